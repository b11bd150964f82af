"""Command line: ``mmstn fit MODEL --image IMG [--landmarks PTS] ... --out DIR`` and the group.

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

from mmstn_format.atomic import atomic_path
from mmstn_runtime.cli.detection import detection_options, detector_factory
from mmstn_runtime.core.model import JAW_CONVENTIONS

__all__ = ["main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="mmstn", prog_name="mmstn")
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
@click.option("--image", "images", multiple=True, required=True, type=click.Path(exists=True),
              help="Photo or folder of photos (repeatable; folders are searched recursively).")
@click.option("--landmarks", "landmark_files", multiple=True,
              type=click.Path(exists=True, dir_okay=False),
              help="iBUG .pts file for the --image at the same position (repeatable). Without "
                   "it each image uses STEM.pts beside it, else detected landmarks.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created).")
@click.option("--landmark-set", default="ibug68", show_default=True,
              type=click.Choice(["ibug68", "aflw21"]), help="Landmark set of the .pts files.")
@click.option("--visibility", default="normals", show_default=True,
              type=click.Choice(["normals", "zbuffer", "none"]), help="Mask of the texture.")
@click.option("--detect", "always_detect", is_flag=True,
              help="Detect landmarks even where a STEM.pts lies beside the image.")
@click.option("--all-faces", is_flag=True,
              help="Detect and fit every face (outputs STEM_0, STEM_1, ... by decreasing size; "
                   "implies --detect), not only the largest.")
@click.option("--contour/--no-contour", default=True, show_default=True,
              help="Fit the jaw points (when the model has contour curves); --no-contour fits "
                   "without them.")
@click.option("--jaw", default="contour", show_default=True, type=click.Choice(JAW_CONVENTIONS),
              help="Jaw convention of the landmarks: contour = the visible silhouette (300-W, "
                   "dlib), 3d = fixed 3D points, hidden or not (AFLW2000-3D, 300W-LP).")
@click.option("--strict", is_flag=True,
              help="Fail on a photo that is unreadable or has no face (default: skip and count).")
@click.option("--texture-size", default=224, show_default=True, type=click.IntRange(min=8, max=1024),
              help="Side of the written textures and masks, px (the model's geometry image "
                   "resampled to it; the same option as `mmstn normalize`).")
@detection_options
def fit_cmd(model_path, images, landmark_files, out_dir, landmark_set, visibility,
            contour, jaw, always_detect, all_faces, strict, texture_size, min_score, verify,
            upsample):
    """Fit pose and shape to landmarks; write theta, errors, texture, mask and overlay.

    All faces are fitted as one batch. Per face STEM: STEM.json, STEM_texture.png,
    STEM_mask.png, STEM_overlay.png; for the whole run summary.csv (one row per face) and a
    summary line (count, mean, median and the five worst landmark errors).

    Landmarks: --landmarks pairs, else STEM.pts beside the image, else detection (the
    optional extra mmstn[detect]: dlib's face detector and 68-point model; the 68-point
    model is not for commercial use, see docs/runtime.md).

    Example: mmstn fit build/model.h5 --image a.png --landmarks a.pts --out fits/

    Example: mmstn fit build/model.h5 --image photos/ --all-faces --out fits/
    """
    from mmstn_runtime.fitting.fit import fit_landmarks
    from mmstn_runtime.fitting.photos import gather_faces

    model = _load_model(model_path)
    if landmark_set not in model.landmark_sets:
        raise click.ClickException(f"{model_path}: has no landmark set {landmark_set!r} "
                                   f"(it has: {', '.join(model.landmark_sets) or 'none'})")
    uv, available = model.landmarks(landmark_set, jaw)
    try:
        faces, problems = gather_faces(images, landmark_files, n_landmarks=uv.shape[0],
                                       landmark_set=landmark_set,
                                       detect="always" if always_detect or all_faces else "auto",
                                       all_faces=all_faces, strict=strict,
                                       make_detector=detector_factory(upsample, min_score, verify),
                                       progress=True)
    except (ValueError, OSError) as e:
        raise click.ClickException(str(e).splitlines()[0]) from None
    for _, problem in problems:
        click.echo(f"skipped {problem}", err=True)
    if not faces:
        raise click.ClickException(f"no face to fit ({len(problems)} photo(s) skipped)")
    if strict or landmark_files:  # named pairs (or --strict): an unreadable image fails before any output
        from mmstn_runtime.io import ImageReadError, WORK_PIXELS, read_image
        sizes = {}
        for path in dict.fromkeys(f.image for f in faces if f.source != "detected"):
            try:
                d = read_image(path, "RGB", WORK_PIXELS)
            except ImageReadError as e:
                raise click.ClickException(str(e)) from None
            sizes[path] = (d.image.size[1] * d.scale, d.image.size[0] * d.scale)
        usable = available.numpy()
        for f in faces:
            if f.source != "detected" and f.image in sizes:
                _check_inside(f.source, f.landmarks, usable, sizes[f.image])
    lms = torch.tensor(np.stack([f.landmarks for f in faces]), dtype=torch.float64)
    try:
        result = fit_landmarks(model, lms, landmark_set=landmark_set, contour=contour, jaw=jaw)
    except ValueError as e:
        if str(e).startswith("batch item "):  # name the file instead of the batch position
            index, _, rest = str(e)[len("batch item "):].partition(" ")
            if index.rstrip(":").isdigit():
                raise click.ClickException(f"{_face_name(faces[int(index.rstrip(':'))])}: "
                                           f"{rest.lstrip(': ')}") from None
        raise click.ClickException(f"fit: {e}") from None
    finite = torch.isfinite(result.theta).all(1) & torch.isfinite(result.mean_error)
    if not bool(finite.all()):
        i = int(torch.nonzero(~finite)[0])
        raise click.ClickException(f"{_face_name(faces[i])}: the fit did not converge (NaN or inf "
                                   "in theta); nothing was written")
    try:
        written = _write_fits(out_dir, faces, model_path, model, landmark_set, visibility,
                              result, strict, jaw, texture_size)
    except OSError as e:
        raise click.ClickException(f"{e.filename or out_dir}: {e.strerror or e}") from None
    except ValueError as e:  # an image unreadable at output time, with --strict
        raise click.ClickException(str(e)) from None
    problems += [(f.image, msg) for f, msg in written if msg]
    for _, msg in written:
        if msg:
            click.echo(f"skipped {msg}", err=True)
    if all(msg for _, msg in written):
        raise click.ClickException(f"no face fitted ({len(problems)} photo(s) skipped)")
    click.echo(_summary([(f, float(result.mean_error[i])) for i, (f, msg) in enumerate(written)
                         if not msg], out_dir, problems))


def _face_name(face) -> str:
    """What an error names for a face: its .pts file, or the photo of a detected face."""
    return face.image + " (detected face)" if face.source == "detected" else face.source


def _check_inside(pts_path, points, available, image_hw) -> None:
    """One-line error when a landmark the model uses lies farther than one image size outside
    the image (a .pts of another image, or of another resolution)."""
    H, W = int(image_hw[0]), int(image_hw[1])
    reach = float(max(H, W))
    x, y = points[:, 0], points[:, 1]
    far = available.astype(bool) & ((x < -reach) | (x > W - 1 + reach) | (y < -reach)
                                    | (y > H - 1 + reach))
    if far.any():
        k = int(np.nonzero(far)[0][0])
        raise click.ClickException(
            f"{pts_path}: point {k + 1} at ({x[k]:.1f}, {y[k]:.1f}) px is far outside the "
            f"{W}x{H} image ({int(far.sum())} such point(s)); is it the .pts of this image?")


@main.command("detect")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True),
                metavar="IMAGES_OR_FOLDERS...")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created): an iBUG folder of face crops + .pts, detections.json.")
@click.option("--overlays", "overlay_dir", default=None, type=click.Path(file_okay=False),
              help="Also write STEM.png per photo here (boxes, k, scores, points); a folder "
                   "outside --out, where an image would be read as an unlabelled face.")
@click.option("--strict", is_flag=True, help="Fail on a photo that is unreadable or has no face.")
@detection_options
def detect_cmd(inputs, out_dir, overlay_dir, strict, min_score, verify, upsample):
    """Detect every face and its 68 iBUG landmarks (dlib; the optional extra mmstn[detect]).

    Per face k of photo STEM: STEM_k.png (the face cut as the 300-W crops are) and STEM_k.pts
    (1-based, like the 300-W files), so `mmstn train --data OUT` and `mmstn eval OUT` read OUT
    as an iBUG folder; detections.json has every box, score and the points in photo pixels.
    Photos with no face are listed and counted (--strict: an error).

    The 68-point model (face-recognition-models, trained on 300-W) is not for commercial use
    (davisking/dlib-models terms).

    Example: mmstn detect photos/ --out labels/
    """
    from mmstn_runtime.fitting.photos import expand_inputs
    from mmstn_runtime.fitting.pseudo_labels import write_pseudo_labels

    paths = expand_inputs(inputs)
    if not paths:
        raise click.ClickException("no images found in " + ", ".join(inputs))
    detector = detector_factory(upsample, min_score, verify)()
    try:
        if overlay_dir is not None and os.path.abspath(overlay_dir).startswith(
                os.path.join(os.path.abspath(out_dir), "")):
            raise click.UsageError(f"--overlays {overlay_dir}: inside --out {out_dir} (its images "
                                   f"would be read as unlabelled faces); give another folder")
        doc = write_pseudo_labels(detector, paths, out_dir, strict=strict, progress=True,
                                  overlay_dir=overlay_dir)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    except OSError as e:
        raise click.ClickException(f"{e.filename or out_dir}: {e.strerror or e}") from None
    for path in doc["no_face"]:
        click.echo(f"no face: {path}", err=True)
    for u in doc["unreadable"]:
        click.echo(f"skipped {u['problem']}", err=True)
    n = sum(len(e["faces"]) for e in doc["images"])
    line = f"detected {n} face(s) in {len(doc['images'])} of {len(paths)} image(s) to {out_dir}"
    if doc["no_face"]:
        line += f"; no face in {len(doc['no_face'])}"
    if doc["unreadable"]:
        line += f"; {len(doc['unreadable'])} unreadable"
    click.echo(line)


def face_size(landmarks) -> float:
    """sqrt(w h) px of the box of a face's finite landmarks ``(L, 2)`` (the NME(box)
    normaliser of AFLW2000-3D protocols; defined for any landmark set)."""
    from mmstn_runtime.fitting.detect import landmark_box

    b = landmark_box(landmarks)
    return float(np.sqrt(max(b[2] - b[0], 1e-9) * max(b[3] - b[1], 1e-9)))


def _summary(done, out_dir, problems) -> str:
    """summary.csv (one row per face) and the summary line of ``mmstn fit``: the mean
    landmark error in px and relative to the face's size (:func:`face_size` of the landmarks
    fitted to)."""
    import csv
    import io as text_io

    buf = text_io.StringIO()
    w = csv.writer(buf)
    w.writerow(["stem", "image", "landmarks", "mean_error_px", "nme_box", "detector_score",
                "verify_score"])
    nme = {id(f): e / face_size(f.landmarks) for f, e in done}
    for f, e in done:
        w.writerow([f.stem, os.path.abspath(f.image), f.source, f"{e:.4f}", f"{nme[id(f)]:.5f}",
                    "" if f.score is None else f"{f.score:.4f}",
                    "" if f.verify_score is None else f"{f.verify_score:.4f}"])
    os.makedirs(out_dir, exist_ok=True)
    with atomic_path(os.path.join(out_dir, "summary.csv")) as temporary:
        temporary.write_text(buf.getvalue(), encoding="utf-8")
    errors = np.array([e for _, e in done])
    rel = np.array([nme[id(f)] for f, _ in done])
    worst = sorted(done, key=lambda d: -nme[id(d[0])])[:5]
    line = (f"fitted {len(done)} face(s) to {out_dir}: mean landmark error "
            f"{errors.mean():.2f} px = {100 * rel.mean():.2f} % of the face size (sqrt(w h) of "
            f"its landmarks' box), median {100 * np.median(rel):.2f} %; worst "
            + ", ".join(f"{f.stem} {100 * nme[id(f)]:.2f} %" for f, _ in worst))
    if problems:
        line += f"; skipped {len(problems)} photo(s)"
    return line + " (summary.csv)"


def _photo_for(path, cache):
    """The photo as ``(1, 3, H, W)`` float64 and its reduction factor (one photo cached)."""
    from mmstn_runtime.io import WORK_PIXELS, image_to_tensor, read_image

    if cache.get("path") != path:
        decoded = read_image(path, "RGB", WORK_PIXELS)
        cache.update(path=path, photo=image_to_tensor(decoded.image).double(), scale=decoded.scale)
    return cache["photo"], cache["scale"]


def _write_fits(out_dir, faces, model_path, model, landmark_set, visibility, result, strict,
                jaw="contour", texture_size=None):
    """Per face: <stem>.json, _texture.png, _mask.png (``texture_size`` px a side), _overlay.png
    (each written atomically), and a named contact_sheet.png of all.

    A photo decoded reduced by k (more than WORK_PIXELS pixels) is sampled with theta in its
    pixels (t' = (t + 0.5) / k - 0.5, log s' = log s - log k); the outputs keep the theta of the
    full-resolution photo. Returns ``[(face, problem or None), ...]``.
    """
    from mmstn_runtime.io import ImageReadError, save_image
    from mmstn_runtime.core.stn import MorphableSTN
    from tqdm import tqdm

    os.makedirs(out_dir, exist_ok=True)
    from mmstn_runtime.fitting.pictures import face_cell, write_contact_sheet, write_overlay
    from mmstn_runtime.learning.data.resample import resample_model

    stn = MorphableSTN(model, landmark_set=landmark_set, visibility=visibility, jaw=jaw)
    tex_stn = stn if texture_size is None else MorphableSTN(
        resample_model(model, texture_size), landmark_set=landmark_set, visibility=visibility, jaw=jaw)
    D = model.n_basis
    cache, written, cells = {}, [], []
    for i, face in enumerate(tqdm(faces, desc="writing", unit="face", disable=None)):
        try:
            photo, k = _photo_for(face.image, cache)
        except ImageReadError as e:
            if strict:
                raise
            written.append((face, str(e)))
            continue
        th = result.theta[i:i + 1]
        th_photo = th.clone()
        if k != 1:
            th_photo[:, 3:5] = (th[:, 3:5] + 0.5) / k - 0.5
            th_photo[:, 5] = th[:, 5] - math.log(k)
        with torch.no_grad():
            out = stn(photo, th_photo)
            tex = out if tex_stn is stn else tex_stn(photo, th_photo)
        stem = face.stem
        save_image(os.path.join(out_dir, f"{stem}_texture.png"), tex.texture[0])
        save_image(os.path.join(out_dir, f"{stem}_mask.png"), tex.mask[0])
        t = th[0].tolist()
        per_point = [None if math.isnan(e) else e for e in result.per_point[i].tolist()]
        doc = {
            "image": os.path.abspath(face.image), "landmarks": face.source,
            "model": os.path.abspath(model_path), "landmark_set": landmark_set,
            "theta": {"r": t[0:3], "t": t[3:5], "log_s": t[5], "alpha": t[6:6 + D]},
            "landmark_error_px": {"mean": float(result.mean_error[i]),
                                  "rmse": float(result.rmse[i]), "per_point": per_point},
            "n_landmarks_used": int(result.usable[i].sum()),
            "objective": float(result.cost[i]),
        }
        if face.source == "detected":
            doc["detection"] = {"score": face.score, "verify_score": face.verify_score,
                                "box": [float(v) for v in face.box],
                                "points": face.landmarks.tolist()}
        with atomic_path(os.path.join(out_dir, f"{stem}.json")) as temporary:
            temporary.write_text(json.dumps(doc, indent=2, allow_nan=False), encoding="utf-8")
        given = (face.landmarks + 0.5) / k - 0.5
        usable = result.usable[i].numpy()
        write_overlay(os.path.join(out_dir, f"{stem}_overlay.png"), photo[0], out.points[0],
                      model.valid, out.landmarks[0].numpy(), usable, given, title=stem)
        from mmstn_runtime.io import tensor_to_image
        cells.append(face_cell(tensor_to_image(photo[0]), out.landmarks[0].numpy(), usable,
                               tex.texture[0], stem))
        written.append((face, None))
    if cells:
        write_contact_sheet(cells, os.path.join(out_dir, "contact_sheet.png"))
    return written


def _register_training_commands() -> None:
    """synth, train, eval, normalize, average (mmstn_runtime.cli.train), profile (.profile),
    export (.export), average-weights (.average_weights)."""
    from mmstn_runtime.cli.average_weights import average_weights_cmd
    from mmstn_runtime.cli.export import export_cmd
    from mmstn_runtime.cli.profile import profile_cmd
    from mmstn_runtime.cli.train import register

    register(main)
    main.add_command(profile_cmd)
    main.add_command(export_cmd)
    main.add_command(average_weights_cmd)


_register_training_commands()


if __name__ == "__main__":  # pragma: no cover
    main()
