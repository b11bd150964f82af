"""The training objective of one step: the four losses of the paper, weighted, over the global
batch of B images followed by their B flips.

``w_l landmark + w_p prior + w_si siamese + w_sy symmetry`` with the functions of
:mod:`mmstn_runtime.core.losses` and ``loss.normalisation`` ("original": sums in 0-255 units,
gradient-equal to the original MatConvNet code on the image half of the Siamese term and on the
symmetry term, and on the flip half too with ``loss.siamese_sign = "original"``; "mean":
per-texel means). Under DDP each rank's
loss is rescaled so that the averaged gradient equals the gradient of the one-process loss over
the global batch: sums (landmark, prior, and the image losses under "original") are multiplied
by W; per-texel means use the all-reduced mask count of the global batch.
"""
from __future__ import annotations

from typing import Dict, NamedTuple, Tuple

import torch

from mmstn_runtime.core.losses import landmark_loss, prior_loss, siamese_loss, symmetry_loss
from mmstn_runtime.learning.distributed import all_reduce

__all__ = ["step_losses", "TERM_NAMES", "loss_terms", "balance_warning"]

#: the order of the per-term values that :func:`step_losses` returns
TERM_NAMES = ("landmark", "prior", "symmetry", "siamese")


class LandmarkOutput(NamedTuple):
    """What :func:`loss_terms` reads of an STN output when the image terms weigh 0:
    ``landmarks (B, L, 2)`` px and ``theta (B, 6 + D)``; no texture."""
    landmarks: torch.Tensor
    theta: torch.Tensor
    texture: None = None


def balance_warning(loss_cfg: dict):
    """A one-line warning when ``"mean"`` normalisation meets image-loss weights of the paper's
    scale (<= 1e-2), which there leave the Siamese and symmetry terms about 1e-11 of the
    objective; None otherwise. The weights of the original's balance under "mean" are about
    1.6e7 (Siamese) and 7.8e6 (symmetry) at a 112 x 112 grid and 32 images + flips
    (docs/runtime.md; re-measure with bench/bench_objective.py)."""
    if loss_cfg["normalisation"] != "mean":
        return None
    small = [k for k in ("siamese", "symmetry") if 0 < loss_cfg[k] <= 1e-2]
    if not small:
        return None
    return (f"loss.normalisation = \"mean\" with {' and '.join(f'loss.{k} = {loss_cfg[k]:g}' for k in small)}: "
            f"per-texel means at the paper's weights leave the image terms about 1e-11 of the "
            f"objective; for the original's balance use about siamese = 1.6e7, symmetry = 7.8e6 "
            f"(docs/runtime.md), or normalisation = \"original\"")


def loss_terms(out, batch, landmark_available: torch.Tensor, loss_cfg: dict) -> Tuple[torch.Tensor, Dict]:
    """This process's four terms ``(4,)`` (order :data:`TERM_NAMES`, with gradient) and the
    masked texel counts ``{"symmetry", "siamese"}`` (no gradient) they were divided by
    ("mean") or 1 ("original").

    Args:
        out: the STN output of ``batch["images"]`` (B images, then their B flips when the
            batch has them: ``(2B, C, H, W)``); ``out.texture`` None: the image terms are 0.
        batch: ``n`` (B), ``landmarks (2B, L, 2)`` px, ``confidence (2B, L)``.
        landmark_available: ``(L,)`` bool, the points the model defines.
        loss_cfg: the config's ``[loss]`` table.
    """
    norm = loss_cfg["normalisation"]
    B = batch["n"]
    conf = batch["confidence"] * landmark_available.to(out.landmarks.dtype)[None]
    target = torch.where(conf[..., None] > 0, batch["landmarks"], torch.zeros_like(batch["landmarks"]))
    # configs written before loss.landmark_form existed trained with the square
    lm = landmark_loss(out.landmarks, target, conf, loss_cfg.get("landmark_form", "squared"),
                       loss_cfg.get("wing_width", 10.0), loss_cfg.get("wing_curvature", 2.0))
    pr = prior_loss(out.theta[:, 6:])
    if out.texture is None:  # not computed: both image terms weigh 0 (step_losses)
        zero, one = pr.new_zeros(()), pr.new_ones(()).detach()
        return torch.stack([lm, pr, zero, zero]), {"symmetry": one, "siamese": one}
    C = out.texture.shape[1]
    m = out.mask
    sym = symmetry_loss(out.texture, m, norm)
    n_sym = (m.sum() * C).clamp_min(1).detach()
    if out.texture.shape[0] == 2 * B:
        # configs written before loss.siamese_sign existed trained with the true sign
        si = siamese_loss(out.texture[:B], out.texture[B:], m[:B], m[B:],
                          loss_cfg["equivariant_siamese"], norm,
                          sign=loss_cfg.get("siamese_sign", "true"))
        n_si = ((m[:B].sum() + m[B:].sum()) * C).clamp_min(1).detach()
    else:
        si, n_si = out.texture.new_zeros(()), out.texture.new_ones(())
    if norm == "original":  # sums: no count to share across processes
        n_sym, n_si = torch.ones_like(n_sym), torch.ones_like(n_si)
    return torch.stack([lm, pr, sym, si]), {"symmetry": n_sym, "siamese": n_si}


def step_losses(stn, localiser, batch, cfg, world: int, image_terms: str = "weighted"):
    """Forward one batch; returns ``(loss for backward, per-term global values (4,) float64 no
    grad, weights (4,) float64)``, terms in the order of :data:`TERM_NAMES`.

    The global values are what one process would compute on the global batch; ``loss`` is this
    rank's share times ``world``, so that DDP's gradient average equals the gradient of the
    one-process loss.

    ``image_terms="weighted"``: when ``loss.siamese`` and ``loss.symmetry`` are both 0 (every
    300-W recipe) the STN computes the landmarks only (``MorphableSTN.landmarks``: no grid,
    mask, texture or their backward) and those two terms are reported as 0; the loss and its
    gradient are the same. ``"always"``: the texture and both terms are computed whatever
    their weights (bench/bench_objective.py reports their values at weight 0).
    """
    if image_terms not in ("weighted", "always"):
        raise ValueError(f"image_terms must be 'weighted' or 'always', got {image_terms!r}")
    lc = cfg["loss"]
    images = batch["images"]
    theta = localiser(images)
    if image_terms == "weighted" and lc["siamese"] == 0 and lc["symmetry"] == 0:
        out = LandmarkOutput(stn.landmarks(theta), theta)
    else:
        out = stn(images, theta, batch.get("image_mask"))  # crops' padding is not image
    terms, counts = loss_terms(out, batch, stn.landmark_available, lc)
    if lc["normalisation"] == "mean":
        total = all_reduce(torch.stack([counts["symmetry"], counts["siamese"]]).double())
        local = torch.stack([counts["symmetry"], counts["siamese"]]).to(terms.dtype)
        scale = torch.cat([terms.new_ones(2), local / total.to(terms.dtype)])
        share = terms * scale  # this rank's share of each global term
    else:
        share = terms
    weights = torch.tensor([lc[k] for k in TERM_NAMES], dtype=share.dtype, device=share.device)
    loss = world * (weights * share).sum()
    global_terms = all_reduce(share.detach().double())
    return loss, global_terms, weights.double()
