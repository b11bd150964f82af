"""Merge folders written by ``mmstn synth`` into one (image symlinks + one labels.h5).

    .venv/bin/python bench/merge_synth.py OUT SRC1 SRC2 ...

Used by the synthetic benchmark of docs/training.md: 5,000 renders of seed 0 + 5,000 of
seed 2 (``mmstn synth`` seeds render i with rng([seed, i]), so two seeds give distinct faces).
Image i of SRCk becomes ``OUT/images/sK_NAME`` (a symlink); every labels.h5 array is
concatenated along its first axis, except the per-set ``available`` flags (equal in all).
"""
from __future__ import annotations

import os
import sys

import h5py
import numpy as np


def merge(out, srcs) -> int:
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    data, names, attrs = {}, [], {}
    for k, src in enumerate(srcs):
        src = os.path.abspath(src)
        with h5py.File(os.path.join(src, "labels.h5"), "r") as f:
            attrs = dict(f.attrs)
            for n in f["images"][()]:
                n = n.decode() if isinstance(n, bytes) else str(n)
                dst = os.path.join(out, "images", f"s{k}_{n}")
                if not os.path.lexists(dst):
                    os.symlink(os.path.join(src, "images", n), dst)
                names.append(f"s{k}_{n}")

            def visit(name, obj):
                if isinstance(obj, h5py.Dataset) and name != "images":
                    data.setdefault(name, []).append(obj[()])
            f.visititems(visit)
    with h5py.File(os.path.join(out, "labels.h5"), "w") as g:
        for key, v in attrs.items():
            g.attrs[key] = v
        g.attrs["seed"] = -1
        g.attrs["merged_from"] = ", ".join(os.path.abspath(s) for s in srcs)
        g["images"] = np.array(names, dtype="S")
        for name, parts in data.items():
            g[name] = parts[0] if name.endswith("available") else np.concatenate(parts)
    return len(names)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    print(f"merged {merge(sys.argv[1], sys.argv[2:])} renders into {sys.argv[1]}")
