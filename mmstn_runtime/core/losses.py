"""Losses of the 3DMM-STN: symmetry, Siamese flip, landmark, alpha prior.

Data form: ``texture (B, C, H, W)`` (the STN output on the model grid, already multiplied by
the mask, intensities in [0, 1]), ``mask (B, 1, H, W)`` in {0, 1}. The mirror of grid column
``col`` is ``W - 1 - col`` (the symmetry line is u = 0.5), so a horizontal flip of the texture is
the bilateral mirror of the face.

The original (anilbas/3DMMasSTN) trains on what each MatConvNet layer's *backward* returns, on
images in 0-255 units (``layer/vl_nnsymmetry.m``, ``vl_nnsiamese.m``, ``vl_nneuclideanloss.m``,
``vl_nnsse.m``). Its symmetry and Siamese layers divide the *forward* value by the number of
non-zero texels, but their backward is ``2 p (x - y) mask`` with no division. Two
normalisations of the image losses (``normalisation=``):

- ``"original"`` (the default): gradient-equal to the original's backward. Intensities are
  multiplied by :data:`INTENSITY_SCALE` (255) and the squared differences are *summed* over the
  masked-in texels of the batch, not divided by their count. Where the original's backward is
  not the gradient of its forward, we follow the correct gradient by default (documented in
  docs/runtime.md): the Siamese backward gives the flipped image the same sign as the image
  (``repelem``); ours gives it the opposite sign, unless ``siamese_loss(..., sign="original")``
  (the config's ``loss.siamese_sign``) asks for the original's. The symmetry backward is half
  the true gradient of its forward; our symmetry loss is half the sum, so its gradient *is*
  the original's backward.
- ``"mean"``: a per-texel mean on [0, 1] intensities (the forward value the original logs).
  About 255² x (masked texel count) smaller than ``"original"``: it needs its own weights
  (docs/runtime.md).

The landmark and prior losses are plain sums over the batch, as in the original. The paper's
weights (``dagnn_3dmmasstn.m``: 0.8998, 0.1, 1e-4, 1e-4) are :data:`PAPER_WEIGHTS`; they mean
what the original meant with ``normalisation="original"``.
"""
from __future__ import annotations

import math
from typing import Optional

import torch

__all__ = ["symmetry_loss", "siamese_loss", "landmark_loss", "prior_loss", "PAPER_WEIGHTS",
           "NORMALISATIONS", "INTENSITY_SCALE", "SIAMESE_SIGNS", "LANDMARK_FORMS", "wing"]

PAPER_WEIGHTS = {"landmark": 0.8998, "prior": 0.1, "siamese": 1e-4, "symmetry": 1e-4}
#: how the image losses are normalised (see the module docstring)
NORMALISATIONS = ("original", "mean")
#: intensity units of the "original" normalisation: [0, 1] textures times 255
INTENSITY_SCALE = 255.0
#: the sign of the Siamese gradient on the flipped texture (see :func:`siamese_loss`)
SIAMESE_SIGNS = ("true", "original")
#: the per-point penalty of :func:`landmark_loss`
LANDMARK_FORMS = ("squared", "wing")


def _check_texture(texture: torch.Tensor, mask: Optional[torch.Tensor], name: str = "texture"):
    if not isinstance(texture, torch.Tensor) or texture.ndim != 4:
        shape = tuple(texture.shape) if isinstance(texture, torch.Tensor) else type(texture).__name__
        raise ValueError(f"{name} must be (B, C, H, W), got {shape}")
    if mask is None:
        return torch.ones_like(texture[:, :1])
    B, _, H, W = texture.shape
    if mask.shape != (B, 1, H, W):
        raise ValueError(f"mask must be ({B}, 1, {H}, {W}), got {tuple(mask.shape)}")
    return mask.to(texture.dtype)


def _check_normalisation(normalisation: str) -> None:
    if normalisation not in NORMALISATIONS:
        raise ValueError(f"normalisation must be one of {', '.join(NORMALISATIONS)}, "
                         f"got {normalisation!r}")


class _RepelemDifference(torch.autograd.Function):
    """``a - b`` whose backward gives ``b`` the gradient ``a`` receives (not its negative).

    The original's Siamese backward (``layer/vl_nnsiamese.m`` lines 9-10 of anilbas/3DMMasSTN:
    ``y = 2*p*((x1 - x2) .* mask); y = repelem(y,1,1,1,2)``) hands the same derivative to both
    images of a pair; the true derivative of ``(a - b)²`` w.r.t. ``b`` is the negative."""

    @staticmethod
    def forward(ctx, a, b):
        return a - b

    @staticmethod
    def backward(ctx, grad):
        return grad, grad


def _check_sign(sign: str) -> None:
    if sign not in SIAMESE_SIGNS:
        raise ValueError(f"sign must be one of {', '.join(SIAMESE_SIGNS)}, got {sign!r}")


def symmetry_loss(texture: torch.Tensor, mask: Optional[torch.Tensor] = None,
                  normalisation: str = "original") -> torch.Tensor:
    """Bilateral symmetry: the texture against its horizontal mirror.

    With ``d = (x - flip(x)) · m · flip(m)`` (flip = reversal of the W axis), over the batch:

    - ``"original"``: ``½ · sum((255 d)²)``; its gradient w.r.t. the 0-255 texture is
      ``2 (X - flip X) m flip(m)``, the original's backward.
    - ``"mean"``: ``sum(d²) / (C · sum(m))``; each mirror pair is counted twice (the original's
      forward value, on [0, 1] intensities).

    Args:
        texture: ``(B, C, H, W)`` in [0, 1].
        mask: ``(B, 1, H, W)``; None = all ones.
        normalisation: "original" or "mean".

    Returns:
        scalar.
    """
    _check_normalisation(normalisation)
    m = _check_texture(texture, mask)
    both = m * m.flip(-1)
    delta = (texture - texture.flip(-1)) * both
    if normalisation == "original":
        return 0.5 * INTENSITY_SCALE ** 2 * (delta ** 2).sum()
    count = (m.sum() * texture.shape[1]).clamp_min(1)
    return (delta ** 2).sum() / count


def siamese_loss(texture: torch.Tensor, texture_flipped: torch.Tensor,
                 mask: Optional[torch.Tensor] = None, mask_flipped: Optional[torch.Tensor] = None,
                 equivariant: bool = False, normalisation: str = "original",
                 sign: str = "true") -> torch.Tensor:
    """Siamese flip loss between the texture of an image and that of its horizontal flip.

    ``equivariant=False`` (the paper/MATLAB form) compares the two textures directly, grid
    point against grid point. Because flipping the photo swaps the subject's sides, the
    model's column ``col`` lands on the mirror side of the face in the flipped photo, so this
    form also asks the texture to be bilaterally symmetric (like the symmetry loss), besides
    asking the two fits to agree.
    ``equivariant=True`` mirrors ``texture_flipped`` (and its mask) first, so each grid point is
    compared with the same physical surface point: it measures only the disagreement of the
    two fits and is zero for a perfectly flip-consistent localiser on an asymmetric face.

    With ``d = (a - b) · m_a · m_b`` over the batch:

    - ``"original"``: ``sum((255 d)²)``; its gradient w.r.t. the 0-255 ``a`` is the original's
      backward ``2 (A - B) m_a m_b``, and w.r.t. ``b`` its negative (the original's
      ``repelem`` gives ``b`` the same sign, not the gradient of its forward: ``sign``).
    - ``"mean"``: ``sum(d²) / (C · (sum(m_a) + sum(m_b)))`` (the original's forward value).

    ``sign`` changes the backward only (the value is the same): ``"true"`` is the gradient of
    the value; ``"original"`` gives ``b`` the gradient ``a`` receives, the same sign, as the
    original's ``repelem`` (``layer/vl_nnsiamese.m`` lines 9-10): in ``"original"``
    normalisation both halves' gradients w.r.t. the 0-255 textures are then the original's
    backward ``2 (A - B) m_a m_b``. With ``equivariant=True`` it is applied after the mirror
    (``b``'s gradient is ``a``'s, mirrored back onto ``texture_flipped``). Not a gradient of
    any loss: gradcheck does not hold for it.

    Args:
        texture, texture_flipped: ``(B, C, H, W)`` in [0, 1].
        mask, mask_flipped: ``(B, 1, H, W)``; None = all ones.
        equivariant: mirror the second texture first.
        normalisation: "original" or "mean".
        sign: "true" or "original", the sign of ``b``'s gradient.

    Returns:
        scalar.
    """
    _check_normalisation(normalisation)
    _check_sign(sign)
    ma = _check_texture(texture, mask)
    mb = _check_texture(texture_flipped, mask_flipped, "texture_flipped")
    if texture_flipped.shape != texture.shape:
        raise ValueError(f"texture_flipped must be {tuple(texture.shape)}, "
                         f"got {tuple(texture_flipped.shape)}")
    b = texture_flipped
    if equivariant:
        b, mb = b.flip(-1), mb.flip(-1)
    diff = _RepelemDifference.apply(texture, b) if sign == "original" else texture - b
    delta = diff * (ma * mb)
    if normalisation == "original":
        return INTENSITY_SCALE ** 2 * (delta ** 2).sum()
    count = ((ma.sum() + mb.sum()) * texture.shape[1]).clamp_min(1)
    return (delta ** 2).sum() / count


def wing(distance: torch.Tensor, width: float = 10.0, curvature: float = 2.0) -> torch.Tensor:
    """The wing penalty of a distance ``d >= 0`` (Feng et al., "Wing Loss for Robust Facial
    Landmark Localisation with CNNs", CVPR 2018, eq. 5): ``w ln(1 + d / eps)`` for ``d < w``,
    ``d - C`` beyond, ``C = w - w ln(1 + w / eps)`` (continuous at ``w``; the slope is
    ``w / (eps + d)`` below ``w``, from ``w / eps`` at 0 down to ``w / (eps + w)``, and 1 past
    it, as in the paper). Same units as ``d`` (px here).

    Args:
        distance: any shape, >= 0.
        width: w > 0, where the log part ends.
        curvature: eps > 0, the log part's scale (small: sharper near 0).
    """
    c = width - width * math.log1p(width / curvature)
    return torch.where(distance < width, width * torch.log1p(distance / curvature), distance - c)


def landmark_loss(predicted: torch.Tensor, target: torch.Tensor,
                  confidence: Optional[torch.Tensor] = None, form: str = "squared",
                  wing_width: float = 10.0, wing_curvature: float = 2.0) -> torch.Tensor:
    """Confidence-weighted sum of per-point penalties, summed over the batch.

    ``form="squared"`` (the paper's): ``sum_b sum_l c_bl · |p_bl - y_bl|²`` px².
    ``form="wing"``: ``sum_b sum_l c_bl · wing(|p_bl - y_bl|)`` (:func:`wing` of the point's
    Euclidean distance, px): errors of a few pixels weigh more, and outliers less, than under
    the square. A zero confidence marks a missing landmark; its target may be NaN (it is never
    touched).

    Args:
        predicted: ``(B, L, 2)`` pixels.
        target: ``(B, L, 2)`` pixels.
        confidence: ``(B, L)`` >= 0; None = all ones.
        form: one of ``LANDMARK_FORMS``.
        wing_width, wing_curvature: w and eps of :func:`wing`, px.

    Returns:
        scalar.
    """
    if form not in LANDMARK_FORMS:
        raise ValueError(f"form must be one of {', '.join(LANDMARK_FORMS)}, got {form!r}")
    if predicted.ndim != 3 or predicted.shape[-1] != 2:
        raise ValueError(f"predicted must be (B, L, 2), got {tuple(predicted.shape)}")
    if target.shape != predicted.shape:
        raise ValueError(f"target must be {tuple(predicted.shape)}, got {tuple(target.shape)}")
    if confidence is None:
        confidence = torch.ones(predicted.shape[:2], dtype=predicted.dtype, device=predicted.device)
    if confidence.shape != predicted.shape[:2]:
        raise ValueError(f"confidence must be {tuple(predicted.shape[:2])}, "
                         f"got {tuple(confidence.shape)}")
    use = confidence > 0
    per_point = ((predicted - torch.where(use[..., None], target, predicted.detach())) ** 2).sum(-1)
    if form == "wing":
        # sqrt's gradient at 0 is infinite: 1e-12 px^2 under the root (1e-6 px) keeps it finite
        per_point = wing(torch.sqrt(per_point + 1e-12), wing_width, wing_curvature)
    return torch.where(use, confidence.to(predicted.dtype) * per_point,
                       torch.zeros_like(per_point)).sum()


def prior_loss(alpha: torch.Tensor) -> torch.Tensor:
    """Shape prior ``sum_b |alpha_b|²`` (alpha ~ N(0, I)).

    Args:
        alpha: ``(B, D)``.

    Returns:
        scalar.
    """
    if alpha.ndim != 2:
        raise ValueError(f"alpha must be (B, D), got {tuple(alpha.shape)}")
    return (alpha ** 2).sum()
