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
    data, names, attrs, links = {}, [], {}, []
    for k, src in enumerate(srcs):
        src = os.path.abspath(src)
        with h5py.File(os.path.join(src, "labels.h5"), "r") as f:
            attrs = dict(f.attrs)
            for n in f["images"][()]:
                n = n.decode() if isinstance(n, bytes) else str(n)
                links.append((os.path.join(src, "images", n), os.path.join(out, "images", f"s{k}_{n}")))
                names.append(f"s{k}_{n}")

            def visit(name, obj):
                if isinstance(obj, h5py.Dataset) and name != "images":
                    data.setdefault(name, []).append(obj[()])
            f.visititems(visit)
    for name, parts in data.items():
        if name.endswith("available") and any(not np.array_equal(p, parts[0]) for p in parts[1:]):
            sys.exit(f"merge_synth: {name} differs between {', '.join(srcs)} (renders with "
                     f"and without --no-contour, or of different models): not merged")
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    for src_image, dst in links:
        if not os.path.lexists(dst):
            os.symlink(src_image, dst)
    target = os.path.join(out, "labels.h5")
    tmp = target + ".tmp"
    with h5py.File(tmp, "w") as g:
        for key, v in attrs.items():
            g.attrs[key] = v
        g.attrs["seed"] = -1
        g.attrs["merged_from"] = ", ".join(os.path.abspath(s) for s in srcs)
        g["images"] = np.array(names, dtype="S")
        for name, parts in data.items():
            g[name] = parts[0] if name.endswith("available") else np.concatenate(parts)
    os.replace(tmp, target)
    return len(names)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    print(f"merged {merge(sys.argv[1], sys.argv[2:])} renders into {sys.argv[1]}")
