"""Surrey Face Model (eos format): ``sfm_shape_3448.bin`` + 6 expression blendshapes.

Files (all in one folder, as in eos's ``share/``):
``sfm_shape_3448.bin`` (PCA shape model: mean, orthonormal basis (3N, 63), eigenvalues =
variances, mm), ``expression_blendshapes_3448.bin`` (6 blendshapes, mm offsets),
``ibug_to_sfm.txt`` (TOML iBUG→vertex map), ``sfm_reference_symmetry.txt`` (1-based mirror
vertex of the first 845 vertices; used as the seed of the mirror map).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from ..contour import read_eos_contours
from ..errors import AssetError
from ..landmark_sets import IBUG68_NAMES
from ..linear_model import LinearFaceModel, input_record, require_file
from ..merge import blendshape_basis

SHAPE_FILE = "sfm_shape_3448.bin"
BLENDSHAPE_FILE = "expression_blendshapes_3448.bin"
LANDMARK_FILE = "ibug_to_sfm.txt"
SYMMETRY_FILE = "sfm_reference_symmetry.txt"
CONTOUR_FILE = "sfm_model_contours.json"


def read_ibug_map(path, n_vertices: int) -> np.ndarray:
    """iBUG-68 → vertex index (68,) int64, -1 where the file has no mapping (eos TOML)."""
    path = require_file(path)
    try:
        table = tomllib.loads(path.read_text())["landmark_mappings"]
    except (tomllib.TOMLDecodeError, KeyError, UnicodeDecodeError) as err:
        raise AssetError(f"not an eos landmark map ({err})", path) from None
    index = np.full(68, -1, dtype=np.int64)
    for key, vertex in table.items():
        point = int(key)
        if not 1 <= point <= 68 or not 0 <= int(vertex) < n_vertices:
            raise AssetError(f"landmark {key} = {vertex} is outside iBUG 1..68 / vertices 0..{n_vertices - 1}", path)
        index[point - 1] = int(vertex)
    return index


def read_reference_symmetry(path, n_vertices: int) -> np.ndarray:
    """Mirror hint (N,) int64: 0-based mirror of the listed vertices, -1 for the rest."""
    path = require_file(path)
    try:
        listed = np.loadtxt(path, comments="#", dtype=np.int64, ndmin=1) - 1
    except ValueError as err:
        raise AssetError(f"not a symmetry list ({err})", path) from None
    if listed.min() < 0 or listed.max() >= n_vertices:
        raise AssetError(f"mirror indices outside 1..{n_vertices}", path)
    hint = np.full(n_vertices, -1, dtype=np.int64)
    hint[: len(listed)] = listed
    return hint


def read_sfm(folder, **_ignored) -> LinearFaceModel:
    """Read the SFM from ``folder`` with eos-py; identity scaled by sqrt(eigenvalue)."""
    import eos  # eos-py: the reference reader of its own format

    folder = Path(folder)
    shape_path = require_file(folder / SHAPE_FILE)
    blend_path = require_file(folder / BLENDSHAPE_FILE)
    try:
        shape_model = eos.morphablemodel.load_model(str(shape_path)).get_shape_model()
    except RuntimeError as err:
        raise AssetError(f"cannot read eos morphable model ({err})", shape_path) from None
    try:
        blendshapes = eos.morphablemodel.load_blendshapes(str(blend_path))
    except RuntimeError as err:
        raise AssetError(f"cannot read eos blendshapes ({err})", blend_path) from None

    vertices = np.asarray(shape_model.get_mean(), dtype=np.float64).reshape(-1, 3)
    n = len(vertices)
    faces = np.asarray(shape_model.get_triangle_list(), dtype=np.int64)
    variances = np.asarray(shape_model.get_eigenvalues(), dtype=np.float64)
    orthonormal = np.asarray(shape_model.get_orthonormal_pca_basis(), dtype=np.float64)  # (3N, K)
    identity = (orthonormal * np.sqrt(variances)).T.reshape(-1, n, 3)  # (K, N, 3) mm per sigma

    offsets = np.stack([np.asarray(b.deformation, dtype=np.float64).reshape(n, 3) for b in blendshapes])
    if offsets.shape[1] != n:
        raise AssetError(f"blendshapes have {offsets.shape[1]} vertices, the shape model {n}", blend_path)
    expression, expression_names = blendshape_basis(offsets, [b.name for b in blendshapes])

    files = [shape_path, blend_path]
    landmarks = {}
    if (folder / LANDMARK_FILE).is_file():
        landmarks["ibug68"] = (list(IBUG68_NAMES), read_ibug_map(folder / LANDMARK_FILE, n))
        files.append(folder / LANDMARK_FILE)
    hint = None
    if (folder / SYMMETRY_FILE).is_file():
        hint = read_reference_symmetry(folder / SYMMETRY_FILE, n)
        files.append(folder / SYMMETRY_FILE)
    contours = None
    if (folder / CONTOUR_FILE).is_file():
        contours = read_eos_contours(folder / CONTOUR_FILE, n)
        files.append(folder / CONTOUR_FILE)
    model = LinearFaceModel(
        vertices=vertices,
        faces=faces,
        identity=identity,
        expression=expression,
        identity_names=[f"id{k:02d}" for k in range(len(identity))],
        expression_names=expression_names,
        landmarks=landmarks,
        source="sfm",
        inputs=[input_record(p) for p in files],
        parameters={"expression_scaling": "blendshape-pca-rms"},
        mirror_hint=hint,
        contours=contours,
    )
    return model.validate(shape_path)
