"""Expression bases on 3DDFA's 53215-vertex subset of the BFM 2009, and their transfer to the BFM.

Formats, exactly as distributed:

- 3DDFA ``Model_Expression.mat``: ``w_exp (3·53215, E)`` (E = 29; x1 y1 z1 x2 … interleaved,
  BFM units = micrometres), ``mu_exp (3·53215, 1)``, ``sigma_exp (E, 1)``. The original
  ``prepareExpressionBFM.m`` adds ``w_exp`` columns to the BFM mean *unscaled*, so
  ``--expression-scale as-is`` (the default for 3DDFA) keeps them so; ``sigma`` multiplies
  column k by ``sigma_exp[k]`` taken as a standard deviation.
- Deep3DFaceRecon ``Exp_Pca.bin`` (little endian): int32 ``n``, float32 mean ``(3·53215,)``,
  float32 components, ``n`` rows of ``3·53215`` (component-major, x y z interleaved per vertex),
  with ``std_exp.txt`` (``n`` standard deviations, whitespace separated). Deep3DFaceRecon scales
  the components by the standard deviations and divides by 1e5 for its BFM in decimetres, so
  ``components · std`` is in BFM units (micrometres): ``sigma`` is this format's default.
- ``map_tddfa_to_basel.mat`` (original code): ``map_tddfa_to_basel (1, 53215)``, 0-based BFM
  vertex of each expression vertex. Deep3DFaceRecon's own ``BFM_exp_idx.mat`` plays the same
  role; we assume Exp_Pca.bin's vertices are in 3DDFA's order (both come from the same subset).

Both means (``mu_exp``, Exp_Pca's mean) are ignored, as the original code and Deep3DFaceRecon do:
the mean shape is the BFM's. ``expressions_on_bfm`` places the columns on the mapped BFM
vertices and fills the rest (the mouth interior, 275 vertices on the real map) by a Laplace
solve with the cotangent Laplacian of the BFM mean, mapped vertices fixed.
"""

from __future__ import annotations

import igl
import numpy as np

from ..errors import AssetError
from ..linear_model import require_file
from ..matlab import as_float, load_mat, require
from ..topology import laplace_extend

UM_PER_MM = 1000.0
SCALES = ("as-is", "sigma")
FORMATS = ("3ddfa", "deep3dface")


def read_map(path, n_vertices: int) -> np.ndarray:
    """``(V,) int64``: 0-based BFM vertex of each expression vertex, checked against the mesh."""
    data = load_mat(path, ["map_tddfa_to_basel"])
    require(data, ["map_tddfa_to_basel"], path)
    raw = np.asarray(data["map_tddfa_to_basel"])
    if raw.dtype.kind not in "iuf" or raw.ndim > 2 or min(raw.shape, default=0) > 1:
        raise AssetError(f"'map_tddfa_to_basel' must be a 1×V index vector, got {raw.shape} {raw.dtype}", path)
    mapping = raw.ravel().astype(np.int64)
    if mapping.min() < 0 or mapping.max() >= n_vertices:
        raise AssetError(f"map indices must be 0-based vertices 0..{n_vertices - 1} of the {n_vertices}-vertex mesh, "
                         f"got {mapping.min()}..{mapping.max()}", path)
    if len(np.unique(mapping)) != len(mapping):
        raise AssetError("map has repeated vertex indices", path)
    return mapping


def _columns(matrix: np.ndarray, n: int, name: str, path) -> np.ndarray:
    """``(3n, E)`` interleaved columns → ``(E, n, 3)``."""
    if matrix.ndim != 2 or matrix.shape[0] != 3 * n:
        raise AssetError(f"'{name}' must be ({3 * n}, E) for {n} vertices, got {matrix.shape}", path)
    return matrix.T.reshape(matrix.shape[1], n, 3)


def read_tddfa(path, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """``w_exp`` as ``(E, n, 3)`` mm (unscaled) and ``sigma_exp (E,)`` from ``Model_Expression.mat``."""
    data = load_mat(path, ["w_exp", "sigma_exp", "mu_exp"])
    require(data, ["w_exp", "sigma_exp"], path)
    w_exp = as_float(data["w_exp"], "w_exp", path)
    components = _columns(w_exp, n_vertices, "w_exp", path) / UM_PER_MM
    sigma = as_float(data["sigma_exp"], "sigma_exp", path).ravel()
    if sigma.shape != (len(components),):
        raise AssetError(f"'sigma_exp' has {sigma.size} values for {len(components)} columns of 'w_exp'", path)
    return components, sigma


def read_deep3dface(path, std_path=None, n_vertices: int = 53215) -> tuple[np.ndarray, np.ndarray]:
    """``Exp_Pca.bin`` components ``(n, V, 3)`` mm (unscaled) and ``std_exp.txt`` ``(n,)``."""
    path = require_file(path)
    std_path = require_file(path.parent / "std_exp.txt" if std_path is None else std_path)
    size = path.stat().st_size
    if size < 4:
        raise AssetError(f"file has {size} bytes, too short for the int32 component count", path)
    with open(path, "rb") as handle:
        count = int(np.frombuffer(handle.read(4), dtype="<i4")[0])
        expected = 4 + 4 * 3 * n_vertices * (1 + count)
        if count <= 0 or size != expected:
            raise AssetError(f"header says {count} components on {n_vertices} vertices, i.e. {expected} bytes; "
                             f"the file has {size}", path)
        handle.seek(4 + 4 * 3 * n_vertices)  # skip the mean (unused, as in Deep3DFaceRecon)
        components = np.frombuffer(handle.read(), dtype="<f4").astype(np.float64).reshape(count, n_vertices, 3)
    if not np.isfinite(components).all():
        raise AssetError("components have NaN/Inf values", path)
    try:
        std = np.loadtxt(std_path, dtype=np.float64, ndmin=1).ravel()
    except ValueError as err:
        raise AssetError(f"not a list of numbers ({err})", std_path) from None
    if std.shape != (count,) or not (std > 0).all():
        raise AssetError(f"expected {count} positive standard deviations (one per Exp_Pca.bin component), got {std.size}", std_path)
    return components / UM_PER_MM, std


def expressions_on_bfm(vertices: np.ndarray, faces: np.ndarray, components: np.ndarray, mapping: np.ndarray) -> np.ndarray:
    """``(E, N, 3)``: ``components (E, V, 3)`` on BFM vertices ``mapping (V,)``, the rest Laplace-filled.

    The fill solves ``L e = 0`` on the unmapped vertices with ``e`` fixed on the mapped ones,
    ``L = igl.cotmatrix(vertices, faces)`` (the cotangent Laplacian of the BFM mean); the
    result is linear in the components and exact on the mapped vertices. (The original code
    solves the least-squares system ``[L; S] x = [L v; S v + w]`` instead, which also moves the
    mapped vertices slightly.)
    """
    n = len(vertices)
    e, v, _ = components.shape
    known = np.zeros(n, dtype=bool)
    known[mapping] = True
    values = np.zeros((n, 3 * e))
    values[mapping] = components.transpose(1, 0, 2).reshape(v, 3 * e)
    laplacian = igl.cotmatrix(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    filled = laplace_extend(laplacian, known, values)  # (N, 3E)
    return filled.reshape(n, e, 3).transpose(1, 0, 2)


def scaled(components: np.ndarray, deviations: np.ndarray, scale: str) -> np.ndarray:
    if scale not in SCALES:
        raise AssetError(f"--expression-scale must be one of {', '.join(SCALES)}, got {scale!r}")
    return components * deviations[:, None, None] if scale == "sigma" else components
