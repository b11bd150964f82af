"""The bilinear sampler: images sampled at pixel positions.

Data form: ``images (B, C, H, W)``, ``points (B, H', W', 2)`` pixels (x right, y down, (0, 0)
the centre of the top-left pixel); output ``(B, C, H', W')``. Outside the image: zeros.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["pixels_to_normalized", "bilinear_sample", "BilinearSampler"]


def pixels_to_normalized(points: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixels to grid_sample's [-1, 1] coordinates with ``align_corners=True``.

    ``x_norm = 2 x / (W - 1) - 1``, ``y_norm = 2 y / (H - 1) - 1``.

    Args:
        points: ``(..., 2)`` pixels (x, y).
        height, width: image size (each >= 2).

    Returns:
        ``(..., 2)``.
    """
    if points.shape[-1] != 2:
        raise ValueError(f"points must be (..., 2), got {tuple(points.shape)}")
    if height < 2 or width < 2:
        raise ValueError(f"image must be at least 2 x 2 pixels, got {height} x {width}")
    den = torch.tensor([width - 1, height - 1], dtype=points.dtype, device=points.device)
    return 2.0 * points / den - 1.0


def bilinear_sample(images: torch.Tensor, points: torch.Tensor,
                    padding_mode: str = "zeros") -> torch.Tensor:
    """Sample ``images`` bilinearly at ``points``.

    Args:
        images: ``(B, C, H, W)`` float.
        points: ``(B, H', W', 2)`` pixels.
        padding_mode: passed to ``grid_sample`` ("zeros", "border" or "reflection").

    Returns:
        ``(B, C, H', W')``.
    """
    if images.ndim != 4:
        raise ValueError(f"images must be (B, C, H, W), got {tuple(images.shape)}")
    if points.ndim != 4 or points.shape[-1] != 2 or points.shape[0] != images.shape[0]:
        raise ValueError(f"points must be ({images.shape[0]}, H', W', 2), got {tuple(points.shape)}")
    H, W = images.shape[-2:]
    grid = pixels_to_normalized(points, H, W).to(images.dtype)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode=padding_mode,
                         align_corners=True)


class BilinearSampler(nn.Module):
    def __init__(self, padding_mode: str = "zeros"):
        super().__init__()
        self.padding_mode = padding_mode

    def forward(self, images, points):
        return bilinear_sample(images, points, self.padding_mode)
