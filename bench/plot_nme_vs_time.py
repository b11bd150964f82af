"""Validation NME against wall-clock time for training runs (their metrics.csv), one PNG.

    .venv/bin/python bench/plot_nme_vs_time.py OUT.png LABEL=RUN_DIR [LABEL=RUN_DIR ...]
"""
from __future__ import annotations

import csv
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_format.atomic import save_figure  # noqa: E402


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for item in args[1:]:
        label, _, run = item.partition("=")
        with open(os.path.join(run, "metrics.csv"), newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("val_nme")]
        t = [float(r["wall_s"]) / 60 for r in rows]
        y = [100 * float(r["val_nme"]) for r in rows]
        ax.plot(t, y, "o-", ms=3, label=label)
    ax.set_xlabel("wall-clock time (min)")
    ax.set_ylabel("validation NME (% of outer-eye distance)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, args[0], dpi=90)
    plt.close(fig)
    print(f"wrote {args[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
