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

from mmstn_runtime.atomic import write_text  # noqa: E402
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


def scores_300w(detector, root):
    """``(annotated (554, 2), others (n, 2))``: (score, passes the check) of each annotated
    face's detection (score nan = not detected) and of every other detection."""
    faces, others = [], []
    pts = sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if f.endswith(".pts"))
    for p in tqdm(pts, desc="300-W test", unit="face"):
        stem = os.path.splitext(p)[0]
        img = next(stem + e for e in (".jpg", ".png") if os.path.exists(stem + e))
        decoded = read_image(img, "RGB", WORK_PIXELS)
        image = np.asarray(decoded.image)
        found = detector.detect(image)
        checks = _checked(detector, image, found)
        dets = [f.scaled(decoded.scale) for f in found]
        gt = landmark_box(read_pts(p))
        ious = [box_iou(f.box, gt) for f in dets]
        best = int(np.argmax(ious)) if dets else -1
        if best >= 0 and ious[best] > 0.3:
            faces.append(checks[best])
        else:
            faces.append((np.nan, False))
            best = -1
        others += [c for i, c in enumerate(checks) if i != best]
    return np.array(faces, float).reshape(-1, 2), np.array(others, float).reshape(-1, 2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--floor", type=float, default=-1.0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    detector = FaceDetector(min_score=a.floor, verify=True)
    detector.verify = False  # every candidate returned; the check is applied (and counted) here
    faces, others = scores_300w(detector, os.path.join(SHARED, "300w", "testset"))
    lines = [f"# dlib detection scores (HOG threshold {a.floor}; CNN check below {VERIFY_BELOW})", "",
             f"300-W common test set: {len(faces)} annotated faces, {np.isfinite(faces[:, 0]).sum()} "
             f"detected at {a.floor}; {len(others)} other detections (false ones, or faces "
             f"nobody annotated).", "",
             "| min score | annotated faces kept | + CNN check | other detections kept | + CNN check |",
             "|---|---|---|---|---|"]
    for c in CANDIDATES:
        fk, ok = faces[:, 0] >= c, others[:, 0] >= c
        lines.append(f"| {c:+.2f} | {fk.sum()} | {(fk & (faces[:, 1] > 0)).sum()} | {ok.sum()} | "
                     f"{(ok & (others[:, 1] > 0)).sum()} |")
    low = np.sort(faces[np.isfinite(faces[:, 0]), 0])[:8]
    lines += ["", "lowest scores of annotated faces: " + ", ".join(f"{s:+.3f}" for s in low), "",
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
