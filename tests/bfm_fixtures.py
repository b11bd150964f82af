"""Fixture files in the exact formats of the Basel Face Model path, without any licensed data.

No BFM, 3DDFA or Deep3DFaceRecon file exists in this project; these writers make files with the
same variable names, layouts, dtypes and (where it matters) sizes:

- ``bfm_like_mesh()``: the real ``BFM_UV.mat`` (53490 vertices) triangulated with scipy's
  Delaunay on the subject's right half (u <= 0.5) and mirrored, so the mesh is a topologically
  symmetric disk with 106466 triangles (the BFM 2009's own count), lifted to a face-like surface;
- ``write_bfm2009_mat``: ``01_MorphableModel.mat`` (v5): shapeMU (3N, 1) and shapePC (3N, K) in
  micrometres (x1 y1 z1 x2 ... interleaved), shapeEV (K, 1) standard deviations, tl (M, 3)
  1-based and wound clockwise seen from the front (the BFM's winding, opposite to ours);
- ``write_tddfa_expressions``: ``Model_Expression.mat`` on the real 53215-entry map;
- ``write_exp_pca_bin``: ``Exp_Pca.bin`` (int32 count, float32 mean, float32 components row by row)
  and ``std_exp.txt``;
- ``write_bfm2017_h5``: the Statismo layout of ``model2017-1_*.h5`` (small mesh, mm);
- ``write_v73_mat``: a MATLAB v7.3 file (HDF5, arrays stored transposed) written with h5py.

The 53490-vertex files are built once per test session (``bfm_files``).
"""

from __future__ import annotations

import struct
from pathlib import Path

import h5py
import numpy as np
import scipy.io
from scipy.spatial import Delaunay, cKDTree

from tests.conftest import SHARED_DATA

BFM_DIR = SHARED_DATA / "bfm"
N_BFM = 53490
N_TDDFA = 53215
UM = 1000.0  # micrometres per mm

_CACHE: dict = {}


def paper_uv() -> np.ndarray:
    """``(53490, 2)`` the paper's embedding as stored (U, V), V = 1 at the forehead."""
    return np.asarray(scipy.io.loadmat(BFM_DIR / "BFM_UV.mat")["UV"], dtype=np.float64)


def tddfa_map() -> np.ndarray:
    """``(53215,)`` 0-based BFM vertex of each 3DDFA expression vertex (the real map)."""
    return np.asarray(scipy.io.loadmat(BFM_DIR / "map_tddfa_to_basel.mat")["map_tddfa_to_basel"], dtype=np.int64).ravel()


def _signed_area(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


def symmetric_delaunay(uv: np.ndarray) -> np.ndarray:
    """``(M, 3)`` triangles of an exactly mirror-symmetric (U ↔ 1 − U) point set, counter-clockwise in (U, V)."""
    _, mirror = cKDTree(uv).query(np.column_stack([1.0 - uv[:, 0], uv[:, 1]]))
    half = np.flatnonzero(uv[:, 0] <= 0.5)
    right = half[Delaunay(uv[half]).simplices]
    faces = np.concatenate([right, mirror[right]])
    flip = _signed_area(uv, faces) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def flip_ears(faces: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Flip the interior edge of every triangle whose three vertices are all on the boundary.

    Delaunay leaves the square's corner vertices in one triangle each; an embedding that pins a
    different vertex to the corner would put all three on one side (zero area). A mesh made for
    flattening has no such ears, so the fixture flips each ear's interior edge.
    """
    from mmstn_assets.topology import boundary_loops

    faces = faces.copy()
    outer = np.zeros(len(uv), dtype=bool)
    outer[boundary_loops(faces)[0]] = True
    for t in np.flatnonzero(outer[faces].all(axis=1)):
        tri = faces[t]
        for k in range(3):
            a, b = tri[(k + 1) % 3], tri[(k + 2) % 3]  # edge opposite tri[k]
            other = np.flatnonzero((faces == a).any(1) & (faces == b).any(1) & (np.arange(len(faces)) != t))
            if len(other) == 1:
                c = int(np.setdiff1d(faces[other[0]], [a, b])[0])
                faces[t], faces[other[0]] = (tri[k], a, c), (tri[k], c, b)
                break
    flip = _signed_area(uv, faces) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def face_surface(uv: np.ndarray) -> np.ndarray:
    """``(N, 3)`` mm: a face-like height field over the paper's (U, V), +x subject's left, +y up, +z front.

    A dome with a nose, brow ridge and a slight asymmetry (0.3 mm) so the mirror plane is not exact.
    """
    x = (uv[:, 0] - 0.5) * 160.0
    y = (uv[:, 1] - 0.5) * 200.0
    z = (70.0 * np.exp(-((x / 75.0) ** 2 + (y / 100.0) ** 2))
         + 22.0 * np.exp(-((x / 11.0) ** 2 + ((y - 5.0) / 20.0) ** 2))
         + 6.0 * np.exp(-(((np.abs(x) - 30.0) / 18.0) ** 2 + ((y - 40.0) / 8.0) ** 2))
         + 0.3 * np.sin(x / 25.0))
    return np.column_stack([x, y, z])


def bfm_like_mesh() -> tuple[np.ndarray, np.ndarray]:
    """``vertices (53490, 3)`` mm and ``faces (106466, 3)`` 0-based with +z normals (our winding)."""
    if "mesh" not in _CACHE:
        uv = paper_uv()
        _CACHE["mesh"] = (face_surface(uv), flip_ears(symmetric_delaunay(uv), uv))
    return _CACHE["mesh"]


def smooth_fields(vertices: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``(count, N, 3)`` smooth displacement fields (mm) over a face-sized mesh."""
    rng = np.random.default_rng(seed)
    x, y = vertices[:, 0] / 80.0, vertices[:, 1] / 100.0
    out = np.empty((count, len(vertices), 3))
    for k in range(count):
        a = rng.normal(size=(3, 4))
        for d in range(3):
            out[k, :, d] = a[d, 0] * np.sin((k + 1) * x + a[d, 1]) + a[d, 2] * np.cos((k % 3 + 1) * y + a[d, 3])
    return out


def write_bfm2009_mat(path: Path, vertices, faces, identity_unit, stddev, offset_um=(1000.0, -4000.0, 25000.0), drop=(), dtype=np.float32) -> Path:
    """``01_MorphableModel.mat`` (v5). ``identity_unit (K, N, 3)`` orthonormal when flattened; ``stddev (K,)`` mm."""
    k = len(identity_unit)
    shape_pc = identity_unit.reshape(k, -1).T  # (3N, K), x1 y1 z1 x2 ...
    data = {
        "shapeMU": ((vertices * UM + np.asarray(offset_um)).reshape(-1, 1)).astype(dtype),
        "shapePC": shape_pc.astype(dtype),
        "shapeEV": (np.asarray(stddev) * UM).reshape(-1, 1).astype(dtype),
        "tl": (faces[:, [0, 2, 1]] + 1).astype(np.int32),  # 1-based, clockwise from the front (BFM winding)
        "segbin": np.zeros((len(vertices), 4), dtype=np.uint8),
    }
    for name in drop:
        data.pop(name)
    scipy.io.savemat(path, data, format="5", do_compression=False)
    return path


def orthonormal_basis(vertices: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``(count, N, 3)`` smooth fields orthonormalised as (3N,) vectors (like shapePC's columns)."""
    fields = smooth_fields(vertices, count, seed).reshape(count, -1)
    q, _ = np.linalg.qr(fields.T)
    return q.T.reshape(count, -1, 3)


def write_tddfa_expressions(path: Path, w_exp_mm: np.ndarray, sigma, drop=(), dtype=np.float32) -> Path:
    """``Model_Expression.mat``: ``w_exp_mm (E, 53215, 3)`` → w_exp (3·53215, E) µm, mu_exp, sigma_exp (E, 1)."""
    e, n, _ = w_exp_mm.shape
    data = {
        "mu_exp": np.zeros((3 * n, 1), dtype=dtype),
        "w_exp": (w_exp_mm.reshape(e, -1).T * UM).astype(dtype),
        "sigma_exp": np.asarray(sigma, dtype=dtype).reshape(-1, 1),
    }
    for name in drop:
        data.pop(name)
    scipy.io.savemat(path, data, format="5", do_compression=False)
    return path


def write_exp_pca_bin(path: Path, components_um: np.ndarray, std, truncate: int = 0) -> Path:
    """``Exp_Pca.bin``: int32 n, float32 mean (3·53215), float32 n rows of 3·53215; ``std_exp.txt`` beside it."""
    n = len(components_um)
    mean = np.zeros(components_um.shape[1] * 3, dtype="<f4")
    payload = struct.pack("<i", n) + mean.tobytes() + components_um.reshape(n, -1).astype("<f4").tobytes()
    path.write_bytes(payload[: len(payload) - truncate] if truncate else payload)
    (path.parent / "std_exp.txt").write_text("\n".join(f"{s:.6f}" for s in std) + "\n")
    return path


def write_bfm2017_h5(path: Path, vertices, faces, identity_unit, variance, expression_unit, expression_variance, reverse_winding=False) -> Path:
    """Statismo layout: ``shape/model/{mean,pcaBasis,pcaVariance}``, ``shape/representer/{points,cells}`` (mm),
    ``expression/model/...``; pcaBasis (3N, K) orthonormal columns, pcaVariance variances, cells (3, M) 0-based."""
    cells = faces[:, [0, 2, 1]] if reverse_winding else faces
    with h5py.File(path, "w") as f:
        f["shape/model/mean"] = vertices.reshape(-1).astype(np.float32)
        f["shape/model/pcaBasis"] = identity_unit.reshape(len(identity_unit), -1).T.astype(np.float32)
        f["shape/model/pcaVariance"] = np.asarray(variance, dtype=np.float32)
        f["shape/representer/points"] = vertices.T.astype(np.float32)
        f["shape/representer/cells"] = cells.T.astype(np.uint32)
        f["expression/model/mean"] = np.zeros(vertices.size, dtype=np.float32)
        f["expression/model/pcaBasis"] = expression_unit.reshape(len(expression_unit), -1).T.astype(np.float32)
        f["expression/model/pcaVariance"] = np.asarray(expression_variance, dtype=np.float32)
        f["expression/representer/points"] = vertices.T.astype(np.float32)
    return path


def write_v73_mat(path: Path, arrays: dict) -> Path:
    """A MATLAB v7.3 file: HDF5 with a 512-byte user block, each variable stored transposed."""
    with h5py.File(path, "w", userblock_size=512) as f:
        for name, value in arrays.items():
            value = np.asarray(value)
            if value.ndim == 1:
                value = value[:, None]
            f.create_dataset(name, data=value.T)
            f[name].attrs["MATLAB_class"] = np.bytes_("double" if value.dtype.kind == "f" else "int32")
    with open(path, "r+b") as handle:
        text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
        handle.write(text.ljust(116) + b"\x00" * 8 + b"\x00\x02IM")  # subsystem offset, version 0x0200, endian
    return path


def bfm_files(tmp_path_factory) -> dict:
    """The 53490-vertex fixture set, written once per session: paths and the arrays behind them."""
    if "files" in _CACHE:
        return _CACHE["files"]
    folder = tmp_path_factory.mktemp("bfm-fixture")
    vertices, faces = bfm_like_mesh()
    identity_unit = orthonormal_basis(vertices, 8, seed=1)
    stddev = np.array([1600.0, 1200.0, 900.0, 700.0, 500.0, 400.0, 300.0, 250.0])  # mm per unit (3N,)-vector: a few mm a vertex
    mapping = tddfa_map()
    w_exp = smooth_fields(vertices[mapping], 29, seed=2) * 2.0  # mm on the 53215 vertices
    sigma = np.linspace(3.0, 0.5, 29)
    exp_unit = orthonormal_basis(vertices[mapping], 7, seed=3)
    files = {
        "folder": folder,
        "bfm": write_bfm2009_mat(folder / "01_MorphableModel.mat", vertices, faces, identity_unit, stddev),
        "tddfa": write_tddfa_expressions(folder / "Model_Expression.mat", w_exp, sigma),
        "deep3d": write_exp_pca_bin(folder / "Exp_Pca.bin", exp_unit, np.linspace(20000.0, 5000.0, 7)),
        "vertices": vertices, "faces": faces, "identity_unit": identity_unit, "stddev": stddev,
        "w_exp": w_exp, "sigma": sigma, "exp_unit": exp_unit, "map": mapping,
    }
    _CACHE["files"] = files
    return files
