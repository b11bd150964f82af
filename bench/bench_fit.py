"""Landmark fitting: ``fit_landmarks`` against eos-py's ``fit_shape_and_pose``, same landmarks, same run.

Landmarks: the four photos of ../shared/data/faces, each repeated 16 times with uniform
jitter in [-1, 1] px (seed 0): 64 landmark sets. mmstn fits all 64 as one batch (and, for
the latency of a single image, one call per set); eos-py fits each set with its documented
call (SFM shape model + expression blendshapes, landmark mapper, edge topology, contour
landmarks and model contour; contour fitting on, 5 iterations, all 63 + 6 coefficients).

Error: mean Euclidean distance in pixels over the landmarks both define (the 50 iBUG points
that ibug_to_sfm.txt maps and the geometry image has available), per set, then averaged.
mmstn fits those 50 fixed points (``contour=False``; the jaw contour is measured on 300-W by
``bench/bench_fit_300w.py``).
For eos, the fitted mesh's mapped vertices are projected with the 3x4 affine camera of its
returned rendering parameters (``eos.fitting.get_3x4_affine_camera_matrix``).

One image per call (issue 17): the first ``--per-call`` landmark sets, one ``fit_landmarks``
call each, without the jaw contour (the 50 fixed points, as above) and with it (``contour=True``:
the jaw points re-selected on the model's curves, as eos's contour fitting does), and eos-py's
call on the same sets, in ``--rounds`` alternating rounds (the order turns each round); each
method's best round, wall time and CPU time of this thread (``time.thread_time``: on a loaded
machine the wall time also counts the waits for a core), and the ratio eos-py / ours of those.
Everything runs on one thread (torch's intra-op threads 1; eos-py is single-threaded).

    .venv/bin/python bench/bench_fit.py [--model build/model.h5] [--repeat 5] [--rounds 5]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_runtime.fitting.fit import fit_landmarks  # noqa: E402
from mmstn_runtime.io import read_pts  # noqa: E402
from mmstn_runtime.core.model import GeometryImageModel  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SHARED = os.path.normpath(os.path.join(HERE, "..", "..", "shared", "data"))
PHOTOS = ["image_0010.png", "einstein.jpg", "breakingbad.jpg", "takeo.ppm"]


def load_eos(sfm):
    import eos
    shape = eos.morphablemodel.load_model(os.path.join(sfm, "sfm_shape_3448.bin"))
    blendshapes = eos.morphablemodel.load_blendshapes(os.path.join(sfm, "expression_blendshapes_3448.bin"))
    model = eos.morphablemodel.MorphableModel(
        shape.get_shape_model(), blendshapes, color_model=eos.morphablemodel.PcaModel(),
        vertex_definitions=None, texture_coordinates=shape.get_texture_coordinates())
    mapper = eos.core.LandmarkMapper(os.path.join(sfm, "ibug_to_sfm.txt"))
    topology = eos.morphablemodel.load_edge_topology(os.path.join(sfm, "sfm_3448_edge_topology.json"))
    contour_landmarks = eos.fitting.ContourLandmarks.load(os.path.join(sfm, "ibug_to_sfm.txt"))
    model_contour = eos.fitting.ModelContour.load(os.path.join(sfm, "sfm_model_contours.json"))
    mapping = {int(k): int(v) for k, v in mapper.get_mappings().items()}  # 1-based iBUG -> vertex

    def fit(points, width, height):
        lms = [eos.core.Landmark(str(i + 1), [float(x), float(y)]) for i, (x, y) in enumerate(points)]
        mesh, pose, shape_coeffs, blend_coeffs = eos.fitting.fit_shape_and_pose(
            model, lms, mapper, width, height, topology, contour_landmarks, model_contour)
        return mesh, pose, len(shape_coeffs), len(blend_coeffs)

    def project(mesh, pose, width, height):
        """(68, 2) projected landmark vertices, NaN where unmapped."""
        P = np.asarray(eos.fitting.get_3x4_affine_camera_matrix(pose, width, height), np.float64)
        V = np.asarray(mesh.vertices, np.float64)
        out = np.full((68, 2), np.nan)
        for i, v in mapping.items():
            out[i - 1] = (P @ np.r_[V[v], 1.0])[:2]
        return out

    return fit, project, mapping


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="build/model.h5", help="geometry-image model (SFM)")
    ap.add_argument("--data", default=SHARED, help="folder with faces/ and sfm/")
    ap.add_argument("--copies", type=int, default=16, help="jittered copies of each photo")
    ap.add_argument("--jitter", type=float, default=1.0, help="uniform jitter, +- px")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats (median)")
    ap.add_argument("--target", type=float, default=10.0, help="speed-up to reach (exit 1 below)")
    ap.add_argument("--per-call", type=int, default=16, help="landmark sets timed one per call")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds of the one-per-call timing")
    ap.add_argument("--single-target", type=float, default=20.0,
                    help="eos-py / ours per call to reach, with and without the contour (exit 1 below; 0: report only)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    faces, sfm = os.path.join(args.data, "faces"), os.path.join(args.data, "sfm")
    pts, sizes, names = [], [], []
    for photo in PHOTOS:
        stem = os.path.splitext(photo)[0]
        pts.append(read_pts(os.path.join(faces, stem + ".pts")))
        with Image.open(os.path.join(faces, photo)) as im:
            sizes.append(im.size)
        names.append(stem)
    rng = np.random.default_rng(0)
    n = args.copies
    lm = np.repeat(np.stack(pts), n, 0) + rng.uniform(-args.jitter, args.jitter, (len(pts) * n, 68, 2))
    size_of = [s for s in sizes for _ in range(n)]
    name_of = [s for s in names for _ in range(n)]
    B = len(lm)

    model = GeometryImageModel.from_file(args.model)
    eos_fit, eos_project, mapping = load_eos(sfm)
    _, available = model.landmarks("ibug68")
    common = np.array([(i + 1) in mapping and bool(available[i]) for i in range(68)])
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, model {args.model} "
          f"({model.height}x{model.width}, D = {model.n_basis}); {B} landmark sets "
          f"({len(PHOTOS)} photos x {n}, jitter +-{args.jitter} px, seed 0); "
          f"{int(common.sum())} common landmarks")

    # ---- mmstn: one batch
    lm_t = torch.tensor(lm)
    fit_landmarks(model, lm_t[:2], contour=False)  # warm-up (the 50 fixed points throughout)
    t_batch = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = fit_landmarks(model, lm_t, contour=False)
        t_batch.append(time.perf_counter() - t0)
    t_ours = statistics.median(t_batch) / B
    pred = (res.per_point.numpy())  # (B, 68) error per point
    err_ours = np.array([pred[i][common].mean() for i in range(B)])

    # ---- eos
    eos_fit(lm[0], *size_of[0])  # warm-up
    t_eos, err_eos = [], []
    for i in range(B):
        W, H = size_of[i]
        t0 = time.perf_counter()
        mesh, pose, n_shape, n_blend = eos_fit(lm[i], W, H)
        t_eos.append(time.perf_counter() - t0)
        proj = eos_project(mesh, pose, W, H)
        err_eos.append(np.linalg.norm(proj - lm[i], axis=1)[common].mean())
    err_eos = np.array(err_eos)
    t_eos_img = statistics.median(t_eos)

    # ---- one image per call: ours without and with the contour, and eos-py, alternating rounds
    n_call = max(1, min(args.per_call, B))
    methods = {
        "eos-py": lambda i: eos_fit(lm[i], *size_of[i]),
        "mmstn contour=False": lambda i: fit_landmarks(model, lm_t[i:i + 1], contour=False),
        "mmstn contour=True": lambda i: fit_landmarks(model, lm_t[i:i + 1], contour=True),
    }
    for f in methods.values():
        f(0)  # warm-up (the contour's tables are gathered on the first call)
    wall = {k: [] for k in methods}
    cpu = {k: [] for k in methods}
    for r in range(args.rounds):
        for name in (list(methods) if r % 2 == 0 else list(methods)[::-1]):
            f = methods[name]
            w0, c0 = time.perf_counter(), time.thread_time()
            for i in range(n_call):
                f(i)
            cpu[name].append((time.thread_time() - c0) / n_call)
            wall[name].append((time.perf_counter() - w0) / n_call)
    t_single = min(wall["mmstn contour=False"])

    print(f"eos-py fit_shape_and_pose ({n_shape} shape + {n_blend} expression coefficients, "
          f"contour fitting): {t_eos_img * 1e3:.1f} ms per image (median of {B}; mean "
          f"{statistics.mean(t_eos) * 1e3:.1f})")
    print(f"mmstn fit_landmarks (D = {model.n_basis}), batch of {B}: {t_ours * 1e3:.2f} ms per "
          f"image (median of {args.repeat} batches); one image per call: {t_single * 1e3:.2f} ms")
    print(f"speed-up per image: batched {t_eos_img / t_ours:.1f}x, single-image calls "
          f"{t_eos_img / t_single:.1f}x")
    print(f"one image per call, {n_call} landmark sets, best of {args.rounds} alternating rounds, "
          f"1 thread (ms per call: wall / CPU of this thread):")
    single_ok = True
    for name in methods:
        w, c = min(wall[name]), min(cpu[name])
        line = f"  {name:20s} {w * 1e3:7.2f} / {c * 1e3:7.2f}"
        if name != "eos-py":
            rw, rc = min(wall["eos-py"]) / w, min(cpu["eos-py"]) / c
            line += f"   eos-py / ours {rw:5.1f}x wall, {rc:5.1f}x CPU"
            single_ok &= rc >= args.single_target
        print(line)
    print("mean landmark error over the common points, px (mean over the jittered copies):")
    print(f"  {'photo':12s} {'mmstn':>7s} {'eos':>7s}")
    for stem in names:
        sel = np.array([s == stem for s in name_of])
        print(f"  {stem:12s} {err_ours[sel].mean():7.3f} {err_eos[sel].mean():7.3f}")
    print(f"  {'all':12s} {err_ours.mean():7.3f} {err_eos.mean():7.3f}")
    speed_ok = t_eos_img / t_ours >= args.target
    err_ok = err_ours.mean() <= err_eos.mean()
    print(f"target: batched speed-up {t_eos_img / t_ours:.1f}x >= {args.target}x  "
          f"{'PASS' if speed_ok else 'FAIL'}; error {err_ours.mean():.3f} <= "
          f"{err_eos.mean():.3f} px  {'PASS' if err_ok else 'FAIL'}; one image per call "
          f"(CPU) >= {args.single_target}x with and without the contour  "
          f"{'PASS' if single_ok else 'FAIL'}{' (report only)' if args.single_target <= 0 else ''}")
    return 0 if speed_ok and err_ok and (single_ok or args.single_target <= 0) else 1


if __name__ == "__main__":
    sys.exit(main())
