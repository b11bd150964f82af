"""The localiser shipped in weights/: the default of `mmstn eval` / `normalize`, on real faces."""
from __future__ import annotations

import json
import os

import pytest
from click.testing import CliRunner

from mmstn_runtime.cli.main import main as mmstn
from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS
from tests.conftest import SHARED_DATA, requires

TEST = SHARED_DATA / "300w" / "testset" / "helen"
# skips locally, fails in CI (MMSTN_REQUIRE_DATA=1): the weights are committed, the data mirrored
pytestmark = [requires(os.path.isfile(DEFAULT_WEIGHTS), f"{DEFAULT_WEIGHTS} (the shipped weights) is not present"),
              requires(TEST.is_dir(), "../shared/data/300w is not present")]


@pytest.fixture(scope="module")
def model_300w(sfm_300w_model):
    """The model of the shipped localiser (`make model-300w`), built here."""
    return sfm_300w_model


def _twelve_faces(tmp_path):
    data = tmp_path / "faces"
    data.mkdir()
    stems = sorted(p[:-4] for p in os.listdir(TEST) if p.endswith(".pts"))[:12]
    for s in stems:
        for ext in (".jpg", ".pts"):
            os.symlink(TEST / (s + ext), data / (s + ext))
    return data


def test_eval_without_checkpoint_uses_the_shipped_localiser(tmp_path, model_300w):
    data = _twelve_faces(tmp_path)
    r = CliRunner().invoke(mmstn, ["eval", str(data), "--model", str(model_300w),
                                   "--out", str(tmp_path / "e"), "--threads", "1"])
    assert r.exit_code == 0, r.output
    assert "using the shipped localiser" in r.output
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())["landmarks_300w"]
    sub = m["subsets"]["68"]
    assert sub["n_points"] == 68 and m["n_faces"] == 12
    from mmstn_runtime.io import read_pts
    import numpy as np

    preds = sorted((tmp_path / "e" / "predictions").glob("*.pts"))
    assert len(preds) == 12
    for p in preds:  # 68 of 68 points, the inner mouth corners 61 and 65 included
        pts = read_pts(p)
        assert pts.shape == (68, 2) and np.isfinite(pts).all(), p
    # these 12 faces measure 4.90 % with the file shipped since 2026-12-23 20:10
    # (configs/300w-lp-wing-deep6.toml; 4.76 % on all 554); the eighth cycle it started from
    # 4.89 %, the seventh 4.92 % (so the bound fails with it), the sixth 4.96 %, the fifth 5.06 %, the file of
    # 2026-12-21 5.21 %, an untrained localiser about 22 %
    assert sub["outer_eye"]["mean"] < 0.0491, sub["outer_eye"]


def test_flip_average_of_the_shipped_localiser(tmp_path, model_300w):
    """`--flip-average` (learning/flip_average.py) on the same 12 faces: one averaged theta per
    face, written as 68 finite points, scored lower than the plain localiser."""
    data = _twelve_faces(tmp_path)
    r = CliRunner().invoke(mmstn, ["eval", str(data), "--model", str(model_300w), "--flip-average",
                                   "--out", str(tmp_path / "e"), "--threads", "1"])
    assert r.exit_code == 0, r.output
    sub = json.loads((tmp_path / "e" / "metrics.json").read_text())["landmarks_300w"]["subsets"]["68"]
    assert sub["n_points"] == 68
    # measured 4.77 % on these 12 faces (the plain localiser: 4.90 %, so the bound fails without
    # the averaging; the eighth cycle averaged: 4.77 %, the seventh 4.80 %); on all 554 4.69 % (4.76 %)
    assert sub["outer_eye"]["mean"] < 0.0481, sub["outer_eye"]
    r = CliRunner().invoke(mmstn, ["eval", str(data), "--flip-average", "--predictions",
                                   str(tmp_path / "e" / "predictions")])
    assert r.exit_code == 2 and "--flip-average runs a localiser" in r.output
    from mmstn_runtime import load_localiser
    from mmstn_runtime.learning.flip_average import FlipAveraged

    stn, loc = load_localiser(model_path=model_300w, flip_average=True)
    assert isinstance(loc, FlipAveraged) and loc.config["data"]["input_size"] == 128
    assert not isinstance(load_localiser(model_path=model_300w)[1], FlipAveraged)


def test_a_missing_model_file_names_make_model_300w(tmp_path, monkeypatch):
    import mmstn_runtime.learning.shipped as shipped

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(shipped, "REPO_ROOT", str(tmp_path))
    (tmp_path / "p").mkdir()
    r = CliRunner().invoke(mmstn, ["normalize", str(tmp_path / "p"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1
    assert "the model file of" in r.output and "build it with `make model-300w`" in r.output
