"""Training: the loss falls, checkpoints are atomic, resume is exact, torchrun matches."""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mmstn_runtime.learning.checkpoint import save_checkpoint
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.train import main
from tests.conftest import require

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def _rows(run):
    with open(os.path.join(run, "metrics.csv"), newline="") as f:
        return list(csv.DictReader(f))


def _losses(run):
    return [(int(r["step"]), float(r["loss"])) for r in _rows(run) if r["loss"]]


#: `python -c` of the training CLI with every step slowed by ``sys.argv[1]`` seconds (the
#: delay injected from the test, not by a hook in the training code)
_SLOW_CLI = ("import sys, time; import mmstn_runtime.learning.train as t; real = t.step_losses; "
             "delay = float(sys.argv.pop(1)); "
             "t.step_losses = lambda *a, **k: (time.sleep(delay), real(*a, **k))[1]; "
             "from mmstn_runtime.cli.train import cli; cli()")


def _cli(*args, env=None, step_delay=None, **kw):
    e = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    e.update(env or {})
    head = ["-m", "mmstn_runtime.cli.train"] if step_delay is None else ["-c", _SLOW_CLI, str(step_delay)]
    return subprocess.Popen([PY, *head, *args], cwd=ROOT, env=e,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)


def test_few_steps_reduce_loss(tmp_path, tiny_config, tiny_synth):
    """30 steps on 12 tiny renders lower the training loss and write the run folder."""
    cfg = load_config(tiny_config)
    res = main(cfg, tiny_synth, tmp_path / "run", max_steps=30)
    assert res["step"] == 30
    losses = [v for _, v in _losses(tmp_path / "run")]
    assert len(losses) == 30
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.7 * first, (first, last)
    for name in ("checkpoint.pt", "metrics.csv", "curves.png"):
        assert (tmp_path / "run" / name).is_file()
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ck["step"] == 30 and ck["config"]["optim"]["batch_size"] == 4
    assert {"torch", "numpy", "python"} <= set(ck["rng"]) and "sampler" in ck
    rows = _rows(tmp_path / "run")
    assert rows[0]["step"] == "0" and rows[0]["val_landmark_px"]  # the untrained localiser
    assert rows[-1]["val_nme"] and rows[-1]["val_yaw_deg"] and rows[-1]["val_texture"]


def test_checkpoint_atomic_on_failure(tmp_path, monkeypatch):
    """A save that dies half-way leaves the previous checkpoint intact."""
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"step": 1, "w": torch.ones(3)})

    def broken_save(obj, f, *a, **k):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"step": 2, "w": torch.zeros(3)})
    monkeypatch.undo()
    ck = torch.load(path, weights_only=True)
    assert ck["step"] == 1 and torch.equal(ck["w"], torch.ones(3))


_SAVER = """
import os, sys, torch
sys.path.insert(0, {root!r})
from mmstn_runtime.learning import checkpoint as ck
x = torch.randn(1_000_000, generator=torch.Generator().manual_seed(0))
ck.save_checkpoint({path!r}, {{"i": 0, "x": x}})
real = getattr(os, {hook!r})

def hooked(*args):
    real(*args)
    print("inside", flush=True)
    sys.stdin.readline()  # held here until SIGKILLed

setattr(os, {hook!r}, hooked)
ck.save_checkpoint({path!r}, {{"i": 1, "x": x + 1}})
"""


@pytest.mark.parametrize("hook, expected", [("fsync", 0), ("replace", 1)])
def test_checkpoint_never_half_written(hook, expected, tmp_path):
    """A saver SIGKILLed inside its second save (``fsync``: the temporary is written, not yet
    renamed; ``replace``: just renamed) leaves a checkpoint that loads and is one complete
    save; the next save removes the dead saver's temporary. No sleeps: the saver says when
    it is inside the save and waits there."""
    import select

    path = tmp_path / "c.pt"
    p = subprocess.Popen([PY, "-c", _SAVER.format(root=str(ROOT), path=str(path), hook=hook)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([p.stdout], [], [], 120)
        assert ready and p.stdout.readline().strip() == "inside"
        os.kill(p.pid, signal.SIGKILL)
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
    ck = torch.load(path, weights_only=True)
    base = torch.randn(1_000_000, generator=torch.Generator().manual_seed(0))
    assert ck["i"] == expected and torch.equal(ck["x"], base + expected)
    stale = tmp_path / f"c.pt.tmp.{p.pid}"
    assert stale.exists() == (hook == "fsync")
    save_checkpoint(path, {"i": 2})
    assert not stale.exists() and sorted(q.name for q in tmp_path.iterdir()) == ["c.pt"]


def test_sigkill_resume_is_exact(tmp_path, tiny_config, tiny_synth):
    """Killed mid-epoch with SIGKILL and resumed, a run ends at the same step with weights
    equal to an uninterrupted run's (deterministic mode)."""
    steps = "20"
    a = _cli("train", tiny_config, "--data", tiny_synth, "--out", str(tmp_path / "a"),
             "--max-steps", steps)
    out_a = a.communicate(timeout=120)[0].decode()
    assert a.returncode == 0, out_a
    b = _cli("train", tiny_config, "--data", tiny_synth, "--out", str(tmp_path / "b"),
             "--max-steps", steps, step_delay=0.15)
    ck_path = tmp_path / "b" / "checkpoint.pt"
    t0 = time.time()
    killed_at = None
    while time.time() - t0 < 120 and b.poll() is None:
        if ck_path.exists():
            step = torch.load(ck_path, map_location="cpu", weights_only=True)["step"]
            if step >= 7:  # 3 steps per epoch, checkpoints every 3: kill between checkpoints
                time.sleep(0.2)
                os.kill(b.pid, signal.SIGKILL)
                killed_at = step
                break
        time.sleep(0.02)
    b.wait()
    assert killed_at is not None and b.returncode == -signal.SIGKILL
    assert torch.load(ck_path, map_location="cpu", weights_only=True)["step"] < int(steps)
    c = _cli("train", tiny_config, "--data", tiny_synth, "--out", str(tmp_path / "b"),
             "--max-steps", steps, "--resume")
    out_c = c.communicate(timeout=120)[0].decode()
    assert c.returncode == 0, out_c
    ka = torch.load(tmp_path / "a" / "checkpoint.pt", map_location="cpu", weights_only=True)
    kb = torch.load(ck_path, map_location="cpu", weights_only=True)
    assert ka["step"] == kb["step"] == int(steps)
    for k, v in ka["localiser"].items():
        assert torch.equal(v, kb["localiser"][k]), k
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert la == lb  # the metrics rows after the last checkpoint were replaced, not duplicated


def test_torchrun_two_processes_match_one(tmp_path, tiny_config, tiny_synth):
    """2 CPU processes (gloo) with the same global batch follow the one-process loss curve.

    Tolerance: 3e-7 relative at step 1 (measured 6.4e-8, float32 rounding), 2e-4 per step over
    6 Adam steps (measured 1.07e-4 at step 6, 8.9e-5 at step 5; the same in repeated runs).
    The loss terms are rescaled to the global batch and BatchNorm runs over the global batch
    (AllReduceBatchNorm2d), so only float rounding differs.
    """
    torchrun = Path(PY).with_name("torchrun")
    require(torchrun.exists(), f"torchrun is not installed ({torchrun} is missing)")
    one = _cli("train", tiny_config, "--data", tiny_synth, "--out", str(tmp_path / "one"),
               "--max-steps", "6")
    out = one.communicate(timeout=120)[0].decode()
    assert one.returncode == 0, out
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    import socket

    with socket.socket() as probe:  # a free port, not a fixed one another job may hold
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    two = subprocess.run([str(torchrun), "--nproc_per_node=2", f"--master_port={port}",
                          "-m", "mmstn_runtime.cli.train", "train", tiny_config, "--data",
                          tiny_synth, "--out", str(tmp_path / "two"), "--max-steps", "6"],
                         cwd=ROOT, env=env, capture_output=True, timeout=180)
    assert two.returncode == 0, two.stdout.decode()[-2000:] + two.stderr.decode()[-2000:]
    l1, l2 = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert [s for s, _ in l1] == [s for s, _ in l2] == list(range(1, 7))
    assert abs(l1[0][1] - l2[0][1]) <= 3e-7 * abs(l1[0][1])  # measured 6.4e-8
    for (_, a), (_, b) in zip(l1, l2):
        assert abs(a - b) <= 2e-4 * abs(a), (l1, l2)  # measured at most 1.07e-4
    assert l1[-1][1] != l1[0][1]
    print("max relative difference", max(abs(a - b) / abs(a) for (_, a), (_, b) in zip(l1, l2)))
    ck = torch.load(tmp_path / "two" / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ck["world_size"] == 2 and len(ck["rng"]) == 2


def test_init_from_starts_from_another_runs_localiser(tmp_path, tiny_config, tiny_synth):
    """localiser.init_from: a fine-tuning run starts from the given checkpoint's weights (after
    one step at lr 1e-12 they are still those, to 1e-6); another architecture is one error."""
    import pytest

    from mmstn_runtime.learning.checkpoint import CheckpointError

    main(load_config(tiny_config), tiny_synth, tmp_path / "a", max_steps=3)
    cfg = load_config(tiny_config, [f"localiser.init_from={tmp_path / 'a' / 'checkpoint.pt'}",
                                    "optim.lr=1e-12", "log.val_at_start=false"])
    main(cfg, tiny_synth, tmp_path / "b", max_steps=1)
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["localiser"]
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["localiser"]
    fresh = main(load_config(tiny_config, ["optim.lr=1e-12", "log.val_at_start=false"]), tiny_synth,
                 tmp_path / "c", max_steps=1)
    c = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["localiser"]
    floats = [k for k, v in a.items() if v.is_floating_point() and "running" not in k]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in floats)
    assert not all(torch.allclose(a[k], c[k], atol=1e-6) for k in floats) and fresh["step"] == 1
    bad = load_config(tiny_config, [f"localiser.init_from={tmp_path / 'a' / 'checkpoint.pt'}",
                                    "localiser.backbone=mobilenet_v2"])
    with pytest.raises(CheckpointError, match="checkpoint.pt: "):
        main(bad, tiny_synth, tmp_path / "d", max_steps=1)


def test_two_trainings_never_share_a_run_folder(tmp_path, tiny_config, tiny_synth):
    """The run folder's lock: a second training into a folder another holds fails with one line
    (even with --overwrite, which would delete the first's files); a lock left by a finished
    (or killed) run does not block the next."""
    import pytest

    from mmstn_runtime.learning.train import lock_run_folder

    held = lock_run_folder(str(tmp_path / "run"))
    try:
        with pytest.raises(ValueError, match=r"another training is using this run folder \(pid \d+\)"):
            main(load_config(tiny_config), tiny_synth, tmp_path / "run", max_steps=1, overwrite=True)
    finally:
        held.close()
    res = main(load_config(tiny_config), tiny_synth, tmp_path / "run", max_steps=1)
    assert res["step"] == 1 and (tmp_path / "run" / ".lock").exists()
    main(load_config(tiny_config), tiny_synth, tmp_path / "run", max_steps=2, resume=True)


def test_resume_of_a_finished_run_writes_no_row_twice(tmp_path, tiny_config, tiny_synth):
    """Issue 18: --resume on a run already at its last step validated again and appended the
    last metrics row a second time; now the run stands as it was (rows and checkpoint)."""
    run = tmp_path / "run"
    res = main(load_config(tiny_config), tiny_synth, run, max_steps=2)
    rows = (run / "metrics.csv").read_text()
    ckpt = (run / "checkpoint.pt").read_bytes()
    again = main(load_config(tiny_config), tiny_synth, run, max_steps=2, resume=True)
    assert (run / "metrics.csv").read_text() == rows
    assert [r["step"] for r in _rows(run)].count("2") == 1
    assert (run / "checkpoint.pt").read_bytes() == ckpt
    assert again["step"] == 2 and again["val"] == res["val"]
    more = main(load_config(tiny_config), tiny_synth, run, max_steps=3, resume=True)  # still goes on
    assert more["step"] == 3 and [r["step"] for r in _rows(run)][-1] == "3"
