"""Landmarks that cannot define a face are bad input, not a 0.00 px fit."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from mmstn_runtime.cli.main import main
from mmstn_runtime.fitting.fit import fit_landmarks


def _write_pts(path, points):
    path.write_text("version: 1\nn_points: 68\n{\n" + "".join(f"{x} {y}\n" for x, y in points) + "}\n")
    return path


def _face_points(model, centre=(100.0, 80.0), size=60.0):
    """Plausible landmarks: the model's landmark uv scaled into the image."""
    uv, _ = model.landmarks("ibug68")
    return [(centre[0] + size * (u - 0.5), centre[1] + size * (v - 0.5)) for u, v in uv.tolist()]


@pytest.mark.parametrize("case", ["all at one point", "on one line"])
def test_fit_landmarks_refuses_degenerate_points(case, model64):
    good = torch.tensor(_face_points(model64), dtype=torch.float64)
    bad = torch.full((68, 2), 40.0, dtype=torch.float64)
    if case == "on one line":
        bad[:, 0] = torch.arange(68, dtype=torch.float64)
    lms = torch.stack([good, bad])
    with pytest.raises(ValueError, match=rf"batch item 1: the landmarks are degenerate \({case}"):
        fit_landmarks(model64, lms)


@pytest.mark.parametrize("tol", [float("nan"), float("inf"), -1e-6])
def test_fit_landmarks_refuses_a_bad_tol(tol, model64):
    """A NaN tol never equals a decrease (the contour rounds could not end): refused at once."""
    lms = torch.tensor(_face_points(model64), dtype=torch.float64)[None]
    with pytest.raises(ValueError, match=r"^tol must be a finite number >= 0, got "):
        fit_landmarks(model64, lms, tol=tol)


def test_a_small_but_genuine_face_still_fits(model64):
    """The spread limit (0.5 px) is far below a real face: an 8 px face fits."""
    lms = torch.tensor(_face_points(model64, size=8.0), dtype=torch.float64)[None]
    res = fit_landmarks(model64, lms)
    assert float(res.mean_error[0]) < 1.0 and float(res.theta[0, 5]) > -10
    # the scale is the face's: 8 px over the model's width (a 60 px face is 2.0 higher in log s)
    assert abs(float(res.theta[0, 5]) - math.log(8.0 / model64.width_mm())) < 0.15


@pytest.mark.parametrize("case, message", [
    ("identical", "the landmarks are degenerate (all at one point"),
    ("far", "is far outside the 200x160 image")])
def test_fit_cli_reports_degenerate_landmarks(case, message, tmp_path, model_path, model64):
    image = tmp_path / "face.png"
    Image.fromarray(np.zeros((160, 200, 3), np.uint8)).save(image)
    if case == "identical":
        points = [(50.0, 50.0)] * 68
    else:  # a face drawn 1e5 px to the right: the .pts of another image
        points = [(x + 1e5, y) for x, y in _face_points(model64)]
    pts = _write_pts(tmp_path / "face.pts", points)
    result = CliRunner().invoke(main, ["fit", model_path, "--image", str(image), "--landmarks",
                                       str(pts), "--out", str(tmp_path / "out")])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1, result.output
    assert lines[0].startswith(f"Error: {pts}: ") and message in lines[0], lines[0]
    assert not (tmp_path / "out").exists()


def test_a_fit_that_ends_in_nan_writes_nothing(tmp_path, model_path, model64, monkeypatch):
    """(Whatever the cause) a non-finite theta is an error, never a JSON with a bare NaN."""
    import mmstn_runtime.fitting.fit as fit_module

    real = fit_module.fit_landmarks

    def broken(*args, **kwargs):
        res = real(*args, **kwargs)
        theta = res.theta.clone()
        theta[0, 6] = float("nan")
        return res._replace(theta=theta)

    monkeypatch.setattr(fit_module, "fit_landmarks", broken)
    image = tmp_path / "face.png"
    Image.fromarray(np.zeros((160, 200, 3), np.uint8)).save(image)
    pts = _write_pts(tmp_path / "face.pts", _face_points(model64))
    result = CliRunner().invoke(main, ["fit", model_path, "--image", str(image), "--landmarks",
                                       str(pts), "--out", str(tmp_path / "out")])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and lines == [f"Error: {pts}: the fit did not converge (NaN or inf "
                                               "in theta); nothing was written"], result.output
    assert not (tmp_path / "out").exists()
