"""The one image decoder (mmstn_runtime.io.read_image): bit depth, EXIF orientation, size limits."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mmstn_runtime import io as mio
from mmstn_runtime.io import ImageReadError, load_image, read_image, to_full_resolution
from tests.conftest import requires


def _asymmetric(h=30, w=40, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _save_with_orientation(path, a, orientation, **kw):
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = orientation
    im.save(path, exif=exif, **kw)
    return str(path)


def test_16bit_grey_is_scaled_not_clipped(tmp_path):
    ramp = np.tile(np.linspace(0, 65535, 64).astype(np.uint16), (8, 1))
    Image.fromarray(ramp).save(tmp_path / "g16.png")
    assert Image.open(tmp_path / "g16.png").mode.startswith("I")
    got = np.asarray(read_image(tmp_path / "g16.png").image)[..., 0].astype(float)
    np.testing.assert_allclose(got, ramp / 257.0, atol=0.51)
    t = load_image(tmp_path / "g16.png")
    assert t.shape == (1, 3, 8, 64) and abs(float(t.mean()) - 0.5) < 0.01


@pytest.mark.parametrize("orientation, upright", [  # all eight, as the EXIF table says them:
    (1, lambda a: a), (2, lambda a: a[:, ::-1]),  # 2: mirror horizontal
    (3, lambda a: np.rot90(a, 2)), (4, lambda a: a[::-1]),  # 3: rotate 180; 4: mirror vertical
    (5, lambda a: np.rot90(a[:, ::-1], 1)),  # mirror horizontal, then rotate 270 CW
    (6, lambda a: np.rot90(a, -1)),  # rotate 90 CW
    (7, lambda a: np.rot90(a[:, ::-1], -1)),  # mirror horizontal, then rotate 90 CW
    (8, lambda a: np.rot90(a, 1))])  # rotate 270 CW
def test_exif_orientation_is_applied(tmp_path, orientation, upright):
    a = _asymmetric()
    path = _save_with_orientation(tmp_path / "r.png", a, orientation)
    d = read_image(path)
    np.testing.assert_array_equal(np.asarray(d.image), upright(a))
    assert d.full_size == d.image.size and d.scale == 1
    assert load_image(path).shape[2:] == upright(a).shape[:2]


@pytest.mark.parametrize("mode", ["P", "RGBA", "LA", "1", "L", "CMYK"])
def test_modes_become_rgb(tmp_path, mode):
    im = Image.fromarray(_asymmetric()).convert(mode)
    path = tmp_path / ("x.tif" if mode == "CMYK" else "x.png")
    im.save(path)
    d = read_image(path)
    assert d.image.mode == "RGB" and d.image.size == (40, 30)
    assert read_image(path, "L").image.mode == "L"


def test_decompression_bomb_is_unreadable(tmp_path, monkeypatch):
    Image.fromarray(_asymmetric()).save(tmp_path / "bomb.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)  # 1200 px > 2 x 100: Pillow raises
    with pytest.raises(ImageReadError, match="bomb.png: not a readable image .*decompression bomb"):
        read_image(tmp_path / "bomb.png")


def test_too_large_png_is_unreadable_and_jpeg_is_reduced(tmp_path, monkeypatch):
    monkeypatch.setattr(mio, "MAX_DECODE_PIXELS", 5000)
    a = np.zeros((120, 160, 3), np.uint8)
    a[40:56, 96:112] = 255  # a bright square centred at (103.5, 47.5)
    Image.fromarray(a).save(tmp_path / "big.png")
    Image.fromarray(a).save(tmp_path / "big.jpg", quality=95)
    with pytest.raises(ImageReadError, match="big.png: too large to decode"):
        read_image(tmp_path / "big.png")
    with pytest.raises(ImageReadError, match="too large"):
        read_image(tmp_path / "big.png", work_pixels=2000)  # 19200 px > MAX_DECODE_PIXELS
    with pytest.raises(ImageReadError):
        read_image(tmp_path / "big.jpg")  # full resolution asked: over the limit
    d = read_image(tmp_path / "big.jpg", work_pixels=2000)
    assert d.scale == 4 and d.image.size == (40, 30) and d.full_size == (160, 120)
    g = np.asarray(d.image, float).mean(-1)
    ys, xs = np.nonzero(g > 128)
    centre = to_full_resolution([xs.mean(), ys.mean()], d.scale)
    np.testing.assert_allclose(centre, [103.5, 47.5], atol=1.0)


def test_reduced_png_within_the_limit(tmp_path):
    a = np.zeros((64, 96, 3), np.uint8)
    a[8:16, 40:48] = 200
    Image.fromarray(a).save(tmp_path / "m.png")
    d = read_image(tmp_path / "m.png", work_pixels=96 * 64 // 4)
    assert d.scale == 2 and d.image.size == (48, 32)
    ys, xs = np.nonzero(np.asarray(d.image)[..., 0] > 100)
    np.testing.assert_allclose(to_full_resolution([xs.mean(), ys.mean()], 2), [43.5, 11.5])


def test_dataset_skips_a_bomb_and_reads_16bit_and_rotated(tmp_path, monkeypatch):
    """FaceDataset (train, eval) reads through the same decoder."""
    from mmstn_runtime.learning.data import FaceDataset, Record

    ramp = np.full((20, 20), 30000, np.uint16)
    Image.fromarray(ramp).save(tmp_path / "g16.png")
    a = _asymmetric(20, 30)
    _save_with_orientation(tmp_path / "rot.png", a, 6)
    Image.fromarray(_asymmetric(60, 60)).save(tmp_path / "bomb.png")
    recs = [Record(str(tmp_path / n), None) for n in ("g16.png", "rot.png", "bomb.png")]
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # bomb.png: 3600 > 2 x 1000
    ds = FaceDataset(recs, size=20, crop="none")
    g = ds[0]
    assert g["ok"] and abs(float(g["image"].mean()) - 30000 / 65535) < 0.01
    r = ds[1]  # upright: 20 wide, 30 high, letterboxed into a 30 x 30 box
    assert r["ok"] and r["box"].tolist() == [-5.0, 0.0, 30.0]  # unrotated: [0, -5, 30]
    assert ds[2]["ok"] is False
    with pytest.raises(ValueError, match="bomb.png: not a readable image"):
        FaceDataset(recs, size=20, crop="none", strict=True)[2]


FACES = Path(__file__).resolve().parents[3] / "shared" / "data" / "faces"


@requires((FACES / "takeo.pts").is_file(), "../shared/data/faces is not present")
def test_fit_folder_skips_a_bomb_and_reads_16bit(model_path, tmp_path, monkeypatch):
    """`mmstn fit` on a folder: an oversized image is skipped and counted, not a traceback; a
    16-bit copy of a photo gives the texture of the 8-bit one (not a white one)."""
    from click.testing import CliRunner

    from mmstn_runtime.cli.main import main

    folder = tmp_path / "photos"
    folder.mkdir()
    takeo = np.asarray(Image.open(FACES / "takeo.ppm").convert("L"))
    Image.fromarray(takeo).save(folder / "t8.png")
    Image.fromarray(takeo.astype(np.uint16) * 257).save(folder / "t16.png")
    Image.fromarray(_asymmetric(600, 600)).save(folder / "bomb.png")
    for stem in ("t8", "t16", "bomb"):
        (folder / f"{stem}.pts").write_text((FACES / "takeo.pts").read_text())
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100_000)  # bomb: 360 000 > 2 x 100 000
    r = CliRunner().invoke(main, ["fit", model_path, "--image", str(folder), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert f"skipped {folder / 'bomb.png'}: not a readable image (too large" in r.output
    assert "fitted 2 face(s)" in r.output and "skipped 1 photo(s)" in r.output
    a = np.asarray(Image.open(tmp_path / "o" / "t8_texture.png"), float)
    b = np.asarray(Image.open(tmp_path / "o" / "t16_texture.png"), float)
    assert np.abs(a - b).max() <= 1.0


def test_reduced_decode_and_face_scaled_round_trip_exactly(tmp_path):
    """A block at known full-resolution pixels, decoded reduced by 4 (box filter): its centroid
    in the reduced image mapped back by Face.scaled ((x + 0.5) k - 0.5) is the full-resolution
    centroid, to 1e-9 px (without the half-pixel terms it is 1.5 px off)."""
    from mmstn_runtime.fitting.detect import Face
    from mmstn_runtime.io import read_image, to_full_resolution

    a = np.zeros((300, 400, 3), np.uint8)
    a[80:96, 40:48] = 255  # pixel centres 40..47 x 80..95: centroid (43.5, 87.5)
    Image.fromarray(a).save(tmp_path / "block.png")
    d = read_image(tmp_path / "block.png", "RGB", work_pixels=400 * 300 // 16)
    assert d.scale == 4 and d.image.size == (100, 75)
    r = np.asarray(d.image, np.float64)[..., 0]
    ys, xs = np.mgrid[0:r.shape[0], 0:r.shape[1]]
    centroid = np.array([(xs * r).sum() / r.sum(), (ys * r).sum() / r.sum()])
    np.testing.assert_allclose(centroid, [10.5, 21.5], atol=1e-12)  # rows 20-23, cols 10-11
    face = Face(np.array([*centroid, *centroid]), 1.0, centroid[None].copy())
    full = face.scaled(d.scale)
    np.testing.assert_allclose(full.landmarks[0], [43.5, 87.5], atol=1e-9)
    np.testing.assert_allclose(full.box, [43.5, 87.5, 43.5, 87.5], atol=1e-9)
    np.testing.assert_allclose(to_full_resolution(centroid, d.scale), [43.5, 87.5], atol=1e-9)


class _Unblocker:
    """Opens ``fifo`` for writing (then closes it) once a reader waits on it, after ``delay``
    s: a reader that opened the FIFO (the bug) is released with an empty file instead of
    hanging the test; ``opened`` says whether any reader did."""

    def __init__(self, fifo, delay=3.0):
        import threading

        self.fifo, self.delay, self.opened = str(fifo), delay, False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        import os
        import time

        self._stop.wait(self.delay)
        end = time.monotonic() + 30
        while time.monotonic() < end and not (self._stop.is_set() and not self.opened):
            try:
                os.close(os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK))  # ENXIO: no reader
                self.opened = True
                time.sleep(0.05)
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.05)

    def close(self):
        self._stop.set()
        self._thread.join(5)


@pytest.mark.skipif(not hasattr(__import__("os"), "mkfifo"), reason="no FIFOs on this system")
def test_a_fifo_is_never_opened_as_an_image_or_pts(tmp_path):
    """Issue 18: a FIFO named x.png (or x.pts) blocked read_image / read_pts in open()."""
    import os

    for name in ("x.png", "x.pts"):
        os.mkfifo(tmp_path / name)
    guard = _Unblocker(tmp_path / "x.png")
    try:
        with pytest.raises(ImageReadError) as e:
            read_image(tmp_path / "x.png")
    finally:
        guard.close()
    assert str(e.value) == f"{tmp_path / 'x.png'}: not a regular file (a FIFO)" and not guard.opened
    guard = _Unblocker(tmp_path / "x.pts")
    try:
        with pytest.raises(ValueError) as e:
            mio.read_pts(tmp_path / "x.pts")
    finally:
        guard.close()
    assert str(e.value) == f"{tmp_path / 'x.pts'}: not a regular file (a FIFO)" and not guard.opened


@pytest.mark.skipif(not hasattr(__import__("os"), "mkfifo"), reason="no FIFOs on this system")
def test_fit_folder_skips_a_fifo_named_like_a_photo(model_path, tmp_path):
    import os

    from click.testing import CliRunner

    from mmstn_runtime.cli.main import main

    folder = tmp_path / "photos"
    folder.mkdir()
    os.mkfifo(folder / "x.png")
    Image.fromarray(_asymmetric(60, 60)).save(folder / "a.png")
    pts = np.random.default_rng(0).uniform(15, 45, (68, 2))
    mio.write_pts(folder / "a.pts", pts)
    guard = _Unblocker(folder / "x.png")
    try:
        r = CliRunner().invoke(main, ["fit", model_path, "--image", str(folder), "--out", str(tmp_path / "o")])
    finally:
        guard.close()
    assert not guard.opened, r.output
    assert f"skipped {folder / 'x.png'}: not a regular file (a FIFO)" in r.output
    assert r.exit_code == 0 and "fitted 1 face(s)" in r.output, r.output
