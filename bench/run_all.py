"""Every benchmark of bench/ at a size that takes a few minutes here (`make bench`), one after the
other, each printing its ratios against the baseline it times in the same run; the tail of each
one's output goes into one markdown file with the commit and the machine.

    .venv/bin/python bench/run_all.py [--out bench/results.md] [--only stn,batch1]

Not run: ``merge_synth.py`` and ``plot_nme_vs_time.py`` (tools, not benchmarks). A benchmark
whose inputs are missing (the shared data, a model file) is listed with its error, not hidden.
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, ".."))
SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "data"))
W300 = os.path.join(SHARED, "300w")

#: name -> (script, arguments): the sizes that keep each to about a minute here
BENCHES = {
    "assets": ("bench_assets.py", ["--quick"]),
    "stn": ("bench_stn.py", ["--model", "build/model.h5", "--batch", "32", "--rounds", "5", "--target", "100"]),
    "batch1": ("bench_batch1.py", ["--rounds", "5", "--repeat", "10",
                                   "--photo", os.path.join(SHARED, "faces", "einstein.jpg")]),
    "onnx": ("bench_onnx.py", ["--rounds", "5", "--repeat", "5"]),
    "contour_stn": ("bench_contour_stn.py", ["--model", "build/model.h5", "--rounds", "5"]),
    "fit": ("bench_fit.py", ["--model", "build/model.h5", "--repeat", "3", "--target", "0", "--rounds", "5",
                             "--single-target", "0"]),
    "fit_300w": ("bench_fit_300w.py", ["--components", "5+5", "--limit", "200", "--rounds", "3",
                                       "--faces", os.path.join(W300, "trainset")]),
    "train": ("bench_train.py", ["--model", "build/model-10-6.h5", "--steps", "4", "--zero-image-weights"]),
    "backbones": ("bench_backbones.py", ["--steps", "2", "--backbones", "compact,compact+1,mobilenet_v2",
                                         "--threads", "1"]),
    "objective": ("bench_objective.py", ["configs/300w.toml", "--data", os.path.join(W300, "trainset"),
                                         "--batches", "2"]),
    "detect": ("bench_detect.py", ["--model", "build/model.h5", "--limit", "100"]),
    "detect_scores": ("bench_detect_scores.py", ["--limit", "60"]),
    "bfm": ("bench_bfm.py", ["--repeats", "1"]),
    "300w": ("bench_300w.py", ["--checkpoint", "shipped=weights/mmstn-300w-sfm.pt",
                               "--out", "bench_out/run_all/300w"]),
    "300w_anchors": ("bench_300w_anchors.py", ["--limit", "60", "--out", "bench_out/run_all/anchors"]),
    "large_pose": ("bench_large_pose.py", ["--checkpoint", "shipped=weights/mmstn-300w-sfm.pt",
                                           "--out", "bench_out/run_all/large-pose"]),
}
TAIL = 14  # lines of each benchmark's output kept in the results


def commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    return (r.stdout.strip() or "unknown") + (" (with uncommitted changes)" if dirty else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "results.md"))
    ap.add_argument("--only", default="", help="comma-separated names (default: all)")
    a = ap.parse_args(argv)
    names = [n for n in a.only.split(",") if n] or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        ap.error(f"unknown benchmark(s) {', '.join(unknown)} (known: {', '.join(BENCHES)})")
    env = dict(os.environ, PYTHONPATH=ROOT)
    parts, summary = [], []
    for name in names:
        script, args = BENCHES[name]
        cmd = [sys.executable, os.path.join("bench", script), *args]
        print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        lines = [ln for ln in (r.stdout + ("\n" + r.stderr if r.returncode else "")).splitlines()
                 if ln.strip() and "\r" not in ln]
        tail = "\n".join(lines[-TAIL:])
        print(tail + f"\n   ({wall:.0f} s, exit {r.returncode})\n", flush=True)
        summary.append(f"| {name} | {wall:.0f} | {'ok' if r.returncode == 0 else f'exit {r.returncode}'} |")
        parts.append(f"## {name}\n\n`{' '.join(cmd[1:])}` ({wall:.0f} s, exit {r.returncode})\n\n"
                     f"```\n{tail}\n```\n")
    head = ["# Benchmarks (`make bench`, bench/run_all.py)", "",
            f"Commit {commit()}, {time.strftime('%Y-%m-%d %H:%M')}, {platform.machine()} "
            f"{os.cpu_count()} cores, Python {platform.python_version()}. Each benchmark times its "
            f"baseline in the same run and reports the ratio; the machine is shared, so compare "
            f"ratios, not milliseconds across runs.", "",
            "| benchmark | wall s | result |", "|---|---|---|", *summary, ""]
    text = "\n".join(head) + "\n" + "\n".join(parts)
    tmp = a.out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, a.out)
    print(f"wrote {a.out}")
    return 0 if all("| ok |" in s for s in summary) else 1


if __name__ == "__main__":
    raise SystemExit(main())
