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
from mmstn_runtime.learning.builders import build_localiser, load_model, make_datasets  # noqa: E402
from mmstn_runtime.learning.config import load_config  # noqa: E402
from mmstn_runtime.learning.data import collate_with_flips  # noqa: E402
from mmstn_runtime.learning.objective import TERM_NAMES, step_losses  # noqa: E402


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
        ck = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
        loc.load_state_dict(ck["localiser"])
    loc.eval()
    stn = MorphableSTN(model, None, cfg["model"]["landmark_set"], cfg["model"]["visibility"])
    B = cfg["optim"]["batch_size"]
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(train))[: a.batches * B]
    collate = functools.partial(collate_with_flips, scheme=train.scheme)
    sums = {n: np.zeros(4) for n in ("original", "mean")}
    texels = 0.0
    with torch.no_grad():
        for k in range(a.batches):
            batch = collate([train[int(i)] for i in idx[k * B:(k + 1) * B]])
            for norm in sums:
                c = copy.deepcopy(cfg)
                c["loss"]["normalisation"] = norm
                _, terms, _ = step_losses(stn, loc, batch, c, 1)
                sums[norm] += terms.numpy()
            out = stn(batch["images"], loc(batch["images"]))
            texels += float(out.mask.sum()) * out.texture.shape[1]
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
