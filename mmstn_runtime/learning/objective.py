"""The training objective of one step: the four losses of the paper, weighted, over the global
batch of B images followed by their B flips.

``w_l landmark + w_p prior + w_si siamese + w_sy symmetry`` with the functions of
:mod:`mmstn_runtime.core.losses`. Under DDP each rank's loss is rescaled so that the averaged
gradient equals the gradient of the one-process loss over the global batch: sums (landmark,
prior) are multiplied by W, normalised losses (symmetry, Siamese) use the all-reduced mask
count of the global batch.
"""
from __future__ import annotations

import torch

from mmstn_runtime.learning.distributed import all_reduce
from mmstn_runtime.core.losses import landmark_loss, prior_loss, siamese_loss, symmetry_loss

__all__ = ["step_losses"]


def step_losses(stn, localiser, batch, cfg, world: int):
    """Forward one batch; returns (loss for backward, per-term global values (4,) no grad).

    The global values are what one process would compute on the global batch.
    """
    lc = cfg["loss"]
    B = batch["n"]
    images = batch["images"]
    theta = localiser(images)
    out = stn(images, theta)
    avail = stn.landmark_available.to(images.dtype)
    conf = batch["confidence"] * avail[None]
    target = torch.where(conf[..., None] > 0, batch["landmarks"], torch.zeros_like(batch["landmarks"]))
    lm = landmark_loss(out.landmarks, target, conf)
    pr = prior_loss(out.theta[:, 6:])
    C = out.texture.shape[1]
    m = out.mask
    sym = symmetry_loss(out.texture, m)
    n_sym = (m.sum() * C).clamp_min(1).detach()
    if images.shape[0] == 2 * B:
        si = siamese_loss(out.texture[:B], out.texture[B:], m[:B], m[B:], lc["equivariant_siamese"])
        n_si = ((m[:B].sum() + m[B:].sum()) * C).clamp_min(1).detach()
    else:
        si, n_si = out.texture.new_zeros(()), out.texture.new_ones(())
    counts = all_reduce(torch.stack([n_sym, n_si]).double())
    # this rank's share of each global loss term
    share = torch.stack([lm, pr, sym * (n_sym / counts[0].to(sym.dtype)),
                         si * (n_si / counts[1].to(si.dtype))])
    weights = torch.tensor([lc["landmark"], lc["prior"], lc["symmetry"], lc["siamese"]],
                           dtype=share.dtype, device=share.device)
    loss = world * (weights * share).sum()
    terms = all_reduce(share.detach().double())  # landmark, prior, symmetry, siamese
    return loss, terms, weights.double()
