"""Forward + backward of the 3DMM-STN head against a classic 2D affine STN, same batch, same run.

The head: grid generator (theta -> sample points) + bilinear sampler + visibility mask.
The baseline: ``affine_grid`` + ``grid_sample`` at the same output size. Prints the ratio.

    .venv/bin/python bench/bench_stn.py [--model build/model.h5] [--batch 32] [--size 224]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_runtime.model import GeometryImageModel  # noqa: E402
from mmstn_runtime.stn import MorphableSTN  # noqa: E402


def timeit(fn, repeat):
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="model file (default: a 224x224 fixture model)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--size", type=int, default=224, help="input image size")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--visibility", default="normals", choices=["normals", "zbuffer", "none"])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    if args.model is None:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "runtime"))
        from fixture_model import write_fixture_model
        path = os.path.join(tempfile.mkdtemp(), "fixture224.h5")
        write_fixture_model(path, 224, 224, 10)
    else:
        path = args.model
    model = GeometryImageModel.from_file(path, device=args.device)
    stn = MorphableSTN(model, landmark_set=None, visibility=args.visibility)
    B, S, dev = args.batch, args.size, args.device
    images = torch.rand(B, 3, S, S, device=dev, requires_grad=True)
    theta = torch.zeros(B, model.n_params, device=dev)
    theta[:, 0:3] = 0.2 * torch.randn(B, 3, device=dev)
    theta[:, 3:5] = (S - 1) / 2
    theta[:, 5] = math.log(0.6 * S / model.width_mm())
    theta[:, 6:] = torch.randn(B, model.n_basis, device=dev)
    theta.requires_grad_()
    aff = torch.tensor([[0.8, 0.1, 0.0], [-0.1, 0.8, 0.0]], device=dev).expand(B, 2, 3).clone().requires_grad_()
    Hp, Wp = model.height, model.width

    def sync():
        if dev.startswith("cuda"):
            torch.cuda.synchronize()

    def run_stn():
        out = stn(images, theta)
        out.texture.sum().backward()
        sync()

    def run_affine():
        grid = F.affine_grid(aff, (B, 3, Hp, Wp), align_corners=True)
        F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=True).sum().backward()
        sync()

    t_stn = timeit(run_stn, args.repeat)
    t_aff = timeit(run_affine, args.repeat)
    print(f"device {dev}, threads {torch.get_num_threads()}, batch {B}, input {S}x{S}, "
          f"output {Hp}x{Wp}, D = {model.n_basis}, visibility {args.visibility}, model {path}")
    print(f"3DMM-STN head fwd+bwd: {t_stn * 1e3:.1f} ms (median of {args.repeat})")
    print(f"affine STN    fwd+bwd: {t_aff * 1e3:.1f} ms")
    print(f"ratio 3DMM-STN / affine: {t_stn / t_aff:.2f}")


if __name__ == "__main__":
    main()
