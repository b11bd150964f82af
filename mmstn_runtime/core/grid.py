"""The grid generator: theta -> sample points on the image for every grid vertex.

Data form: ``theta (B, 6 + D)`` = (r (3) rad, t (2) px, log s (1), alpha (D)) in that order
(as in the paper); outputs ``points2d (B, H, W, 2)`` pixels and ``rotated (B, H, W, 3)`` mm.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
import torch
from torch import nn

from mmstn_runtime.core.geometry import (axis_angle_to_matrix, axis_angle_to_matrix_np, morphable, project_orthographic, rotate, scale,
                       translate)

__all__ = ["ThetaParts", "split_theta", "check_theta", "theta_to_points", "stack_basis",
           "theta_to_points2d", "project_stacked", "projection_rows", "project_rows", "scale_rows",
           "rows_from_rotation_np", "projection_rows_np", "scale_rows_np",
           "GridGenerator"]


class ThetaParts(NamedTuple):
    r: torch.Tensor  # (B, 3)
    t: torch.Tensor  # (B, 2)
    log_s: torch.Tensor  # (B,)
    alpha: torch.Tensor  # (B, D)


def check_theta(theta: torch.Tensor, n_basis: int) -> None:
    """Raise ValueError unless theta is a finite float (B, 6 + n_basis) tensor."""
    P = 6 + n_basis
    if not isinstance(theta, torch.Tensor):
        raise TypeError(f"theta must be a torch.Tensor (B, {P}), got {type(theta).__name__}")
    if theta.ndim != 2 or theta.shape[1] != P:
        raise ValueError(f"theta must be (B, {P}) = (B, 6 + D) with D = {n_basis}, "
                         f"got {tuple(theta.shape)}")
    if not theta.is_floating_point():
        raise ValueError(f"theta must be a float tensor, got {theta.dtype}")
    if not bool(torch.isfinite(theta).all()):
        bad = sorted(set(torch.nonzero(~torch.isfinite(theta))[:, 0].tolist()))
        raise ValueError(f"theta contains NaN or inf (batch items {bad})")


def split_theta(theta: torch.Tensor) -> ThetaParts:
    """Split ``theta (B, 6 + D)`` into ``r (B, 3), t (B, 2), log_s (B,), alpha (B, D)``."""
    if theta.ndim != 2 or theta.shape[1] < 6:
        raise ValueError(f"theta must be (B, 6 + D), got {tuple(theta.shape)}")
    return ThetaParts(theta[:, 0:3], theta[:, 3:5], theta[:, 5], theta[:, 6:])


def theta_to_points(theta: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor):
    """Grid generator: the projected position of every grid vertex.

    ``points2d = s * [[1, 0, 0], [0, -1, 0]] @ R(r) @ (mean + basis . alpha) + t``.

    Args:
        theta: ``(B, 6 + D)``.
        mean: ``(H, W, 3)`` mm.
        basis: ``(D, H, W, 3)`` mm.

    Returns:
        ``(points2d (B, H, W, 2) px, rotated (B, H, W, 3) mm)``.
    """
    r, t, log_s, alpha = split_theta(theta)
    shape = morphable(mean, basis, alpha)  # (B, H, W, 3)
    rotated = rotate(shape, axis_angle_to_matrix(r))  # (B, H, W, 3)
    points2d = translate(scale(project_orthographic(rotated), log_s), t)  # (B, H, W, 2)
    return points2d, rotated


def stack_basis(mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Mean, basis and a ones row stacked, for :func:`theta_to_points2d`.

    Args:
        mean: ``(H, W, 3)``.
        basis: ``(D, H, W, 3)``.

    Returns:
        ``(3 (D + 1) + 1, H W)``: rows 3 d + j hold coordinate j of component d (d = 0 the
        mean, d = 1 + i basis i) at every grid vertex k = row W + col; the last row is 1.
    """
    H, W, _ = mean.shape
    D = basis.shape[0]
    parts = torch.cat([mean[None], basis], 0).reshape(D + 1, H * W, 3)  # (D + 1, N, 3)
    rows = parts.permute(0, 2, 1).reshape(3 * (D + 1), H * W)  # (3 (D + 1), N)
    return torch.cat([rows, mean.new_ones(1, H * W)], 0)


def theta_to_points2d(theta: torch.Tensor, stacked: torch.Tensor, height: int, width: int,
                      factor: Optional[torch.Tensor] = None,
                      offset: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The projected grid points as one matrix product (the STN's fast path).

    ``points2d = s P R (mean + basis . alpha) + t`` is linear in the stacked model: with
    ``M = s [[1, 0, 0], [0, -1, 0]] R`` (2 x 3) and c = (1, alpha), vertex k lands at
    ``sum_d c_d M X_d,k + t``, so all batch items come from one
    ``(2 B, 3 (D + 1) + 1) @ (3 (D + 1) + 1, H W)`` product and no ``(B, H, W, 3)`` shape is
    built. Same values as :func:`theta_to_points` up to rounding. With ``factor`` and
    ``offset`` (``(2,)`` each) the result is ``points2d * factor + offset`` (e.g. grid_sample's
    normalised coordinates), folded into the same product.

    Args:
        theta: ``(B, 6 + D)``.
        stacked: ``(3 (D + 1) + 1, H W)`` from :func:`stack_basis`.
        height, width: the grid size H, W.
        factor, offset: ``(2,)`` or None.

    Returns:
        ``(B, H, W, 2)``, a permuted view of contiguous ``(B, 2, H, W)`` coordinate planes.
    """
    B = theta.shape[0]
    Q = 3 * (theta.shape[1] - 6 + 1) + 1
    if stacked.shape != (Q, height * width):
        raise ValueError(f"stacked must be ({Q}, {height * width}), got {tuple(stacked.shape)}")
    planes = project_stacked(theta, stacked, factor, offset)  # (B, 2, H W)
    return planes.view(B, 2, height, width).permute(0, 2, 3, 1)  # (B, H, W, 2)


def project_stacked(theta: torch.Tensor, stacked: torch.Tensor,
                    factor: Optional[torch.Tensor] = None,
                    offset: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``(B, 2, K)``: the projection of K stacked columns (any subset of the grid vertices),
    as in :func:`theta_to_points2d` (x plane, then y plane)."""
    return project_rows(projection_rows(theta, factor, offset), stacked)


def project_rows(rows: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
    """``(B, 2, K)``: :func:`projection_rows` ``(B, 2, Q)`` applied to stacked columns
    ``(Q, K)`` (one matrix product for the whole batch)."""
    B, two, Q = rows.shape
    return (rows.reshape(two * B, Q) @ columns).view(B, two, columns.shape[1])


def projection_rows(theta: torch.Tensor, factor: Optional[torch.Tensor] = None,
                    offset: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``(B, 2, Q)``: the rows that project stacked columns, ``K = [c_0 M, ..., c_D M, t]``
    with ``M = s [[1, 0, 0], [0, -1, 0]] R`` (2 x 3) and c = (1, alpha): column k of
    :func:`stack_basis` lands at ``K @ X_k``. Built once per theta; the grid, the landmarks and
    the contour all multiply it (:func:`project_rows`). With ``factor`` / ``offset``
    (``(2,)``): the rows of ``points2d * factor + offset``."""
    r, t, log_s, alpha = split_theta(theta)
    B, D = alpha.shape
    R = axis_angle_to_matrix(r)  # (B, 3, 3)
    M = torch.stack([R[:, 0], -R[:, 1]], 1) * torch.exp(log_s)[:, None, None]  # (B, 2, 3)
    if factor is not None:
        M = M * factor[:, None]
        t = t * factor
    if offset is not None:
        t = t + offset
    c = torch.cat([torch.ones_like(log_s[:, None]), alpha], 1)  # (B, D + 1); D may be 0
    K = (M[:, :, None, :] * c[:, None, :, None]).reshape(B, 2, 3 * (D + 1))  # (B, 2, Q - 1)
    return torch.cat([K, t[:, :, None]], 2)  # (B, 2, Q)


def rows_from_rotation_np(R: np.ndarray, t: np.ndarray, log_s: np.ndarray,
                          alpha: np.ndarray) -> np.ndarray:
    """:func:`projection_rows` in NumPy float64 from a rotation: ``R (N, 3, 3)``, ``t (N, 2)`` px,
    ``log_s (N,)``, ``alpha (N, D)`` -> ``(N, 2, 3 (D + 1) + 1)`` (no gradient)."""
    N = R.shape[0]
    M = R[:, :2] * (np.exp(log_s)[:, None, None] * _FLIP_Y2)  # s [[1, 0, 0], [0, -1, 0]] R
    c = np.concatenate([np.ones((N, 1)), alpha], 1)  # (N, D + 1)
    K = (M[:, :, None, :] * c[:, None, :, None]).reshape(N, 2, 3 * c.shape[1])
    return np.concatenate([K, t[:, :, None]], 2)


_FLIP_Y2 = np.array([1.0, -1.0])[:, None]  # the rows of [[1, 0, 0], [0, -1, 0]] R: y negated


def projection_rows_np(theta: np.ndarray) -> np.ndarray:
    """:func:`projection_rows` in NumPy float64 (the STN's no-grad path, where eager torch
    spends most of the time on the dispatch of some 80 ops on 3 x 3 matrices): ``theta
    (N, 6 + D)`` -> ``(N, 2, 3 (D + 1) + 1)``."""
    theta = np.asarray(theta, np.float64)
    return rows_from_rotation_np(axis_angle_to_matrix_np(theta[:, :3]), theta[:, 3:5], theta[:, 5],
                                 theta[:, 6:])


def scale_rows_np(rows: np.ndarray, factor: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """:func:`scale_rows` in NumPy: the rows of ``points2d * factor + offset`` (``(N, 2, Q)``;
    ``factor``, ``offset`` ``(2,)``)."""
    scaled = rows * factor[None, :, None]
    scaled[..., -1] += offset[None, :]
    return scaled


def scale_rows(rows: torch.Tensor, factor: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """The rows of ``points2d * factor + offset`` from those of ``points2d`` (``(B, 2, Q)``)."""
    scaled = rows * factor[None, :, None]
    return torch.cat([scaled[..., :-1], scaled[..., -1:] + offset[None, :, None]], -1)


class GridGenerator(nn.Module):
    """Thin shell over :func:`theta_to_points` holding the model."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, theta: torch.Tensor):
        check_theta(theta, self.model.n_basis)
        return theta_to_points(theta, self.model.mean, self.model.basis)
