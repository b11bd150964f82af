"""``mmstn profile``: large-pose training faces from annotated ones (learning/profile.py)."""
from __future__ import annotations

import os

import click

__all__ = ["profile_cmd"]


@click.command("profile")
@click.argument("model_path", metavar="MODEL", type=click.Path(exists=True, dir_okay=False))
@click.argument("dataset", type=click.Path(exists=True))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created; refused when it holds a labels.h5, unless --overwrite).")
@click.option("--views", default=4, show_default=True, type=click.IntRange(min=1),
              help="New views per face; view k's |yaw| comes from bin k of --yaw-bins (cycled).")
@click.option("--yaw-bins", default="15:40,40:65,65:90,15:90", show_default=True,
              help="Target |yaw| ranges in degrees, LO:HI separated by commas.")
@click.option("--max-pitch-change", default=10.0, show_default=True, type=click.FloatRange(0, 45),
              help="Pitch change U(±this), degrees.")
@click.option("--render-size", default=112, show_default=True, type=click.IntRange(min=8),
              help="Grid side of the rendered mesh (the training grid of configs/300w.toml).")
@click.option("--seed", default=0, show_default=True, help="Face i draws from rng([seed, i]).")
@click.option("--limit", default=0, show_default=True, type=click.IntRange(min=0),
              help="Profile only the first N faces (0 = all).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Processes (the output does not depend on it).")
@click.option("--overwrite", is_flag=True, help="Replace the profiles of an earlier run in OUT.")
@click.option("--progress/--no-progress", default=True, help="tqdm progress bars.")
def profile_cmd(model_path, dataset, out_dir, views, yaw_bins, max_pitch_change, render_size,
                seed, limit, workers, overwrite, progress):
    """Turn the annotated faces of DATASET (an iBUG-68 folder such as the 300-W training set)
    out of plane, the way 3DDFA made 300W-LP from 300-W: fit MODEL to each face, rotate the
    fitted head to new yaws (and pitches), render the photo's own texture on it (hidden texels
    from their mirror) and warp the background with the face's outline.

    Writes images/NNNNNN.jpg, pts/contour/ and pts/3d/ (the 68 points in each jaw convention),
    labels.h5 (theta, pose, both conventions, the source image of each view) and
    contact_sheet.png. `mmstn train --data DATASET --data OUT` trains on both (a profiled face
    goes with its source photo's side of the validation split, to training only).

    The faces made from 300-W are for research use only, like 300-W.

    Example: mmstn profile build/model-10-6.h5 ../shared/data/300w/trainset -o data/300w-lp
    """
    from mmstn_runtime.cli.main import _load_model
    from mmstn_runtime.learning.data.readers import DatasetError, open_records
    from mmstn_runtime.learning.profile import ProfileSettings, write_profiles

    try:
        bins = tuple(tuple(float(v) for v in b.split(":")) for b in yaw_bins.split(","))
        if not bins or any(len(b) != 2 or not 0 <= b[0] <= b[1] <= 90 for b in bins):
            raise ValueError
    except ValueError:
        raise click.BadParameter(f"{yaw_bins!r}: expected LO:HI[,LO:HI...] with 0 <= LO <= HI <= 90",
                                 param_hint="--yaw-bins") from None
    if os.path.exists(os.path.join(out_dir, "labels.h5")) and not overwrite:
        raise click.ClickException(f"{out_dir}: holds profiles already (labels.h5); give "
                                   f"--overwrite to replace them, or another --out")
    model = _load_model(model_path)
    try:
        kind, records = open_records(dataset, "auto")
    except DatasetError as e:
        raise click.ClickException(str(e)) from None
    if kind != "ibug":
        raise click.ClickException(f"{dataset}: not an iBUG-68 folder (found {kind} data)")
    if limit:
        records = records[:limit]
    settings = ProfileSettings(views=views, yaw_bins=bins, max_pitch_change=max_pitch_change,
                               render_size=render_size)
    try:
        info = write_profiles(model, records, out_dir, seed=seed, settings=settings,
                              progress=progress, workers=workers)
    except ValueError as e:
        raise click.ClickException(str(e).splitlines()[0]) from None
    click.echo(f"profiled {info['faces']} faces into {info['views']} views in {info['seconds']:.0f} s "
               f"({info['per_view_ms']:.0f} ms a view; median fit error {info['fit_error_px_median']:.2f} px): "
               f"{out_dir}/labels.h5, contact_sheet.png")
