"""run.max_minutes ends a run on time, as at its last step; best.pt follows the validation NME."""
from __future__ import annotations

import csv

from mmstn_runtime.learning.checkpoint import read_checkpoint
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.train import main


def _slow_steps(monkeypatch, seconds: float) -> None:
    """Every training step takes ``seconds`` longer (the delay injected here, not by a hook in
    the training code)."""
    import time

    import mmstn_runtime.learning.train as train

    real = train.step_losses

    def slow(*args, **kwargs):
        time.sleep(seconds)
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "step_losses", slow)


def test_wall_clock_budget_ends_the_run(tmp_path, tiny_config, tiny_synth, monkeypatch):
    cfg = load_config(tiny_config)
    cfg["run"]["max_minutes"] = 0.5 / 60  # half a second
    _slow_steps(monkeypatch, 0.2)
    res = main(cfg, tiny_synth, tmp_path / "run", max_steps=200)
    assert 1 <= res["step"] < 20 and res["stopped_by_budget"]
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


def test_the_budget_sets_the_progress_bar_and_the_last_line(tmp_path, tiny_config, tiny_synth,
                                                             monkeypatch):
    """With run.max_minutes (given by --set) the bar ends where the budget will (not at the
    200 steps asked for), and the last line says the budget stopped the run."""
    import re

    from click.testing import CliRunner

    from mmstn_runtime.cli.main import main as mmstn

    _slow_steps(monkeypatch, 0.1)
    r = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                   str(tmp_path / "run"), "--max-steps", "200", "--progress",
                                   "--set", "run.max_minutes=0.02"])  # 1.2 s
    assert r.exit_code == 0, r.output
    last = r.output.strip().splitlines()[-1]
    planned = re.search(r"stopped by run.max_minutes = 0.02 before step (\d+)\)", last)
    assert planned and int(planned.group(1)) == 150, last  # the tiny config's 50 epochs x 3
    totals = [int(t) for t in re.findall(r"\d+/(\d+) \[", r.output)]
    # the bar's end follows the budget: about 1.2 s / 0.1 s a step, not 150
    assert totals and totals[-1] < 40 and max(totals[2:] or [0]) < 60, totals[-5:]
    assert "No artists" not in r.output  # matplotlib's empty-legend warning
