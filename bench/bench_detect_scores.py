"""dlib's detection scores: where to put ``--min-score`` (issue 16).

The detector runs at a low threshold (``--floor``, default -1.0) on

- the 300-W common test set (554 annotated faces, ../shared/data/300w/testset): a detection is
  the annotated face when its box overlaps the box of the 68 manual points by IoU > 0.3 (the
  best such box per face), else "other" (a false detection, or a real face nobody annotated);
- the four shared photos (../shared/data/faces), every detection listed with its score.

Each candidate also gets the CNN check's confidence (``FaceDetector.verify_score``: dlib's MMOD
CNN detector on a crop around it; none = no face there), as the default detector applies it
below ``VERIFY_BELOW``. Printed: per candidate minimum score, the annotated faces and the
other detections kept by the score alone and by the score with the check; the lowest scores
of annotated faces; the four photos' detections. Also written as ``--out`` (markdown). About
5 min on one core (the CNN check of every candidate).

    .venv/bin/python bench/bench_detect_scores.py --out bench_out/detect-scores.md
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from tqdm import tqdm

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_format.atomic import write_text  # noqa: E402
from mmstn_runtime.fitting.detect import VERIFY_BELOW, FaceDetector, box_iou, landmark_box  # noqa: E402
from mmstn_runtime.io import WORK_PIXELS, read_image, read_pts  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SHARED = os.path.normpath(os.path.join(HERE, "..", "..", "shared", "data"))
PHOTOS = ["image_0010.png", "einstein.jpg", "breakingbad.jpg", "takeo.ppm"]
CANDIDATES = (-1.0, -0.5, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.5)


def _checked(detector, image, faces):
    """``[(score, passes the default CNN check), ...]`` of the faces of ``image``."""
    return [(f.score, f.score >= VERIFY_BELOW or detector.verify_score(image, f.box) is not None)
            for f in faces]


def scores_300w(detector, root, limit=None):
    """``(faces, others)``: per annotated face the (score, passes the check) of each detection
    overlapping it (IoU > 0.3 with the box of its manual points), and the (score, passes) of
    every detection overlapping no annotated face (false ones, or faces nobody annotated)."""
    faces, others = [], []
    pts = sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if f.endswith(".pts"))
    for p in tqdm(pts[:limit], desc="300-W test", unit="face"):
        stem = os.path.splitext(p)[0]
        img = next(stem + e for e in (".jpg", ".png") if os.path.exists(stem + e))
        decoded = read_image(img, "RGB", WORK_PIXELS)
        image = np.asarray(decoded.image)
        found = detector.detect(image)
        checks = _checked(detector, image, found)
        dets = [f.scaled(decoded.scale) for f in found]
        gt = landmark_box(read_pts(p))
        hit = [box_iou(f.box, gt) > 0.3 for f in dets]
        faces.append([c for c, h in zip(checks, hit) if h])
        others += [c for c, h in zip(checks, hit) if not h]
    return faces, np.array(others, float).reshape(-1, 2)


def kept(faces, c: float, check: bool) -> int:
    """Annotated faces with a detection at score >= c (that passes the check, with ``check``)."""
    return sum(any(s >= c and (ok or not check) for s, ok in f) for f in faces)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--floor", type=float, default=-1.0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--limit", type=int, default=None, help="the first N test faces only")
    a = ap.parse_args(argv)
    detector = FaceDetector(min_score=a.floor, verify=True)
    detector.verify = False  # every candidate returned; the check is applied (and counted) here
    faces, others = scores_300w(detector, os.path.join(SHARED, "300w", "testset"), a.limit)
    lines = [f"# dlib detection scores (HOG threshold {a.floor}; CNN check below {VERIFY_BELOW})", "",
             f"300-W common test set: {len(faces)} annotated faces, {kept(faces, a.floor, False)} "
             f"detected at {a.floor} (a detection with IoU > 0.3); {len(others)} other "
             f"detections (overlapping no annotated face: false ones, or faces nobody annotated).", "",
             "| min score | annotated faces kept | + CNN check | other detections kept | + CNN check |",
             "|---|---|---|---|---|"]
    for c in CANDIDATES:
        ok = others[:, 0] >= c
        lines.append(f"| {c:+.2f} | {kept(faces, c, False)} | {kept(faces, c, True)} | {ok.sum()} | "
                     f"{(ok & (others[:, 1] > 0)).sum()} |")
    best = np.sort([max(s for s, _ in f) for f in faces if f])
    lines += ["", "lowest best scores of annotated faces: " + ", ".join(f"{s:+.3f}" for s in best[:8]), "",
              "| photo | detections: score, box width px, CNN check (x = rejected) |", "|---|---|"]
    for name in PHOTOS:
        path = os.path.join(SHARED, "faces", name)
        image = np.asarray(read_image(path, "RGB", WORK_PIXELS).image)
        found = detector.detect(image)
        checks = _checked(detector, image, found)
        lines.append(f"| {name} | " + ", ".join(
            f"{f.score:+.3f} ({f.box[2] - f.box[0]:.0f}{'' if ok else ', x'})"
            for f, (_, ok) in zip(found, checks)) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        write_text(a.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
