"""The 3DMM spatial transformer: localiser -> theta -> grid generator -> sampler -> mask.

Data form: ``images (B, C, H, W)`` float, ``theta (B, 6 + D)``; outputs on the model grid
``(B, C, H', W')`` with H' x W' the model's geometry-image size.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import nn

from .geometry import landmarks_2d
from .grid import check_theta, theta_to_points
from .sampling import bilinear_sample
from .visibility import VISIBILITY_MODES, visibility_mask

__all__ = ["STNOutput", "MorphableSTN", "check_images"]


class STNOutput(NamedTuple):
    texture: torch.Tensor  # (B, C, H', W') sampled * mask
    sampled: torch.Tensor  # (B, C, H', W') unmasked
    mask: torch.Tensor  # (B, 1, H', W') in {0, 1}, no gradient
    points: torch.Tensor  # (B, H', W', 2) pixels
    landmarks: torch.Tensor  # (B, L, 2) pixels (all L points of the set; see `available`)
    theta: torch.Tensor  # (B, 6 + D)


def check_images(images) -> None:
    """Raise unless ``images`` is a float ``(B, C, H, W)`` tensor with H, W >= 2."""
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a torch.Tensor (B, C, H, W), got {type(images).__name__}")
    if images.ndim != 4:
        raise ValueError(f"images must be (B, C, H, W), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be a float tensor, got {images.dtype}")
    if images.shape[-1] < 2 or images.shape[-2] < 2:
        raise ValueError(f"images must be at least 2 x 2 pixels, got {tuple(images.shape)}")


class MorphableSTN(nn.Module):
    """3D morphable model as a spatial transformer.

    Args:
        model: a :class:`~mmstn_runtime.model.GeometryImageModel`.
        localiser: a module mapping images ``(B, C, H, W)`` to ``theta (B, 6 + D)``; may be None
            when ``forward`` is always given theta.
        landmark_set: the model's landmark set used for ``STNOutput.landmarks``.
        visibility: "normals" (the paper's back-face test), "zbuffer" (self-occlusion as well)
            or "none".
    """

    def __init__(self, model, localiser: Optional[nn.Module] = None,
                 landmark_set: Optional[str] = "ibug68", visibility: str = "normals"):
        super().__init__()
        if visibility not in VISIBILITY_MODES:
            raise ValueError(f"visibility must be one of {', '.join(VISIBILITY_MODES)}, "
                             f"got {visibility!r}")
        if landmark_set is not None:
            model.landmarks(landmark_set)  # raises KeyError naming the sets it has
        self.model = model
        self.localiser = localiser
        self.landmark_set = landmark_set
        self.visibility = visibility

    @property
    def landmark_available(self) -> torch.Tensor:
        """``(L,)`` bool: which landmarks the model defines."""
        return self.model.landmarks(self.landmark_set)[1]

    def forward(self, images: torch.Tensor, theta: Optional[torch.Tensor] = None) -> STNOutput:
        check_images(images)
        if theta is None:
            if self.localiser is None:
                raise ValueError("MorphableSTN has no localiser: pass theta (B, 6 + D)")
            theta = self.localiser(images)
        check_theta(theta, self.model.n_basis)
        if theta.shape[0] != images.shape[0]:
            raise ValueError(f"theta must be ({images.shape[0]}, {self.model.n_params}), "
                             f"got {tuple(theta.shape)}")
        m = self.model
        theta = theta.to(m.mean.dtype)
        points, rotated = theta_to_points(theta, m.mean, m.basis)  # (B, H', W', 2), (B, H', W', 3)
        sampled = bilinear_sample(images.to(points.dtype), points)  # (B, C, H', W')
        mask = visibility_mask(rotated.detach(), m.faces, m.valid, self.visibility)
        texture = sampled * mask
        if self.landmark_set is not None:
            uv, _ = m.landmarks(self.landmark_set)
            lms = landmarks_2d(points, uv)  # (B, L, 2)
        else:
            lms = points.new_zeros(points.shape[0], 0, 2)
        return STNOutput(texture, sampled, mask, points, lms, theta)
