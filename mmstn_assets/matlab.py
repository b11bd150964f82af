"""MATLAB files: a reader for v5 and v7.3 ``.mat``, the paper's UV file, and the original code's model.

- ``load_mat``: v5 (and v4/v6/v7) through ``scipy.io.loadmat``; v7.3 files are HDF5 and are read
  with h5py, each variable transposed back (MATLAB writes column-major arrays, so an (m, n)
  MATLAB matrix is an (n, m) HDF5 dataset).
- ``read_paper_uv``: ``BFM_UV.mat`` (``UV (N, 2)``, U = 0 the subject's right, **V = 1 the
  forehead**) → our ``uv (N, 2)`` with v = 0 the forehead, i.e. ``(u, v) = (U, 1 − V)``.
- ``import_model`` / ``export_model``: the ``model.mat`` written by the original
  ``prepareModel/resampleModel.m`` (``nverts = res²``, ``shapeMU (3·res², 1)`` mm, ``shapePC
  (3·res², D)`` mm per unit coefficient, both x1 y1 z1 x2 … interleaved, ``faces (F, 3)``
  1-based). Its grid vertex k (0-based) is our grid row ``k // res``, column ``k % res``: the
  original samples ``gridx(:)`` column-major after transposing, so MATLAB's first index runs
  along our columns (u = U) and its flipped second index along our rows (v = 1 − V).
"""

from __future__ import annotations

import numpy as np
import scipy.io

from . import __version__, remesh
from mmstn_format.atomic import atomic_path
from .errors import AssetError
from .geometry_image import GeometryImage, LandmarkSet
from .landmark_sets import AFLW21_FROM_IBUG, IBUG68_NAMES
from .linear_model import input_record, require_file
from .quality import quality_report

MATLAB_IMPORT = "3DMMasSTN model.mat"


def load_mat(path, names: list[str] | None = None) -> dict[str, np.ndarray]:
    """Variables of a ``.mat`` file (all, or only ``names``) as numpy arrays, MATLAB shapes kept."""
    path = require_file(path)
    try:
        data = scipy.io.loadmat(path, variable_names=names)
    except NotImplementedError:  # "Please use HDF reader for matlab v7.3 files"
        return _load_v73(path, names)
    except (ValueError, TypeError, OSError, EOFError, scipy.io.matlab.MatReadError) as err:
        import h5py

        if h5py.is_hdf5(path):  # a v7.3 file whose header scipy does not recognise
            return _load_v73(path, names)
        raise AssetError(f"cannot read MATLAB file ({err})", path) from None
    return {k: v for k, v in data.items() if not k.startswith("__")}


def _load_v73(path, names) -> dict[str, np.ndarray]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise AssetError(f"cannot read MATLAB v7.3 file ({str(err).splitlines()[0]})", path) from None
    out = {}
    with f:
        from mmstn_format.safe_hdf5 import unsafe_object

        unsafe = unsafe_object(f)
        if unsafe:
            raise AssetError(unsafe, path)
        for name in names if names is not None else list(f.keys()):
            if name not in f or not isinstance(f[name], h5py.Dataset):
                continue
            value = f[name][()]
            out[name] = value.T if value.ndim >= 2 else value
    return out


def require(data: dict, names: list[str], path) -> None:
    """AssetError naming the file and the first missing variable."""
    for name in names:
        if name not in data:
            raise AssetError(f"missing variable '{name}' (expected {', '.join(names)})", path)


def as_float(value, name: str, path) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "fiu":
        raise AssetError(f"variable '{name}' is not numeric ({array.dtype})", path)
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise AssetError(f"variable '{name}' has NaN/Inf values", path)
    return array


def read_paper_uv(path, n_vertices: int | None = None) -> np.ndarray:
    """``uv (N, 2)`` in our convention from a ``.mat`` with variable ``UV`` in the paper's (V up)."""
    data = load_mat(path, ["UV"])
    require(data, ["UV"], path)
    uv = as_float(data["UV"], "UV", path)
    if uv.ndim != 2 or uv.shape[1] != 2 or (n_vertices is not None and len(uv) != n_vertices):
        expected = f"({n_vertices}, 2)" if n_vertices is not None else "(N, 2)"
        raise AssetError(f"'UV' must be {expected}, got {uv.shape}", path)
    return np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])


def original_grid_faces(res: int) -> np.ndarray:
    """``(2 (res−1)², 3)`` 1-based faces exactly as ``resampleModel.m`` writes them (loop i outer, j inner)."""
    i, j = np.meshgrid(np.arange(1, res), np.arange(1, res), indexing="ij")
    i, j = i.ravel(), j.ravel()
    sub = lambda a, b: a + (b - 1) * res  # noqa: E731  MATLAB sub2ind([res res], a, b)
    first = np.column_stack([sub(i, j), sub(i + 1, j), sub(i, j + 1)])
    second = np.column_stack([sub(i + 1, j + 1), sub(i, j + 1), sub(i + 1, j)])
    return np.stack([first, second], axis=1).reshape(-1, 3)


def _landmark_names(name: str, count: int) -> list[str]:
    if name == "ibug68" and count == 68:
        return list(IBUG68_NAMES)
    if name == "aflw21" and count == 21:
        return [n for n, _ in AFLW21_FROM_IBUG]
    return [f"{name}{i:02d}" for i in range(count)]


def import_model(path, landmarks: dict | None = None, n_expression: int = 0) -> GeometryImage:
    """The original's ``model.mat`` → a schema-v1 ``GeometryImage`` (centred by a recorded translation).

    Args:
        path: ``model.mat`` with ``nverts``, ``shapeMU``, ``shapePC`` (``faces`` is not needed:
            the grid is rebuilt with our +z-wound faces).
        landmarks: set name → ``.anl`` of 1-based grid vertex indices.
        n_expression: how many of the last shapePC columns are expression components.
    """
    from .anl import read_anl

    data = load_mat(path, ["nverts", "shapeMU", "shapePC", "faces"])
    require(data, ["nverts", "shapeMU", "shapePC"], path)
    nverts = int(round(float(np.asarray(data["nverts"]).ravel()[0])))
    res = int(round(np.sqrt(nverts)))
    if res * res != nverts or res < 2:
        raise AssetError(f"nverts = {nverts} is not the square of a grid size", path)
    mean = as_float(data["shapeMU"], "shapeMU", path).ravel()
    if mean.size != 3 * nverts:
        raise AssetError(f"'shapeMU' has {mean.size} values, expected 3·nverts = {3 * nverts}", path)
    shape_pc = as_float(data["shapePC"], "shapePC", path)
    if shape_pc.ndim != 2 or shape_pc.shape[0] != 3 * nverts:
        raise AssetError(f"'shapePC' must be ({3 * nverts}, D), got {shape_pc.shape}", path)
    d = shape_pc.shape[1]
    if not 0 <= n_expression <= d:
        raise AssetError(f"--n-expression {n_expression} is more than the {d} components of 'shapePC'", path)
    mean = mean.reshape(res, res, 3)  # vertex k -> row k // res, column k % res
    basis = shape_pc.T.reshape(d, res, res, 3)
    translation = -np.array([0.5 * (mean[..., 0] + mean[:, ::-1, 0]).mean(), mean[..., 1].mean(), mean[..., 2].mean()])
    mean = mean + translation
    valid = np.ones((res, res), dtype=np.uint8)
    grid = remesh.grid_uv(res, res)
    sets, checks, inputs = {}, {}, [input_record(path)]
    for name, anl_path in (landmarks or {}).items():
        index, available = read_anl(anl_path, nverts)
        names = _landmark_names(name, len(index))
        sets[name] = LandmarkSet(names, grid[index], available)
        checks[name] = (names, grid[index], mean.reshape(-1, 3)[index], available)
        inputs.append(input_record(anl_path))
    quality = quality_report(mean, valid, np.zeros((res, res)), 0, checks)
    n_identity = d - n_expression
    provenance = {
        "tool": f"mmstn_assets {__version__}",
        "source": "matlab",
        "inputs": inputs,
        "parameters": {"n_identity": n_identity, "n_expression": n_expression},
        "centring": {"rotation": np.eye(3).tolist(), "translation_mm": translation.tolist()},
        "imported_from": {"format": MATLAB_IMPORT, "translation_mm": translation.tolist(),
                          "vertex_order": "k = row * res + col (row 0 forehead, column 0 subject's right)"},
        "grid": {"height": res, "width": res},
    }
    return GeometryImage(
        mean=mean, basis=basis, basis_names=[f"id{k:02d}" for k in range(n_identity)] + [f"exp{k:02d}" for k in range(n_expression)],
        faces=remesh.grid_faces(res, res), valid=valid, landmarks=sets, source_vertices=mean.reshape(-1, 3),
        source_faces=remesh.grid_faces(res, res).astype(np.int64), source_uv=grid, n_identity=n_identity,
        n_expression=n_expression, source="matlab", provenance=provenance, quality=quality,
    )


def nearest_grid_vertex(uv: np.ndarray, res: int) -> np.ndarray:
    """``(L,)`` 0-based grid vertex (row-major) nearest to each ``uv (L, 2)``."""
    col = np.clip(np.rint(uv[:, 0] * (res - 1)), 0, res - 1).astype(np.int64)
    row = np.clip(np.rint(uv[:, 1] * (res - 1)), 0, res - 1).astype(np.int64)
    return row * res + col


def export_model(image: GeometryImage, out, landmarks_dir=None) -> list:
    """Write ``image`` as the original's ``model.mat`` (v5); returns the written paths.

    The mean is written in the frame it had before ``import_model`` centred it (when the file
    came from there), so import → export reproduces the original file to float32 precision.
    ``landmarks_dir``: also write ``Landmarks<L>_<res>.anl`` (sets aflw21/ibug68) or
    ``<set>_<res>.anl``, each point at its nearest grid vertex.
    """
    from .anl import write_anl

    if image.height != image.width:
        raise AssetError(f"the original's model.mat needs a square grid, this model is {image.height}x{image.width}")
    res = image.height
    mean = image.mean.astype(np.float64)
    imported = image.provenance.get("imported_from", {})
    if imported.get("format") == MATLAB_IMPORT:
        mean = mean - np.asarray(imported["translation_mm"])
    data = {
        "nverts": np.array([[float(res * res)]]),
        "shapeMU": mean.reshape(-1, 1),
        "shapePC": image.basis.astype(np.float64).reshape(len(image.basis), -1).T,
        "faces": original_grid_faces(res).astype(np.float64),
    }
    with atomic_path(out) as temporary:
        scipy.io.savemat(temporary, data, format="5", appendmat=False, do_compression=False)
    written = [out]
    if landmarks_dir is not None:
        from pathlib import Path

        folder = Path(landmarks_dir)
        for name, marks in image.landmarks.items():
            stem = {"aflw21": "Landmarks21", "ibug68": "Landmarks68"}.get(name, name)
            target = folder / f"{stem}_{res}.anl"
            header = [f"{len(marks.names)} landmarks '{name}' as 1-based vertices of the {res}x{res} grid (mmstn-assets export-matlab)",
                      "vertex k (0-based) = row * res + col; row 0 forehead, column 0 the subject's right", ""]
            write_anl(target, nearest_grid_vertex(np.asarray(marks.uv, dtype=np.float64), res), header, marks.available)
            written.append(target)
    return written
