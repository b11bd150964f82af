"""``fit_landmarks`` to the manual 68-point landmarks of the 300-W training faces: the fitting floor.

Faces: the 2,012 ``.pts`` of ``../shared/data/300w/trainset`` (lfpw, helen, afw). The files are
1-based (top-left pixel centre = (1, 1)); ``read_pts`` subtracts the 1 (the runtime's 0-based convention).
Each model is fitted to every face (batches of ``--chunk``) with the default objective
(0.8998 Σ |p - y|² + 0.1 |alpha|²); NME = mean point error / outer-eye-corner distance of the
ground truth (iBUG points 37 and 46, 1-based), averaged over the faces, in %.

The SFM defines 66 of the 68 points (not the inner-lip corners 61 and 65), so "all" is those
66 and "inner" the 49 defined points of 18-68. Columns, per model (built with ``mmstn-assets
build --source sfm --size 224 --n-identity I --n-expression E`` into a temporary folder unless
``--model`` is given):

- ``marching``: fitted on all 66, the 16 jaw points re-chosen on their contour curves between
  LM rounds (``contour=True``); NME over the 66 and over the 49 inner points.
- ``fixed jaw``: the same with each jaw point fixed at its frontal-contour node (the curves
  cut to that one node): what the marching buys.
- ``no jaw``: fitted without the jaw (``contour=False``: 49 inner points + the chin vertex);
  NME over the 49 inner points.
- ``STN head``: ``MorphableSTN`` forward + ``texture.sum().backward()`` (B = ``--stn-batch``,
  224² in and out, normals visibility, 1 thread), median time over alternating rounds and the
  median per-round ratio to the first model (5 + 5).

    PYTHONPATH=$PWD .venv/bin/python bench/bench_fit_300w.py [--components 5+5 10+6 20+6 40+6 63+6]
"""
from __future__ import annotations

import argparse
import glob
import math
import os
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_runtime.core.model import GeometryImageModel  # noqa: E402
from mmstn_runtime.core.stn import MorphableSTN  # noqa: E402
from mmstn_runtime.fitting.fit import fit_landmarks  # noqa: E402
from mmstn_runtime.io import read_pts  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SHARED = os.path.normpath(os.path.join(HERE, "..", "..", "shared", "data"))
INNER = np.arange(17, 68)  # iBUG 18..68, 0-based


def load_faces(root):
    """``(N, 68, 2)`` 0-based pixels of every ``.pts`` under ``root`` (sorted)."""
    paths = sorted(glob.glob(os.path.join(root, "**", "*.pts"), recursive=True))
    if not paths:
        raise SystemExit(f"Error: {root}: no .pts files")
    return torch.from_numpy(np.stack([read_pts(p) for p in paths])), paths


def build_model(n_id, n_exp, folder):
    from mmstn_assets import pipeline

    path = os.path.join(folder, f"sfm-{n_id}+{n_exp}.h5")
    pipeline.build("sfm", path, 224, n_id, n_exp, show_progress=False,
                   folder=os.path.join(SHARED, "sfm"))
    return path


def nme(pred, truth, points):
    """Mean over faces of the mean error over ``points`` / eye-corner distance, in %."""
    return float(face_nme(pred, truth, points).mean())


def frontal_only(model, name="ibug68"):
    """``model`` with its jaw curves cut to their frontal node (bench only: edits the buffers)."""
    curves = model.contour(name)
    K, C = curves.nodes.shape
    fixed = curves.frontal[:, None].expand(K, C).contiguous()
    getattr(model, f"landmarks_{name}_contour_nodes").copy_(fixed)
    return model


def fit_all(model, truth, contour, chunk):
    """Fitted 2D landmarks ``(N, 68, 2)``, theta ``(N, 6 + D)`` and seconds."""
    preds, thetas, t0 = [], [], time.perf_counter()
    for i in range(0, len(truth), chunk):
        res = fit_landmarks(model, truth[i:i + chunk], contour=contour)
        preds.append(res.landmarks)
        thetas.append(res.theta)
    return torch.cat(preds), torch.cat(thetas), time.perf_counter() - t0


def face_nme(pred, truth, points):
    """``(N,)`` per-face NME, %: ``landmark_metrics``' point errors over ``points`` divided by
    its outer-eye-corner distance."""
    from mmstn_runtime.learning.landmark_metrics import normalisers, point_errors

    err = point_errors(pred.numpy(), truth.numpy())[:, points].mean(1)
    return torch.from_numpy(err / normalisers(truth.numpy())["outer_eye"] * 100)


def yaw_deg(theta):
    """``(N,)`` yaw of the fitted pose, degrees (rotation about the camera's y axis)."""
    from mmstn_runtime.core.geometry import axis_angle_to_matrix

    R = axis_angle_to_matrix(theta[:, :3])
    return torch.rad2deg(torch.atan2(R[:, 0, 2], R[:, 2, 2]))


def by_yaw(yaw, columns, bins=(0, 15, 30, 45, 90)):
    """Lines of mean per-face NME of each column in |yaw| bins."""
    lines = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (yaw.abs() >= lo) & (yaw.abs() < hi)
        if sel.any():
            cells = "  ".join(f"{name} {float(v[sel].mean()):5.2f}" for name, v in columns)
            lines.append(f"           |yaw| {lo:2d}-{hi:2d} deg ({int(sel.sum()):4d} faces): {cells}")
    return lines


def stn_times(paths, batch, rounds):
    """Median fwd+bwd seconds per model and median per-round ratio to the first model."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(batch, 3, 224, 224, generator=g).requires_grad_()
    runs = []
    for path in paths:
        model = GeometryImageModel.from_file(path)
        stn = MorphableSTN(model, landmark_set="ibug68", visibility="normals")
        theta = torch.zeros(batch, model.n_params)
        theta[:, 0:3] = 0.2 * torch.randn(batch, 3, generator=g)
        theta[:, 3:5] = 111.5
        theta[:, 5] = math.log(0.6 * 224 / model.width_mm())
        theta[:, 6:] = torch.randn(batch, model.n_basis, generator=g)
        theta.requires_grad_()

        def run(stn=stn, theta=theta):
            images.grad = theta.grad = None
            out = stn(images, theta)
            (out.texture.sum() + out.landmarks.sum()).backward()

        runs.append(run)
    for run in runs:
        run()
        run()
    times = [[] for _ in runs]
    for i in range(rounds):
        order = range(len(runs)) if i % 2 == 0 else reversed(range(len(runs)))
        for k in order:
            t0 = time.perf_counter()
            runs[k]()
            times[k].append(time.perf_counter() - t0)
    ratios = [statistics.median(a / b for a, b in zip(t, times[0])) for t in times]
    return [statistics.median(t) for t in times], ratios


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--components", nargs="+", default=["5+5", "10+6", "20+6", "40+6", "63+6"],
                    help="identity+expression counts of the SFM builds")
    ap.add_argument("--model", nargs="+", default=None, help="model files instead of builds")
    ap.add_argument("--faces", default=os.path.join(SHARED, "300w", "trainset"))
    ap.add_argument("--limit", type=int, default=None, help="first N faces only")
    ap.add_argument("--chunk", type=int, default=256, help="faces per fit_landmarks call")
    ap.add_argument("--stn-batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=9, help="alternating STN timing rounds (0: skip)")
    ap.add_argument("--no-contour", action="store_true", help="skip the 68-point contour fits")
    ap.add_argument("--by-yaw", action="store_true",
                    help="also the NME over all points of marching and fixed jaw by |yaw| of the fit")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    truth, paths = load_faces(args.faces)
    if args.limit:
        truth, paths = truth[:args.limit], paths[:args.limit]
    print(f"{len(truth)} faces from {args.faces}; torch {torch.__version__}, 1 thread")
    folder = tempfile.mkdtemp()
    if args.model:
        models = args.model
        labels = [os.path.basename(m) for m in models]
    else:
        counts = [tuple(int(x) for x in c.split("+")) for c in args.components]
        models = [build_model(i, e, folder) for i, e in counts]
        labels = args.components
    print("NME % (outer-eye-corner distance), mean over faces; s = fitting seconds")
    print(f"{'model':>8} | {'marching all':>12} {'inner':>6} {'s':>5} | {'fixed jaw all':>13} "
          f"{'inner':>6} | {'no jaw inner':>12} {'s':>5}")
    for label, path in zip(labels, models):
        model = GeometryImageModel.from_file(path)
        every = np.flatnonzero(model.available("ibug68").numpy())
        inner = np.intersect1d(every, INNER)
        row = f"{label:>8} | "
        extra = []
        if not args.no_contour and model.contour("ibug68") is not None:
            pred, theta, sec = fit_all(model, truth, True, args.chunk)
            row += f"{nme(pred, truth, every):12.2f} {nme(pred, truth, inner):6.2f} {sec:5.1f} | "
            fixed, _, _ = fit_all(frontal_only(GeometryImageModel.from_file(path)), truth, True, args.chunk)
            row += f"{nme(fixed, truth, every):13.2f} {nme(fixed, truth, inner):6.2f} | "
            if args.by_yaw:
                extra = by_yaw(yaw_deg(theta), [("marching", face_nme(pred, truth, every)),
                                                ("fixed jaw", face_nme(fixed, truth, every))])
        else:
            row += f"{'-':>12} {'-':>6} {'-':>5} | {'-':>13} {'-':>6} | "
        pred, _, sec = fit_all(model, truth, False, args.chunk)
        row += f"{nme(pred, truth, inner):12.2f} {sec:5.1f}"
        print("\n".join([row + f"   (all = {len(every)}, inner = {len(inner)} points)"] + extra), flush=True)
    if args.rounds:
        times, ratios = stn_times(models, args.stn_batch, args.rounds)
        print(f"STN head fwd+bwd, B = {args.stn_batch}, 224², normals, 1 thread, "
              f"{args.rounds} alternating rounds, medians:")
        for label, t, r in zip(labels, times, ratios):
            print(f"{label:>10}: {t * 1e3:7.1f} ms, ratio to {labels[0]} {r:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
