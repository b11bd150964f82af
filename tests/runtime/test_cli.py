import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mmstn_runtime.cli.main import main

FACES = str(Path(__file__).resolve().parents[3] / "shared" / "data" / "faces")


def run(*args):
    return CliRunner().invoke(main, list(args))


def test_every_command_has_help():
    assert run("--help").exit_code == 0
    for name in main.commands:
        r = run(name, "--help")
        assert r.exit_code == 0 and "Example:" in r.output


def test_fit_two_images(model_path, tmp_path):
    out = tmp_path / "out"
    r = run("fit", model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks", f"{FACES}/takeo.pts",
            "--image", f"{FACES}/einstein.jpg", "--landmarks", f"{FACES}/einstein.pts", "--out", str(out))
    assert r.exit_code == 0, r.output
    for stem in ("takeo", "einstein"):
        doc = json.loads((out / f"{stem}.json").read_text())
        assert len(doc["theta"]["r"]) == 3 and len(doc["theta"]["t"]) == 2
        assert isinstance(doc["theta"]["log_s"], float) and len(doc["theta"]["alpha"]) == 4
        e = doc["landmark_error_px"]
        assert set(e) == {"mean", "rmse", "per_point"} and len(e["per_point"]) == 68
        assert e["per_point"][0] is None and e["mean"] < 15
        for suffix in ("texture", "mask", "overlay"):
            assert (out / f"{stem}_{suffix}.png").stat().st_size > 0
    from PIL import Image
    # --texture-size (default 224, as normalize): the 32 x 32 fixture model resampled
    assert Image.open(out / "takeo_texture.png").size == (224, 224)


def _error_line(r):
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1
    return lines[0]


def test_bad_model(tmp_path):
    p = tmp_path / "m.h5"
    p.write_text("no")
    r = run("fit", str(p), "--image", f"{FACES}/takeo.ppm", "--landmarks", f"{FACES}/takeo.pts",
            "--out", str(tmp_path / "o"))
    assert _error_line(r) == f"Error: {p}: not an HDF5 file"


def test_bad_pts(model_path, tmp_path):
    p = tmp_path / "x.pts"
    p.write_text("version: 1\nn_points: 68\n{\n1 2\n}\n")
    r = run("fit", model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks", str(p), "--out", str(tmp_path / "o"))
    assert _error_line(r) == f"Error: {p}: n_points is 68 but 1 points follow"


def test_wrong_count(model_path, tmp_path):
    p = tmp_path / "x.pts"
    p.write_text("version: 1\nn_points: 2\n{\n1 2\n3 4\n}\n")
    r = run("fit", model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks", str(p), "--out", str(tmp_path / "o"))
    assert _error_line(r) == f"Error: {p}: has 2 points, landmark set 'ibug68' has 68"


def test_bad_image(model_path, tmp_path):
    p = tmp_path / "x.png"
    p.write_text("not an image")
    r = run("fit", model_path, "--image", str(p), "--landmarks", f"{FACES}/takeo.pts", "--out", str(tmp_path / "o"))
    assert _error_line(r) == f"Error: {p}: not a readable image (UnidentifiedImageError)"


def test_unpaired(model_path, tmp_path):
    r = run("fit", model_path, "--image", f"{FACES}/takeo.ppm", "--image", f"{FACES}/takeo.ppm",
            "--landmarks", f"{FACES}/takeo.pts", "--out", str(tmp_path / "o"))
    assert _error_line(r) == "Error: got 2 --image but 1 --landmarks; give one .pts file per image"


def test_missing_file_is_usage_error(model_path, tmp_path):
    r = run("fit", model_path, "--image", str(tmp_path / "none.png"), "--landmarks",
            f"{FACES}/takeo.pts", "--out", str(tmp_path / "o"))
    assert r.exit_code == 2 and "does not exist" in r.output


def _aflw21_from_ibug(pts68):
    """AFLW-21 points from iBUG-68 ones: a coinciding iBUG point where there is one, the mean
    of the defining iBUG points for the eye and mouth centres, a placeholder for the ears
    (the model has no ears: unavailable, so not used)."""
    from mmstn_assets.landmark_sets import AFLW21_FROM_IBUG
    out = []
    for _, members in AFLW21_FROM_IBUG:
        idx = [m - 1 for m in members] or [0]
        out.append(pts68[idx].mean(0))
    return np.asarray(out)


def test_fit_aflw21(sfm_model_path, tmp_path):
    """--landmark-set aflw21 with a 21-point file: the 19 available points are used, they fit
    to 1.60 px (the iBUG-68 fit: 1.73 px over 50 points) and the face lands where the iBUG-68
    fit puts it (the two point sets pull t apart by 0.58, 2.35 px)."""
    from mmstn_runtime.io import read_pts, write_pts
    pts = tmp_path / "takeo.pts"
    write_pts(pts, _aflw21_from_ibug(read_pts(f"{FACES}/takeo.pts")))
    out = tmp_path / "out"
    r = run("fit", sfm_model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks", str(pts),
            "--landmark-set", "aflw21", "--out", str(out / "aflw"))
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "aflw" / "takeo.json").read_text())
    assert doc["landmark_set"] == "aflw21" and doc["n_landmarks_used"] == 19
    e = doc["landmark_error_px"]["per_point"]
    assert len(e) == 21 and e[12] is None and e[16] is None
    assert doc["landmark_error_px"]["mean"] < 1.75  # px; measured 1.601
    r = run("fit", sfm_model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks",
            f"{FACES}/takeo.pts", "--out", str(out / "ibug"))
    assert r.exit_code == 0, r.output
    ref = json.loads((out / "ibug" / "takeo.json").read_text())
    dt = np.abs(np.subtract(doc["theta"]["t"], ref["theta"]["t"]))
    assert dt[0] < 0.75 and dt[1] < 2.6, dt  # px; measured 0.581, 2.346
    # pitch and scale trade off on near-frontal inner points: compare where the face lands and
    # its size only (measured: log s -0.4956 vs -0.4910; -0.496 vs -0.434 with an earlier fit)
    assert abs(doc["theta"]["log_s"] - ref["theta"]["log_s"]) < 0.02  # measured 0.0046
    from PIL import Image
    assert Image.open(out / "aflw" / "takeo_texture.png").size == (224, 224)


def test_aflw21_count_mismatch(sfm_model_path, tmp_path):
    r = run("fit", sfm_model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks",
            f"{FACES}/takeo.pts", "--landmark-set", "aflw21", "--out", str(tmp_path / "o"))
    assert _error_line(r) == f"Error: {FACES}/takeo.pts: has 68 points, landmark set 'aflw21' has 21"


def test_fit_into_an_unwritable_folder_is_a_one_line_error(model_path, tmp_path):
    """An output folder that cannot be made gives `Error: <path>: <reason>`, exit 1, and no files."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run("fit", model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks", f"{FACES}/takeo.pts",
            "--out", str(blocker / "out"))
    assert r.exit_code == 1
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {blocker}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_outputs_are_written_atomically(tmp_path, monkeypatch):
    """A failing image save leaves neither the target nor a temporary file behind."""
    import torch
    from PIL import Image

    from mmstn_runtime.io import save_image

    def broken(self, fp, *args, **kwargs):
        Path(fp).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        save_image(tmp_path / "x.png", torch.rand(3, 4, 4))
    assert list(tmp_path.iterdir()) == []


def test_fit_contour_flag(sfm_model_path, tmp_path):
    """The jaw contour is fitted by default (68 points of the SFM), not with --no-contour (52)."""
    used = {}
    for flag in ("--contour", "--no-contour"):
        r = run("fit", sfm_model_path, "--image", f"{FACES}/takeo.ppm", "--landmarks",
                f"{FACES}/takeo.pts", "--out", str(tmp_path / flag), flag)
        assert r.exit_code == 0, r.output
        doc = json.loads((tmp_path / flag / "takeo.json").read_text())
        used[flag] = (doc["n_landmarks_used"], doc["landmark_error_px"]["per_point"][0])
    assert used["--contour"][0] == 68 and used["--contour"][1] is not None
    assert used["--no-contour"] == (52, None)


def test_version():
    from importlib.metadata import version

    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"mmstn, version {version('mmstn')}"


def test_a_bad_pts_in_a_folder_skips_its_photo_and_a_bom_is_read(model_path, tmp_path):
    """A folder run: takeo's .pts with a UTF-8 byte-order mark is read; a malformed .pts beside
    another photo skips that photo (named, counted) instead of ending the run; --strict fails."""
    import shutil

    folder = tmp_path / "photos"
    folder.mkdir()
    shutil.copy(f"{FACES}/takeo.ppm", folder / "takeo.ppm")
    (folder / "takeo.pts").write_bytes(b"\xef\xbb\xbf" + open(f"{FACES}/takeo.pts", "rb").read())
    shutil.copy(f"{FACES}/takeo.ppm", folder / "broken.ppm")
    (folder / "broken.pts").write_text("version: 1\nn_points: 68\n{\n1 2\n}\n")
    r = run("fit", model_path, "--image", str(folder), "--out", str(tmp_path / "o"))
    assert r.exit_code == 0, r.output
    assert f"skipped {folder / 'broken.pts'}: n_points is 68 but 1 points follow" in r.output
    assert "fitted 1 face(s)" in r.output and (tmp_path / "o" / "takeo.json").is_file()
    r = run("fit", model_path, "--image", str(folder), "--out", str(tmp_path / "s"), "--strict")
    assert r.exit_code == 1 and "broken.pts: n_points is 68" in _error_line(r)
