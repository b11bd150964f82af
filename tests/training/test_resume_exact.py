"""Resume is exact with the shipped cosine schedule (with warm-up), a checkpoint in the middle
of an epoch, and random draws of torch, numpy and python in every step (as augmentation
would make): the weights and the loss rows equal an uninterrupted run's."""
from __future__ import annotations

import csv
import random

import numpy as np
import pytest
import torch

import mmstn_runtime.learning.train as train_module
from mmstn_runtime.learning.checkpoint import read_checkpoint
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.objective import step_losses as real_step_losses

from .conftest import TINY_CONFIG

STEPS = 12  # 4 epochs of 3 steps


class _Interrupted(Exception):
    pass


def _config(tmp_path, tiny_model_path):
    text = (TINY_CONFIG.replace('schedule = "constant"', 'schedule = "cosine"\nwarmup_steps = 3')
            .replace("epochs = 50", "epochs = 4").replace("checkpoint_every = 3", "checkpoint_every = 2"))
    assert 'schedule = "cosine"' in text and "checkpoint_every = 2" in text
    path = tmp_path / "cosine.toml"
    path.write_text(text.format(model=tiny_model_path))
    return load_config(path)


def _random_step_losses(interrupt_at=None):
    """step_losses with a loss scale drawn from torch, numpy and python's RNGs (so the weights
    depend on every RNG state), optionally raising before step ``interrupt_at``."""
    calls = {"n": 0}

    def step_losses(stn, localiser, batch, cfg, world):
        calls["n"] += 1
        if interrupt_at is not None and calls["n"] == interrupt_at:
            raise _Interrupted
        loss, terms, weights = real_step_losses(stn, localiser, batch, cfg, world)
        scale = 1.0 + 0.5 * float(torch.rand(())) + 0.5 * np.random.rand() + 0.5 * random.random()
        return loss * scale, terms, weights

    return step_losses


def _losses(run):
    with open(run / "metrics.csv", newline="") as f:
        return [(int(r["step"]), float(r["loss"]), float(r["lr"])) for r in csv.DictReader(f) if r["loss"]]


def test_resume_mid_epoch_with_cosine_and_random_draws_is_exact(tmp_path, tiny_model_path, tiny_synth,
                                                               monkeypatch):
    cfg = _config(tmp_path, tiny_model_path)
    monkeypatch.setattr(train_module, "step_losses", _random_step_losses())
    train_module.main(cfg, tiny_synth, tmp_path / "a")

    monkeypatch.setattr(train_module, "step_losses", _random_step_losses(interrupt_at=6))
    with pytest.raises(_Interrupted):
        train_module.main(cfg, tiny_synth, tmp_path / "b")
    ck = read_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert ck["step"] == 4 and ck["batch_in_epoch"] == 1  # the last checkpoint is mid-epoch
    lr_at_checkpoint = ck["scheduler"]["_last_lr"][0]
    assert 0 < lr_at_checkpoint < cfg["optim"]["lr"]  # cosine under way, warm-up over
    # another process state before the resume: the RNGs must come from the checkpoint
    torch.manual_seed(123)
    np.random.seed(123)
    random.seed(123)
    monkeypatch.setattr(train_module, "step_losses", _random_step_losses())
    train_module.main(cfg, tiny_synth, tmp_path / "b", resume=True)

    ka, kb = (read_checkpoint(tmp_path / r / "checkpoint.pt") for r in ("a", "b"))
    assert ka["step"] == kb["step"] == STEPS
    for k, v in ka["localiser"].items():
        assert torch.equal(v, kb["localiser"][k]), k
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert [s for s, _, _ in la] == list(range(1, STEPS + 1))
    assert la == lb
    lrs = [lr for _, _, lr in la]
    assert len(set(lrs)) > 6  # the schedule really varies over the run

