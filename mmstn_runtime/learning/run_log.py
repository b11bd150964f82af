"""The run's log: ``metrics.csv`` rows and the curve PNG."""
from __future__ import annotations

import csv
import io
import os

from mmstn_format.atomic import write_text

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

    poses = [name for name in ("val_yaw_deg", "val_pitch_deg", "val_roll_deg") if col(name)[0]]
    # the pose panel only where validation has pose labels (synthetic renders; not real photos)
    fig, axes = plt.subplots(1, 3 if poses else 2, figsize=(15 if poses else 10, 4))
    for name in ("loss", "landmark", "prior", "symmetry", "siamese"):
        x, y = col(name)
        if x and any(v > 0 for v in y):
            axes[0].semilogy(x, y, label=name)
    axes[0].set_title("training loss terms (unweighted; loss = weighted sum)")
    for name, ax in [("val_landmark_px", axes[1])] + [(n, axes[2]) for n in poses]:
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
    if poses:
        axes[2].set_title("validation pose error (deg, mean abs)")
    for ax in axes:
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:  # (an empty legend warns)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path + ".tmp.png", dpi=90)
    plt.close(fig)
    os.replace(png_path + ".tmp.png", png_path)


def write_texture_sheet(stn, localiser, loader, png_path, n: int = 16, columns: int = 8) -> int:
    """``png_path``: the first ``n`` validation crops over their normalised textures (the
    localiser's theta, the STN's texture, masked), ``columns`` a row; returns the count."""
    import numpy as np
    import torch
    from PIL import Image

    from mmstn_format.atomic import save_pil

    crops, textures = [], []
    device = next(localiser.parameters()).device
    was_training = localiser.training
    localiser.eval()
    with torch.no_grad():
        for batch in loader:
            images = batch["images"].to(device)
            out = stn(images, localiser(images))
            crops.append(images.cpu())
            textures.append((out.texture * out.mask).cpu())
            if sum(len(c) for c in crops) >= n:
                break
    localiser.train(was_training)
    if not crops:
        return 0
    crops, textures = torch.cat(crops)[:n], torch.cat(textures)[:n]
    cell = 96
    to_pil = lambda x: Image.fromarray((x.clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5)  # noqa: E731
                                       .astype(np.uint8)).resize((cell, cell), Image.BILINEAR)
    cols = min(columns, len(crops))
    rows = -(-len(crops) // cols)
    sheet = Image.new("RGB", (cols * cell, rows * 2 * cell), (255, 255, 255))
    for i, (c, t) in enumerate(zip(crops, textures)):
        x, y = (i % cols) * cell, (i // cols) * 2 * cell
        sheet.paste(to_pil(c), (x, y))
        sheet.paste(to_pil(t), (x, y + cell))
    save_pil(sheet, png_path)
    return len(crops)
