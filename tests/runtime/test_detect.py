"""Face and landmark detection (fitting/detect.py, `mmstn detect`, `mmstn fit` without --landmarks)."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from mmstn_runtime.cli.main import main
from tests.conftest import require_module, requires

FACES = Path(__file__).resolve().parents[3] / "shared" / "data" / "faces"
PHOTOS = ["image_0010.png", "einstein.jpg", "breakingbad.jpg", "takeo.ppm"]

needs_faces = requires((FACES / "takeo.pts").is_file(), "../shared/data/faces is not present")


@pytest.fixture(scope="module")
def detector():
    require_module("dlib", "dlib (the optional extra mmstn[detect]) is not installed")
    from mmstn_runtime.fitting.detect import FaceDetector
    return FaceDetector()


def _manual(name):
    from mmstn_runtime.io import read_pts
    return read_pts(FACES / (os.path.splitext(name)[0] + ".pts"))  # 0-based (read_pts)


def _matching_face(faces, gt):
    from mmstn_runtime.fitting.detect import box_iou, landmark_box
    ious = [box_iou(f.box, landmark_box(gt)) for f in faces]
    k = int(np.argmax(ious))
    return faces[k], ious[k]


def _nme(points, gt):
    return float(np.linalg.norm(points - gt, axis=1).mean() / np.linalg.norm(gt[36] - gt[45]))


@needs_faces
@pytest.mark.parametrize("name", PHOTOS)
def test_detects_the_annotated_face(detector, name):
    """IoU > 0.3 with the manual landmarks' box; 68 points within 8 % of the outer-eye-corner
    distance (measured: 2.8, 6.7, 4.4, 3.8 %)."""
    faces = detector.detect_file(FACES / name)
    gt = _manual(name)
    face, iou = _matching_face(faces, gt)
    assert iou > 0.3
    assert face.landmarks.shape == (68, 2)
    assert _nme(face.landmarks, gt) < 0.08
    assert [f.area for f in faces] == sorted((f.area for f in faces), reverse=True)


@needs_faces
def test_exif_rotated_copy_gives_the_same_landmarks(detector, tmp_path):
    """Pixels stored sideways with an EXIF tag that turns them upright: detection (and so fit)
    sees the upright photo; without the tag applied the face is sideways (not found)."""
    im = Image.open(FACES / "takeo.ppm").convert("RGB")
    sideways = im.transpose(Image.Transpose.ROTATE_90)  # stored turned 90 degrees left
    exif = sideways.getexif()
    exif[0x0112] = 6  # display: rotate 90 degrees right -> upright again
    sideways.save(tmp_path / "takeo_exif.png", exif=exif)
    ref = detector.detect_file(FACES / "takeo.ppm")
    got = detector.detect_file(tmp_path / "takeo_exif.png")
    assert len(got) == len(ref) == 1
    np.testing.assert_allclose(got[0].landmarks, ref[0].landmarks, atol=1e-9)
    assert detector.detect(np.asarray(sideways)) == [] or not np.allclose(
        detector.detect(np.asarray(sideways))[0].landmarks, ref[0].landmarks, atol=5)


@needs_faces
def test_large_photo_is_detected_reduced(detector, tmp_path, monkeypatch):
    """A photo over the work budget is decoded reduced (x2 here); points come back in its
    full-resolution pixels."""
    import mmstn_runtime.io as mio
    im = Image.open(FACES / "takeo.ppm").convert("RGB")
    im.resize((im.width * 2, im.height * 2), Image.LANCZOS).save(tmp_path / "big.png")
    monkeypatch.setattr(mio, "WORK_PIXELS", im.width * im.height)
    got = detector.detect_file(tmp_path / "big.png")
    ref = detector.detect_file(FACES / "takeo.ppm")
    expected = (ref[0].landmarks + 0.5) * 2 - 0.5
    assert len(got) == 1
    assert np.abs(got[0].landmarks - expected).mean() < 2.0  # px of the 2x photo


def test_flat_grey_has_no_face(detector):
    assert detector.detect(np.full((200, 160, 3), 128, np.uint8)) == []


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@needs_faces
def test_detect_writes_an_ibug_folder(detector, tmp_path):
    from mmstn_runtime.fitting.pseudo_labels import crop_to_photo
    from mmstn_runtime.io import read_pts
    from mmstn_runtime.learning.data import open_records

    Image.new("RGB", (120, 90), (128, 128, 128)).save(tmp_path / "grey.png")
    out = tmp_path / "labels"
    r = run("detect", FACES / "takeo.ppm", FACES / "breakingbad.jpg", tmp_path / "grey.png", "--out", out,
            "--overlays", tmp_path / "overlays")
    assert r.exit_code == 0, r.output
    # an overlay per photo with a face, outside the iBUG folder; the photo's size, reduced to 1024
    assert sorted(p.name for p in (tmp_path / "overlays").iterdir()) == ["breakingbad.png", "takeo.png"]
    assert max(Image.open(tmp_path / "overlays" / "breakingbad.png").size) == 1024
    assert Image.open(tmp_path / "overlays" / "takeo.png").size == Image.open(FACES / "takeo.ppm").size
    bad = run("detect", FACES / "takeo.ppm", "--out", tmp_path / "l2", "--overlays", tmp_path / "l2" / "o")
    assert bad.exit_code == 2 and "inside --out" in bad.output
    assert f"no face: {tmp_path / 'grey.png'}" in r.output
    doc = json.loads((out / "detections.json").read_text())
    assert doc["no_face"] == [str(tmp_path / "grey.png")]
    n_bb = len(doc["images"][1]["faces"])
    assert n_bb >= 2 and f"detected {1 + n_bb} face(s) in 2 of 3 image(s)" in r.output
    kind, recs = open_records(out)
    assert kind == "ibug" and len(recs) == 1 + n_bb and all(rec.confidence.all() for rec in recs)
    face = doc["images"][0]["faces"][0]
    pts = read_pts(out / f"{face['name']}.pts")
    np.testing.assert_allclose(crop_to_photo(pts, face["crop"]), face["landmarks"], atol=1e-5)
    crop = Image.open(out / f"{face['name']}.png")
    assert crop.size == (face["crop"]["right"] - face["crop"]["left"], face["crop"]["bottom"] - face["crop"]["top"])
    r = run("detect", tmp_path / "grey.png", "--out", tmp_path / "strict", "--strict")
    assert r.exit_code == 1 and r.output.strip() == f"Error: {tmp_path / 'grey.png'}: no face found"


@needs_faces
def test_fit_all_faces_and_no_face(detector, model_path, tmp_path):
    """--all-faces: one result per detected face; a grey photo is reported and skipped."""
    Image.new("RGB", (120, 90), (128, 128, 128)).save(tmp_path / "grey.png")
    n = len(detector.detect_file(FACES / "breakingbad.jpg"))
    out = tmp_path / "fits"
    r = run("fit", model_path, "--image", FACES / "breakingbad.jpg", "--image", tmp_path / "grey.png",
            "--all-faces", "--out", out)
    assert r.exit_code == 0, r.output
    assert f"skipped {tmp_path / 'grey.png'}: no face found" in r.output
    assert f"fitted {n} face(s)" in r.output and "skipped 1 photo(s)" in r.output
    rows = (out / "summary.csv").read_text().splitlines()
    assert len(rows) == 1 + n and rows[1].startswith("breakingbad_0,")
    for k in range(n):
        doc = json.loads((out / f"breakingbad_{k}.json").read_text())
        assert doc["landmarks"] == "detected" and len(doc["detection"]["points"]) == 68
        assert (out / f"breakingbad_{k}_texture.png").is_file()
    r = run("fit", model_path, "--image", tmp_path / "grey.png", "--out", tmp_path / "f2", "--strict")
    assert r.exit_code == 1 and r.output.strip() == f"Error: {tmp_path / 'grey.png'}: no face found"


@needs_faces
def test_fit_folder_uses_pts_beside_then_detection(detector, model_path, tmp_path):
    """A folder: takeo.pts beside takeo.png is used; einstein (no .pts) is detected; the
    summary names the worst faces, not every image."""
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.open(FACES / "takeo.ppm").save(folder / "takeo.png")
    (folder / "takeo.pts").write_text((FACES / "takeo.pts").read_text())
    Image.open(FACES / "einstein.jpg").save(folder / "einstein.png")
    out = tmp_path / "fits"
    r = run("fit", model_path, "--image", folder, "--out", out)
    assert r.exit_code == 0, r.output
    assert json.loads((out / "takeo.json").read_text())["landmarks"] == str(folder / "takeo.pts")
    # a detected face is STEM_k (k = 0 the largest), as `mmstn normalize` names it
    assert json.loads((out / "einstein_0.json").read_text())["landmarks"] == "detected"
    assert "fitted 2 face(s)" in r.output and "median" in r.output and "worst" in r.output
    assert "% of the face size" in r.output
    for stem in ("takeo", "einstein_0"):
        for suffix in ("_texture.png", "_mask.png", "_overlay.png"):
            assert (out / (stem + suffix)).is_file()
        assert Image.open(out / f"{stem}_texture.png").size == (224, 224)
    assert (out / "contact_sheet.png").is_file()
    r = run("fit", model_path, "--image", folder, "--out", tmp_path / "small", "--texture-size", "112")
    assert r.exit_code == 0, r.output
    assert Image.open(tmp_path / "small" / "takeo_texture.png").size == (112, 112)


def test_fit_without_the_extra_is_a_one_line_error(model_path, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "dlib", None)  # `import dlib` raises ImportError
    Image.new("RGB", (60, 50), (10, 20, 30)).save(tmp_path / "p.png")
    r = run("fit", model_path, "--image", tmp_path / "p.png", "--out", tmp_path / "o")
    assert r.exit_code == 1
    assert r.output.strip().splitlines() == [
        "Error: face detection needs the optional extra 'detect': pip install 'mmstn[detect]' "
        "(dlib-bin, face-recognition-models), or give --landmarks"]
    assert not (tmp_path / "o").exists()




@needs_faces
def test_the_cnn_check_drops_the_car_seat_and_keeps_both_faces(detector):
    """breakingbad.jpg: HOG at -0.3 finds the two faces (scores -0.15 and +0.40) and a car seat
    (-0.19, between them: no score threshold separates it); the default CNN check rejects the
    seat only (bench/bench_detect_scores.py: it keeps the 553 of 554 300-W test faces HOG finds)."""
    from mmstn_runtime.fitting.detect import VERIFY_BELOW, FaceDetector, box_iou

    faces = detector.detect_file(FACES / "breakingbad.jpg")
    unchecked = FaceDetector(verify=False).detect_file(FACES / "breakingbad.jpg")
    assert len(unchecked) == 3 and len(faces) == 2
    seat = [u for u in unchecked if max(box_iou(u.box, f.box) for f in faces) < 0.5]
    assert len(seat) == 1 and -0.3 <= seat[0].score <= max(f.score for f in faces)
    assert min(f.score for f in faces) < seat[0].score + 0.1  # not separable by score
    face, iou = _matching_face(faces, _manual("breakingbad.jpg"))
    assert iou > 0.3
    for f in faces:  # checked ones carry the CNN's confidence
        assert (f.verify_score is not None) == (f.score < VERIFY_BELOW)


@needs_faces
def test_min_score_is_the_hog_threshold(detector):
    from mmstn_runtime.fitting.detect import FaceDetector

    strict = FaceDetector(min_score=0.2, verify=False).detect_file(FACES / "breakingbad.jpg")
    assert [round(f.score, 3) for f in strict] == [round(f.score, 3) for f in
                                                   detector.detect_file(FACES / "breakingbad.jpg")
                                                   if f.score >= 0.2]
    assert len(strict) == 1 and strict[0].score >= 0.2
