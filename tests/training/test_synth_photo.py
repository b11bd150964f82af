"""Synthetic faces wearing textures extracted from real photos (``mmstn fit`` output folders)."""

import numpy as np
import pytest
from PIL import Image

from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.learning.synth import SynthSettings, load_photo_textures, synthesize


def _write_fit_output(folder, colour, mask_left_only=False, size=16):
    folder.mkdir(parents=True, exist_ok=True)
    texture = np.zeros((size, size, 3), np.uint8)
    texture[:] = colour
    mask = np.full((size, size), 255, np.uint8)
    if mask_left_only:
        texture[:, size // 2:] = (0, 0, 0)  # hidden texels carry no colour
        mask[:, size // 2:] = 0
    Image.fromarray(texture).save(folder / "face_texture.png")
    Image.fromarray(mask).save(folder / "face_mask.png")
    return folder


def test_hidden_texels_are_completed_by_symmetry(tmp_path):
    """Texels masked out on the far side take the colour of their mirror texel."""
    folder = _write_fit_output(tmp_path / "fit", (200, 40, 40), mask_left_only=True)
    [(texture, known)] = load_photo_textures(folder, 16, 16)
    assert known.all()
    np.testing.assert_allclose(texture, np.broadcast_to(np.array([200, 40, 40]) / 255.0, (16, 16, 3)), atol=1e-9)


def test_missing_mask_is_a_clear_error(tmp_path):
    folder = _write_fit_output(tmp_path / "fit", (10, 200, 10))
    (folder / "face_mask.png").unlink()
    with pytest.raises(ValueError, match=r"face_mask.png: missing \(every STEM_texture.png"):
        load_photo_textures(folder, 16, 16)
    with pytest.raises(ValueError, match="no STEM_texture.png files"):
        load_photo_textures(tmp_path, 16, 16)


def test_renders_wear_the_photo_texture(tmp_path, tiny_model_path):
    """A green photo texture on every render turns the face green; the procedural one does not."""
    folder = _write_fit_output(tmp_path / "fit", (20, 230, 20))
    model = GeometryImageModel.from_file(tiny_model_path)
    photo = SynthSettings(size=32, max_yaw=10, max_pitch=5, max_roll=5, photo_fraction=1.0)
    plain = photo._replace(photo_fraction=0.0)
    synthesize(model, 3, tmp_path / "photo", seed=0, settings=photo, progress=False, photo_textures=folder)
    synthesize(model, 3, tmp_path / "plain", seed=0, settings=plain, progress=False)
    for name in ("000000.png", "000001.png", "000002.png"):
        a = np.asarray(Image.open(tmp_path / "photo" / "images" / name), np.float64)
        b = np.asarray(Image.open(tmp_path / "plain" / "images" / name), np.float64)
        centre = (slice(12, 20), slice(12, 20))  # the face covers the image centre
        green_minus_red = (a[centre][..., 1] - a[centre][..., 0]).mean()
        assert green_minus_red > 40.0, green_minus_red
        assert (b[centre][..., 1] - b[centre][..., 0]).mean() < green_minus_red - 40.0


def test_a_bomb_among_the_photo_textures_is_one_line(tmp_path, tiny_model_path, monkeypatch):
    """Issue 18: textures were decoded by Image.open, so a decompression bomb was a traceback."""
    from click.testing import CliRunner

    from mmstn_runtime.cli.main import main

    folder = _write_fit_output(tmp_path / "fit", (20, 230, 20), size=64)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # 4096 px > 2 x 1000: a bomb
    r = CliRunner().invoke(main, ["synth", tiny_model_path, "-n", "2", "-o", str(tmp_path / "s"),
                                  "--size", "16", "--photo-textures", str(folder), "--no-progress"])
    assert r.exit_code == 1 and r.output.strip() == (
        f"Error: {folder / 'face_texture.png'}: not a readable image (too large, a decompression bomb)")
    assert not (tmp_path / "s").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["fit"]
