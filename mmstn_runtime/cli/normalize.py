"""``mmstn normalize`` and ``mmstn average``: photos to normalised textures, and their
mask-weighted mean (:mod:`~mmstn_runtime.learning.normalize`)."""
from __future__ import annotations

import os

import click

from mmstn_runtime.cli.detection import detection_options, detector_factory
from mmstn_runtime.cli.common import (_fail, _load_checkpoint, _texture_stn,
                                      _one_line_os_errors, _threads, checkpoint_option,
                                      model_option, jaw_option, threads_option, device_option,
                                      batch_option, texture_size_option, flip_average_option,
                                      margin_option)


crop_option = click.option(
    "--crop", default="auto", show_default=True, type=click.Choice(["auto", "detect", "landmarks", "none"]),
    help="auto: from STEM.pts beside the photo when present, else every detected face (the "
         "extra mmstn[detect]); detect: always detect; none: the whole photo.")


@click.command("normalize")
@checkpoint_option
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created): per face STEM_k_texture.png, _mask.png, .json; "
                   "contact_sheet.png.")
@batch_option
@crop_option
@margin_option
@texture_size_option
@click.option("--overlays/--no-overlays", default=True, show_default=True,
              help="Write STEM_overlay.png per face (the model's grid and landmarks on the photo).")
@click.option("--strict", is_flag=True, help="Fail on a photo that is unreadable or has no face.")
@detection_options
@jaw_option
@flip_average_option
@model_option
@threads_option
@device_option
@_one_line_os_errors
def normalize_cmd(checkpoint, inputs, out_dir, batch_size, crop, margin, texture_size, overlays,
                  strict, min_score, verify, upsample, jaw, flip_average, model_path, threads,
                  device):
    """Pose-normalised textures of photos: per face STEM_texture.png, STEM_mask.png,
    STEM.json (theta, landmarks) and a contact_sheet.png. Detected faces are STEM_0,
    STEM_1, ... (largest first), cropped from their 68 points as the localiser was trained.

    Detection uses dlib and its 68-point model (face-recognition-models, trained on 300-W),
    which is not for commercial use (davisking/dlib-models terms).

    Example: mmstn normalize --checkpoint runs/synthetic/checkpoint.pt photos/ --out norm/
    """
    from mmstn_runtime.learning.normalize import collect_images, normalize_photos

    _threads(threads)
    stn, localiser, cfg = _load_checkpoint(checkpoint, model_path, jaw, device, flip_average)
    paths = collect_images(inputs)
    if not paths:
        raise click.ClickException("no images found in " + ", ".join(inputs))
    try:
        res, problems = normalize_photos(stn, localiser, cfg, paths, out_dir, batch_size, crop,
                                         margin, strict, progress=True,
                                         detector=detector_factory(upsample, min_score, verify),
                                         texture_stn=_texture_stn(stn, cfg, texture_size),
                                         overlays=overlays)
    except ValueError as e:
        raise _fail(e) from None
    for _, problem in problems:
        click.echo(f"skipped {problem}", err=True)
    n_photos = len({r["path"] for r in res})
    click.echo(f"normalised {len(res)} face(s) of {n_photos} image(s) to {out_dir}"
               + (f"; skipped {len(problems)} (unreadable or no face)" if problems else ""))


@click.command("average")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--checkpoint", default=None, type=click.Path(exists=True, dir_okay=False),
              help="The localiser that normalises photos among INPUTS (default: the shipped "
                   "one, trained on 300-W).")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Average texture PNG (a STEM_coverage.png is written beside it).")
@batch_option
@crop_option
@detection_options
@flip_average_option
@model_option
@threads_option
@device_option
@_one_line_os_errors
def average_cmd(inputs, checkpoint, out_path, batch_size, crop, min_score, verify, upsample,
                flip_average, model_path, threads, device):
    """Mask-weighted mean of the normalised textures of many photos of one person
    (the paper's Figure 4). INPUTS are `mmstn normalize` output folders (their
    STEM_texture.png and STEM_mask.png) or photos and folders of photos, normalised here.

    Example: mmstn average person/ --out mean.png
    """
    from mmstn_runtime.io import save_image
    from mmstn_runtime.learning.normalize import average_textures, collect_images, normalize_images, read_normalized

    _threads(threads)
    loaded = (_load_checkpoint(checkpoint, model_path, None, device, flip_average)
              if checkpoint else None)
    textures, masks, photos = [], [], []
    for d in inputs:
        try:  # a damaged STEM_texture.png / STEM_mask.png: one line naming it
            t, m = read_normalized(d) if os.path.isdir(d) else ([], [])
        except ValueError as e:
            raise _fail(e) from None
        if t:  # a normalize output folder
            textures += t
            masks += m
        else:
            photos.append(d)
    paths = collect_images(photos)
    if photos and not paths:
        raise click.ClickException(f"{', '.join(photos)}: no photos and no `mmstn normalize` "
                                   f"textures (STEM_texture.png) to average")
    if paths:
        stn, localiser, cfg = loaded or _load_checkpoint(checkpoint, model_path, None, device,
                                                         flip_average)
        try:
            res = normalize_images(stn, localiser, cfg, paths, None, batch_size, crop,
                                   detector=detector_factory(upsample, min_score, verify))
        except ValueError as e:
            raise _fail(e) from None
        textures += [r["texture"] for r in res]
        masks += [r["mask"] for r in res]
    if not textures:
        raise click.ClickException(f"no face found in the {len(paths)} photo(s) of "
                                   f"{', '.join(photos)}: nothing to average")
    try:
        mean, coverage = average_textures(textures, masks)
    except ValueError as e:
        raise _fail(e) from None
    d = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(d, exist_ok=True)
    save_image(out_path, mean)
    stem = os.path.splitext(out_path)[0]
    save_image(stem + "_coverage.png", coverage / coverage.max().clamp_min(1))
    click.echo(f"averaged {len(textures)} texture(s) into {out_path}")


