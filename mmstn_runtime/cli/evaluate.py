"""``mmstn eval``: a localiser (or a folder of predictions) scored on a labelled set
(:mod:`~mmstn_runtime.learning.evaluate`)."""
from __future__ import annotations

import json
import os

import click
import numpy as np

from mmstn_format.atomic import write_text
from mmstn_runtime.cli.common import (_fail, _resolve_checkpoint, _load_checkpoint,
                                      _one_line_os_errors, _threads, model_option, jaw_option,
                                      threads_option, device_option, batch_option,
                                      flip_average_option, margin_option)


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
    from mmstn_runtime.learning.data import open_records
    from mmstn_runtime.learning.data.readers import DatasetError
    from mmstn_runtime.learning.evaluate import evaluate
    from mmstn_runtime.learning.predictions import check_one_file_per_face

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
    loader = _eval_loader(stn, cfg, recs, crop, margin, batch_size)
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
    rows = _summary_rows(s, scored)
    # an unreadable image's faces: predicted nowhere (NaN), so an annotated one is a failure
    all_recs = (res["records"] or []) + (res["skipped_records"] or [])
    all_pred = np.concatenate([res["pred_image"],
                               np.full((len(res["skipped_records"] or []),) + res["pred_image"].shape[1:],
                                       np.nan)])
    annotated = [i for i, r in enumerate(all_recs)
                 if r.scheme == "ibug68" and r.confidence is not None and r.confidence.sum() > 0]
    if scored and annotated:
        extra["jaw"] = stn.jaw
        rows += _write_scored(out_dir, dataset, all_recs, all_pred, annotated, label, names, extra)
        written = "metrics.json, per_landmark.csv, ced.png, predictions/"
    else:
        _write_unscored(out_dir, names, res, extra, label)
        written = "metrics.json, per_landmark.csv, ced.png"
    _echo_rows(rows)
    worst = [(e, n) for n, e in zip(names, res["per_landmark"]) if np.isfinite(e)]
    if worst:
        worst.sort(reverse=True)
        click.echo("worst landmarks (input px): " + ", ".join(f"{n} {e:.2f}" for e, n in worst[:5]))
    click.echo(f"wrote {out_dir}/{written}")


def _eval_loader(stn, cfg, recs, crop, margin, batch_size):
    """The evaluation's DataLoader: the checkpoint's crop and input size, no flips."""
    import functools

    from torch.utils.data import DataLoader

    from mmstn_runtime.learning.data import FaceDataset, collate_with_flips

    ds = FaceDataset(recs, cfg["data"]["input_size"], crop or cfg["data"]["crop"],
                     cfg["data"]["margin"] if margin is None else margin,
                     n_landmarks=len(stn.model.landmarks(stn.landmark_set)[0]),
                     n_params=stn.model.n_params)
    return DataLoader(ds, batch_size=batch_size, shuffle=False,
                      collate_fn=functools.partial(collate_with_flips, scheme=ds.scheme,
                                                   flips=False))


def _summary_rows(s: dict, scored: bool) -> list:
    """The printed rows of ``evaluate``'s summary: (label, text)."""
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
    return rows


def _write_scored(out_dir, dataset, all_recs, all_pred, annotated, label, names, extra) -> list:
    """iBUG-68 data: predictions/ (every face), then the 300-W figures of the annotated faces
    (metrics.json, per_landmark.csv, ced.png; by yaw where the data has it). Returns the
    printed rows."""
    from mmstn_runtime.learning.landmark_metrics import score_landmarks, summary_rows, write_landmark_report
    from mmstn_runtime.learning.predictions import write_predictions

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
    write_landmark_report(out_dir, scores, stems, label, names, extra)
    return summary_rows(scores) + yaw_rows


def _write_unscored(out_dir, names, res, extra, label) -> None:
    """Other data: per_landmark.csv (mean error, input px), metrics.json, ced.png of the NME."""
    from mmstn_runtime.learning.evaluate import write_ced_png

    per = [f"{i},{n},{'' if not np.isfinite(e) else f'{e:.4f}'}"
           for i, (n, e) in enumerate(zip(names, res["per_landmark"]))]
    write_text(os.path.join(out_dir, "per_landmark.csv"),
               "index,name,mean_error_px\n" + "\n".join(per) + "\n")
    write_text(os.path.join(out_dir, "metrics.json"),
               json.dumps(extra, indent=2, default=float))
    nme = np.array([r["nme"] for r in res["per_image"]], dtype=float)
    write_ced_png(os.path.join(out_dir, "ced.png"), {label: nme})
