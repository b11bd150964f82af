"""Basel Face Model 2009 (``01_MorphableModel.mat``) with optional 3DDFA / Deep3DFaceRecon expressions.

``01_MorphableModel.mat`` (MATLAB v5; v7.3 is read too): ``shapeMU (3N, 1)`` micrometres,
x1 y1 z1 x2 … interleaved; ``shapePC (3N, K)`` orthonormal columns; ``shapeEV (K, 1)`` standard
deviations (not variances), micrometres; ``tl (M, 3)`` 1-based triangles whose front faces are
clockwise (eos's converter swaps two indices for the same reason); N = 53490, K = 199.
Identity component k = ``shapePC(:, k) · shapeEV(k)``, converted to mm, as the original
``prepareExpressionBFM.m`` does.

The BFM frame is ours (+x the subject's left, +y up, +z towards the camera). ``tl`` is reversed
and then checked: the area-weighted mean normal must point to +z (if the stored winding already
does, it is kept; the choice is recorded in ``parameters["tl_winding"]``).

On the 53490-vertex BFM the public files of the original code and of eos (recipes ``3dmmasstn``
and ``eos-bfm``) add: landmark sets ``aflw21`` (``Landmarks21_BFM.anl``), ``ibug68``
(``Landmarks68_BFM.anl``) and ``ibug68_eos`` (``ibug_to_bfm2009.txt``), and the mirror hint (the
exact mirror pairs of the paper's symmetric embedding ``BFM_UV.mat``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..anl import read_anl
from ..errors import AssetError
from ..landmark_sets import AFLW21_FROM_IBUG, IBUG68_NAMES
from ..linear_model import LinearFaceModel, input_record, require_file
from ..matlab import as_float, load_mat, read_paper_uv, require
from . import tddfa
from .sfm import read_ibug_map

N_BFM2009 = 53490
UM_PER_MM = 1000.0
FIELDS = ["shapeMU", "shapePC", "shapeEV", "tl"]


def orient_plus_z(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, bool]:
    """``faces`` wound so the area-weighted normal sum points to +z; True when they were reversed."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    if np.cross(b - a, c - a)[:, 2].sum() < 0:
        return faces[:, [0, 2, 1]].copy(), True
    return faces, False


def public_file(recipe: str, name: str):
    """Path of a public file of a data recipe (mirror, cache or checked download)."""
    from data_recipes import fetch

    return fetch(recipe, progress=False)[name]


def mirror_hint_from_uv(uv: np.ndarray) -> np.ndarray:
    """``(N,)`` mirror vertex of each vertex from an exactly symmetric embedding (u ↔ 1 − u), −1 where none."""
    distance, partner = cKDTree(uv).query(np.column_stack([1.0 - uv[:, 0], uv[:, 1]]))
    hint = np.where(distance < 1e-9, partner, -1)
    hint[(hint >= 0) & (hint[np.maximum(hint, 0)] != np.arange(len(uv)))] = -1  # keep involutive pairs only
    return hint.astype(np.int64)


def read_shape_mat(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """vertices (N, 3) mm, faces (M, 3) 0-based +z, identity (K, N, 3) mm per sigma, winding note."""
    path = require_file(path)
    data = load_mat(path, FIELDS)
    require(data, FIELDS, path)
    mean = as_float(data["shapeMU"], "shapeMU", path).ravel()
    if mean.size % 3:
        raise AssetError(f"'shapeMU' has {mean.size} values, not a multiple of 3", path)
    n = mean.size // 3
    shape_pc = np.asarray(data["shapePC"])
    if shape_pc.ndim != 2 or shape_pc.shape[0] != 3 * n:
        raise AssetError(f"'shapePC' must be ({3 * n}, K) for the {n} vertices of 'shapeMU', got {shape_pc.shape}", path)
    stddev = as_float(data["shapeEV"], "shapeEV", path).ravel()
    if stddev.shape != (shape_pc.shape[1],):
        raise AssetError(f"'shapeEV' has {stddev.size} values for the {shape_pc.shape[1]} columns of 'shapePC'", path)
    tl = np.asarray(data["tl"])
    if tl.ndim != 2 or tl.shape[1] != 3 or tl.dtype.kind not in "iuf":
        raise AssetError(f"'tl' must be (M, 3) 1-based triangles, got {tl.shape}", path)
    if tl.min() < 1 or tl.max() > n:
        raise AssetError(f"'tl' indices must be 1-based vertices 1..{n}, got {tl.min()}..{tl.max()}", path)
    vertices = mean.reshape(n, 3) / UM_PER_MM
    identity = (as_float(shape_pc, "shapePC", path) * (stddev / UM_PER_MM)).T.reshape(-1, n, 3)
    faces, reversed_ = orient_plus_z(vertices, tl.astype(np.int64) - 1)
    return vertices, faces, identity, "reversed (stored clockwise from the front)" if reversed_ else "as stored"


def bfm_landmarks(n: int) -> tuple[dict, list, np.ndarray | None]:
    """Landmark sets, input records and mirror hint from the public BFM 2009 files (N = 53490 only)."""
    if n != N_BFM2009:
        return {}, [], None
    aflw_path = public_file("3dmmasstn", "Landmarks21_BFM.anl")
    ibug_path = public_file("3dmmasstn", "Landmarks68_BFM.anl")
    eos_path = public_file("eos-bfm", "ibug_to_bfm2009.txt")
    uv_path = public_file("3dmmasstn", "BFM_UV.mat")
    aflw, aflw_ok = read_anl(aflw_path, n)
    ibug, ibug_ok = read_anl(ibug_path, n)
    if len(aflw) != 21 or len(ibug) != 68:
        raise AssetError(f"expected 21 and 68 landmarks, got {len(aflw)} and {len(ibug)}", aflw_path)
    sets = {
        "aflw21": ([name for name, _ in AFLW21_FROM_IBUG], np.where(aflw_ok, aflw, -1)),
        "ibug68": (list(IBUG68_NAMES), np.where(ibug_ok, ibug, -1)),
        "ibug68_eos": (list(IBUG68_NAMES), read_ibug_map(eos_path, n)),
    }
    hint = mirror_hint_from_uv(read_paper_uv(uv_path, n))
    return sets, [input_record(p) for p in (aflw_path, ibug_path, eos_path, uv_path)], hint


def read_bfm2009(bfm=None, expressions=None, expression_format=None, expression_scale=None, expression_map=None, **_ignored) -> LinearFaceModel:
    """Read the BFM 2009 and, optionally, an expression basis transferred onto it.

    Args:
        bfm: ``01_MorphableModel.mat`` (default: the ``bfm2009`` data recipe).
        expressions: ``Model_Expression.mat`` (3DDFA) or ``Exp_Pca.bin`` (Deep3DFaceRecon; its
            ``std_exp.txt`` beside it).
        expression_format: ``3ddfa`` or ``deep3dface`` (default: from the suffix, .mat / .bin).
        expression_scale: ``as-is`` or ``sigma`` (default: as-is for 3DDFA, as the original; sigma
            for Deep3DFaceRecon).
        expression_map: ``map_tddfa_to_basel.mat`` (default: the ``3dmmasstn`` recipe's).
    """
    path = require_file(public_file("bfm2009", "01_MorphableModel.mat") if bfm is None else bfm)
    vertices, faces, identity, winding = read_shape_mat(path)
    n = len(vertices)
    landmarks, records, hint = bfm_landmarks(n)
    parameters = {"units": "micrometres converted to mm", "identity_scaling": "shapePC * shapeEV (standard deviations)",
                  "tl_winding": winding}
    expression = np.zeros((0, n, 3))
    inputs = [input_record(path)]
    if expressions is not None:
        expressions = require_file(expressions)
        fmt = expression_format or ("deep3dface" if expressions.suffix.lower() == ".bin" else "3ddfa")
        if fmt not in tddfa.FORMATS:
            raise AssetError(f"--expression-format must be one of {', '.join(tddfa.FORMATS)}, got {fmt!r}")
        scale = expression_scale or ("as-is" if fmt == "3ddfa" else "sigma")
        map_path = require_file(public_file("3dmmasstn", "map_tddfa_to_basel.mat") if expression_map is None else expression_map)
        mapping = tddfa.read_map(map_path, n)
        if fmt == "3ddfa":
            components, deviations = tddfa.read_tddfa(expressions, len(mapping))
            inputs.append(input_record(expressions))
        else:
            components, deviations = tddfa.read_deep3dface(expressions, n_vertices=len(mapping))
            inputs += [input_record(expressions), input_record(expressions.parent / "std_exp.txt")]
        components = tddfa.scaled(components, deviations, scale)
        expression = tddfa.expressions_on_bfm(vertices, faces, components, mapping)
        inputs.append(input_record(map_path))
        parameters.update({
            "expression_format": fmt, "expression_scale": scale,
            "expression_mean": "ignored (the mean shape is the BFM's, as prepareExpressionBFM.m)",
            "expression_fill": "cotangent Laplacian of the BFM mean (igl.cotmatrix), mapped vertices fixed",
            "expression_filled_vertices": int(n - len(mapping)),
        })
    model = LinearFaceModel(
        vertices=vertices, faces=faces, identity=identity, expression=expression,
        identity_names=[f"id{k:02d}" for k in range(len(identity))],
        expression_names=[f"exp{k:02d}" for k in range(len(expression))],
        landmarks=landmarks, source="bfm2009", inputs=inputs + records, parameters=parameters, mirror_hint=hint,
    )
    return model.validate(path)
