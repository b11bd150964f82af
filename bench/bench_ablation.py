"""The loss ablation over seeds: each arm's runs scored as ``bench_300w.py`` scores one, then
each arm's mean and spread.

    .venv/bin/python bench/bench_ablation.py \\
        --arm landmark+prior=runs/ablation/300w-s0,runs/ablation/300w-s1,runs/ablation/300w-s2 \\
        --arm four-losses-original=runs/ablation/300w-paper-losses-original-s0,... \\
        [--data ../shared/data/300w/testset] [--out bench_out/ablation]

Per run (its ``best.pt``, chosen by the run's own validation split): the validation NME that
chose it (``best_val`` of the checkpoint), then on ``--data`` (the 300-W common subset, reported
figures only) NME 68 by the outer-eye distance, failure rate at 8 %, and the texture figures
of ``learning/texture_metrics.py`` (flip consistency, bilateral symmetry: RMS in [0, 1] over the
texels seen on both sides). Per arm: mean ± sample standard deviation and [min, max] over its
seeds. Writes ``OUT/table.md`` and ``OUT/summary.json`` (and ``OUT/ARM/RUN/score.json``, reused
while it is newer than the run's ``best.pt``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_300w import texture_part  # noqa: E402
from mmstn_format.atomic import write_text  # noqa: E402

FIGURES = ("val_nme", "nme68", "failure8", "flip_consistency", "bilateral_symmetry")


def score_run(label, run, data, out, threads):
    ckpt = os.path.join(run, "best.pt")
    cached = os.path.join(out, "score.json")
    if os.path.isfile(cached) and os.path.getmtime(cached) > os.path.getmtime(ckpt):
        with open(cached) as f:  # scored before, from this very best.pt
            return json.load(f)
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    val = state.get("best_val")  # the lowest validation NME of the run (the one best.pt holds)
    val_nme = float(val) if isinstance(val, (int, float)) else float("nan")
    cmd = [sys.executable, "-m", "mmstn_runtime.cli.main", "eval", "--checkpoint", ckpt, data,
           "--out", out, "--label", label, "--threads", str(threads)]
    subprocess.run(cmd, check=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT),
                   stdout=subprocess.DEVNULL)
    with open(os.path.join(out, "metrics.json")) as f:
        o68 = json.load(f)["landmarks_300w"]["subsets"]["68"]["outer_eye"]
    tex = texture_part(label, ckpt, data, out, threads)
    score = {"run": run, "step": int(state.get("step", -1)), "val_nme": val_nme,
             "nme68": o68["mean"], "failure8": o68["failure_0.08"],
             "flip_consistency": tex["flip_consistency"], "bilateral_symmetry": tex["bilateral_symmetry"]}
    write_text(cached, json.dumps(score, indent=1) + "\n")
    return score


def spread(values):
    v = np.asarray(values, dtype=np.float64)
    sd = float(v.std(ddof=1)) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "sd": sd, "min": float(v.min()), "max": float(v.max()), "n": len(v)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arm", action="append", required=True, help="LABEL=RUN_DIR,RUN_DIR,...")
    ap.add_argument("--data", default=os.path.join(ROOT, "..", "shared", "data", "300w", "testset"))
    ap.add_argument("--out", default="bench_out/ablation")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    runs_rows = ["| arm | run | best step | validation NME | 300-W NME 68 | failure > 8 % | flip consistency | bilateral symmetry |",
                 "|---|---|---|---|---|---|---|---|"]
    summary = {}
    for item in a.arm:
        label, _, dirs = item.partition("=")
        rows = []
        for run in [d for d in dirs.split(",") if d]:
            r = score_run(label, run, a.data, os.path.join(a.out, label, os.path.basename(run)), a.threads)
            rows.append(r)
            runs_rows.append(f"| {label} | {os.path.basename(run)} | {r['step']} | {100 * r['val_nme']:.2f} % | "
                             f"{100 * r['nme68']:.2f} % | {100 * r['failure8']:.1f} % | "
                             f"{r['flip_consistency']:.4f} | {r['bilateral_symmetry']:.4f} |")
            print(runs_rows[-1], flush=True)
        summary[label] = {"runs": rows, **{k: spread([r[k] for r in rows]) for k in FIGURES}}
    arm_rows = ["| arm (seeds) | validation NME | 300-W NME 68 | failure > 8 % | flip consistency | bilateral symmetry |",
                "|---|---|---|---|---|---|"]
    for label, s in summary.items():
        cells = []
        for k in FIGURES:
            f = s[k]
            scale, fmt = (100, "{:.2f}") if k != "flip_consistency" and k != "bilateral_symmetry" else (1, "{:.4f}")
            cells.append(f"{fmt.format(scale * f['mean'])} ± {fmt.format(scale * f['sd'])} "
                         f"[{fmt.format(scale * f['min'])}, {fmt.format(scale * f['max'])}]")
        arm_rows.append(f"| {label} ({s['nme68']['n']}) | " + " | ".join(cells) + " |")
    text = "\n".join(arm_rows) + "\n\n" + "\n".join(runs_rows) + "\n"
    write_text(os.path.join(a.out, "table.md"), text)
    write_text(os.path.join(a.out, "summary.json"), json.dumps(summary, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
