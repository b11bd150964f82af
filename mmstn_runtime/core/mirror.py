"""The mirror image of a face in theta: what theta shows the horizontally flipped image.

A photo flipped left-right (``x -> W - 1 - x``, 0-based pixel centres, x only) shows the
mirrored face, ``M X`` with ``M = diag(-1, 1, 1)`` in the model frame (+x to the subject's
left). With ``y_img = s [[1, 0, 0], [0, -1, 0]] R X + t`` (core/geometry.py):

- rotation ``R' = M R M``: in axis-angle ``r' = (r_x, -r_y, -r_z)`` (yaw and roll change
  sign, pitch stays);
- translation ``t' = (W - 1 - t_x, t_y)`` px; scale unchanged;
- shape: on a geometry image whose embedding is mirror-symmetric (texel ``(i, j)`` mirrors
  texel ``(i, W_g - 1 - j)``, as the assets' symmetric embedding builds it) the mirrored
  surface is ``M flip(mean + basis . alpha)``; a linear model's span need not hold it (the
  SFM's does not exactly), so ``alpha'`` is its least-squares projection over the valid
  texels, ``alpha' = A alpha + c`` (``c`` takes the mean's own asymmetry), computed once per
  model (:func:`theta_mirror`).

:func:`average_theta` is the mean of two thetas (the chordal mean of the rotations, the
arithmetic mean of the rest): averaging a localiser's theta of an image with the mirrored
theta of its flip (learning/flip_average.py) is test-time flip averaging whose result is one
theta, so the texture, mask and landmarks all follow from it.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from mmstn_runtime.core.geometry import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["ThetaMirror", "theta_mirror", "mirror_theta", "average_theta", "MAX_MEAN_ASYMMETRY"]

#: the most the model's mean may differ from its own mirror image (RMS over the valid texels),
#: as a fraction of its RMS extent about its centroid; the SFM builds measure 0.004
MAX_MEAN_ASYMMETRY = 0.05


class ThetaMirror(NamedTuple):
    """``alpha' = alpha @ A.T + c``: ``A (D, D)``, ``c (D,)`` (float64); ``asymmetry``: the mean's
    relative asymmetry (see :data:`MAX_MEAN_ASYMMETRY`); ``residual (D,)``: per component, the
    part of its mirror image outside the span (relative norm; 0 for a mirror-closed basis)."""
    A: torch.Tensor
    c: torch.Tensor
    asymmetry: float
    residual: torch.Tensor


def theta_mirror(model) -> ThetaMirror:
    """The shape part of the mirror map of ``model`` (a GeometryImageModel).

    Raises:
        ValueError: the geometry image is not mirror-symmetric (its valid texels do not flip
            onto themselves, or the mean differs from its mirror image by more than
            :data:`MAX_MEAN_ASYMMETRY`): flipping the image would not flip the grid.
    """
    valid = model.valid.detach().cpu() > 0
    if not bool((valid == valid.flip(1)).all()):
        raise ValueError("the model's valid texels are not mirror-symmetric (column j against "
                         "W - 1 - j): its embedding is not symmetric, no mirror map")
    sign = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    mean = model.mean.detach().cpu().double()  # (H, W, 3)
    basis = model.basis.detach().cpu().double()  # (D, H, W, 3)
    D = basis.shape[0]
    delta = (mean.flip(1) * sign - mean)[valid]  # (n, 3)
    centred = mean[valid] - mean[valid].mean(0)
    asym = float(delta.square().mean().sqrt() / centred.square().mean().sqrt().clamp_min(1e-12))
    if asym > MAX_MEAN_ASYMMETRY:
        raise ValueError(f"the model's mean differs from its mirror image by {asym:.3f} of its "
                         f"extent (at most {MAX_MEAN_ASYMMETRY}): not a mirror-symmetric model")
    if D == 0:
        z = torch.zeros(0, dtype=torch.float64)
        return ThetaMirror(torch.zeros(0, 0, dtype=torch.float64), z, asym, z)
    X = basis[:, valid].reshape(D, -1).T  # (3n, D): the components
    Y = (basis.flip(2) * sign)[:, valid].reshape(D, -1).T  # (3n, D): their mirror images
    rhs = torch.cat([Y, delta.reshape(-1, 1)], 1)
    sol = torch.linalg.lstsq(X, rhs, driver="gelsd").solution  # (D, D + 1)
    A, c = sol[:, :D], sol[:, D]
    resid = (Y - X @ A).norm(dim=0) / Y.norm(dim=0).clamp_min(1e-12)
    return ThetaMirror(A, c, asym, resid)


def mirror_theta(theta: torch.Tensor, mirror: ThetaMirror, width: int) -> torch.Tensor:
    """Theta of the horizontally flipped image.

    Args:
        theta: ``(B, 6 + D)`` in the pixels of an image ``width`` px wide.
        mirror: :func:`theta_mirror` of the model theta belongs to.
        width: the image width W, px (the flip is ``x -> W - 1 - x``).

    Returns:
        ``(B, 6 + D)``, differentiable in theta.
    """
    D = mirror.A.shape[0]
    if theta.ndim != 2 or theta.shape[1] != 6 + D:
        raise ValueError(f"theta must be (B, {6 + D}), got {tuple(theta.shape)}")
    A = mirror.A.to(theta)
    c = mirror.c.to(theta)
    r, t, rest, alpha = theta[:, :3], theta[:, 3:5], theta[:, 5:6], theta[:, 6:]
    r2 = r * r.new_tensor([1.0, -1.0, -1.0])
    t2 = torch.stack([(width - 1) - t[:, 0], t[:, 1]], 1)
    return torch.cat([r2, t2, rest, alpha @ A.T + c], 1)


def average_theta(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The mean of two thetas ``(B, 6 + D)``: the rotation nearest (Frobenius) to the mean of
    the two rotation matrices (its SVD projection onto SO(3)), the mean of t, log s and alpha."""
    if a.shape != b.shape:
        raise ValueError(f"thetas of different shapes: {tuple(a.shape)} and {tuple(b.shape)}")
    U, _, Vh = torch.linalg.svd(axis_angle_to_matrix(a[:, :3]) + axis_angle_to_matrix(b[:, :3]))
    d = torch.det(U @ Vh)  # -1 only for rotations half a turn apart
    U = torch.cat([U[..., :2], U[..., 2:] * d[:, None, None]], -1)
    return torch.cat([matrix_to_axis_angle(U @ Vh), 0.5 * (a[:, 3:] + b[:, 3:])], 1)
