"""Checkpoints are loaded safely (weights_only), bad ones are one-line errors, and a run folder
is never silently overwritten."""
from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mmstn_runtime.cli.main import main as mmstn
from mmstn_runtime.learning import checkpoint as ckmod
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.train import main as train

from tests.runtime.fixture_model import write_fixture_model


class _Trap:
    """Unpickling this object runs ``touch <marker>`` (with the unsafe loader)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def _error_lines(output):
    return [line for line in output.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_synth, tiny_model_path):
    from .conftest import TINY_CONFIG

    d = tmp_path_factory.mktemp("trust_run")
    cfg_path = d / "tiny.toml"
    cfg_path.write_text(TINY_CONFIG.format(model=tiny_model_path))
    train(load_config(cfg_path), tiny_synth, d / "run", max_steps=2)
    return d / "run", cfg_path


def test_the_unsafe_loader_would_run_the_trap(tmp_path):
    """(Check of the test itself: the trap does run under weights_only=False.)"""
    marker = tmp_path / "ran"
    torch.save({"x": _Trap(marker)}, tmp_path / "trap.pt")
    torch.load(tmp_path / "trap.pt", weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("command", ["eval", "normalize", "average", "resume"])
def test_a_booby_trapped_checkpoint_never_runs_code(command, tmp_path, tiny_config, tiny_synth):
    marker = tmp_path / "code-ran"
    run = tmp_path / "run"
    run.mkdir()
    ck = run / "checkpoint.pt"
    torch.save({"localiser": _Trap(marker), "config": {}, "step": 1}, ck)
    data = tmp_path / "data"
    data.mkdir()
    if command == "resume":
        args = ["train", tiny_config, "--data", tiny_synth, "--out", str(run), "--resume"]
    elif command == "average":
        args = ["average", "--checkpoint", str(ck), str(data), "--out", str(tmp_path / "mean.png")]
    else:
        args = [command, "--checkpoint", str(ck), str(data), "--out", str(tmp_path / "out")]
    result = CliRunner().invoke(mmstn, args)
    assert not marker.exists(), "the checkpoint's pickle ran code"
    assert result.exit_code == 1, result.output
    errors = [line for line in _error_lines(result.output) if line.startswith("Error")]
    assert len(errors) == 1 and errors[0].startswith(f"Error: {ck}: not a safe mmstn checkpoint "
                                                     f"(refused to unpickle:"), result.output
    assert "system" in errors[0]


def test_a_training_checkpoint_loads_with_weights_only(tiny_run):
    run, _ = tiny_run
    ck = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ck["step"] == 2 and {"torch", "numpy", "python"} <= set(ck["rng"])


def test_rng_state_round_trip():
    """set_rng_state(rng_state()) brings back the same torch, numpy and python draws
    (including numpy's cached Gaussian)."""
    torch.manual_seed(3)
    np.random.seed(3)
    random.seed(3)
    np.random.standard_normal()  # leaves a cached Gaussian (has_gauss = 1)
    state = ckmod.rng_state()
    first = (torch.rand(4), np.random.standard_normal(3), [random.random() for _ in range(3)])
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    ckmod.set_rng_state(state)
    again = (torch.rand(4), np.random.standard_normal(3), [random.random() for _ in range(3)])
    assert torch.equal(first[0], again[0])
    assert np.array_equal(first[1], again[1])
    assert first[2] == again[2]


@pytest.mark.parametrize("content, why", [(b"", "the checkpoint is empty"),
                                          (None, "truncated or not a torch checkpoint")])
def test_resume_from_an_empty_or_truncated_checkpoint(content, why, tmp_path, tiny_run,
                                                      tiny_config, tiny_synth):
    run = tmp_path / "run"
    run.mkdir()
    whole = (tiny_run[0] / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(whole[: len(whole) // 2] if content is None else content)
    result = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                        str(run), "--resume"])
    assert result.exit_code == 1, result.output
    errors = [line for line in _error_lines(result.output) if not line.startswith("INFO")]
    assert len(errors) == 1 and errors[0].startswith(f"Error: {run / 'checkpoint.pt'}: {why}"), \
        result.output


def test_a_checkpoint_of_another_model_size_names_the_tensor(tmp_path, tiny_run):
    run, _ = tiny_run
    other = write_fixture_model(tmp_path / "other.h5", 16, 16, 3)  # D = 3 instead of 2
    result = CliRunner().invoke(mmstn, ["eval", "--checkpoint", str(run / "checkpoint.pt"),
                                        "--model", str(other), str(tmp_path)])
    assert result.exit_code == 1, result.output
    lines = _error_lines(result.output)
    assert len(lines) == 1 and lines[0].startswith(f"Error: {run / 'checkpoint.pt'}: head")
    assert "in the checkpoint but" in lines[0] and "(8, 1024)" in lines[0] and "(9, 1024) here" in lines[0], lines[0]


def test_read_checkpoint_refuses_a_non_dict(tmp_path):
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ckmod.CheckpointError, match="holds a list"):
        ckmod.read_checkpoint(tmp_path / "list.pt")


def test_train_refuses_a_non_empty_run_folder(tmp_path, tiny_config, tiny_synth):
    """Without --resume or --overwrite a previous run is left exactly as it was."""
    run = tmp_path / "run"
    r1 = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out", str(run),
                                    "--max-steps", "2"])
    assert r1.exit_code == 0, r1.output
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert {"checkpoint.pt", "metrics.csv"} <= set(before)
    r2 = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out", str(run),
                                    "--max-steps", "1"])
    assert r2.exit_code == 1, r2.output
    lines = [line for line in _error_lines(r2.output) if line.startswith("Error")]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {run}: the run folder is not empty"), r2.output
    assert "--resume" in lines[0] and "--overwrite" in lines[0]
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    r3 = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out", str(run),
                                    "--max-steps", "1", "--overwrite"])
    assert r3.exit_code == 0, r3.output
    assert ckmod.read_checkpoint(run / "checkpoint.pt")["step"] == 1
    steps = [line.split(",")[0] for line in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert "2" not in steps  # the old run's rows are gone, not mixed with the new ones


def test_overwrite_and_resume_together_are_refused(tmp_path, tiny_config, tiny_synth):
    result = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                        str(tmp_path / "run"), "--resume", "--overwrite"])
    assert result.exit_code == 1
    assert "not both" in result.output


def test_a_checkpoint_with_legacy_numpy_rng_state_still_loads(tmp_path, tiny_run):
    """Checkpoints written before the change hold numpy's RNG state as an ndarray tuple: plain
    arrays are allowed, and their state still restores."""
    run, _ = tiny_run
    ck = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    np.random.seed(5)
    ck["rng"]["numpy"] = np.random.get_state()  # the old format: ('MT19937', ndarray, ...)
    ck["rng"]["python"] = random.getstate()
    expected = np.random.rand(3)
    torch.save(ck, tmp_path / "old.pt")
    back = ckmod.read_checkpoint(tmp_path / "old.pt")
    assert isinstance(back["rng"]["numpy"][1], np.ndarray)
    np.random.seed(0)
    ckmod.set_rng_state(back["rng"])
    assert np.array_equal(np.random.rand(3), expected)


def test_an_array_of_objects_is_still_refused(tmp_path):
    marker = tmp_path / "code-ran"
    bad = np.empty(1, dtype=object)
    bad[0] = _Trap(marker)
    torch.save({"rng": bad}, tmp_path / "objects.pt")
    with pytest.raises(ckmod.CheckpointError, match="not a safe mmstn checkpoint"):
        ckmod.read_checkpoint(tmp_path / "objects.pt")
    assert not marker.exists()
