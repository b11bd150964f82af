"""The 3DMM-STN at batch 1 (issue 17): the shipped localiser's STN against a 2D STN and the
localiser itself, same run, one thread, no gradient.

Timed calls (the shipped localiser, its model at the 112 x 112 training grid, normals
visibility, a 128 x 128 crop):
- ``stn``: ``MorphableSTN(images, theta)`` (grid, mask, texture, 68 landmarks with the contour);
- ``stn_3d``: the same with ``jaw="3d"`` (no contour marching);
- ``localiser``: the localiser alone;
- ``localiser+stn``: both, as ``normalize`` runs them;
- ``stn2d``: ``affine_grid`` + ``grid_sample`` to the same 112 x 112 output.

With ``--photo PATH`` (a photo with one face), end to end as a user normalises one photo:
- ``normalize_photo``: ``mmstn_runtime.normalize_photo(PATH)`` with the same localiser (read,
  detect, crop, localiser, STN; the detector made once and reused);
- ``detect``: its detection alone (``FaceDetector.detect_file``: dlib's HOG detector, the CNN
  check of a face scoring below ``VERIFY_BELOW``, the 68-point predictor);
- ``landmarks_given``: ``normalize_photo(PATH, landmarks=...)`` with the detected points
  (read, crop, localiser, STN: no detection).
These take one call per round (``--photo-repeat``), the rest as above.

Each call is timed in ``--rounds`` rounds of ``--repeat`` calls (the order of the calls
rotates every round); a round's figure is its best call; the table gives the median over the
rounds and the ratios against ``stn2d`` and ``localiser`` taken per round (median). Writes
``--out`` (markdown) with the commit.

    .venv/bin/python bench/bench_batch1.py --out bench_out/batch1.md
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys

import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

from mmstn_format.atomic import write_text  # noqa: E402
from timing import best_of, commit  # noqa: E402  (bench/timing.py)
from mmstn_runtime.core.stn import MorphableSTN  # noqa: E402
from mmstn_runtime import load_localiser  # noqa: E402
from mmstn_runtime.learning.shipped import default_weights  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=os.path.join(HERE, "..", "build", "model-10-6.h5"))
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--photo", default=None, help="also time normalize_photo on this photo end to end")
    ap.add_argument("--photo-repeat", type=int, default=1, help="calls per round of the photo's timings")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    stn, localiser = load_localiser(default_weights(), a.model)  # normalize_photo's loader: config attached
    cfg = localiser.config
    stn3d = MorphableSTN(stn.model, landmark_set=stn.landmark_set, visibility=stn.visibility, jaw="3d")
    S = cfg["data"]["input_size"]
    Hm, Wm = stn.model.height, stn.model.width
    g = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, S, S, generator=g)
    with torch.no_grad():
        theta = localiser(image)
    affine = torch.tensor([[[0.9, 0.1, 0.02], [-0.1, 0.9, -0.03]]])
    calls = {
        "stn": lambda: stn(image, theta),
        "stn_3d": lambda: stn3d(image, theta),
        "localiser": lambda: localiser(image),
        "localiser+stn": lambda: stn(image, localiser(image)),
        "stn2d": lambda: F.grid_sample(image, F.affine_grid(affine, (1, 3, Hm, Wm), align_corners=False),
                                       align_corners=False),
    }
    repeat = {n: a.repeat for n in calls}
    if a.photo:
        from mmstn_runtime import normalize_photo
        from mmstn_runtime.fitting.detect import FaceDetector

        detector = FaceDetector()
        found = detector.detect_file(a.photo)
        if not found:
            print(f"{a.photo}: no face found", file=sys.stderr)
            return 2
        points = found[0].landmarks
        calls["normalize_photo"] = lambda: normalize_photo(a.photo, stn, localiser, detector=detector)
        calls["detect"] = lambda: detector.detect_file(a.photo)
        calls["landmarks_given"] = lambda: normalize_photo(a.photo, stn, localiser, landmarks=points)
        repeat.update({n: a.photo_repeat for n in ("normalize_photo", "detect", "landmarks_given")})
    names = list(calls)
    times = {n: [] for n in names}
    with torch.no_grad():
        for fn in calls.values():  # warm-up (the STN gathers its columns on the first call)
            best_of(fn, 3)
        for r in range(a.rounds):
            for n in names[r % len(names):] + names[:r % len(names)]:
                times[n].append(best_of(calls[n], repeat[n]))
    med = {n: statistics.median(v) * 1e3 for n, v in times.items()}
    ratio = lambda n, base: statistics.median(x / y for x, y in zip(times[n], times[base]))  # noqa: E731
    lines = [f"# batch 1, 1 thread, no grad (commit {commit()}; the shipped localiser, grid "
             f"{Hm} x {Wm}, {S} px crop; median of {a.rounds} rounds of best-of-{a.repeat}"
             + (f"; {os.path.basename(a.photo)} best-of-{a.photo_repeat}" if a.photo else "") + ")", "",
             "| call | ms | x 2D STN | x localiser |", "|---|---|---|---|"]
    for n in names:
        lines.append(f"| {n} | {med[n]:.3f} | {ratio(n, 'stn2d'):.2f} | {ratio(n, 'localiser'):.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        write_text(a.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
