"""The 300-W benchmark of trained localisers: landmark figures (via ``mmstn eval``), texture
figures (flip consistency, bilateral symmetry), a contact sheet of 16 test faces including the
largest yaws, the average texture of the frontal and the profile half of the test set, and the
inference cost beside dlib's 68-point predictor and ``fit_landmarks``.

    .venv/bin/python bench/bench_300w.py --checkpoint LABEL=runs/300w/checkpoint.pt [...] \
        [--data ../shared/data/300w/testset] [--out bench_out/300w] [--threads 1]

Writes ``OUT/table.md`` (one row per checkpoint), ``OUT/LABEL/`` (the ``mmstn eval`` output,
``contact-sheet.png``, ``average-frontal-profile.png``, ``texture.json``) and ``OUT/cost.md``.
The test set is only for reported figures: choose checkpoints on the validation split.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

from mmstn_format.atomic import save_pil, write_text  # noqa: E402
from mmstn_runtime.learning.checkpoint import load_for_inference  # noqa: E402
from mmstn_runtime.learning.data import FaceDataset, collate_with_flips, open_records  # noqa: E402
from mmstn_runtime.learning.normalize import (average_textures, contact_sheet,  # noqa: E402
                                              normalize_images, tensor_to_pil)
from mmstn_runtime.learning.texture_metrics import texture_figures  # noqa: E402


def _yaw_deg(r: torch.Tensor) -> torch.Tensor:
    from scipy.spatial.transform import Rotation

    e = Rotation.from_rotvec(r.double().numpy()).as_euler("YXZ", degrees=True)
    return torch.from_numpy(e[:, 0])


def texture_part(label, ckpt, data, out, threads):
    torch.set_num_threads(threads)
    stn, loc, cfg = load_for_inference(ckpt)
    _, recs = open_records(data, "ibug", None, cfg["model"]["landmark_set"])
    ds = FaceDataset(recs, cfg["data"]["input_size"], cfg["data"]["crop"], cfg["data"]["margin"],
                     n_params=stn.model.n_params)
    figs = {"flip_consistency": [], "bilateral_symmetry": []}
    yaws, texs, masks = [], [], []
    with torch.no_grad():
        for k in range(0, len(ds), 32):
            batch = collate_with_flips([ds[i] for i in range(k, min(k + 32, len(ds)))], ds.scheme,
                                       flips=False)
            f = texture_figures(stn, loc, batch["images"], batch["image_mask"])  # one forward for all of it
            for n in figs:
                figs[n] += f[n].tolist()
            yaws += _yaw_deg(f["theta"][:, :3]).tolist()
            texs.append(f["texture"])
            masks.append(f["mask"])
    texs, masks = torch.cat(texs), torch.cat(masks)
    yaw = np.abs(np.array(yaws))
    order = np.argsort(yaw)
    half = len(order) // 2
    frontal, profile = order[:half], order[half:]
    avg_f, _ = average_textures(list(texs[frontal]), list(masks[frontal]))
    avg_p, _ = average_textures(list(texs[profile]), list(masks[profile]))
    from PIL import Image

    a, b = tensor_to_pil(avg_f), tensor_to_pil(avg_p)
    pair = Image.new("RGB", (a.width * 2 + 8, a.height), (255, 255, 255))
    pair.paste(a, (0, 0))
    pair.paste(b, (a.width + 8, 0))
    pair = pair.resize((pair.width * 2, pair.height * 2), Image.BILINEAR)
    save_pil(pair, os.path.join(out, "average-frontal-profile.png"))
    # contact sheet: the 8 largest |yaw| and 8 others spread over the rest
    big = list(order[::-1][:8])
    rest = [int(i) for i in order[np.linspace(0, len(order) - 9, 8).astype(int)]]
    pick = big + [i for i in rest if i not in big]
    results = normalize_images(stn, loc, cfg, [recs[i].path for i in pick], None, sheet=False)
    save_pil(contact_sheet(results, cell=128, columns=4), os.path.join(out, "contact-sheet.png"))
    tex = {n: float(np.nanmean(v)) for n, v in figs.items()}
    tex.update(median_abs_yaw_deg=float(np.median(yaw)), frontal_max_abs_yaw_deg=float(yaw[frontal].max()),
               n_faces=len(yaw), units="RMS, intensities in [0, 1], texels masked in on both sides")
    write_text(os.path.join(out, "texture.json"), json.dumps(tex, indent=1) + "\n")
    return tex


def cost_part(ckpt, data, threads, repeats=5):
    torch.set_num_threads(threads)
    stn, loc, cfg = load_for_inference(ckpt)
    S = cfg["data"]["input_size"]
    rows = []
    for B in (1, 64):
        x = torch.rand(B, 3, S, S)
        with torch.no_grad():
            stn(x, loc(x))
            ts = []
            for _ in range(repeats):
                t = time.perf_counter()
                stn(x, loc(x))
                ts.append(time.perf_counter() - t)
        rows.append((f"localiser + STN, batch {B}", 1000 * statistics.median(ts) / B))
    from mmstn_runtime.fitting.fit import fit_landmarks
    _, recs = open_records(data, "ibug", None, "ibug68")
    lms = torch.tensor(np.stack([r.landmarks for r in recs[:64]]), dtype=torch.float32)
    conf = torch.tensor(np.stack([r.confidence for r in recs[:64]]), dtype=torch.float32)
    from mmstn_runtime.core.model import GeometryImageModel
    model = GeometryImageModel.from_file(cfg["model"]["path"])
    ts = []
    for _ in range(max(1, repeats // 2)):
        t = time.perf_counter()
        fit_landmarks(model, lms, conf)
        ts.append(time.perf_counter() - t)
    rows.append(("fit_landmarks (model file of the run), batch 64", 1000 * statistics.median(ts) / 64))
    try:
        import importlib.util

        import dlib
        from mmstn_runtime.io import read_image

        spec = importlib.util.find_spec("face_recognition_models")
        path = os.path.join(spec.submodule_search_locations[0], "models",
                            "shape_predictor_68_face_landmarks.dat")
        pred = dlib.shape_predictor(path)
        ts = []
        for r in recs[:64]:
            img = np.asarray(read_image(r.path).image)
            lo, hi = np.nanmin(r.landmarks, 0), np.nanmax(r.landmarks, 0)
            rect = dlib.rectangle(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
            t = time.perf_counter()
            pred(img, rect)
            ts.append(time.perf_counter() - t)
        rows.append(("dlib 68-point shape predictor (box given), per face", 1000 * statistics.median(ts)))
    except ImportError:
        rows.append(("dlib 68-point shape predictor", float("nan")))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", required=True, help="LABEL=PATH")
    ap.add_argument("--data", default=os.path.join(ROOT, "..", "shared", "data", "300w", "testset"))
    ap.add_argument("--out", default="bench_out/300w")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-cost", action="store_true")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    table = ["| localiser | NME 68 (points) | NME 51 | median | failure > 8 % | > 10 % | AUC@8 % | "
             "flip consistency | bilateral symmetry |", "|---|---|---|---|---|---|---|---|---|"]
    for item in a.checkpoint:
        label, _, path = item.partition("=")
        out = os.path.join(a.out, label)
        cmd = [sys.executable, "-m", "mmstn_runtime.cli.main", "eval", "--checkpoint", path, a.data,
               "--out", out, "--label", label, "--threads", str(a.threads)]
        subprocess.run(cmd, check=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT))
        with open(os.path.join(out, "metrics.json")) as f:
            m = json.load(f)["landmarks_300w"]["subsets"]
        tex = texture_part(label, path, a.data, out, a.threads)
        o68, o51 = m["68"]["outer_eye"], m["51"]["outer_eye"]
        table.append(f"| {label} | {100 * o68['mean']:.2f} % ({m['68']['n_points']}) | "
                     f"{100 * o51['mean']:.2f} % | {100 * o68['median']:.2f} % | "
                     f"{100 * o68['failure_0.08']:.1f} % | {100 * o68['failure_0.10']:.1f} % | "
                     f"{o68['auc_0.08']:.3f} | {tex['flip_consistency']:.4f} | "
                     f"{tex['bilateral_symmetry']:.4f} |")
        print(table[-1], flush=True)
    write_text(os.path.join(a.out, "table.md"), "\n".join(table) + "\n")
    print("\n".join(table))
    if not a.no_cost:
        label, _, path = a.checkpoint[0].partition("=")
        rows = cost_part(path, a.data, a.threads)
        text = [f"inference cost per face, {a.threads} thread(s), checkpoint {label} (ms)", "",
                "| what | ms per face |", "|---|---|"]
        text += [f"| {n} | {v:.2f} |" for n, v in rows]
        write_text(os.path.join(a.out, "cost.md"), "\n".join(text) + "\n")
        print("\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
