"""Forward + backward of the 3DMM-STN head against a classic 2D affine STN, same batch, same run.

The head: grid generator (theta -> sample points) + bilinear sampler + visibility mask, as
``MorphableSTN.forward(images, theta)`` runs it; the loss is ``texture.sum()``. The baseline:
``affine_grid`` + ``grid_sample`` at the same output size, loss ``output.sum()``. Both
backward passes reach the images and the transformation parameters.

The machine is noisy, so the two are timed in alternating rounds (the order flips every
round) and the ratio is taken per round; the median ratio over the rounds is reported.

``--stn default`` (the default) times ``MorphableSTN(model)`` with its defaults, as a user
gets it: the ibug68 landmarks with the jaw contour are computed in the forward pass (they
are not in the loss). ``--stn head`` times ``MorphableSTN(model, landmark_set=None)``: grid,
mask and sampler only. ``--model`` defaults to ``build/model.h5`` when it exists (else a
224 x 224 fixture model, D = 10).

    .venv/bin/python bench/bench_stn.py [--model build/model.h5] [--stn default|head]
        [--batch 32 8] [--size 224] [--threads 2]
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_runtime.core.model import GeometryImageModel  # noqa: E402
from mmstn_runtime.core.stn import MorphableSTN  # noqa: E402


def once(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def compare(stn, model, B, S, dev, rounds, warmup=2):
    """Median per-round times (s) of the head and the affine STN and the median ratio."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(B, 3, S, S, generator=g).to(dev).requires_grad_()
    theta = torch.zeros(B, model.n_params)
    theta[:, 0:3] = 0.2 * torch.randn(B, 3, generator=g)
    theta[:, 3:5] = (S - 1) / 2
    theta[:, 5] = math.log(0.6 * S / model.width_mm())
    theta[:, 6:] = torch.randn(B, model.n_basis, generator=g)
    theta = theta.to(dev).requires_grad_()
    aff = torch.tensor([[0.8, 0.1, 0.0], [-0.1, 0.8, 0.0]], device=dev).expand(B, 2, 3).clone()
    aff.requires_grad_()
    Hp, Wp = model.height, model.width

    def sync():
        if str(dev).startswith("cuda"):
            torch.cuda.synchronize()

    def run_stn():
        images.grad = theta.grad = None
        out = stn(images, theta)
        out.texture.sum().backward()
        sync()

    def run_affine():
        images.grad = aff.grad = None
        grid = F.affine_grid(aff, (B, 3, Hp, Wp), align_corners=True)
        F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros",
                      align_corners=True).sum().backward()
        sync()

    for _ in range(warmup):
        run_stn()
        run_affine()
    t_stn, t_aff, ratios = [], [], []
    for i in range(rounds):
        if i % 2:
            a, s = once(run_affine), once(run_stn)
        else:
            s, a = once(run_stn), once(run_affine)
        t_stn.append(s)
        t_aff.append(a)
        ratios.append(s / a)
    return statistics.median(t_stn), statistics.median(t_aff), statistics.median(ratios), ratios


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_model = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                                  "build", "model.h5"))
    ap.add_argument("--model", default=default_model if os.path.exists(default_model) else None,
                    help="model file (default: build/model.h5, else a 224x224 fixture model)")
    ap.add_argument("--stn", default="default", choices=["default", "head"],
                    help="default: MorphableSTN(model) with its defaults (landmarks + jaw contour); "
                         "head: landmark_set=None")
    ap.add_argument("--batch", type=int, nargs="+", default=[32, 8])
    ap.add_argument("--size", type=int, default=224, help="input image size")
    ap.add_argument("--rounds", type=int, default=15, help="alternating timing rounds")
    ap.add_argument("--visibility", default="normals", choices=["normals", "zbuffer", "none"],
                    help="normals is MorphableSTN's default")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--target", type=float, default=1.5,
                    help="exit 1 if the B = first --batch median ratio exceeds this")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.model is None:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "runtime"))
        from fixture_model import write_fixture_model
        path = os.path.join(tempfile.mkdtemp(), "fixture224.h5")
        write_fixture_model(path, 224, 224, 10)
    else:
        path = args.model
    model = GeometryImageModel.from_file(path, device=args.device)
    if args.stn == "default" and args.visibility == "normals":
        stn = MorphableSTN(model)  # exactly what a user gets
    elif args.stn == "default":
        stn = MorphableSTN(model, visibility=args.visibility)
    else:
        stn = MorphableSTN(model, landmark_set=None, visibility=args.visibility)
    S, dev = args.size, args.device
    print(f"device {dev}, threads {torch.get_num_threads()}, torch {torch.__version__}, "
          f"input {S}x{S}, output {model.height}x{model.width}, D = {model.n_basis}, "
          f"visibility {args.visibility}, model {path}, stn {args.stn} "
          f"(landmarks {stn.landmark_set}, jaw {stn.jaw})")
    print(f"{args.rounds} alternating rounds after 2 warm-up rounds; medians")
    first = None
    for B in args.batch:
        t_stn, t_aff, ratio, ratios = compare(stn, model, B, S, dev, args.rounds)
        first = ratio if first is None else first
        print(f"B = {B:3d}: 3DMM-STN head fwd+bwd {t_stn * 1e3:7.1f} ms, affine STN fwd+bwd "
              f"{t_aff * 1e3:7.1f} ms, ratio {ratio:.2f} (per-round range "
              f"{min(ratios):.2f}-{max(ratios):.2f})")
    ok = first <= args.target
    print(f"target: B = {args.batch[0]} ratio {first:.2f} <= {args.target}  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
