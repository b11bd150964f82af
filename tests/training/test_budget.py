"""run.max_minutes ends a run on time, as at its last step; best.pt follows the validation NME."""
from __future__ import annotations

import csv

from mmstn_runtime.learning.checkpoint import read_checkpoint
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.train import main


def test_wall_clock_budget_ends_the_run(tmp_path, tiny_config, tiny_synth, monkeypatch):
    cfg = load_config(tiny_config)
    cfg["run"]["max_minutes"] = 0.5 / 60  # half a second
    monkeypatch.setenv("MMSTN_TEST_STEP_DELAY", "0.2")
    res = main(cfg, tiny_synth, tmp_path / "run", max_steps=200)
    assert 1 <= res["step"] < 20
    ck = read_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck["step"] == res["step"] and ck["wall_s"] > 0.5
    with open(tmp_path / "run" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows[-1]["val_landmark_px"]  # the final validation ran


def test_best_checkpoint_is_the_lowest_validation(tmp_path, tiny_config, tiny_synth):
    cfg = load_config(tiny_config)
    main(cfg, tiny_synth, tmp_path / "run", max_steps=12)
    with open(tmp_path / "run" / "metrics.csv", newline="") as f:
        vals = [(int(r["step"]), float(r["val_nme"])) for r in csv.DictReader(f)
                if r["val_nme"] and int(r["step"]) > 0]
    best_step = min(vals, key=lambda v: v[1])[0]
    best = read_checkpoint(tmp_path / "run" / "best.pt")
    assert best["step"] == best_step and len(vals) >= 2
    assert best["best_val"] == min(v for _, v in vals)
