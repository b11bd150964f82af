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

from typing import Dict, NamedTuple, Optional

import numpy as np
import torch

from mmstn_runtime.core.geometry import axis_angle_to_matrix
from mmstn_runtime.core.grid import project_rows, projection_rows, split_theta
from mmstn_runtime._threads import matmul_one_thread

__all__ = ["JawCurves", "CONTOUR_DATASETS", "read_contour_group", "contour_tensors",
           "curve_columns", "select_nodes", "select_nodes_with", "select_positions_with",
           "select_positions_np", "choose_positions_np", "project_nodes",
           "project_nodes_with", "contour_landmarks", "with_contour"]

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
def curve_columns(stacked: torch.Tensor, curves: JawCurves) -> torch.Tensor:
    """``(Q, 3 K C)``: what :func:`select_nodes` projects, gathered once (it does not depend on
    theta): the stacked columns of every curve node, then of the central differences along
    the grid's columns (right - left neighbour) and rows (below - above). A difference's ones
    row is 0, so its projection is the projected difference, without the translation."""
    K, C = curves.nodes.shape
    nb = curves.neighbours.reshape(K * C, 4)
    centre = stacked.index_select(1, curves.nodes.reshape(-1))
    du = stacked.index_select(1, nb[:, 1]) - stacked.index_select(1, nb[:, 0])
    dv = stacked.index_select(1, nb[:, 3]) - stacked.index_select(1, nb[:, 2])
    return torch.cat([centre, du, dv], 1)


@torch.no_grad()
def select_nodes(theta: torch.Tensor, stacked: torch.Tensor, curves: JawCurves,
                 columns: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``(B, K)`` long: the chosen grid node of every curve for every pose (no gradient).

    Visible: the image-frame cross product of the central differences along the grid's columns
    and rows is positive (the mesh's front faces, as ``normals_mask(..., image_frame=True)``).
    ``columns``: :func:`curve_columns` of ``stacked`` when already gathered (the STN keeps it).
    """
    theta = theta.detach().to(stacked.dtype)
    if columns is None:
        columns = curve_columns(stacked, curves)
    return select_nodes_with(projection_rows(theta), curves, columns)


@torch.no_grad()
def select_nodes_with(rows: torch.Tensor, curves: JawCurves, columns: torch.Tensor) -> torch.Tensor:
    """:func:`select_nodes` from the projection rows of theta (``grid.projection_rows``,
    ``(B, 2, Q)``) and the gathered :func:`curve_columns`: one product, no rotation rebuilt."""
    best = select_positions_with(rows, curves, columns)
    K, C = curves.nodes.shape
    return curves.nodes[None].expand(best.shape[0], K, C).gather(2, best[..., None])[..., 0]


@torch.no_grad()
def select_positions_with(rows: torch.Tensor, curves: JawCurves, columns: torch.Tensor) -> torch.Tensor:
    """``(B, K)`` long: the position along its curve (0 = outermost) of every chosen node, as
    :func:`select_nodes_with` chooses it (``curves.nodes[k, position]`` is the node)."""
    rows = rows.detach()
    K, C = curves.nodes.shape
    p = project_rows(rows, columns)  # (B, 2, 3 K C)
    B = p.shape[0]
    centre = p[:, :, :K * C].reshape(B, 2, K, C)
    du = p[:, :, K * C:2 * K * C].reshape(B, 2, K, C)  # along +col
    dv = p[:, :, 2 * K * C:].reshape(B, 2, K, C)  # along +row
    visible = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0] > 0  # (B, K, C)
    # the curves' outward directions on the image: M o_k, M = the mean's block of the rows
    # (s P R; the positive scale s does not change the argmax)
    direction = rows[:, :, :3] @ curves.outward.to(rows.dtype).T  # (B, 2, K)
    score = (centre * direction[..., None]).sum(1)  # (B, K, C)
    any_visible = visible.any(-1, keepdim=True)
    score = torch.where(visible | ~any_visible, score, torch.full_like(score, -torch.inf))
    return score.argmax(-1)  # (B, K); ties: the outermost (first) node


def select_positions_np(rows: np.ndarray, outward: np.ndarray, columns: np.ndarray,
                        K: int, C: int) -> np.ndarray:
    """:func:`select_positions_with` in NumPy (no gradient; the fit's node choices, where a
    torch op's dispatch costs more than its arithmetic; the STN's no-grad path gathers the same
    rule's inputs from its grid planes instead, ``MorphableSTN._landmarks_np``):
    ``rows (B, 2, Q)``, the curves' ``outward (K, 3)``, their :func:`curve_columns`
    ``(Q, 3 K C)`` -> ``(B, K)`` positions along the curves (int64). Computed in the dtype of
    ``columns`` (the model's, as :func:`select_nodes`: float32 halves the product's time)."""
    rows = rows.astype(columns.dtype, copy=False)
    p = matmul_one_thread(rows, columns).reshape(rows.shape[0], 2, 3, K, C)  # (B, 2, 3, K, C)
    direction = rows[:, :, :3] @ outward.T.astype(columns.dtype)  # (B, 2, K): M o_k
    return choose_positions_np(p[:, :, 0], p[:, :, 1], p[:, :, 2], direction)


def choose_positions_np(centre: np.ndarray, du: np.ndarray, dv: np.ndarray,
                        direction: np.ndarray) -> np.ndarray:
    """The choice of :func:`select_positions_with` from projected curve nodes: ``centre``,
    their central differences along the grid's columns ``du`` and rows ``dv`` (each
    ``(B, 2, K, C)``; x and y may be scaled by any positive factors, which keep the visibility's
    sign) and the curves' outward directions on the image ``direction (B, 2, K)`` (in the
    frame of ``centre``) -> ``(B, K)``: the outermost visible node, else the outermost node;
    ties go to the first, as torch.argmax."""
    visible = du[:, 0] * dv[:, 1] > du[:, 1] * dv[:, 0]  # (B, K, C)
    score = centre[:, 0] * direction[:, 0, :, None] + centre[:, 1] * direction[:, 1, :, None]
    return np.where(visible | ~visible.any(-1, keepdims=True), score, -np.inf).argmax(-1)


def project_nodes(theta: torch.Tensor, stacked: torch.Tensor, nodes: torch.Tensor) -> torch.Tensor:
    """``(B, K, 2)`` pixels: grid node ``nodes[b, k]`` of the model at ``theta[b]`` (differentiable)."""
    r, t, log_s, alpha = split_theta(theta)
    B, D = alpha.shape
    X = stacked[:3 * (D + 1)].index_select(1, nodes.reshape(-1)).view(D + 1, 3, B, -1)  # (D + 1, 3, B, K)
    c = torch.cat([torch.ones_like(log_s[:, None]), alpha], 1)  # (B, D + 1); D may be 0
    shape = torch.einsum("bd,dcbk->bkc", c, X)  # (B, K, 3)
    Y = shape @ axis_angle_to_matrix(r).transpose(1, 2)  # (B, K, 3)
    p = torch.stack([Y[..., 0], -Y[..., 1]], -1)
    return p * torch.exp(log_s)[:, None, None] + t[:, None, :]


def project_nodes_with(rows: torch.Tensor, stacked: torch.Tensor, nodes: torch.Tensor) -> torch.Tensor:
    """:func:`project_nodes` from the projection rows ``(B, 2, Q)`` (differentiable through
    them): ``(B, K, 2)`` px."""
    B, K = nodes.shape
    X = stacked.index_select(1, nodes.reshape(-1)).view(-1, B, K).permute(1, 0, 2)  # (B, Q, K)
    return torch.bmm(rows, X).transpose(1, 2)


def contour_landmarks(theta: torch.Tensor, stacked: torch.Tensor, curves: JawCurves,
                      columns: Optional[torch.Tensor] = None, rows: Optional[torch.Tensor] = None):
    """The jaw points for ``theta``: ``(points (B, K, 2) px, nodes (B, K) long)``. ``columns``
    (:func:`curve_columns`) and ``rows`` (``grid.projection_rows(theta)``, in pixels) when
    already at hand: then no rotation is rebuilt and nothing gathered but the chosen nodes."""
    if rows is None:
        nodes = select_nodes(theta, stacked, curves, columns)
        return project_nodes(theta, stacked, nodes), nodes
    nodes = select_nodes_with(rows, curves, curve_columns(stacked, curves) if columns is None
                              else columns)
    return project_nodes_with(rows, stacked, nodes), nodes


def with_contour(landmarks: torch.Tensor, theta: torch.Tensor, stacked: torch.Tensor,
                 curves, columns: Optional[torch.Tensor] = None,
                 rows: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``landmarks (B, L, 2)`` with the curves' points replaced by the marching contour
    (unchanged when ``curves`` is None)."""
    if curves is None:
        return landmarks
    points, _ = contour_landmarks(theta, stacked, curves, columns, rows)
    return landmarks.index_copy(1, curves.point, points.to(landmarks.dtype))
