"""Pose-dependent jaw contour landmarks ("landmark marching", 3DDFA / HPEN).

The model file may hold, per landmark set, ``landmarks/<set>/contour`` (docs/model-format.md):
K curves of grid nodes, one per jaw point, outermost first, with an outward direction each.
For a pose theta, jaw point k is the node of its curve that is **visible** (its rotated normal
faces the camera) and lies **outermost**, i.e. has the largest projection on the image of its
curve's outward direction ``s P R o_k``; a curve with no visible node takes its outermost node.
The choice is piecewise constant in theta (no gradient); the chosen point's position is the
model at that node, so its gradient flows to theta (r, t, log s, alpha) as for any landmark.
At the frontal pose of the mean it gives the stored ``frontal`` nodes (the documented frontal
contour, computed by ``mmstn_assets.contour`` with the same rule).

Data form: ``theta (B, 6 + D)``; ``stacked (3 (D + 1) + 1, H W)`` from
:func:`~mmstn_runtime.core.grid.stack_basis`; node indices k = row W + col; pixels out.
"""
from __future__ import annotations

from typing import Dict, NamedTuple

import numpy as np
import torch

from mmstn_runtime.core.geometry import axis_angle_to_matrix
from mmstn_runtime.core.grid import project_stacked, split_theta

__all__ = ["JawCurves", "CONTOUR_DATASETS", "read_contour_group", "contour_tensors",
           "select_nodes", "project_nodes", "contour_landmarks", "with_contour"]

CONTOUR_DATASETS = ("point", "uv", "count", "outward", "frontal")


class JawCurves(NamedTuple):
    """The curves of one landmark set as tensors (K curves, C nodes per curve, padded).

    ``point (K,)`` long: the landmark each curve belongs to; ``nodes (K, C)`` long grid nodes,
    outermost first, padded by repeating the last; ``neighbours (K, C, 4)`` long: the nodes left,
    right, above and below (clamped at the grid border); ``outward (K, 3)`` unit, model frame;
    ``frontal (K,)`` long: the node chosen at the frontal pose of the mean.
    """
    point: torch.Tensor
    nodes: torch.Tensor
    neighbours: torch.Tensor
    outward: torch.Tensor
    frontal: torch.Tensor


def read_contour_group(group) -> Dict[str, np.ndarray]:
    """The arrays of an h5py ``landmarks/<set>/contour`` group; ValueError when incomplete."""
    missing = [k for k in CONTOUR_DATASETS if k not in group]
    if missing:
        raise ValueError(f"contour needs {', '.join(missing)}")
    return {k: np.asarray(group[k][()]) for k in CONTOUR_DATASETS}


def _node(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    col = np.rint(uv[..., 0] * (width - 1)).astype(np.int64)
    row = np.rint(uv[..., 1] * (height - 1)).astype(np.int64)
    return row, col


def contour_tensors(arrays: Dict[str, np.ndarray], height: int, width: int,
                    n_points: int) -> Dict[str, torch.Tensor]:
    """Check a contour's arrays and turn its uv into grid nodes: the fields of :class:`JawCurves`.

    Raises:
        ValueError: shapes that disagree, points outside the set, uv outside [0, 1]².
    """
    point = np.asarray(arrays["point"], np.int64).reshape(-1)
    uv = np.asarray(arrays["uv"], np.float64)
    count = np.asarray(arrays["count"], np.int64).reshape(-1)
    outward = np.asarray(arrays["outward"], np.float64)
    frontal = np.asarray(arrays["frontal"], np.float64)
    K = len(point)
    if uv.ndim != 3 or uv.shape[0] != K or uv.shape[2] != 2 or count.shape != (K,) \
            or outward.shape != (K, 3) or frontal.shape != (K, 2):
        raise ValueError(f"contour: point ({K},), uv (K, C, 2), count (K,), outward (K, 3) and "
                         f"frontal (K, 2) disagree (uv {uv.shape}, outward {outward.shape})")
    if K and (point.min() < 0 or point.max() >= n_points or len(set(point.tolist())) != K):
        raise ValueError(f"contour: point must be distinct indices into the set's {n_points} points")
    if K and (count.min() < 1 or count.max() > uv.shape[1]):
        raise ValueError(f"contour: count must lie in 1..{uv.shape[1]}")
    for label, a in (("uv", uv), ("frontal", frontal)):
        if not np.isfinite(a).all() or (a < 0).any() or (a > 1).any():
            raise ValueError(f"contour: {label} must lie in [0, 1]")
    if not np.isfinite(outward).all():
        raise ValueError("contour: outward has NaN/Inf values")
    # padding repeats each curve's last node (whatever the file holds beyond count)
    C = uv.shape[1]
    take = np.minimum(np.arange(C)[None], count[:, None] - 1)  # (K, C)
    uv = np.take_along_axis(uv, take[..., None], 1)
    row, col = _node(uv, height, width)
    nb = np.stack([row * width + np.maximum(col - 1, 0), row * width + np.minimum(col + 1, width - 1),
                   np.maximum(row - 1, 0) * width + col, np.minimum(row + 1, height - 1) * width + col], -1)
    fr, fc = _node(frontal, height, width)
    return {"point": torch.from_numpy(point), "nodes": torch.from_numpy(row * width + col),
            "neighbours": torch.from_numpy(nb), "outward": torch.from_numpy(outward),
            "frontal": torch.from_numpy(fr * width + fc)}


@torch.no_grad()
def select_nodes(theta: torch.Tensor, stacked: torch.Tensor, curves: JawCurves) -> torch.Tensor:
    """``(B, K)`` long: the chosen grid node of every curve for every pose (no gradient).

    Visible: the image-frame cross product of the central differences along the grid's columns
    and rows is positive (the mesh's front faces, as ``normals_mask(..., image_frame=True)``).
    """
    theta = theta.detach().to(stacked.dtype)
    K, C = curves.nodes.shape
    cols = torch.cat([curves.nodes.reshape(-1), curves.neighbours.reshape(-1)])
    p = project_stacked(theta, stacked[:, cols])  # (B, 2, K C 5)
    B = p.shape[0]
    centre = p[:, :, :K * C].reshape(B, 2, K, C)
    nb = p[:, :, K * C:].reshape(B, 2, K, C, 4)
    du = nb[..., 1] - nb[..., 0]  # (B, 2, K, C) along +col
    dv = nb[..., 3] - nb[..., 2]  # along +row
    visible = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0] > 0  # (B, K, C)
    r, _, _, _ = split_theta(theta)
    R = axis_angle_to_matrix(r)
    direction = torch.stack([R[:, 0], -R[:, 1]], 1) @ curves.outward.to(theta.dtype).T  # (B, 2, K)
    score = (centre * direction[..., None]).sum(1)  # (B, K, C)
    any_visible = visible.any(-1, keepdim=True)
    score = torch.where(visible | ~any_visible, score, torch.full_like(score, -torch.inf))
    best = score.argmax(-1)  # (B, K); ties: the outermost (first) node
    return curves.nodes[None].expand(B, K, C).gather(2, best[..., None])[..., 0]


def project_nodes(theta: torch.Tensor, stacked: torch.Tensor, nodes: torch.Tensor) -> torch.Tensor:
    """``(B, K, 2)`` pixels: grid node ``nodes[b, k]`` of the model at ``theta[b]`` (differentiable)."""
    r, t, log_s, alpha = split_theta(theta)
    B, D = alpha.shape
    X = stacked[:3 * (D + 1), nodes.reshape(-1)].view(D + 1, 3, B, -1)  # (D + 1, 3, B, K)
    c = torch.cat([torch.ones_like(alpha[:, :1]), alpha], 1)  # (B, D + 1)
    shape = torch.einsum("bd,dcbk->bkc", c, X)  # (B, K, 3)
    Y = shape @ axis_angle_to_matrix(r).transpose(1, 2)  # (B, K, 3)
    p = torch.stack([Y[..., 0], -Y[..., 1]], -1)
    return p * torch.exp(log_s)[:, None, None] + t[:, None, :]


def contour_landmarks(theta: torch.Tensor, stacked: torch.Tensor, curves: JawCurves):
    """The jaw points for ``theta``: ``(points (B, K, 2) px, nodes (B, K) long)``."""
    nodes = select_nodes(theta, stacked, curves)
    return project_nodes(theta, stacked, nodes), nodes


def with_contour(landmarks: torch.Tensor, theta: torch.Tensor, stacked: torch.Tensor,
                 curves) -> torch.Tensor:
    """``landmarks (B, L, 2)`` with the curves' points replaced by the marching contour
    (unchanged when ``curves`` is None)."""
    if curves is None:
        return landmarks
    points, _ = contour_landmarks(theta, stacked, curves)
    return landmarks.index_copy(1, curves.point, points.to(landmarks.dtype))
