"""The ONNX export (`mmstn export --onnx`, issue 17) beside torch: the shipped localiser and the
STN's sampler run by onnxruntime and by torch, same run, one thread, no gradient.

Timed calls at each ``--batches`` size (the shipped localiser, its model at the 112 x 112
training grid, normals visibility, 128 x 128 crops of random pixels):
- ``localiser``: torch ``Localiser`` vs ``localiser.onnx``;
- ``stn``: torch ``MorphableSTN(model, landmark_set=None)`` (texture and mask, the exported
  outputs; no landmarks) vs ``stn.onnx``;
- ``localiser+stn``: both, theta fed from one to the other.

Each call is timed in ``--rounds`` rounds (torch and onnxruntime alternate, the order flipping
every round); a round's figure is the best of ``--repeat`` calls; the table gives the median over
the rounds and the ratio onnxruntime / torch taken per round (median; < 1: onnxruntime is
faster). The export is made into a temporary folder first (about 30 s) unless ``--onnx DIR``
names one. Also prints the max |onnxruntime - torch| of each output.

    .venv/bin/python bench/bench_onnx.py [--onnx onnx/] [--batches 1,64] [--out bench_out/onnx.md]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

from mmstn_format.atomic import write_text  # noqa: E402
from timing import best_of, commit  # noqa: E402  (bench/timing.py)
from mmstn_runtime.core.stn import MorphableSTN  # noqa: E402
from mmstn_runtime.learning.checkpoint import load_for_inference  # noqa: E402
from mmstn_runtime.learning.shipped import default_weights  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=os.path.join(HERE, "..", "build", "model-10-6.h5"))
    ap.add_argument("--checkpoint", default=None, help="default: the shipped localiser")
    ap.add_argument("--onnx", default=None, help="a folder of `mmstn export --onnx` (default: export now)")
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write the table here (markdown)")
    a = ap.parse_args(argv)
    try:
        import onnxruntime as ort
    except ImportError:
        print("bench_onnx: onnxruntime is not installed (pip install 'mmstn[onnx]')", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    checkpoint = a.checkpoint or default_weights()
    stn, localiser, cfg = load_for_inference(checkpoint, model_path=a.model)
    S = int(cfg["data"]["input_size"])
    sampler = MorphableSTN(stn.model, None, None, stn.visibility, jaw=stn.jaw)

    with tempfile.TemporaryDirectory() as tmp:
        folder = a.onnx
        if folder is None:
            from mmstn_runtime.learning.export_onnx import export_loaded

            folder = os.path.join(tmp, "onnx")
            t0 = time.perf_counter()
            export_loaded(stn, localiser, cfg, folder)
            print(f"exported to a temporary folder in {time.perf_counter() - t0:.1f} s", flush=True)
        options = ort.SessionOptions()
        options.intra_op_num_threads = a.threads
        options.inter_op_num_threads = 1
        sess_loc = ort.InferenceSession(os.path.join(folder, "localiser.onnx"), options,
                                        providers=["CPUExecutionProvider"])
        sess_stn = ort.InferenceSession(os.path.join(folder, "stn.onnx"), options,
                                        providers=["CPUExecutionProvider"])

        rows, diffs = [], []
        for B in [int(b) for b in a.batches.split(",") if b]:
            g = torch.Generator().manual_seed(B)
            images = torch.rand(B, 3, S, S, generator=g)
            x = images.numpy()
            with torch.no_grad():
                theta = localiser(images)
            th = theta.numpy()

            def t_loc():
                with torch.no_grad():
                    return localiser(images)

            def t_stn():
                with torch.no_grad():
                    o = sampler(images, theta)
                    return o.texture, o.mask

            def t_both():
                with torch.no_grad():
                    o = sampler(images, localiser(images))
                    return o.texture, o.mask

            def o_loc():
                return sess_loc.run(["theta"], {"images": x})

            def o_stn():
                return sess_stn.run(["texture", "mask"], {"images": x, "theta": th})

            def o_both():
                t = sess_loc.run(["theta"], {"images": x})[0]
                return sess_stn.run(["texture", "mask"], {"images": x, "theta": t})

            tex_t, mask_t = t_stn()
            tex_o, mask_o = o_stn()
            diffs.append(f"batch {B}: theta {np.abs(o_loc()[0] - th).max():.2g}, texture "
                         f"{np.abs(tex_o - tex_t.numpy()).max():.2g}, mask texels differing "
                         f"{int((mask_o != mask_t.numpy()).sum())}")
            for name, ft, fo in (("localiser", t_loc, o_loc), ("stn", t_stn, o_stn),
                                 ("localiser+stn", t_both, o_both)):
                ft(), fo()  # warm-up
                times_t, times_o, ratios = [], [], []
                for r in range(a.rounds):
                    pair = [(ft, times_t), (fo, times_o)]
                    for fn, acc in (pair if r % 2 == 0 else pair[::-1]):
                        acc.append(best_of(fn, a.repeat))
                    ratios.append(times_o[-1] / times_t[-1])
                rows.append((B, name, 1e3 * statistics.median(times_t), 1e3 * statistics.median(times_o),
                             statistics.median(ratios)))
                print(f"  batch {B:3d} {name:14s} torch {rows[-1][2]:8.3f} ms  onnxruntime "
                      f"{rows[-1][3]:8.3f} ms  ratio {rows[-1][4]:.2f}", flush=True)

    head = (f"# onnxruntime {ort.__version__} vs torch {torch.__version__}, {a.threads} thread(s), no grad "
            f"(commit {commit()}; the shipped localiser, grid {stn.model.height} x {stn.model.width}, "
            f"{S} px crops; median of {a.rounds} rounds of best-of-{a.repeat})")
    lines = [head, "| batch | call | torch ms | onnxruntime ms | onnxruntime / torch |", "|---|---|---|---|---|"]
    lines += [f"| {B} | {name} | {t:.3f} | {o:.3f} | {r:.2f} |" for B, name, t, o, r in rows]
    lines += ["", "max |onnxruntime - torch|: " + "; ".join(diffs)]
    text = "\n".join(lines)
    print(text)
    if a.out:
        write_text(a.out, text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
