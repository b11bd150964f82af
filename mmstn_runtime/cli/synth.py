"""``mmstn synth``: ray-cast synthetic faces with exact labels
(:mod:`~mmstn_runtime.learning.synth`)."""
from __future__ import annotations


import click

from mmstn_runtime.cli.common import _fail, _load_model, _one_line_os_errors


@click.command("synth")
@click.argument("model_path", metavar="MODEL", type=click.Path(exists=True, dir_okay=False))
@click.option("-n", "n", default=1000, show_default=True, type=click.IntRange(min=1),
              help="Number of renders.")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (images/ + labels.h5).")
@click.option("--seed", default=0, show_default=True, help="Render i uses rng([seed, i]).")
@click.option("--size", default=128, show_default=True, type=click.IntRange(min=8, max=1024),
              help="Image side in pixels.")
@click.option("--vis-size", default=0, show_default=True, type=click.IntRange(min=0, max=1024),
              help="Grid side of the stored uv visibility (0 = the model grid).")
@click.option("--render-size", default=0, show_default=True, type=click.IntRange(min=0, max=1024),
              help="Grid side of the ray-cast mesh (0 = the model grid; smaller is faster).")
@click.option("--max-yaw", default=75.0, show_default=True, help="Yaw range ± (degrees).")
@click.option("--max-pitch", default=30.0, show_default=True, help="Pitch range ± (degrees).")
@click.option("--max-roll", default=20.0, show_default=True, help="Roll range ± (degrees).")
@click.option("--photo-textures", type=click.Path(exists=True, file_okay=False), default=None,
              help="An `mmstn fit` output folder: textures extracted from real photos.")
@click.option("--photo-fraction", default=0.5, show_default=True, type=click.FloatRange(0, 1),
              help="Share of renders wearing a photo texture (with --photo-textures).")
@click.option("--contour/--no-contour", default=True, show_default=True,
              help="Label the jaw by the model's marching contour (a model with jaw curves); "
                   "--no-contour labels only the fixed points, as before the contour existed.")
@click.option("--overwrite", is_flag=True,
              help="Replace a non-empty output folder (default: refused). The renders go to a "
                   "hidden sibling folder first, renamed into place when all are done.")
@click.option("--progress/--no-progress", default=True, help="tqdm progress bar.")
@_one_line_os_errors
def synth_cmd(model_path, n, out_dir, seed, size, vis_size, render_size, max_yaw, max_pitch,
              max_roll, photo_textures, photo_fraction, contour, overwrite, progress):
    """Render synthetic faces of MODEL by ray casting, with exact labels.

    Random identity/expression alpha ~ N(0, I), pose, scale, translation, procedural symmetric
    skin textures (and, with --photo-textures, textures extracted from real photos by
    `mmstn fit`) and backgrounds; stores theta, 2D landmarks with visibility and the exact
    visibility of the grid in (u, v). Deterministic for a seed.

    Example: mmstn synth build/model.h5 -n 5000 -o data/synth/train --seed 0
    """
    from mmstn_runtime.learning.synth import SynthSettings, synthesize

    model = _load_model(model_path)
    st = SynthSettings(size=size, vis_size=vis_size or None, render_size=render_size or None,
                       max_yaw=max_yaw, max_pitch=max_pitch, max_roll=max_roll,
                       photo_fraction=photo_fraction if photo_textures else 0.0, contour=contour)
    try:
        info = synthesize(model, n, out_dir, seed=seed, settings=st, progress=progress,
                          photo_textures=photo_textures, overwrite=overwrite)
    except ValueError as e:
        raise _fail(e) from None
    click.echo(f"rendered {info['n']} faces to {out_dir} in {info['seconds']:.1f} s "
               f"({info['per_image_ms']:.1f} ms each, {size} px)")


