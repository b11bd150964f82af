"""Anchors for the 300-W figures, on the common subset (554 test faces), scored by the same
code as ``mmstn eval`` (``mmstn_runtime.learning.landmark_metrics``):

(a) dlib's 68-point shape predictor (``shape_predictor_68_face_landmarks.dat`` of PyPI
    ``face-recognition-models==0.3.0``, run by ``dlib-bin==20.0.1.post1``) on the
    ground-truth box (the bounding box of the 68 annotated points, as 300-W protocols do for
    landmark-only evaluation). **Contaminated**: it was trained on all public 300-W images,
    this test set included; a reference, never a target.
(b) ``fit_landmarks`` of our model to the ground truth, then the model's landmarks projected
    at the fitted theta: the floor our model can reach (the points it defines only).

Writes to OUT: ``table.md`` (markdown), ``ced.png`` (both CEDs), and per anchor
``<anchor>/predictions/*.pts`` (1-based photo pixels, like the input: rescore them with
``mmstn eval --predictions OUT/<anchor>/predictions DATA``), ``metrics.json``,
``per_landmark.csv``, ``ced.png``.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_300w_anchors.py --out bench_out/300w-anchors
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from data_recipes.ibug300w import fetch_300w  # noqa: E402
from mmstn_format.atomic import write_text  # noqa: E402
from mmstn_runtime.core.model import GeometryImageModel  # noqa: E402
from mmstn_runtime.fitting.fit import fit_landmarks  # noqa: E402
from mmstn_runtime.learning.evaluate import write_ced_png  # noqa: E402
from mmstn_runtime.learning.landmark_metrics import score_landmarks, write_landmark_report  # noqa: E402
from mmstn_runtime.learning.predictions import ground_truth_records, write_predictions  # noqa: E402
from tqdm import tqdm  # noqa: E402


def dlib_model_path() -> str:
    """``shape_predictor_68_face_landmarks.dat`` inside the face_recognition_models package
    (located without importing it: its ``__init__`` needs setuptools' pkg_resources)."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None:
        raise SystemExit("Error: face_recognition_models is not installed "
                         "(pip install dlib-bin==20.0.1.post1 face-recognition-models==0.3.0)")
    path = os.path.join(spec.submodule_search_locations[0], "models",
                        "shape_predictor_68_face_landmarks.dat")
    if not os.path.isfile(path):
        raise SystemExit(f"Error: {path}: missing")
    return path


def _image(path) -> np.ndarray:
    with Image.open(path) as im:
        return np.ascontiguousarray(np.asarray(im.convert("RGB")))


def _gt_box(landmarks):
    """Centre (2,) and size (2,) of the ground-truth landmarks' box, 0-based px."""
    g = landmarks  # 0-based pixel centres (read_pts), as dlib's
    lo, hi = g.min(0), g.max(0)
    return (lo + hi) / 2, hi - lo


def calibrate_detector_box(train_records):
    """How dlib's own face detector boxes a face, relative to its ground-truth landmark box,
    measured on training faces (never the test set): the medians of (dx / w, dy / h,
    side / w, side / h) over the detections whose centre lies within 0.3 of the box's size."""
    import dlib

    det = dlib.get_frontal_face_detector()
    rel = []
    for r in tqdm(train_records, desc="calibrating the detector box", unit="face"):
        c, sz = _gt_box(r.landmarks)
        for d in det(_image(r.path), 1):
            dc = np.array([(d.left() + d.right()) / 2, (d.top() + d.bottom()) / 2])
            side = d.right() - d.left()
            if np.linalg.norm(dc - c) < 0.3 * sz.max():
                rel.append([(dc[0] - c[0]) / sz[0], (dc[1] - c[1]) / sz[1], side / sz[0], side / sz[1]])
    rel = np.asarray(rel)
    return np.median(rel, 0), len(rel)


def run_dlib(records, calibration=None):
    """``(pred (N, 68, 2) 0-based px, seconds per face)``: the predictor on the GT box (the
    landmarks' bounding box), or with ``calibration`` on that box moved and squared the way
    dlib's detector boxes faces."""
    import dlib

    predictor = dlib.shape_predictor(dlib_model_path())
    out, spent = [], 0.0
    for r in tqdm(records, desc="dlib", unit="face"):
        img = _image(r.path)
        c, sz = _gt_box(r.landmarks)
        if calibration is None:
            lo, hi = c - sz / 2, c + sz / 2
        else:
            dx, dy, kw, kh = calibration
            c = c + (dx * sz[0], dy * sz[1])
            half = (kw * sz[0] + kh * sz[1]) / 4
            lo, hi = c - half, c + half
        rect = dlib.rectangle(int(round(lo[0])), int(round(lo[1])), int(round(hi[0])), int(round(hi[1])))
        t0 = time.perf_counter()
        shape = predictor(img, rect)
        spent += time.perf_counter() - t0
        out.append([(float(shape.part(i).x), float(shape.part(i).y)) for i in range(68)])
    return np.asarray(out, dtype=np.float64), spent / len(records)


def run_fit_floor(records, model_path, jaw="contour"):
    """``(pred (N, 68, 2), seconds per face, n_available)``: fit_landmarks to the ground
    truth (its jaw convention ``jaw``), the model's landmarks at the fitted theta (NaN where
    the model has none)."""
    model = GeometryImageModel.from_file(model_path, dtype=torch.float64)
    gt = torch.from_numpy(np.stack([r.landmarks for r in records]))
    t0 = time.perf_counter()
    res = fit_landmarks(model, gt, jaw=jaw)
    spent = time.perf_counter() - t0
    # the fitted points: the fixed ones and, where the model has curves, the jaw chosen on them
    pred = res.landmarks.double().numpy()
    available = model.available("ibug68").numpy().astype(bool)
    pred[:, ~available] = np.nan
    return pred, spent / len(records), int(available.sum())


ROW = ("| {name} | {n68} | {m68:.2f} | {med68:.2f} | {f8:.1f} | {f10:.1f} | {auc:.3f} | {m51:.2f} | {p68:.2f} "
       "| {b68:.2f} | {ms:.2f} |")


def table(results) -> str:
    lines = ["| anchor | points | NME 68, outer eyes (%) | median (%) | failure > 8 % (%) "
             "| failure > 10 % (%) | AUC@8 % | NME 51 inner, outer eyes (%) | NME 68, pupils (%) "
             "| NME 68, sqrt(wh) box (%) | ms / face |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s, ms in results:
        a = s["subsets"]["68"]
        lines.append(ROW.format(
            name=name, n68=f"{a['n_points']} of 68", m68=100 * a["outer_eye"]["mean"],
            med68=100 * a["outer_eye"]["median"],
            f8=100 * a["outer_eye"]["failure_0.08"], f10=100 * a["outer_eye"]["failure_0.10"],
            auc=a["outer_eye"]["auc_0.08"], m51=100 * s["subsets"]["51"]["outer_eye"]["mean"],
            p68=100 * a["pupil"]["mean"], b68=100 * a["box"]["mean"], ms=1000 * ms))
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None,
                    help="ground-truth folder (default: the 300w recipe's testset/)")
    ap.add_argument("--model", default="build/model.h5", help="model file for the fit floor")
    ap.add_argument("--out", default="bench_out/300w-anchors")
    ap.add_argument("--limit", type=int, default=0, help="first N faces only (0 = all)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train", default=None,
                    help="training folder of the detector-box calibration (default: DATA's sibling "
                         "trainset/, else the 300w recipe's)")
    ap.add_argument("--jaw", default="contour", choices=["contour", "3d"],
                    help="jaw convention of DATA for the fit floor (3d: AFLW2000-3D)")
    ap.add_argument("--calibration-faces", type=int, default=100,
                    help="training faces per trainset subfolder for the detector-box calibration")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    data = args.data or str(fetch_300w(progress=False) / "testset")
    records = ground_truth_records(data)
    if args.limit:
        records = records[:args.limit]
    print(f"{len(records)} faces from {data}, {args.threads} thread(s)")
    results = []
    pred, ms = run_dlib(records)
    results.append(("dlib_gt_box", "(a) dlib 68-point predictor, GT landmark box — "
                    "**contaminated** (trained on all 300-W)", pred, ms))
    train_root = args.train or os.path.join(os.path.dirname(os.path.abspath(data)), "trainset")
    if not os.path.isdir(train_root):
        train_root = str(fetch_300w(progress=False) / "trainset")
    train = [r for sub in sorted(os.listdir(train_root))
             for r in ground_truth_records(os.path.join(train_root, sub))[:args.calibration_faces]]
    cal, n_cal = calibrate_detector_box(train)
    print(f"detector box from {n_cal} training detections: centre + ({cal[0]:.3f} w, "
          f"{cal[1]:.3f} h), side {cal[2]:.3f} w = {cal[3]:.3f} h")
    pred, ms = run_dlib(records, cal)
    results.append(("dlib_detector_box", f"(a') dlib, GT box moved/squared like dlib's detector "
                    f"(dy {cal[1]:+.3f} h, side {(cal[2] + cal[3]) / 2:.3f} (w + h)/2; from "
                    f"{n_cal} training faces) — **contaminated**", pred, ms))
    pred, ms, n_av = run_fit_floor(records, args.model, args.jaw)
    results.append(("fit_floor", f"(b) fit_landmarks of {os.path.basename(args.model)} to the "
                    f"GT (floor, {n_av} model points)", pred, ms))
    gt = np.stack([r.landmarks for r in records])
    rows, curves = [], {}
    for key, name, pred, ms in results:
        folder = os.path.join(args.out, key)
        stems = write_predictions(os.path.join(folder, "predictions"), records, pred, data)
        s = score_landmarks(pred, gt)
        write_landmark_report(folder, s, stems, key, extra={"anchor": name, "dataset": os.path.abspath(data),
                                                             "seconds_per_face": ms,
                                                             "threads": args.threads})
        rows.append((name, s, ms))
        curves[f"{key}, {s['subsets']['68']['n_points']} pts"] = s["per_face"]["68_outer_eye"]
    text = table(rows)
    write_text(os.path.join(args.out, "table.md"), text)
    write_ced_png(os.path.join(args.out, "ced.png"), curves, max_nme=0.10,
                  xlabel="NME (% of the outer-eye-corner distance)", mark=0.08)
    print(text)
    print(f"wrote {args.out}/table.md, ced.png, dlib/, fit_floor/")


if __name__ == "__main__":
    main()
