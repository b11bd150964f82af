"""Command line for learning and using the localiser: ``synth``, ``train``, ``eval``,
``normalize``, ``average``.

``from mmstn_runtime.cli.train import register; register(main_group)`` adds the commands to
the ``mmstn`` group; ``python -m mmstn_runtime.cli.train`` (or ``torchrun ... -m
mmstn_runtime.cli.train train ...``) runs them standalone. A thin layer over
:mod:`~mmstn_runtime.learning.synth`, :mod:`~mmstn_runtime.learning.train`, :mod:`~mmstn_runtime.learning.evaluate` and
:mod:`~mmstn_runtime.learning.normalize`: library errors become ``Error: ...`` lines (exit 1).
"""
from __future__ import annotations

import json
import logging
import os

import click
import numpy as np

from mmstn_format.atomic import write_text
from mmstn_runtime.cli.detection import detection_options, detector_factory
from mmstn_runtime.core.model import JAW_CONVENTIONS

__all__ = ["register", "cli", "COMMANDS"]


def _fail(e) -> click.ClickException:
    return click.ClickException(str(e).splitlines()[0] if str(e) else type(e).__name__)


def _load_model(path):
    import torch

    from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
    try:
        return GeometryImageModel.from_file(path, dtype=torch.float32)
    except ModelFormatError as e:
        raise _fail(e) from None


def _resolve_checkpoint(checkpoint):
    """``checkpoint``, else the localiser shipped in weights/ (trained on 300-W, research use)."""
    if checkpoint is not None:
        return checkpoint
    from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS, default_weights

    found = default_weights()
    if found is None:
        raise click.UsageError(f"no --checkpoint given and no shipped localiser at {DEFAULT_WEIGHTS}")
    shown = os.path.relpath(found)
    shown = found if shown.startswith("..") else shown
    terms = os.path.join(os.path.dirname(found), "README.md")
    click.echo(f"using the shipped localiser {shown} (trained on 300-W: research use only, "
               f"{terms})", err=True)
    return found


def _load_checkpoint(checkpoint, model_path, jaw=None, device="cpu", flip_average=False):
    """``(stn, localiser, cfg)`` of ``checkpoint`` (default: the shipped file) or a one-line
    error; ``flip_average``: the localiser wrapped in learning/flip_average.FlipAveraged."""
    import pickle

    import torch

    checkpoint = _resolve_checkpoint(checkpoint)
    if device == "cuda" and not torch.cuda.is_available():
        raise click.ClickException("--device cuda: no CUDA device is available (torch "
                                   f"{torch.__version__})")
    from mmstn_runtime.core.model import ModelFormatError
    from mmstn_runtime.learning.checkpoint import CheckpointError, load_for_inference
    try:
        stn, localiser, cfg = load_for_inference(checkpoint, model_path, device=device, jaw=jaw)
    except (ModelFormatError, CheckpointError) as e:
        raise _fail(e) from None
    except (ValueError, OSError, KeyError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise click.ClickException(f"{checkpoint}: not a readable mmstn checkpoint ({type(e).__name__}: {text})") from None
    if flip_average:
        from mmstn_runtime.learning.flip_average import FlipAveraged
        try:
            localiser = FlipAveraged(localiser, stn.model)
        except ValueError as e:  # a model whose geometry image is not mirror-symmetric
            raise click.ClickException(f"--flip-average: {e}") from None
    return stn, localiser, cfg


def _texture_stn(stn, cfg, size: int):
    """The STN that writes ``size`` x ``size`` textures: ``stn`` when its grid is that size,
    else the same model file resampled (``--texture-size``)."""
    from mmstn_runtime.core.stn import MorphableSTN
    from mmstn_runtime.learning.data.resample import resample_model

    if (stn.model.height, stn.model.width) == (size, size):
        return stn
    model = resample_model(_load_model(cfg["model"]["path"]), size).to(stn.model.mean.device)
    return MorphableSTN(model, landmark_set=stn.landmark_set, visibility=cfg["model"]["visibility"],
                        jaw=stn.jaw)


def _one_line_os_errors(command):
    """A filesystem error (read-only or missing folder, disk full) in ``command`` becomes
    ``Error: <file>: <reason>`` instead of a traceback."""
    import functools

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except OSError as e:
            where = e.filename or "output"
            raise click.ClickException(f"{where}: {e.strerror or e}") from None

    return run


def _threads(n):
    import torch
    if n:
        torch.set_num_threads(n)


checkpoint_option = click.option("--checkpoint", "checkpoint", default=None,
                                 type=click.Path(exists=True, dir_okay=False),
                                 help="checkpoint.pt of `mmstn train` (default: the localiser "
                                      "shipped in weights/, trained on 300-W).")
model_option = click.option("--model", "model_path", default=None,
                            type=click.Path(exists=True, dir_okay=False),
                            help="Model file (default: the one in the checkpoint's config).")
jaw_option = click.option(
    "--jaw", default=None, type=click.Choice(JAW_CONVENTIONS),
    help="Jaw convention of the landmarks: contour = the visible silhouette (300-W), 3d = fixed "
         "3D points, hidden or not (AFLW2000-3D, 300W-LP). Default: the config's model.jaw (contour).")
threads_option = click.option("--threads", default=0, show_default=True, type=click.IntRange(min=0, max=256),
                              help="torch CPU threads (0 = torch's default).")
device_option = click.option("--device", default="cpu", show_default=True,
                             type=click.Choice(["cpu", "cuda"]),
                             help="Where the localiser and the STN run.")
batch_option = click.option("--batch-size", default=16, show_default=True, type=click.IntRange(min=1),
                            help="Faces per localiser batch.")
texture_size_option = click.option(
    "--texture-size", default=224, show_default=True, type=click.IntRange(min=8, max=1024),
    help="Side of the written textures and masks, px (the model's geometry image resampled to "
         "it; the same option as `mmstn fit`).")
flip_average_option = click.option(
    "--flip-average", is_flag=True,
    help="Test-time flip averaging: the localiser also sees each crop mirrored, and the two "
         "thetas are averaged (the mirrored one mapped back) into one; twice the localiser's "
         "cost, the STN's once (docs/training.md, \"Large poses\").")
margin_option = click.option("--margin", default=None, type=float,
                             help="Crop side / extent of the face's landmarks (default: the "
                                  "localiser's training config, data.margin).")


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


@click.command("train")
@click.argument("config", type=click.Path(exists=True, dir_okay=False))
@click.option("--data", "data", required=True, multiple=True, type=click.Path(exists=True),
              help="Dataset: folder (synthetic, profiled, iBUG, unlabelled; with train/ and val/ "
                   "inside, or split by data.val_fraction) or an AFLW .sqlite file. Repeatable: "
                   "the datasets are joined and split by photo together (profiled faces go "
                   "with their source photo, to training only).")
@click.option("--val", "val", default=None, type=click.Path(exists=True),
              help="Validation dataset (default: see --data).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Run folder: checkpoint.pt, metrics.csv, curves.png.")
@click.option("--max-steps", default=0, show_default=True, type=click.IntRange(min=0),
              help="Stop after N steps (0 = config).")
@click.option("--resume", is_flag=True, help="Continue from RUN_DIR/checkpoint.pt exactly.")
@click.option("--overwrite", is_flag=True,
              help="Start afresh in a non-empty run folder (removes its checkpoint, metrics, "
                   "curves and TensorBoard log).")
@click.option("--strict", is_flag=True, help="Fail on an unreadable image instead of skipping it.")
@click.option("--progress/--no-progress", default=None, help="tqdm progress bar (default: config).")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override one config value (repeatable), checked like the file: "
                   "--set optim.lr=1e-3 --set run.max_minutes=3.")
@jaw_option
@_one_line_os_errors
def train_cmd(config, data, val, out_dir, max_steps, resume, overwrite, strict, progress,
              overrides, jaw):
    """Train the localiser with the paper's losses (landmark, prior, Siamese, symmetry).

    Runs on one process, or on N with torchrun (gloo on CPU, NCCL on GPU):
    torchrun --nproc_per_node=2 -m mmstn_runtime.cli.train train CONFIG ...

    A run folder that already holds files is refused unless --resume or --overwrite is given.

    Example: mmstn train configs/synthetic.toml --data data/synth --out runs/synthetic

    Example: mmstn train configs/quick.toml --data ../shared/data/300w/trainset --out runs/quick
    --set run.max_minutes=2
    """
    from mmstn_runtime.learning.data.readers import DatasetError
    from mmstn_runtime.core.model import ModelFormatError
    from mmstn_runtime.learning.config import ConfigError, load_config
    from mmstn_runtime.learning.distributed import DistributedStartError
    from mmstn_runtime.learning.train import main

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(config, overrides)
        if strict:
            cfg["data"]["strict"] = True
        if jaw is not None:
            cfg["model"]["jaw"] = jaw
        data = data[0] if len(data) == 1 else list(data)
        result = main(cfg, data, out_dir, max_steps=max_steps or None, resume=resume, val=val,
                      progress=progress, overwrite=overwrite)
    except (ConfigError, DatasetError, ModelFormatError, ImportError, KeyError) as e:
        raise _fail(e) from None
    except (ValueError, DistributedStartError) as e:
        raise _fail(e) from None
    if result["rank"] == 0:
        v = result["val"]
        figs = ", ".join(f"{k} {v[k]:.4g}" for k in ("landmark_px", "yaw_deg") if k in v)
        if "nme" in v:
            figs += f"{', ' if figs else ''}NME {100 * v['nme']:.2f} %"
        click.echo(f"trained to step {result['step']} in {result['wall_s']:.0f} s"
                   + (f" (stopped by run.max_minutes = {cfg['run']['max_minutes']:g} before "
                      f"step {result['max_steps']})" if result.get("stopped_by_budget") else "")
                   + (f"; validation: {figs}" if figs else "")
                   + (f"; skipped {result['skipped']} unreadable image(s)" if result["skipped"] else ""))


@click.command("eval")
@click.option("--checkpoint", "checkpoint", default=None,
              type=click.Path(exists=True, dir_okay=False),
              help="checkpoint.pt of `mmstn train` (or give --predictions).")
@click.option("--predictions", "predictions", default=None,
              type=click.Path(exists=True, file_okay=False),
              help="Score this folder of .pts predictions (image pixels, iBUG order) instead "
                   "of running a checkpoint.")
@click.argument("dataset", type=click.Path(exists=True))
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Folder for metrics.json, per_landmark.csv, ced.png and predictions/ "
                   "(default: next to the checkpoint, or to the predictions, eval-DATASET).")
@click.option("--kind", default="auto", show_default=True,
              type=click.Choice(["auto", "ibug", "aflw", "unlabelled", "synthetic"]),
              help="Dataset layout (auto: from the folder's files).")
@click.option("--crop", default=None, type=click.Choice(["auto", "rect", "landmarks", "none"]),
              help="Face crop (default: the training config's).")
@margin_option
@batch_option
@click.option("--label", default=None, help="Name of the curve in ced.png (default: DATASET).")
@jaw_option
@flip_average_option
@model_option
@threads_option
@device_option
@_one_line_os_errors
def eval_cmd(checkpoint, predictions, dataset, out_dir, kind, crop, margin, batch_size, label,
             jaw, flip_average, model_path, threads, device):
    """Landmark error (mean, median, per landmark), NME and a CED curve of a checkpoint, or of
    a folder of predictions (--predictions).

    On iBUG-68 data also the 300-W figures: NME over the 68 and the 51 inner points by the
    outer-eye-corner distance, the inter-pupil distance and sqrt(w h) of the ground-truth box,
    failure rates at 8 % and 10 %, AUC of the CED up to 8 %, and predictions/<stem>.pts in the
    original image's pixels. On synthetic renders also yaw/pitch/roll, alpha and texture errors.

    Example: mmstn eval --checkpoint runs/300w/checkpoint.pt ../shared/data/300w/testset
    """
    from mmstn_runtime.learning.data.readers import DatasetError

    if checkpoint is not None and predictions is not None:
        raise click.UsageError("give --checkpoint or --predictions, not both")
    if flip_average and predictions is not None:
        raise click.UsageError("--flip-average runs a localiser: not with --predictions")
    if predictions is None:
        checkpoint = _resolve_checkpoint(checkpoint)
    name = os.path.basename(os.path.normpath(dataset))
    label = label or name
    if predictions is not None:
        from mmstn_runtime.learning.landmark_metrics import score_landmarks, summary_rows, write_landmark_report
        from mmstn_runtime.learning.predictions import ground_truth_records, read_predictions

        out_dir = out_dir or os.path.join(os.path.dirname(os.path.abspath(predictions)),
                                          "eval-" + name)
        try:
            recs = ground_truth_records(dataset)
            pred, stems = read_predictions(predictions, recs, dataset)
        except DatasetError as e:
            raise _fail(e) from None
        gt = np.stack([r.landmarks for r in recs])
        scores = score_landmarks(pred, gt)
        yaw_rows, yaw_figures = _yaw_figures(dataset, stems, scores, out_dir, label)
        extra = {"dataset": os.path.abspath(dataset), "predictions": os.path.abspath(predictions)}
        if yaw_figures is not None:
            extra["by_yaw_68_box"] = yaw_figures
        write_landmark_report(out_dir, scores, stems, label, extra=extra)
        _echo_rows([("faces", str(len(recs)))] + summary_rows(scores) + yaw_rows)
        click.echo(f"wrote {out_dir}/metrics.json, per_landmark.csv, ced.png")
        return
    _eval_checkpoint(checkpoint, dataset, out_dir, kind, crop, margin, batch_size, label,
                     model_path, threads, jaw, device, flip_average)


def _yaw_figures(dataset, stems, scores, out_dir, label):
    """With ``DATASET/yaw.json`` (AFLW2000-3D): ``(rows, figures)`` of the per-|yaw|-bin and
    balanced NME (68 points / sqrt(w h) of the box), and ``ced_yaw.png`` in ``out_dir``;
    else ``([], None)``."""
    from mmstn_runtime.learning.landmark_metrics import (read_yaw_file, write_yaw_ced_png,
                                                         yaw_bin_rows, yaw_bin_scores)

    try:
        yaw_of = read_yaw_file(dataset)
    except ValueError as e:
        raise _fail(e) from None
    if yaw_of is None:
        return [], None
    yaw = np.array([yaw_of.get(os.path.splitext(os.path.basename(s))[0], np.nan) for s in stems])
    nme = scores["per_face"]["68_box"]
    figures = yaw_bin_scores(nme, yaw)
    figures["n_without_yaw"] = int(np.isnan(yaw).sum())
    os.makedirs(out_dir, exist_ok=True)
    write_yaw_ced_png(os.path.join(out_dir, "ced_yaw.png"), nme, yaw, label)
    return yaw_bin_rows(figures), figures


def _echo_rows(rows):
    width = max(len(r[0]) for r in rows)
    for a, b in rows:
        click.echo(f"{a:<{width}}  {b}")


def _skipped_note(n_skipped: int, scored: bool) -> str:
    """`` (K unreadable skipped...)`` after the image count, or nothing when none was."""
    if not n_skipped:
        return ""
    return (f" ({n_skipped} unreadable skipped"
            + ("; their annotated faces count as failures)" if scored else ")"))


def _eval_checkpoint(checkpoint, dataset, out_dir, kind, crop, margin, batch_size, label,
                     model_path, threads, jaw=None, device="cpu", flip_average=False):
    import functools

    from torch.utils.data import DataLoader

    from mmstn_runtime.learning.data import FaceDataset, collate_with_flips, open_records
    from mmstn_runtime.learning.data.readers import DatasetError
    from mmstn_runtime.learning.evaluate import evaluate, write_ced_png
    from mmstn_runtime.learning.landmark_metrics import score_landmarks, summary_rows, write_landmark_report
    from mmstn_runtime.learning.predictions import check_one_file_per_face, write_predictions

    _threads(threads)
    stn, localiser, cfg = _load_checkpoint(checkpoint, model_path, jaw, device, flip_average)
    try:
        kind, recs = open_records(dataset, kind, None, cfg["model"]["landmark_set"], jaw=stn.jaw)
    except DatasetError as e:
        raise _fail(e) from None
    if not recs:
        raise click.ClickException(f"{dataset}: no images")
    scored = kind == "ibug" and stn.landmark_set == "ibug68"
    if scored:  # before the evaluation: two images of one face (y.png, y.jpg) are refused now
        try:
            check_one_file_per_face(recs, dataset)
        except DatasetError as e:
            raise _fail(e) from None
    ds = FaceDataset(recs, cfg["data"]["input_size"], crop or cfg["data"]["crop"],
                     cfg["data"]["margin"] if margin is None else margin,
                     n_landmarks=len(stn.model.landmarks(stn.landmark_set)[0]),
                     n_params=stn.model.n_params)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False,
                        collate_fn=functools.partial(collate_with_flips, scheme=ds.scheme,
                                                     flips=False))
    try:
        res = evaluate(stn, localiser, loader)
    except ValueError as e:
        raise _fail(e) from None
    s = res["summary"]
    for path in res["skipped"]:
        click.echo(f"skipped {path}: unreadable image", err=True)
    if not s["n_images"]:
        raise click.ClickException(f"{dataset}: none of its {len(res['skipped'])} image(s) "
                                   f"could be read (first: {res['skipped'][0]})")
    out_dir = out_dir or os.path.join(os.path.dirname(os.path.abspath(checkpoint)),
                                      "eval-" + os.path.basename(os.path.normpath(dataset)))
    os.makedirs(out_dir, exist_ok=True)
    names = stn.model.landmark_names(stn.landmark_set)
    extra = {"summary": s, "per_image": res["per_image"], "checkpoint": os.path.abspath(checkpoint),
             "dataset": os.path.abspath(dataset), "skipped": res["skipped"]}
    rows = [("images", f"{s['n_images']}" + _skipped_note(s["n_skipped"], scored))]
    for k, text in (("landmark_px", "landmark error (input px)"),
                    ("landmark_image_px", "landmark error (image px)"), ("nme", "NME (IOD)"),
                    ("yaw_deg", "yaw error (deg)"), ("pitch_deg", "pitch error (deg)"),
                    ("roll_deg", "roll error (deg)"), ("alpha", "alpha RMS error"),
                    ("texture", "texture RMS error")):
        if k in s:
            med = s.get(k + "_median")
            scale = 100.0 if k == "nme" else 1.0
            unit = " %" if k == "nme" else ""
            rows.append((text, f"mean {scale * s[k]:.3f}{unit}"
                         + (f", median {scale * med:.3f}{unit}" if med is not None else "")))
    # an unreadable image's faces: predicted nowhere (NaN), so an annotated one is a failure
    all_recs = (res["records"] or []) + (res["skipped_records"] or [])
    all_pred = np.concatenate([res["pred_image"],
                               np.full((len(res["skipped_records"] or []),) + res["pred_image"].shape[1:],
                                       np.nan)])
    annotated = [i for i, r in enumerate(all_recs)
                 if r.scheme == "ibug68" and r.confidence is not None and r.confidence.sum() > 0]
    if scored and annotated:
        names_all = write_predictions(os.path.join(out_dir, "predictions"), all_recs,
                                      all_pred, dataset)  # every face, annotated or not
        recs_a = [all_recs[i] for i in annotated]
        pred = all_pred[annotated]
        stems = [names_all[i] for i in annotated]
        gt = np.stack([np.where(r.confidence[:, None] > 0, r.landmarks, np.nan) for r in recs_a])
        scores = score_landmarks(pred, gt)
        yaw_rows, yaw_figures = _yaw_figures(dataset, stems, scores, out_dir, label)
        if yaw_figures is not None:
            extra["by_yaw_68_box"] = yaw_figures
        extra["jaw"] = stn.jaw
        write_landmark_report(out_dir, scores, stems, label, names, extra)
        rows += summary_rows(scores) + yaw_rows
        written = "metrics.json, per_landmark.csv, ced.png, predictions/"
    else:
        per = [f"{i},{n},{'' if not np.isfinite(e) else f'{e:.4f}'}"
               for i, (n, e) in enumerate(zip(names, res["per_landmark"]))]
        write_text(os.path.join(out_dir, "per_landmark.csv"),
                   "index,name,mean_error_px\n" + "\n".join(per) + "\n")
        write_text(os.path.join(out_dir, "metrics.json"),
                   json.dumps(extra, indent=2, default=float))
        nme = np.array([r["nme"] for r in res["per_image"]], dtype=float)
        write_ced_png(os.path.join(out_dir, "ced.png"), {label: nme})
        written = "metrics.json, per_landmark.csv, ced.png"
    _echo_rows(rows)
    worst = [(e, n) for n, e in zip(names, res["per_landmark"]) if np.isfinite(e)]
    if worst:
        worst.sort(reverse=True)
        click.echo("worst landmarks (input px): " + ", ".join(f"{n} {e:.2f}" for e, n in worst[:5]))
    click.echo(f"wrote {out_dir}/{written}")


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


@click.command("report")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("extra_dirs", nargs=-1, type=click.Path(exists=True, file_okay=False))
@_one_line_os_errors
def report_cmd(run_dir, extra_dirs):
    """Write RUN_DIR/report.html: one self-contained page (images inline) with the run's last
    validation, curves and config, and the metrics, CED and pictures of EXTRA_DIRS (the output
    folders of `mmstn eval` / `mmstn normalize` / bench/bench_300w.py).

    Example: mmstn report runs/300w runs/300w/eval-testset
    """
    from mmstn_runtime.learning.report import write_report

    try:
        click.echo(f"wrote {write_report(run_dir, extra_dirs)}")
    except ValueError as e:
        raise _fail(e) from None


COMMANDS = [synth_cmd, train_cmd, eval_cmd, normalize_cmd, average_cmd, report_cmd]


def register(group: click.Group) -> click.Group:
    """Add ``synth``, ``train``, ``eval``, ``normalize``, ``average`` and ``report`` to ``group``."""
    for cmd in COMMANDS:
        group.add_command(cmd)
    return group


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def cli():
    """mmstn training commands (standalone; the same commands are registered in `mmstn`)."""


register(cli)

if __name__ == "__main__":  # pragma: no cover
    cli()
