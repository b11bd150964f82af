"""Bad values and bad places are one-line errors (issue 9, item 8), never a traceback, a hang
or a silent exit 0."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from mmstn_runtime.cli.main import main as mmstn
from mmstn_runtime.learning.config import ConfigError, merge_config

ROOT = Path(__file__).resolve().parents[2]


def _one_error(result):
    lines = [line for line in result.output.splitlines() if line.strip() and not line.startswith("INFO")]
    assert result.exit_code == 1 and len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


@pytest.mark.parametrize("section, key, value, message", [
    ("optim", "batch_size", 0, "optim.batch_size must be >= 1, got 0"),
    ("log", "every", 0, "log.every must be >= 1, got 0"),
    ("run", "threads", -1, "run.threads must be >= 0, got -1"),
    ("data", "input_size", 0, "data.input_size must be >= 16, got 0"),
    ("optim", "lr", 0.0, "optim.lr must be > 0, got 0.0"),
    ("optim", "lr", float("nan"), "optim.lr must be finite, got nan"),
    ("data", "val_fraction", 1.0, "data.val_fraction must be < 1, got 1.0"),
    # issue 18: tracebacks (a 240 GB allocation, thousands of threads, an overflow at step 1)
    ("optim", "lr", 1e300, "optim.lr must be <= 10, got 1e+300"),
    ("model", "grid_size", 100000, "model.grid_size must be <= 1024, got 100000"),
    ("data", "input_size", 100000, "data.input_size must be <= 1024, got 100000"),
    ("run", "threads", 100000, "run.threads must be <= 256, got 100000"),
    ("loss", "siamese", 1e300, "loss.siamese must be <= 1e+12, got 1e+300"),
])
def test_config_values_out_of_range(section, key, value, message):
    with pytest.raises(ConfigError) as e:
        merge_config({section: {key: value}}, "bad.toml")
    assert str(e.value) == f"bad.toml: {message}"


def test_config_defaults_and_shipped_configs_pass_the_ranges():
    from mmstn_runtime.learning.config import DEFAULT_CONFIG, load_config

    merge_config({s: dict(v) for s, v in DEFAULT_CONFIG.items()})
    for path in sorted((ROOT / "configs").glob("*.toml")):
        load_config(path)


def test_train_with_batch_size_zero_is_one_line(tmp_path, tiny_config, tiny_synth):
    Path(tiny_config).write_text(Path(tiny_config).read_text().replace("batch_size = 4", "batch_size = 0"))
    line = _one_error(CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                                 str(tmp_path / "run")]))
    assert line == f"Error: {tiny_config}: optim.batch_size must be >= 1, got 0"
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("env, message", [
    ({"RANK": "0", "WORLD_SIZE": "0"}, "environment: WORLD_SIZE=0 must be at least 1"),
    ({"RANK": "5", "WORLD_SIZE": "2"}, "environment: RANK=5 must be in 0..1 (WORLD_SIZE=2)"),
    ({"RANK": "x", "WORLD_SIZE": "2"}, "environment: RANK='x', WORLD_SIZE='2', LOCAL_RANK='0': expected integers"),
    # issue 18: one without the other ran silently as a single process
    ({"RANK": "1"}, "environment: RANK='1' is set but WORLD_SIZE is not (torchrun sets both; "
                    "unset RANK for one process)"),
    ({"WORLD_SIZE": "2"}, "environment: WORLD_SIZE='2' is set but RANK is not (torchrun sets "
                          "both; unset WORLD_SIZE for one process)"),
])
def test_a_bad_torchrun_environment_is_one_line(env, message, tmp_path, tiny_config, tiny_synth, monkeypatch):
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    line = _one_error(CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                                 str(tmp_path / "run"), "--max-steps", "1"]))
    assert line == f"Error: {message}"


def test_a_missing_peer_times_out_with_a_message(tmp_path, tiny_config, tiny_synth):
    """Rank 1 of 2 with nobody at the rendezvous gives up after MMSTN_DIST_TIMEOUT_S."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=str(ROOT), RANK="1", WORLD_SIZE="2", LOCAL_RANK="0",
               MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), MMSTN_DIST_TIMEOUT_S="3",
               OMP_NUM_THREADS="1")
    try:
        done = subprocess.run([sys.executable, "-m", "mmstn_runtime.cli.train", "train", tiny_config,
                               "--data", tiny_synth, "--out", str(tmp_path / "run"), "--max-steps", "1"],
                              capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    except subprocess.TimeoutExpired:
        pytest.fail("a launch with a missing peer hung")
    errors = [line for line in done.stderr.splitlines() if line.startswith("Error")]
    assert done.returncode == 1 and len(errors) == 1, done.stderr[-2000:]
    assert errors[0].startswith("Error: distributed start: the 2 processes did not all join at "
                                f"127.0.0.1:{port} within 3 s (rank 1"), errors[0]


def test_negative_max_steps_is_refused(tmp_path, tiny_config, tiny_synth):
    result = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                        str(tmp_path / "run"), "--max-steps", "-1"])
    assert result.exit_code == 2 and "-1 is not in the range x>=0" in result.output
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["eval", "normalize", "average"])
def test_negative_threads_and_zero_batch_are_refused(command, tmp_path):
    ck = tmp_path / "c.pt"
    ck.write_bytes(b"x")
    out = ["--out", str(tmp_path / ("o.png" if command == "average" else "o"))]
    for option, value, text in (("--threads", "-1", "-1 is not in the range 0<=x<=256"),
                                ("--threads", "100000", "100000 is not in the range 0<=x<=256"),
                                ("--batch-size", "0", "0 is not in the range x>=1")):
        result = CliRunner().invoke(mmstn, [command, "--checkpoint", str(ck), str(tmp_path), *out, option, value])
        assert result.exit_code == 2 and text in result.output, result.output


def test_an_unwritable_output_folder_is_one_line(tmp_path, tiny_model_path, tiny_config, tiny_synth):
    """(Run as root, a read-only folder is writable; a path below a file fails for everyone.)"""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    target = blocker / "out"
    r = CliRunner().invoke(mmstn, ["synth", tiny_model_path, "-n", "1", "-o", str(target), "--size", "24",
                                   "--no-progress"])
    assert _one_error(r) == f"Error: {target}: Not a directory"
    r = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out", str(target),
                                   "--max-steps", "1"])
    assert _one_error(r) == f"Error: {target}: Not a directory"


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_synth, tiny_model_path):
    from mmstn_runtime.learning.config import load_config
    from mmstn_runtime.learning.train import main

    from .conftest import TINY_CONFIG

    d = tmp_path_factory.mktemp("one_line_run")
    (d / "tiny.toml").write_text(TINY_CONFIG.format(model=tiny_model_path))
    main(load_config(d / "tiny.toml"), tiny_synth, d / "run", max_steps=1)
    return d / "run" / "checkpoint.pt"


def test_a_one_pixel_photo_is_skipped_by_normalize(tmp_path, trained):
    from PIL import Image

    from .conftest import write_image

    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (1, 1), (200, 10, 10)).save(photos / "dot.png")
    write_image(photos / "face.png", size=(40, 30))
    result = CliRunner().invoke(mmstn, ["normalize", "--checkpoint", str(trained), str(photos),
                                        "--out", str(tmp_path / "norm"), "--crop", "none"])
    assert result.exit_code == 0, result.output
    assert "normalised 1 face(s) of 1 image(s)" in result.output and "skipped 1 " in result.output
    assert (tmp_path / "norm" / "face_texture.png").is_file() and not (tmp_path / "norm" / "dot.json").exists()
    strict = CliRunner().invoke(mmstn, ["normalize", "--checkpoint", str(trained), str(photos),
                                        "--out", str(tmp_path / "norm2"), "--strict", "--crop", "none"])
    assert _one_error(strict) == f"Error: {photos / 'dot.png'}: the image is 1x1 px, too small to sample (at least 2x2)"


def test_a_run_that_fails_before_its_first_checkpoint_leaves_nothing_that_blocks_a_retry(
        tmp_path, tiny_config, tiny_synth, monkeypatch):
    """Issue 18: a run that failed at step 1 left config.json and metrics.csv, so the retry was
    refused ('the run folder is not empty'); a run with a checkpoint keeps its files."""
    import mmstn_runtime.learning.train as train

    real = train.step_losses
    calls = []

    def fail_at_step_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("value cannot be converted to type float without overflow")
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "step_losses", fail_at_step_2)
    run = tmp_path / "run"
    args = ["train", tiny_config, "--data", tiny_synth, "--out", str(run), "--max-steps", "4"]
    r = CliRunner().invoke(mmstn, args)
    assert r.exit_code != 0 and "overflow" in repr(r.exception)
    assert sorted(p.name for p in run.iterdir()) == [".lock"]
    monkeypatch.setattr(train, "step_losses", real)
    r = CliRunner().invoke(mmstn, args)
    assert r.exit_code == 0, r.output
    assert "trained to step 4" in r.output
    calls.clear()
    monkeypatch.setattr(train, "step_losses", fail_at_step_2)  # a checkpoint at step 1, then the failure
    r = CliRunner().invoke(mmstn, ["train", tiny_config, "--data", tiny_synth, "--out",
                                   str(tmp_path / "kept"), "--max-steps", "8", "--set",
                                   "log.checkpoint_every=1"])
    assert r.exit_code != 0
    assert {"checkpoint.pt", "config.json", "metrics.csv"} <= {p.name for p in (tmp_path / "kept").iterdir()}


def test_average_of_a_folder_with_a_damaged_texture_is_one_line(tmp_path):
    """Issue 18: a broken STEM_texture.png in a `mmstn normalize` folder was a traceback."""
    from PIL import Image

    folder = tmp_path / "norm"
    folder.mkdir()
    (folder / "a_texture.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    Image.new("L", (8, 8), 255).save(folder / "a_mask.png")
    r = CliRunner().invoke(mmstn, ["average", str(folder), "--out", str(tmp_path / "mean.png")])
    assert _one_error(r) == f"Error: {folder / 'a_texture.png'}: not a readable image (UnidentifiedImageError)"
    assert not (tmp_path / "mean.png").exists()
