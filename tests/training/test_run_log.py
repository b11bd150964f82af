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
