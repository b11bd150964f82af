"""Basel Face Model 2017 (``model2017-1_bfm_nomouth.h5``, ``model2017-1_face12_nomouth.h5``), Statismo HDF5.

Layout (identity and expression from one file):
``shape/model/mean (3N,)``, ``shape/model/pcaBasis (3N, K)`` with orthonormal columns,
``shape/model/pcaVariance (K,)`` variances, ``shape/representer/points (3, N)``,
``shape/representer/cells (3, M)`` 0-based triangles, ``expression/model/{mean, pcaBasis,
pcaVariance}`` the same for the expression deformation; all lengths in mm; x1 y1 z1 x2 …
interleaved. What we relied on: eos's ``share/scripts/convert-bfm2017-to-eos.py`` (the basis
"is unit norm" and orthogonal, pcaVariance are variances, cells are transposed to (M, 3)).

Component k = ``pcaBasis(:, k) · sqrt(pcaVariance(k))``. The expression model's mean (a mean
deformation) is added to the shape mean, as eos does when it draws a sample. Cells are checked
to face +z like the BFM 2009's (reversed if not; recorded). ``bfm_nomouth`` files get the
``ibug68`` set from eos's ``ibug_to_bfm2017-1_bfm_nomouth.txt``.
"""

from __future__ import annotations

import numpy as np

from ..errors import AssetError
from ..landmark_sets import IBUG68_NAMES
from ..linear_model import LinearFaceModel, input_record, require_file
from .bfm2009 import orient_plus_z, public_file
from .sfm import read_ibug_map

DATASETS = ["shape/model/mean", "shape/model/pcaBasis", "shape/model/pcaVariance", "shape/representer/cells",
            "expression/model/mean", "expression/model/pcaBasis", "expression/model/pcaVariance"]


def _pca(f, group: str, n: int, path) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(f[f"{group}/model/mean"][()], dtype=np.float64).ravel()
    basis = np.asarray(f[f"{group}/model/pcaBasis"][()], dtype=np.float64)
    variance = np.asarray(f[f"{group}/model/pcaVariance"][()], dtype=np.float64).ravel()
    if mean.shape != (3 * n,):
        raise AssetError(f"'{group}/model/mean' has {mean.size} values, expected 3·{n}", path)
    if basis.ndim != 2 or basis.shape[0] != 3 * n:
        raise AssetError(f"'{group}/model/pcaBasis' must be ({3 * n}, K), got {basis.shape}", path)
    if variance.shape != (basis.shape[1],) or (variance < 0).any():
        raise AssetError(f"'{group}/model/pcaVariance' must be {basis.shape[1]} non-negative variances, got {variance.shape}", path)
    for label, array in ((f"{group}/model/mean", mean), (f"{group}/model/pcaBasis", basis)):
        if not np.isfinite(array).all():
            raise AssetError(f"'{label}' has NaN/Inf values", path)
    return mean.reshape(n, 3), (basis * np.sqrt(variance)).T.reshape(-1, n, 3)


def read_bfm2017(bfm=None, expressions=None, **_ignored) -> LinearFaceModel:
    """Read a BFM 2017 Statismo file (default: the ``bfm2017`` recipe's ``model2017-1_bfm_nomouth.h5``)."""
    import h5py

    if expressions is not None:
        raise AssetError("--expressions is for the bfm2009 source; the BFM 2017 file has its own expression model")
    path = require_file(public_file("bfm2017", "model2017-1_bfm_nomouth.h5") if bfm is None else bfm)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise AssetError(f"not an HDF5 file ({str(err).splitlines()[0]})", path) from None
    with f:
        from mmstn_format.safe_hdf5 import unsafe_object

        unsafe = unsafe_object(f)
        if unsafe:
            raise AssetError(unsafe, path)
        missing = [name for name in DATASETS if name not in f]
        if missing:
            raise AssetError(f"missing dataset '{missing[0]}' (not a BFM 2017 Statismo file)", path)
        n = np.asarray(f["shape/model/mean"]).size // 3
        cells = np.asarray(f["shape/representer/cells"][()])
        if cells.ndim != 2 or cells.shape[0] != 3:
            raise AssetError(f"'shape/representer/cells' must be (3, M), got {cells.shape}", path)
        faces = cells.T.astype(np.int64)
        if faces.min() < 0 or faces.max() >= n:
            raise AssetError(f"'shape/representer/cells' indices must be 0-based vertices 0..{n - 1}, got {faces.min()}..{faces.max()}", path)
        mean, identity = _pca(f, "shape", n, path)
        expression_mean, expression = _pca(f, "expression", n, path)
    vertices = mean + expression_mean
    faces, reversed_ = orient_plus_z(vertices, faces)
    inputs = [input_record(path)]
    landmarks = {}
    if "bfm_nomouth" in path.name:
        map_path = public_file("eos-bfm", "ibug_to_bfm2017-1_bfm_nomouth.txt")
        landmarks["ibug68"] = (list(IBUG68_NAMES), read_ibug_map(map_path, n))
        inputs.append(input_record(map_path))
    model = LinearFaceModel(
        vertices=vertices, faces=faces, identity=identity, expression=expression,
        identity_names=[f"id{k:02d}" for k in range(len(identity))],
        expression_names=[f"exp{k:02d}" for k in range(len(expression))],
        landmarks=landmarks, source="bfm2017", inputs=inputs,
        parameters={"units": "mm", "identity_scaling": "pcaBasis * sqrt(pcaVariance)",
                    "expression_scaling": "pcaBasis * sqrt(pcaVariance)",
                    "expression_mean_added_mm": float(np.abs(expression_mean).max()),
                    "cells_winding": "reversed" if reversed_ else "as stored"},
    )
    return model.validate(path)
