"""Command line: ``mmstn fit MODEL --image IMG --landmarks PTS ... --out DIR``.

A thin layer: parse, call the library, turn library errors into one-line
``click.ClickException`` messages ("Error: ...", exit 1).
"""
from __future__ import annotations

import json
import math
import os

import click
import numpy as np
import torch

from mmstn_runtime.atomic import atomic_path

__all__ = ["main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main():
    """mmstn: the 3D morphable model spatial transformer (torch runtime).

    Example: mmstn fit build/model.h5 --image face.png --landmarks face.pts --out out/
    """


def _load_model(path):
    from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
    try:
        return GeometryImageModel.from_file(path, dtype=torch.float64)
    except ModelFormatError as e:
        raise click.ClickException(str(e)) from None


@main.command("fit")
@click.argument("model_path", metavar="MODEL", type=click.Path(exists=True, dir_okay=False))
@click.option("--image", "images", multiple=True, required=True,
              type=click.Path(exists=True, dir_okay=False), help="Photo (repeatable).")
@click.option("--landmarks", "landmark_files", multiple=True, required=True,
              type=click.Path(exists=True, dir_okay=False),
              help="iBUG .pts file for the --image at the same position (repeatable).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created).")
@click.option("--landmark-set", default="ibug68", show_default=True,
              type=click.Choice(["ibug68", "aflw21"]), help="Landmark set of the .pts files.")
@click.option("--visibility", default="normals", show_default=True,
              type=click.Choice(["normals", "zbuffer", "none"]), help="Mask of the texture.")
@click.option("--contour/--no-contour", default=True, show_default=True,
              help="Fit the jaw points on the model's contour curves (when it has them).")
def fit_cmd(model_path, images, landmark_files, out_dir, landmark_set, visibility, contour):
    """Fit pose and shape to landmarks; write theta, errors, texture, mask and overlay.

    All images are fitted as one batch. Per image STEM: STEM.json, STEM_texture.png,
    STEM_mask.png, STEM_overlay.png.

    Example: mmstn fit build/model.h5 --image a.png --landmarks a.pts --out fits/
    """
    from mmstn_runtime.fitting.fit import fit_landmarks
    from mmstn_runtime.io import load_image, read_pts

    if len(images) != len(landmark_files):
        raise click.ClickException(f"got {len(images)} --image but {len(landmark_files)} "
                                   f"--landmarks; give one .pts file per image")
    stems = [os.path.splitext(os.path.basename(p))[0] for p in images]
    if len(set(stems)) != len(stems):
        raise click.ClickException("two images share the file stem "
                                   f"{next(s for s in stems if stems.count(s) > 1)!r}")
    model = _load_model(model_path)
    if landmark_set not in model.landmark_sets:
        raise click.ClickException(f"{model_path}: has no landmark set {landmark_set!r} "
                                   f"(it has: {', '.join(model.landmark_sets) or 'none'})")
    uv, available = model.landmarks(landmark_set)
    L = uv.shape[0]
    pts, photos = [], []
    for img_path, pts_path in zip(images, landmark_files):
        try:
            p = read_pts(pts_path)
        except (ValueError, OSError) as e:
            raise click.ClickException(str(e)) from None
        if p.shape[0] != L:
            raise click.ClickException(f"{pts_path}: has {p.shape[0]} points, landmark set "
                                       f"{landmark_set!r} has {L}")
        if not np.isfinite(p).all():
            raise click.ClickException(f"{pts_path}: contains NaN or inf coordinates")
        try:
            photos.append(load_image(img_path))
        except ValueError as e:
            raise click.ClickException(str(e)) from None
        pts.append(p)
    lms = torch.tensor(np.stack(pts), dtype=torch.float64)
    try:
        result = fit_landmarks(model, lms, landmark_set=landmark_set, contour=contour)
    except ValueError as e:
        raise click.ClickException(f"fit: {e}") from None
    try:
        _write_fits(out_dir, stems, images, landmark_files, model_path, model, landmark_set,
                    visibility, photos, pts, result)
    except OSError as e:
        raise click.ClickException(f"{e.filename or out_dir}: {e.strerror or e}") from None
    click.echo(f"fitted {len(stems)} image(s) to {out_dir}: mean landmark error "
               + ", ".join(f"{s} {float(e):.2f} px" for s, e in zip(stems, result.mean_error)))


def _write_fits(out_dir, stems, images, landmark_files, model_path, model, landmark_set,
                visibility, photos, pts, result) -> None:
    """Per image: <stem>.json, _texture.png, _mask.png, _overlay.png (each written atomically)."""
    from mmstn_runtime.io import save_image
    from mmstn_runtime.core.stn import MorphableSTN

    os.makedirs(out_dir, exist_ok=True)
    stn = MorphableSTN(model, landmark_set=landmark_set, visibility=visibility)
    D = model.n_basis
    for i, stem in enumerate(stems):
        th = result.theta[i:i + 1]
        with torch.no_grad():
            out = stn(photos[i].double(), th)
        save_image(os.path.join(out_dir, f"{stem}_texture.png"), out.texture[0])
        save_image(os.path.join(out_dir, f"{stem}_mask.png"), out.mask[0])
        t = th[0].tolist()
        per_point = [None if math.isnan(e) else e for e in result.per_point[i].tolist()]
        doc = {
            "image": os.path.abspath(images[i]), "landmarks": os.path.abspath(landmark_files[i]),
            "model": os.path.abspath(model_path), "landmark_set": landmark_set,
            "theta": {"r": t[0:3], "t": t[3:5], "log_s": t[5], "alpha": t[6:6 + D]},
            "landmark_error_px": {"mean": float(result.mean_error[i]),
                                  "rmse": float(result.rmse[i]), "per_point": per_point},
            "n_landmarks_used": int(result.usable[i].sum()),
            "objective": float(result.cost[i]),
        }
        with atomic_path(os.path.join(out_dir, f"{stem}.json")) as temporary:
            temporary.write_text(json.dumps(doc, indent=2), encoding="utf-8")
        _overlay(os.path.join(out_dir, f"{stem}_overlay.png"), photos[i][0], out.points[0],
                 model.valid, pts[i], out.landmarks[0].numpy(), result.usable[i].numpy())


def _overlay(path, photo, points, valid, given, fitted, usable, max_lines: int = 24):
    """Photo, the projected grid (every k-th row and column), given (o) vs fitted (x) landmarks."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = photo.permute(1, 2, 0).numpy()
    H, W = img.shape[:2]
    P = points.detach().numpy()  # (H', W', 2)
    V = valid.cpu().numpy() > 0
    step = max(1, int(math.ceil(max(P.shape[:2]) / max_lines)))
    fig = plt.figure(figsize=(W / 100.0, H / 100.0), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(img.squeeze() if img.shape[2] == 1 else img, cmap="gray")
    for r in list(range(0, P.shape[0], step)) + [P.shape[0] - 1]:
        row = np.where(V[r][:, None], P[r], np.nan)
        ax.plot(row[:, 0], row[:, 1], "-", color="cyan", lw=0.5, alpha=0.7)
    for c in list(range(0, P.shape[1], step)) + [P.shape[1] - 1]:
        col = np.where(V[:, c][:, None], P[:, c], np.nan)
        ax.plot(col[:, 0], col[:, 1], "-", color="cyan", lw=0.5, alpha=0.7)
    ax.plot(given[usable, 0], given[usable, 1], "o", ms=3, mfc="none", color="lime")
    ax.plot(fitted[usable, 0], fitted[usable, 1], "x", ms=3, color="red")
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.axis("off")
    with atomic_path(path) as temporary:
        fig.savefig(temporary, dpi=100, format="png")
    plt.close(fig)


def _register_training_commands() -> None:
    """synth, train, eval, normalize, average (mmstn_runtime.cli.train)."""
    from mmstn_runtime.cli.train import register

    register(main)


_register_training_commands()


if __name__ == "__main__":  # pragma: no cover
    main()
