"""The grid generator: theta -> sample points on the image for every grid vertex.

Data form: ``theta (B, 6 + D)`` = (r (3) rad, t (2) px, log s (1), alpha (D)) in that order
(as in the paper); outputs ``points2d (B, H, W, 2)`` pixels and ``rotated (B, H, W, 3)`` mm.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .geometry import (axis_angle_to_matrix, morphable, project_orthographic, rotate, scale,
                       translate)

__all__ = ["ThetaParts", "split_theta", "check_theta", "theta_to_points", "GridGenerator"]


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


class GridGenerator(nn.Module):
    """Thin shell over :func:`theta_to_points` holding the model."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, theta: torch.Tensor):
        check_theta(theta, self.model.n_basis)
        return theta_to_points(theta, self.model.mean, self.model.basis)
