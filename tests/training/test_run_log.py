"""metrics.csv on resume: rows after the checkpoint are dropped, and the file is replaced whole."""
from __future__ import annotations

import csv
import pathlib

import pytest

from mmstn_runtime.learning.run_log import append_metrics, truncate_metrics


def _steps(path):
    with open(path, newline="") as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


@pytest.fixture()
def metrics(tmp_path):
    path = tmp_path / "metrics.csv"
    for step in (0, 20, 40, 60, 80):
        append_metrics(path, {"step": step, "loss": 1.0 / (step + 1)})
    return path


def test_rows_after_the_step_are_dropped(metrics):
    truncate_metrics(metrics, 40)
    assert _steps(metrics) == [0, 20, 40]
    append_metrics(metrics, {"step": 60, "loss": 0.5})  # the resumed run goes on appending
    assert _steps(metrics) == [0, 20, 40, 60]


def test_a_failed_rewrite_keeps_the_old_file_whole(metrics, monkeypatch):
    before = metrics.read_bytes()

    def fail(self, *args, **kwargs):
        self.write_bytes(b"step,epo")  # half a file, then the crash
        raise OSError("disk full")

    monkeypatch.setattr(pathlib.Path, "write_text", fail)
    with pytest.raises(OSError, match="disk full"):
        truncate_metrics(metrics, 20)
    assert metrics.read_bytes() == before
    assert sorted(p.name for p in metrics.parent.iterdir()) == ["metrics.csv"]


def test_no_file_is_a_no_op(tmp_path):
    truncate_metrics(tmp_path / "metrics.csv", 10)
    assert not (tmp_path / "metrics.csv").exists()


def test_curves_of_real_data_have_no_empty_pose_panel_and_no_warning(tmp_path):
    """Validation without pose labels (real photos): two panels, no empty-legend warning;
    with pose labels (synthetic renders): three."""
    import warnings

    from PIL import Image

    from mmstn_runtime.learning.run_log import write_curves

    real, synth = tmp_path / "real.csv", tmp_path / "synth.csv"
    for step in (0, 10, 20):
        row = {"step": step, "loss": 1.0 / (step + 1), "landmark": 2.0 / (step + 1),
               "val_landmark_px": 5.0 - step / 10, "val_nme": 0.1 - step / 1000}
        append_metrics(real, row)
        append_metrics(synth, dict(row, val_yaw_deg=3.0, val_pitch_deg=2.0, val_roll_deg=1.0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        write_curves(real, str(tmp_path / "real.png"))
        write_curves(synth, str(tmp_path / "synth.png"))
    assert not [w for w in caught if "artists" in str(w.message)], [str(w.message) for w in caught]
    w_real, w_synth = Image.open(tmp_path / "real.png").size[0], Image.open(tmp_path / "synth.png").size[0]
    assert w_real / w_synth == pytest.approx(10 / 15, abs=0.01)  # 2 panels of 3
