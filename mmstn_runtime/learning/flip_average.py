"""Test-time flip averaging: a localiser that also sees the mirror image and averages.

``FlipAveraged(localiser, model)(images)`` runs the localiser once on ``images (B, 3, H, W)``
and their horizontal flips (one batch of 2B), maps the flips' theta back to the unflipped
image (core/mirror.py: ``x -> W - 1 - x``, 0-based pixel centres) and returns the mean theta
``(B, 6 + D)`` in the images' pixels, so the STN's texture, mask and landmarks all follow from
one theta. It costs the localiser at twice the batch; the STN runs once. Measured on the
shipped localiser (docs/training.md, "Large poses"): lower NME on the 300-W validation photos,
the 300-W common subset and aflw2000-val.

It is a wrapper, so whatever takes a localiser takes it (``evaluate``, ``normalize_photos``);
the wrapped localiser's ``config`` (the training config, when it has one) is passed through.
"""
from __future__ import annotations

import torch
from torch import nn

from mmstn_runtime.core.mirror import average_theta, mirror_theta, theta_mirror

__all__ = ["FlipAveraged"]


class FlipAveraged(nn.Module):
    """``localiser`` averaged with its mirror image's prediction (see the module docstring).

    Args:
        localiser: ``images (B, 3, H, W) -> theta (B, 6 + D)`` in input pixels.
        model: the GeometryImageModel theta belongs to (mirror-symmetric geometry image).
    """

    def __init__(self, localiser: nn.Module, model):
        super().__init__()
        self.localiser = localiser
        self.mirror = theta_mirror(model)
        if hasattr(localiser, "config"):
            self.config = localiser.config

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        B = images.shape[0]
        theta = self.localiser(torch.cat([images, images.flip(-1)]))
        return average_theta(theta[:B], mirror_theta(theta[B:], self.mirror, images.shape[-1]))
