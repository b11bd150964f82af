"""A short training run on real 300-W faces (the configs/300w.toml recipe, scaled down, with
augmentation): the landmark loss falls and every artefact of a run is written."""
from __future__ import annotations

import csv
import os

from mmstn_runtime.learning.config import merge_config
from mmstn_runtime.learning.train import main
from tests.conftest import SHARED_DATA, requires

W300 = SHARED_DATA / "300w" / "trainset" / "lfpw"
needs_300w = requires((W300 / "image_0001.pts").is_file(), "../shared/data/300w is not present")


@needs_300w
def test_short_real_run_writes_every_artefact(tmp_path, sfm_build):
    data = tmp_path / "faces"
    data.mkdir()
    stems = sorted(p[:-4] for p in os.listdir(W300) if p.endswith(".pts"))[:20]
    for s in stems:  # links: the shared data stays where it is
        for ext in (".jpg", ".pts"):
            os.symlink(W300 / (s + ext), data / (s + ext))
    cfg = merge_config({
        "model": {"path": str(sfm_build[0]), "grid_size": 56}, "data": {"input_size": 64, "crop": "landmarks",
                                                     "margin": 1.4, "val_fraction": 0.2},
        "augment": {"enabled": True}, "localiser": {"fill": 0.7},
        # per-texel means: 24 steps show the loop working, not the balance of the objective
        # (tested term by term in test_objective.py; at the original's balance the first
        # steps are spent on the image terms)
        "loss": {"normalisation": "mean"},
        "optim": {"lr": 5e-4, "batch_size": 4, "epochs": 20, "schedule": "constant",
                  "warmup_steps": 6},
        "log": {"every": 1, "checkpoint_every": 0, "val_every_epochs": 2, "tensorboard": True,
                "progress": False},
        "run": {"threads": 1, "seed": 0}})
    run = tmp_path / "run"
    res = main(cfg, str(data), run, max_steps=24)
    assert res["step"] == 24
    for name in ("checkpoint.pt", "best.pt", "metrics.csv", "curves.png", "config.json",
                 "report.html"):
        assert (run / name).is_file(), name
    events = [f for _, _, fs in os.walk(run / "tensorboard") for f in fs if "tfevents" in f]
    assert events and os.path.getsize(os.path.join(run / "tensorboard", events[0])) > 100
    html = (run / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 1 and "Last validation" in html
    with open(run / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    lm = [float(r["landmark"]) for r in rows if r["landmark"]]
    assert sum(lm[-6:]) / 6 < 0.7 * sum(lm[:6]) / 6, lm
    val = [r for r in rows if r["val_landmark_px"]]
    assert len(val) >= 3 and all(r["val_nme"] for r in val)
    wall = [float(r["wall_s"]) for r in rows]
    assert all(b >= a for a, b in zip(wall, wall[1:])) and wall[-1] > 0
