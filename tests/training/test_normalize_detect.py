"""`mmstn normalize` finds faces by detection (any checkpoint: a 2-step one here)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from mmstn_runtime.cli.train import cli
from mmstn_runtime.learning.train import main as train_main
from mmstn_runtime.learning.config import load_config
from tests.conftest import require_module, requires

FACES = Path(__file__).resolve().parents[3] / "shared" / "data" / "faces"
needs_faces = requires((FACES / "takeo.pts").is_file(), "../shared/data/faces is not present")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_synth, tiny_model_path):
    from .conftest import TINY_CONFIG

    d = tmp_path_factory.mktemp("run2")
    cfg = d / "tiny.toml"
    cfg.write_text(TINY_CONFIG.format(model=tiny_model_path))
    train_main(load_config(cfg), tiny_synth, d / "run", max_steps=2)
    return str(d / "run" / "checkpoint.pt")


@pytest.fixture(scope="module")
def detector():
    require_module("dlib", "dlib (the optional extra mmstn[detect]) is not installed")
    from mmstn_runtime.fitting.detect import FaceDetector
    return FaceDetector()


@needs_faces
def test_normalize_detects_every_face(checkpoint, detector, tmp_path):
    """breakingbad.jpg (no .pts beside the copy): one texture per detected face, each cropped
    from its 68 points as in training (box = margin x the points' extent); a grey photo is
    reported and skipped."""
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.open(FACES / "breakingbad.jpg").save(photos / "bb.png")
    Image.new("RGB", (90, 70), (128, 128, 128)).save(photos / "grey.png")
    faces = detector.detect_file(photos / "bb.png")
    out = tmp_path / "norm"
    r = CliRunner().invoke(cli, ["normalize", "--checkpoint", checkpoint, str(photos), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"normalised {len(faces)} face(s) of 1 image(s)" in r.output
    assert f"skipped {photos / 'grey.png'}: no face found" in r.output and "skipped 1 (unreadable" in r.output
    margin = 1.3  # the tiny config's data.margin (default)
    for k, face in enumerate(faces):
        doc = json.loads((out / f"bb_{k}.json").read_text())
        np.testing.assert_allclose(doc["detection"]["points"], face.landmarks)
        lo, hi = face.landmarks.min(0), face.landmarks.max(0)
        side = margin * (hi - lo).max()
        box = doc["crop_box"]
        np.testing.assert_allclose([box["left"], box["top"], box["side"]],
                                   [*((lo + hi) / 2 + 0.5 - side / 2), side], rtol=1e-9)
        assert (out / f"bb_{k}_texture.png").is_file()
    r = CliRunner().invoke(cli, ["normalize", "--checkpoint", checkpoint, str(photos / "grey.png"),
                                 "--out", str(tmp_path / "n2"), "--strict"])
    assert r.exit_code == 1 and r.output.strip() == f"Error: {photos / 'grey.png'}: no face found"


@needs_faces
def test_normalize_large_photo_is_reduced_consistently(checkpoint, tmp_path, monkeypatch):
    """A photo over the work budget is decoded reduced by 2; theta and landmarks still come
    back in its full-resolution pixels (close to the full decode's; same crop from the .pts).
    Bounds near what it achieves: a half-pixel slip in either map (the .pts into the reduced
    image, theta or the landmarks back to full resolution) moves them by 0.5 px."""
    import mmstn_runtime.io as mio
    from mmstn_runtime.learning.checkpoint import load_for_inference
    from mmstn_runtime.learning.normalize import normalize_photos

    stn, loc, cfg = load_for_inference(checkpoint, None)
    im = Image.open(FACES / "image_0010.png")
    im.save(tmp_path / "p.png")
    (tmp_path / "p.pts").write_text((FACES / "image_0010.pts").read_text())
    full, _ = normalize_photos(stn, loc, cfg, [str(tmp_path / "p.png")])
    monkeypatch.setattr(mio, "WORK_PIXELS", im.width * im.height // 4)
    half, _ = normalize_photos(stn, loc, cfg, [str(tmp_path / "p.png")])
    np.testing.assert_allclose(half[0]["box"], full[0]["box"], rtol=0, atol=1e-6)  # px; measured 0.0
    # all 8 parameters (t in px of the 1280 px photo); measured max 8.3e-5 (t_y), 1.5e-5 (log s)
    np.testing.assert_allclose(half[0]["theta"], full[0]["theta"], rtol=0, atol=3e-4)
    assert np.abs(half[0]["landmarks"] - full[0]["landmarks"]).max() < 0.005  # px; measured 0.0021


@needs_faces
def test_normalize_decodes_each_photo_once(checkpoint, tmp_path, monkeypatch):
    """Three photos with .pts, two faces a batch: each photo is read once (the batch keeps its
    decoded photos), and the results equal those of one face a batch; a held-pixel budget
    below one photo samples every face on its own, with the same results."""
    import mmstn_runtime.io as mio
    from mmstn_runtime.learning import normalize
    from mmstn_runtime.learning.checkpoint import load_for_inference

    stn, loc, cfg = load_for_inference(checkpoint, None)
    paths = []
    for name in ("takeo", "einstein", "image_0010"):
        src = next(FACES.glob(f"{name}.*[!s]"))  # the photo, not the .pts
        Image.open(src).convert("RGB").save(tmp_path / f"{name}.png")
        (tmp_path / f"{name}.pts").write_text((FACES / f"{name}.pts").read_text())
        paths.append(str(tmp_path / f"{name}.png"))
    reads = []
    real = mio.read_image
    monkeypatch.setattr(mio, "read_image", lambda p, *a, **k: reads.append(p) or real(p, *a, **k))
    batched, _ = normalize.normalize_photos(stn, loc, cfg, paths, batch_size=2)
    assert sorted(reads) == sorted(paths)
    one, _ = normalize.normalize_photos(stn, loc, cfg, paths, batch_size=1)
    monkeypatch.setattr(normalize, "HELD_PIXELS", 1)
    budget, _ = normalize.normalize_photos(stn, loc, cfg, paths, batch_size=3)
    assert len(batched) == len(one) == len(budget) == 3
    for a, b, c in zip(batched, one, budget):
        assert a["path"] == b["path"] == c["path"]
        for key in ("theta", "landmarks"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(c[key], b[key], rtol=1e-5, atol=1e-4)
        assert float((a["texture"] - b["texture"]).abs().max()) < 1e-4
