"""The jaw contour's cost in the STN head: ``MorphableSTN`` forward + backward with and without
the model's ``landmarks/ibug68/contour`` (the same model file, the group deleted in a copy).

Loss ``texture.sum() + landmarks.sum()`` (so both backward passes reach theta through the
landmarks); B = ``--batch``, 224² in and out, normals visibility, 1 thread; alternating rounds,
median time and median per-round ratio.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_contour_stn.py --model build/model.h5
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

import h5py
import torch

from mmstn_format.safe_hdf5 import CHECKSUM_ATTR, datasets_sha256

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_fit_300w import stn_times  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="build/model.h5")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    plain = os.path.join(tempfile.mkdtemp(), "no-contour.h5")
    shutil.copy(args.model, plain)
    with h5py.File(plain, "a") as f:
        if "landmarks/ibug68/contour" not in f:
            raise SystemExit(f"Error: {args.model}: has no landmarks/ibug68/contour")
        del f["landmarks/ibug68/contour"]
        f.attrs[CHECKSUM_ATTR] = datasets_sha256(f)  # a deliberate edit: re-seal the file
    times, ratios = stn_times([plain, args.model], args.batch, args.rounds)
    print(f"B = {args.batch}, 224², normals, 1 thread, {args.rounds} alternating rounds, medians:")
    print(f"without contour {times[0] * 1e3:7.1f} ms, with contour {times[1] * 1e3:7.1f} ms, "
          f"ratio {ratios[1]:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
