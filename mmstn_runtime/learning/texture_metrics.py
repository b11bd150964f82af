"""Figures of the normalised textures themselves: the paper's claim about its two image losses.

- **flip consistency**: the texture of an image against the mirrored texture of its
  horizontally flipped copy. A localiser that is consistent under flips sees the same surface
  point at each grid point in both, so the texture of the flip, mirrored about the symmetry line
  (column ``col`` <-> ``W - 1 - col``), equals the texture of the image. RMS over the texels
  masked in in both, intensities in [0, 1].
- **bilateral symmetry error**: a texture against its own mirror, RMS over the texels masked in
  on both sides, [0, 1] units. Faces are nearly symmetric, so a well-registered texture is too
  (lighting and expression keep it above 0).

Data form: ``texture (B, C, H, W)`` in [0, 1] (the STN output, zero where masked out),
``mask (B, 1, H, W)`` in {0, 1}.
"""
from __future__ import annotations

from typing import Tuple

import torch

__all__ = ["flip_consistency", "bilateral_symmetry", "texture_figures"]


def _rms(delta: torch.Tensor, both: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per image: (sum of squares, count of values) over the masked-in texels."""
    C = delta.shape[1]
    sq = ((delta * both) ** 2).flatten(1).sum(1)
    n = both.flatten(1).sum(1) * C
    return sq, n


def flip_consistency(texture: torch.Tensor, mask: torch.Tensor, texture_of_flip: torch.Tensor,
                     mask_of_flip: torch.Tensor) -> torch.Tensor:
    """``(B,)`` RMS of ``texture - mirror(texture_of_flip)`` over texels masked in in both
    (NaN for an image with none)."""
    both = mask * mask_of_flip.flip(-1)
    sq, n = _rms(texture - texture_of_flip.flip(-1), both)
    return torch.where(n > 0, (sq / n.clamp_min(1)).sqrt(), torch.full_like(sq, float("nan")))


def bilateral_symmetry(texture: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(B,)`` RMS of ``texture - mirror(texture)`` over texels masked in on both sides (NaN
    for an image with none)."""
    both = mask * mask.flip(-1)
    sq, n = _rms(texture - texture.flip(-1), both)
    return torch.where(n > 0, (sq / n.clamp_min(1)).sqrt(), torch.full_like(sq, float("nan")))


@torch.no_grad()
def texture_figures(stn, localiser, images: torch.Tensor, image_mask=None) -> dict:
    """Both figures for a batch ``images (B, C, H, W)``: runs the localiser and the STN on the
    images and on their horizontal flips (``image_mask (B, 1, H, W)``: the crops' photo
    content, as in training; None = every pixel). Returns ``{"flip_consistency": (B,),
    "bilateral_symmetry": (B,)}`` (float64, NaN where undefined) and, for callers that need
    them, the images' own ``theta (B, 6 + D)``, ``texture (B, C, H', W')``, ``mask (B, 1, H', W')``."""
    both = torch.cat([images, images.flip(-1)])
    theta = localiser(both)
    out = stn(both, theta, None if image_mask is None else torch.cat([image_mask, image_mask.flip(-1)]))
    B = images.shape[0]
    t, m = out.texture.double(), out.mask.double()
    return {"flip_consistency": flip_consistency(t[:B], m[:B], t[B:], m[B:]),
            "bilateral_symmetry": bilateral_symmetry(t[:B], m[:B]),
            "theta": theta[:B], "texture": out.texture[:B], "mask": out.mask[:B]}
