"""The run's log: ``metrics.csv`` rows and the curve PNG."""
from __future__ import annotations

import csv
import io
import os

from mmstn_runtime.atomic import write_text

__all__ = ["METRIC_COLUMNS", "truncate_metrics", "append_metrics", "write_curves"]

METRIC_COLUMNS = ["step", "epoch", "wall_s", "lr", "loss", "landmark", "prior", "siamese", "symmetry",
                  "images_per_s", "skipped", "val_landmark_px", "val_nme", "val_yaw_deg",
                  "val_pitch_deg", "val_roll_deg", "val_alpha", "val_texture"]


def truncate_metrics(path, step: int) -> None:
    """Drop rows after ``step`` (written by a run that was killed after its last checkpoint).

    The file is replaced in one rename: a crash while it is rewritten keeps the old one whole.
    """
    if not os.path.isfile(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    rows = [r for r in rows if int(r["step"]) <= step]
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, METRIC_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    write_text(path, text.getvalue())


def append_metrics(path, row: dict) -> None:
    new = not os.path.isfile(path)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, METRIC_COLUMNS)
        if new:
            w.writeheader()
        w.writerow({k: ("" if row.get(k) is None else row[k]) for k in METRIC_COLUMNS})


def write_curves(metrics_csv, png_path) -> None:
    """Loss terms (weighted, log scale) and validation figures against the step."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return

    def col(name):
        xs, ys = [], []
        for r in rows:
            if r.get(name) not in (None, ""):
                xs.append(int(r["step"]))
                ys.append(float(r[name]))
        return xs, ys

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name in ("loss", "landmark", "prior", "symmetry", "siamese"):
        x, y = col(name)
        if x and any(v > 0 for v in y):
            axes[0].semilogy(x, y, label=name)
    axes[0].set_title("training loss terms (unweighted; loss = weighted sum)")
    axes[0].set_xlabel("step")
    axes[0].legend(fontsize=8)
    for name, ax in (("val_landmark_px", axes[1]), ("val_yaw_deg", axes[2]),
                     ("val_pitch_deg", axes[2]), ("val_roll_deg", axes[2])):
        x, y = col(name)
        if x:
            ax.plot(x, y, "o-", ms=3, label=name)
    x, y = col("val_nme")
    if x:
        ax2 = axes[1].twinx()
        ax2.plot(x, [100 * v for v in y], "s--", ms=3, color="tab:red", label="val NME %")
        ax2.set_ylabel("NME (%)")
        ax2.legend(loc="upper center", fontsize=8)
    axes[1].set_title("validation landmark error (px)")
    axes[2].set_title("validation pose error (deg, mean abs)")
    for ax in axes[1:]:
        ax.set_xlabel("step")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path + ".tmp.png", dpi=90)
    plt.close(fig)
    os.replace(png_path + ".tmp.png", png_path)
