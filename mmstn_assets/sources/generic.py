"""Generic linear model: a mean mesh (any format trimesh reads: OBJ, PLY, OFF, STL) plus a basis.

The basis file is an ``.npz`` with:

- ``identity`` ``(K, N, 3)`` float, mm, and optionally ``identity_std`` ``(K,)`` (standard
  deviations; when present the components are multiplied by them, otherwise they are taken as
  already scaled so that alpha ~ N(0, I));
- optionally ``expression`` ``(E, N, 3)`` and ``expression_std`` ``(E,)``, same rules;
- optionally ``landmarks_<set>`` ``(L,)`` int vertex indices (-1 undefined) and
  ``landmark_names_<set>`` ``(L,)`` str.

``N`` must equal the mesh's vertex count (vertices are read without merging or reordering).
"""

from __future__ import annotations

import zipfile

import numpy as np

from ..errors import AssetError
from ..linear_model import LinearFaceModel, input_record, require_file


def _scaled(data, key: str, n: int, path) -> np.ndarray:
    if key not in data:
        return np.zeros((0, n, 3))
    basis = np.asarray(data[key], dtype=np.float64)
    if basis.ndim == 2 and basis.shape[0] == 3 * n:  # (3N, K) column layout
        basis = basis.T.reshape(-1, n, 3)
    if basis.ndim != 3 or basis.shape[1:] != (n, 3):
        raise AssetError(f"'{key}' must be (K, {n}, 3) for the {n}-vertex mesh, got {basis.shape}", path)
    if not np.isfinite(basis).all():
        raise AssetError(f"'{key}' has NaN/Inf values", path)
    std_key = f"{key}_std"
    if std_key in data:
        std = np.asarray(data[std_key], dtype=np.float64).ravel()
        if std.shape != (len(basis),):
            raise AssetError(f"'{std_key}' must be ({len(basis)},), got {std.shape}", path)
        basis = basis * std[:, None, None]
    return basis


def read_generic(mesh=None, basis=None, **_ignored) -> LinearFaceModel:
    """Read ``mesh`` (trimesh) and ``basis`` (.npz) into a LinearFaceModel."""
    import trimesh

    if mesh is None or basis is None:
        raise AssetError("the generic source needs --mesh and --basis")
    mesh_path, basis_path = require_file(mesh), require_file(basis)
    try:
        loaded = trimesh.load(mesh_path, force="mesh", process=False, maintain_order=True)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise AssetError(f"cannot read mesh ({type(err).__name__}: {err})", mesh_path) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise AssetError("no triangle mesh in file", mesh_path)
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    n = len(vertices)
    try:
        data = dict(np.load(basis_path, allow_pickle=False))
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise AssetError(f"cannot read .npz basis ({err})", basis_path) from None
    if "identity" not in data:
        raise AssetError("basis file has no 'identity' array", basis_path)
    identity = _scaled(data, "identity", n, basis_path)
    expression = _scaled(data, "expression", n, basis_path)
    landmarks = {}
    for key in data:
        if key.startswith("landmarks_"):
            name = key[len("landmarks_"):]
            index = np.asarray(data[key], dtype=np.int64).ravel()
            if index.max(initial=-1) >= n:
                raise AssetError(f"'{key}' has vertex indices beyond the mesh's {n} vertices", basis_path)
            names = [str(s) for s in data.get(f"landmark_names_{name}", [f"{name}{i:02d}" for i in range(len(index))])]
            landmarks[name] = (names, index)
    model = LinearFaceModel(
        vertices=vertices,
        faces=faces,
        identity=identity,
        expression=expression,
        identity_names=[f"id{k:02d}" for k in range(len(identity))],
        expression_names=[f"exp{k:02d}" for k in range(len(expression))],
        landmarks=landmarks,
        source="generic",
        inputs=[input_record(mesh_path), input_record(basis_path)],
    )
    return model.validate(basis_path)
