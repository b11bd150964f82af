"""The balance of the training objective on one batch: the four terms, weighted, under both
normalisations of the image losses, and the per-texel-mean weights that give the same balance.

    .venv/bin/python bench/bench_objective.py CONFIG --data DATA [--checkpoint CKPT] [--batches 4]

With ``--checkpoint`` the localiser of a run is used (the balance late in training), else the
untrained one of the config (the balance at the start). Prints a markdown table.
"""
from __future__ import annotations

import argparse
import copy
import functools
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_runtime.core.stn import MorphableSTN  # noqa: E402
from mmstn_runtime.learning.checkpoint import read_checkpoint  # noqa: E402
from mmstn_runtime.learning.builders import build_localiser, load_model, make_datasets  # noqa: E402
from mmstn_runtime.learning.config import load_config  # noqa: E402
from mmstn_runtime.learning.data import collate_with_flips  # noqa: E402
from mmstn_runtime.core.losses import siamese_loss, symmetry_loss  # noqa: E402
from mmstn_runtime.learning.objective import TERM_NAMES, step_losses  # noqa: E402
from tests.runtime.test_losses import (  # noqa: E402  the numpy transcription of the original
    _from_matlab, _to_matlab, matlab_siamese_backward, matlab_symmetry_backward)


def gradient_ratios(out, B: int, weights: dict) -> dict:
    """Ours against the original's backward, on one batch's STN output (B images + B flips).

    The weighted symmetry and Siamese terms under "original" are differentiated w.r.t. the
    0-255 texture and compared with the transcribed MatConvNet backward of ``layer/
    vl_nnsymmetry.m`` / ``vl_nnsiamese.m`` on the masked texture (the original's mask is
    "value != 0"). Returns, per term and half (images, flips): ``|ours| / |original|`` and
    the cosine between the two (-1: the opposite sign, the original's ``repelem`` error).
    The Siamese term is the paper's form (``equivariant=False``), whatever the config says:
    the original has no other.
    """
    t = (out.texture * out.mask).detach().double().requires_grad_(True)
    m = out.mask.detach().double()
    res = {}
    for name, loss, ref in (
            ("symmetry", lambda: weights["symmetry"] * symmetry_loss(t, m),
             lambda X: matlab_symmetry_backward(X, weights["symmetry"])),
            ("siamese", lambda: weights["siamese"] * siamese_loss(t[:B], t[B:], m[:B], m[B:]),
             lambda X: matlab_siamese_backward(X, weights["siamese"]))):
        t.grad = None
        loss().backward()
        ours = t.grad.numpy() / 255.0  # d/dX for X = 255 t
        orig = _from_matlab(ref(_to_matlab(t)))
        for half, sl in (("images", slice(0, B)), ("flips", slice(B, 2 * B))):
            a, b = ours[sl].ravel(), orig[sl].ravel()
            res[name, half] = (np.linalg.norm(a) / np.linalg.norm(b),
                               float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint")
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = load_config(a.config)
    cfg["augment"]["enabled"] = False
    model = load_model(cfg)
    train, _ = make_datasets(cfg, a.data, None, model.n_params)
    loc = build_localiser(cfg, model)
    if a.checkpoint:
        ck = read_checkpoint(a.checkpoint)  # weights_only=True: no code from the file runs
        loc.load_state_dict(ck["localiser"])
    loc.eval()
    stn = MorphableSTN(model, None, cfg["model"]["landmark_set"], cfg["model"]["visibility"])
    B = cfg["optim"]["batch_size"]
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(train))[: a.batches * B]
    collate = functools.partial(collate_with_flips, scheme=train.scheme)
    sums = {n: np.zeros(4) for n in ("original", "mean")}
    texels = 0.0
    ratios = []
    with torch.no_grad():
        for k in range(a.batches):
            batch = collate([train[int(i)] for i in idx[k * B:(k + 1) * B]])
            for norm in sums:
                c = copy.deepcopy(cfg)
                c["loss"]["normalisation"] = norm
                _, terms, _ = step_losses(stn, loc, batch, c, 1, image_terms="always")
                sums[norm] += terms.numpy()
            out = stn(batch["images"], loc(batch["images"]), batch["image_mask"])
            texels += float(out.mask.sum()) * out.texture.shape[1]
            with torch.enable_grad():
                ratios.append(gradient_ratios(out, batch["n"], cfg["loss"]))
    w = np.array([cfg["loss"][n] for n in TERM_NAMES])
    o, m = sums["original"] / a.batches, sums["mean"] / a.batches
    print(f"config {a.config}, data {a.data}, {'checkpoint ' + a.checkpoint if a.checkpoint else 'untrained localiser'}, "
          f"{a.batches} batches of {B} + flips, masked texel values per batch {texels / a.batches:.4g}")
    print("| term | weight | original: term | original: weighted | share of the weighted total | "
          "mean: term | original / mean | mean weight for the same balance |")
    print("|---|---|---|---|---|---|---|---|")
    total = float((w * o).sum())
    for i, n in enumerate(TERM_NAMES):
        ratio = o[i] / m[i] if m[i] else float("nan")
        print(f"| {n} | {w[i]:.4g} | {o[i]:.4g} | {w[i] * o[i]:.4g} | {100 * w[i] * o[i] / total:.1f} % | "
              f"{m[i]:.4g} | {ratio:.4g} | {w[i] * ratio:.4g} |")
    print()
    print("Gradient w.r.t. the 0-255 texture, ours (\"original\") against the transcribed "
          "MatConvNet backward, on the same batches (min-max over batches):")
    print("| term | half | norm ratio ours / original | cosine |")
    print("|---|---|---|---|")
    for key in ratios[0]:
        r = np.array([x[key][0] for x in ratios])
        c = np.array([x[key][1] for x in ratios])
        print(f"| {key[0]} | {key[1]} | {r.min():.6f} - {r.max():.6f} | {c.min():+.6f} - {c.max():+.6f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
