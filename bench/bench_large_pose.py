"""Large poses and unseen faces (issue 15): localisers side by side on 300-W and AFLW2000-3D.

    .venv/bin/python bench/bench_large_pose.py --checkpoint shipped=weights/mmstn-300w-sfm.pt \\
        --checkpoint lp=runs/300w-lp/best.pt [--predictions dlib=bench_out/anchors/dlib/predictions] \\
        [--out bench_out/large-pose]

Per checkpoint, with the same code as ``mmstn eval`` (it runs it): the 300-W common subset
(``--w300``, the contour jaw: NME over the points the model defines by the outer-eye distance,
failure rate at 8 %, AUC at 8 %, the mean signed offset) and ``aflw2000-val`` (``--aflw``,
``--jaw 3d``: NME 68 by sqrt(w h) of the box per |yaw| bin and balanced), each from the landmark
box crop as ``mmstn eval`` takes it; and the localiser + STN inference cost per face at batch 1
and 64 (1 thread, median of 5, random crops at the checkpoint's input size). ``--predictions
LABEL=DIR`` scores a folder of ``.pts`` predictions on AFLW (an anchor such as dlib's);
``--flip-average`` adds a row per checkpoint with test-time flip averaging; ``--photos DIR``
(default ``../shared/data/faces``) scores its photos through detection (``normalize_photo``). Writes
``table.md`` and, per checkpoint, the eval folders (``ced.png``, ``ced_yaw.png``, predictions)
and ``turned.png``: the normalised textures of the 16 validation faces of largest |yaw|
(AFLW2000-3D faces: research use only, never to be committed).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SHARED = os.path.join(ROOT, "..", "shared", "data")


def _mmstn():
    return [os.path.join(os.path.dirname(sys.executable), "mmstn")]


def _eval(args, out):
    cmd = _mmstn() + ["eval"] + args + ["--out", out, "--threads", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"bench_large_pose: {' '.join(cmd)} failed:\n{r.stdout}{r.stderr}")
    with open(os.path.join(out, "metrics.json")) as f:
        return json.load(f)


def _localiser(stn, localiser, flip):
    if not flip:
        return localiser
    from mmstn_runtime.learning.flip_average import FlipAveraged

    return FlipAveraged(localiser, stn.model)


def _infer_ms(checkpoint, flip=False):
    import torch

    from mmstn_runtime.learning.checkpoint import load_for_inference

    torch.set_num_threads(1)
    stn, localiser, cfg = load_for_inference(checkpoint)
    localiser = _localiser(stn, localiser, flip)
    S = cfg["data"]["input_size"]
    out = {}
    for n in (1, 64):
        x = torch.rand(n, 3, S, S)
        with torch.no_grad():
            stn(x, localiser(x))
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                for _ in range(10 if n == 1 else 1):
                    stn(x, localiser(x))
                ts.append((time.perf_counter() - t0) / (10 if n == 1 else 1) / n)
        out[n] = 1000 * statistics.median(ts)
    return out


def _val_nme(checkpoint, train_data, flip=False):
    """NME (outer eyes, the points the model defines) on the 300-W validation split of
    ``train_data`` as training drew it (data.val_fraction of the photos, data.split_seed or run.seed): the
    criterion that chooses checkpoints and the shipped localiser."""
    import functools

    import torch
    from torch.utils.data import DataLoader

    from mmstn_runtime.learning.builders import make_datasets
    from mmstn_runtime.learning.checkpoint import load_for_inference
    from mmstn_runtime.learning.data import collate_with_flips
    from mmstn_runtime.learning.evaluate import evaluate

    torch.set_num_threads(1)
    stn, localiser, cfg = load_for_inference(checkpoint)
    localiser = _localiser(stn, localiser, flip)
    _, val = make_datasets(cfg, train_data, None, stn.model.n_params)
    loader = DataLoader(val, batch_size=32, shuffle=False,
                        collate_fn=functools.partial(collate_with_flips, scheme=val.scheme, flips=False))
    return evaluate(stn, localiser, loader)["summary"]["nme"], len(val)


def _turned(checkpoint, aflw, out_png, n=16, flip=False):
    """The normalised textures of the n faces of largest |yaw| (their .pts crop)."""
    import tempfile

    with open(os.path.join(aflw, "yaw.json")) as f:
        yaw = json.load(f)
    stems = sorted(yaw, key=lambda s: -abs(float(yaw[s])))[:n]
    tmp = tempfile.mkdtemp()
    for s in stems:
        for ext in (".jpg", ".pts"):
            os.symlink(os.path.abspath(os.path.join(aflw, s + ext)), os.path.join(tmp, s + ext))
    norm = os.path.join(os.path.dirname(out_png), "turned")
    cmd = _mmstn() + ["normalize", "--checkpoint", checkpoint, "--crop", "landmarks", tmp,
                      "--out", norm, "--jaw", "3d", "--threads", "1"] + (["--flip-average"] if flip else [])
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode == 0 and os.path.isfile(os.path.join(norm, "contact_sheet.png")):
        os.replace(os.path.join(norm, "contact_sheet.png"), out_png)


def _photo_records(photos):
    """The faces of ``photos`` that have 68 annotated points (``read_ibug_folder``: 0-based)."""
    from mmstn_runtime.learning.data.readers import read_ibug_folder

    return [r for r in read_ibug_folder(photos) if r.confidence is not None and (r.confidence > 0).all()]


def _photos_nme(checkpoint, records, flip=False):
    """Through detection, as a user runs it: ``normalize_photo`` on each record's photo (dlib
    finds the faces; the annotation only scores), the face whose 68 points lie nearest the
    annotation's centre, NME over the 68 points by the annotation's outer-eye distance.
    Returns ``({stem: NME}, mean)``; a photo where no face is found counts as missing (None)."""
    import numpy as np

    from mmstn_runtime import normalize_photo
    from mmstn_runtime.learning.data.schemes import OUTER_EYE_CORNERS
    from mmstn_runtime.learning.one_photo import load_localiser

    stn, localiser = load_localiser(checkpoint, flip_average=flip)
    e0, e1 = OUTER_EYE_CORNERS["ibug68"]
    out = {}
    for rec in records:
        truth = rec.landmarks.astype(np.float64)
        stem = os.path.splitext(os.path.basename(rec.path))[0]
        faces = normalize_photo(rec.path, stn=stn, localiser=localiser)
        if not faces:
            out[stem] = None
            continue
        got = min((np.asarray(f.landmarks, dtype=np.float64) for f in faces),
                  key=lambda p: np.linalg.norm(p.mean(0) - truth.mean(0)))
        out[stem] = float(np.linalg.norm(got - truth, axis=1).mean()
                          / np.linalg.norm(truth[e0] - truth[e1]))
    found = [v for v in out.values() if v is not None]
    return out, (sum(found) / len(found) if found else None)


def _row(label, w300, aflw, ms, val=None, photos=None):
    cells = [label, f"{100 * val[0]:.2f} % ({val[1]})" if val else "—"]
    if w300 is not None:
        s = w300["landmarks_300w"]["subsets"]["68"]
        f = s["outer_eye"]
        cells += [f"{100 * f['mean']:.2f} % ({s['n_points']} pts)", f"{100 * f['failure_0.08']:.1f} %",
                  f"{f['auc_0.08']:.3f}",
                  "x {:+.2f} %, y {:+.2f} %".format(*(100 * v for v in w300["landmarks_300w"]["mean_offset_outer_eye"]))]
    else:
        cells += ["—"] * 4
    if aflw is not None and aflw.get("by_yaw_68_box"):
        b = aflw["by_yaw_68_box"]
        cells += [" / ".join(f"{100 * x['mean']:.2f}" for x in b["bins"]), f"**{100 * b['balanced']:.2f} %**"]
    else:
        cells += ["—", "—"]
    if photos is not None:
        per, mean = photos
        cells.append(" / ".join("—" if v is None else f"{100 * v:.2f}" for v in per.values())
                     + (f", mean **{100 * mean:.2f} %**" if mean is not None else ""))
    else:
        cells.append("—")
    cells += [f"{ms[1]:.2f} / {ms[64]:.2f}" if ms else "—"]
    return "| " + " | ".join(cells) + " |"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", default=[], help="LABEL=PATH")
    ap.add_argument("--predictions", action="append", default=[], help="LABEL=DIR (AFLW .pts)")
    ap.add_argument("--w300", default=os.path.join(SHARED, "300w", "testset"))
    ap.add_argument("--aflw", default=os.path.join(SHARED, "aflw2000-val"))
    ap.add_argument("--train", default=os.path.join(SHARED, "300w", "trainset"),
                    help="the training set whose validation split is scored (as training drew it)")
    ap.add_argument("--out", default="bench_out/large-pose")
    ap.add_argument("--photos", default=os.path.join(SHARED, "faces"),
                    help="photos with STEM.pts beside them, scored through detection (normalize_photo); "
                         "'' to skip")
    ap.add_argument("--flip-average", action="store_true",
                    help="also a row per checkpoint with test-time flip averaging (LABEL+flip)")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    photo_records = _photo_records(a.photos) if a.photos else []
    photo_names = ", ".join(os.path.splitext(os.path.basename(r.path))[0] for r in photo_records) or "none"
    rows = []
    for spec in a.checkpoint:
        label, _, path = spec.partition("=")
        for flip in (False, True) if a.flip_average else (False,):
            t0 = time.perf_counter()
            name = label + ("+flip" if flip else "")
            opt = ["--flip-average"] if flip else []
            w300 = _eval(["--checkpoint", path, a.w300] + opt, os.path.join(a.out, name, "300w"))
            aflw = _eval(["--checkpoint", path, "--jaw", "3d", a.aflw] + opt,
                         os.path.join(a.out, name, "aflw"))
            _turned(path, a.aflw, os.path.join(a.out, name, "turned.png"), flip=flip)
            photos = _photos_nme(path, photo_records, flip) if photo_records else None
            rows.append(_row(name, w300, aflw, _infer_ms(path, flip), _val_nme(path, a.train, flip),
                             photos))
            print(f"{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    for spec in a.predictions:
        label, _, path = spec.partition("=")
        aflw = _eval(["--predictions", path, a.aflw], os.path.join(a.out, label, "aflw"))
        rows.append(_row(label, None, aflw, None))
    head = ("| localiser | 300-W validation NME | 300-W common NME 68 / outer eye | failure @ 8 % | AUC @ 8 % | mean offset "
            "| AFLW2000-val NME 68 / box [0,30) / [30,60) / [60,90] | balanced "
            f"| photos through detection, NME 68 / outer eye ({photo_names}) | ms per face, batch 1 / 64 |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    text = head + "\n" + "\n".join(rows) + "\n"
    with open(os.path.join(a.out, "table.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
