"""Localiser backbones side by side: parameters, training throughput, inference cost.

    .venv/bin/python bench/bench_backbones.py [--model build/model-10-6.h5] [--grid 112]
        [--input 128] [--batch 32] [--steps 5] [--threads 2] [--backbones compact,compact+1,mobilenet_v2,resnet18]

Per backbone, in one run (rounds alternate between the backbones, median per backbone, so a
noisy machine slows all alike): one training step as ``mmstn train`` takes it without data
loading (localiser forward on B images + their B flips, the STN, the losses of
configs/300w.toml, backward, Adam), and the inference of localiser + STN under ``no_grad`` at
batch 1 and 64. Ratios are against the first backbone (the compact one) of the same run.
``compact+N``: the compact backbone with ``localiser.compact_blocks = N`` residual blocks per
stage (configs/300w-lp-deep.toml).
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="build/model-10-6.h5")
    ap.add_argument("--grid", type=int, default=112)
    ap.add_argument("--input", type=int, default=128)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5, help="rounds (each times every backbone)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backbones", default="compact,compact+1,mobilenet_v2,resnet18")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    from mmstn_runtime.core.stn import MorphableSTN
    from mmstn_runtime.learning.builders import build_localiser, load_model, make_optimizer
    from mmstn_runtime.learning.config import merge_config
    from mmstn_runtime.learning.objective import step_losses

    names = a.backbones.split(",")
    base = {"model": {"path": a.model, "grid_size": a.grid}, "data": {"input_size": a.input},
            "optim": {"lr": 1e-4}, "loss": {"siamese": 0.0, "symmetry": 0.0}}
    model = load_model(merge_config(base))
    stn = MorphableSTN(model, None, "ibug68")
    B, S = a.batch, a.input
    L = len(model.landmarks("ibug68")[0])
    x = torch.rand(B, 3, S, S)
    batch = {"n": B, "images": torch.cat([x, x.flip(-1)]),
             "landmarks": torch.rand(2 * B, L, 2) * S, "confidence": torch.ones(2 * B, L)}
    runs = {}
    for name in names:
        backbone, _, blocks = name.partition("+")
        cfg = merge_config({**base, "localiser": {"backbone": backbone, "pool": "spatial",
                                                  "compact_blocks": int(blocks or 0)}})
        loc = build_localiser(cfg, model)
        runs[name] = (cfg, loc, make_optimizer(cfg, loc))

    def train_step(name):
        cfg, loc, opt = runs[name]
        loc.train()
        loss, _, _ = step_losses(stn, loc, batch, cfg, 1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def infer(name, images):
        _, loc, _ = runs[name]
        loc.eval()
        with torch.no_grad():
            stn(images, loc(images))

    x1, x64 = x[:1], torch.rand(64, 3, S, S)
    tasks = {"train step": train_step, "infer b1": lambda n: infer(n, x1),
             "infer b64": lambda n: infer(n, x64)}
    times = {(t, n): [] for t in tasks for n in names}
    for name in names:  # warm-up
        for fn in tasks.values():
            fn(name)
    for _ in range(a.steps):
        for t, fn in tasks.items():
            reps = 10 if t == "infer b1" else 1
            for name in names:
                t0 = time.perf_counter()
                for _ in range(reps):
                    fn(name)
                times[(t, name)].append((time.perf_counter() - t0) / reps)
    med = {k: statistics.median(v) for k, v in times.items()}
    ref = names[0]
    print(f"model {a.model} grid {model.height}x{model.width}, input {S} px, batch {B} + {B} flips, "
          f"{a.threads} thread(s), median of {a.steps} alternating rounds")
    print(f"| backbone | parameters | train step, ms | photos/s | x {ref} | localiser + STN, batch 1, ms "
          f"| x {ref} | batch 64, ms per face | x {ref} |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names:
        n_par = sum(p.numel() for p in runs[name][1].parameters())
        ts, t1, t64 = med[("train step", name)], med[("infer b1", name)], med[("infer b64", name)]
        print(f"| {name} | {n_par:,} | {1000 * ts:.0f} | {B / ts:.1f} | {ts / med[('train step', ref)]:.2f} "
              f"| {1000 * t1:.2f} | {t1 / med[('infer b1', ref)]:.2f} | {1000 * t64 / 64:.2f} "
              f"| {t64 / med[('infer b64', ref)]:.2f} |")


if __name__ == "__main__":
    main()
