"""A geometry-image model resampled to another grid size (linear, so the shape model stays exact
in the sense ``resample(model(alpha)) = resampled_model(alpha)``).

Used to train on CPU at a coarser grid (e.g. 112 x 112 instead of 224 x 224): mean and basis
are interpolated bilinearly at ``u = linspace(0, 1, size)`` (``align_corners=True``), ``valid``
by nearest neighbour, the grid faces rebuilt (two triangles per cell whose corners are valid,
oriented so the mean's normals point +z), the landmark uv kept (they are normalised) and the
jaw contour curves carried over through their uv.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from mmstn_runtime.core.model import GeometryImageModel

__all__ = ["resample_model", "grid_cell_faces"]


def grid_cell_faces(valid: np.ndarray) -> np.ndarray:
    """Triangles ``(F, 3)`` of the cells of an ``(H, W)`` grid whose four corners are valid:
    (k, k + W, k + 1) and (k + 1, k + W, k + W + 1), k = row * W + col."""
    H, W = valid.shape
    r, c = np.meshgrid(np.arange(H - 1), np.arange(W - 1), indexing="ij")
    ok = (valid[:-1, :-1] & valid[1:, :-1] & valid[:-1, 1:] & valid[1:, 1:]).reshape(-1)
    k = (r * W + c).reshape(-1)[ok]
    t1 = np.stack([k, k + W, k + 1], -1)
    t2 = np.stack([k + 1, k + W, k + W + 1], -1)
    return np.concatenate([t1, t2]).astype(np.int64)


def _node_uv(nodes: np.ndarray, height: int, width: int) -> np.ndarray:
    """Grid node indices -> their (u, v) = (col / (W - 1), row / (H - 1))."""
    row, col = np.divmod(np.asarray(nodes, np.int64), width)
    return np.stack([col / (width - 1), row / (height - 1)], -1)


def _resampled_contours(model: GeometryImageModel) -> dict:
    """The jaw curves of every landmark set as the uv arrays of the model file, so that the new
    grid finds its own nodes along them (the curves are defined in uv, not in grid nodes)."""
    out = {}
    for name in model.landmark_sets:
        c = model.contour(name)
        if c is None:
            continue
        H, W = model.height, model.width
        uv = _node_uv(c.nodes.cpu().numpy(), H, W)  # (K, C, 2)
        out[name] = {"point": c.point.cpu().numpy(), "uv": uv,
                     "count": np.full(len(uv), uv.shape[1], np.int64),
                     "outward": c.outward.detach().cpu().double().numpy(),
                     "frontal": _node_uv(c.frontal.cpu().numpy(), H, W)}
    return out


def resample_model(model: GeometryImageModel, size) -> GeometryImageModel:
    """``model`` on a ``size x size`` (or ``(H', W')``) grid; the model itself if the size is equal."""
    Hn, Wn = (size, size) if isinstance(size, int) else tuple(size)
    if (Hn, Wn) == (model.height, model.width):
        return model
    if Hn < 2 or Wn < 2:
        raise ValueError(f"grid size must be >= 2 x 2, got {Hn} x {Wn}")
    dt = model.mean.dtype
    mean = F.interpolate(model.mean.detach().permute(2, 0, 1)[None].double(), size=(Hn, Wn),
                         mode="bilinear", align_corners=True)[0].permute(1, 2, 0)  # (H', W', 3)
    basis = F.interpolate(model.basis.detach().permute(0, 3, 1, 2).double(), size=(Hn, Wn),
                          mode="bilinear", align_corners=True).permute(0, 2, 3, 1)  # (D, H', W', 3)
    rows = np.rint(np.linspace(0, model.height - 1, Hn)).astype(int)
    cols = np.rint(np.linspace(0, model.width - 1, Wn)).astype(int)
    valid = model.valid.cpu().numpy()[np.ix_(rows, cols)]
    faces = grid_cell_faces(valid > 0)
    # orientation: the mean's face normals should point +z on the whole
    v = mean.reshape(-1, 3).numpy()
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    if fn[:, 2].sum() < 0:
        faces = faces[:, [0, 2, 1]]
    landmarks = {}
    for name in model.landmark_sets:
        uv, avail = model.landmarks(name)
        landmarks[name] = (uv.detach().cpu().double(), avail.cpu(), model.landmark_names(name))
    out = GeometryImageModel(mean, basis, torch.from_numpy(faces), torch.from_numpy(valid),
                             model.basis_names, landmarks, dict(model.attrs),
                             contours=_resampled_contours(model))
    out.path = getattr(model, "path", None)
    return out.to(device=model.mean.device, dtype=dt)
