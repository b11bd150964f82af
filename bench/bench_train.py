"""Training throughput of the compact localiser and the STN's share of a step.

    .venv/bin/python bench/bench_train.py [--model build/model.h5] [--grid 112] [--input 128]
        [--batch 32] [--steps 10] [--threads 1] [--pool spatial|avg] [--zero-image-weights]

One step = localiser forward on B images + their B flips, the STN (grid generator, sampler,
mask), the four losses, backward and an Adam step: the loop of ``mmstn train`` without data
loading (random images). The STN's share is the time of its forward + backward (from theta,
with the localiser's output detached) over the time of the whole step, in the same run.

``--zero-image-weights``: the Siamese and symmetry weights 0, as every 300-W recipe has them;
``step_losses`` then asks the STN for the landmarks alone, and the STN part is also timed
computing the texture anyway (``image_terms="always"``, what training did before) for the
ratio in the same run.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="build/model.h5")
    ap.add_argument("--grid", type=int, default=112, help="STN grid side (0 = the model's)")
    ap.add_argument("--input", type=int, default=128, help="localiser input side")
    ap.add_argument("--batch", type=int, default=32, help="images per step (+ as many flips)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--pool", default="spatial", help="compact backbone pooling: spatial, avg")
    ap.add_argument("--zero-image-weights", action="store_true",
                    help="loss.siamese = loss.symmetry = 0 (the 300-W recipes)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    from mmstn_runtime.learning.builders import build_localiser, load_model, make_optimizer
    from mmstn_runtime.learning.config import merge_config
    from mmstn_runtime.learning.objective import step_losses
    from mmstn_runtime.core.stn import MorphableSTN

    cfg = merge_config({"model": {"path": a.model, "grid_size": a.grid},
                        "data": {"input_size": a.input}, "optim": {"lr": 1e-4},
                        "localiser": {"pool": a.pool},
                        "loss": {"siamese": 0.0, "symmetry": 0.0} if a.zero_image_weights else {}})
    model = load_model(cfg)
    loc = build_localiser(cfg, model)
    stn = MorphableSTN(model, None, cfg["model"]["landmark_set"])
    opt = make_optimizer(cfg, loc)
    B, S = a.batch, a.input
    L = len(model.landmarks("ibug68")[0])
    x = torch.rand(B, 3, S, S)
    batch = {"n": B, "images": torch.cat([x, x.flip(-1)]),
             "landmarks": torch.rand(2 * B, L, 2) * S, "confidence": torch.ones(2 * B, L)}

    def full_step():
        loss, _, _ = step_losses(stn, loc, batch, cfg, 1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    class Fixed(torch.nn.Module):  # the localiser's output, detached: times the STN alone
        def __init__(self, theta):
            super().__init__()
            self.theta = theta

        def forward(self, images):
            return self.theta

    with torch.no_grad():
        theta0 = loc(batch["images"])

    def stn_step(image_terms="weighted"):
        th = theta0.clone().requires_grad_(True)
        loss, _, _ = step_losses(stn, Fixed(th), batch, cfg, 1, image_terms=image_terms)
        loss.backward()

    def timed(fn):
        fn()  # warm-up
        ts = []
        for _ in range(a.steps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    t_step = timed(full_step)
    t_stn = timed(stn_step)
    t_always = timed(lambda: stn_step("always")) if a.zero_image_weights else None
    print(f"model {a.model} grid {model.height}x{model.width}, input {S}px, batch {B} + {B} "
          f"flips, {a.threads} thread(s), median of {a.steps}")
    print(f"step (localiser + STN + losses + backward + Adam): {1000 * t_step:.1f} ms")
    print(f"STN + losses forward/backward from theta:          {1000 * t_stn:.1f} ms")
    print(f"training images/s (with flips): {2 * B / t_step:.1f}   "
          f"(photos/s: {B / t_step:.1f})")
    print(f"STN share of a step: {100 * t_stn / t_step:.1f} %")
    if t_always is not None:
        old_step = t_step - t_stn + t_always  # the step as it was, computing the texture
        print(f"STN + losses with the texture computed anyway:    {1000 * t_always:.1f} ms "
              f"(landmarks alone: {t_stn / t_always:.2f}x of it; the step with the texture, "
              f"estimated: {1000 * old_step:.1f} ms, {old_step / t_step:.2f}x the step without it)")


if __name__ == "__main__":
    main()
