"""`mmstn average-weights`: the mean of localisers of one architecture, refused across kinds."""
from __future__ import annotations

import copy

import pytest
import torch
from click.testing import CliRunner

from mmstn_runtime.cli.main import main as mmstn
from mmstn_runtime.learning.average_weights import average_checkpoints
from mmstn_runtime.learning.builders import build_localiser, load_model
from mmstn_runtime.learning.checkpoint import CheckpointError, load_for_inference, save_checkpoint
from mmstn_runtime.learning.config import load_config


def _run(tmp_path, cfg, name, seed, step=0, drop=None):
    """A checkpoint of a localiser with random weights and BatchNorm statistics (``seed``;
    integer tensors ``step + seed``), without the tensor ``drop``."""
    torch.manual_seed(seed)
    loc = build_localiser(cfg, load_model(cfg))
    with torch.no_grad():
        for t in loc.state_dict().values():
            if t.is_floating_point():
                t.copy_(torch.rand_like(t) + 0.5)  # positive: running_var stays valid
            else:
                t.fill_(step + seed)
    path = tmp_path / name
    state = {k: v for k, v in loc.state_dict().items() if k != drop}
    save_checkpoint(path, {"localiser": state, "config": cfg, "n_params": 8,
                           "input_size": cfg["data"]["input_size"], "optimizer": {}})
    return path, {k: v.clone() for k, v in loc.state_dict().items()}


def test_the_average_is_the_mean_of_every_float_tensor(tmp_path, tiny_config):
    cfg = load_config(tiny_config)
    # the largest integers first: the maximum, not the last checkpoint's
    (a, sa), (b, sb), (c, sc) = (_run(tmp_path, cfg, f"{n}.pt", s) for n, s in (("a", 3), ("b", 1), ("c", 2)))
    avg = average_checkpoints([a, b, c])
    assert set(avg["localiser"]) == set(sa) and avg["averaged_from"] == [str(a), str(b), str(c)]
    n_float = 0
    for name, t in avg["localiser"].items():
        if t.is_floating_point():
            n_float += 1
            # unequal weights: a dropped checkpoint or a swapped tensor would not match
            want = (sa[name].double() + sb[name].double() + sc[name].double()) / 3
            assert t.dtype == sa[name].dtype
            assert torch.allclose(t.double(), want, rtol=0, atol=1e-6), name
        else:
            assert torch.equal(t, sa[name]) and not torch.equal(t, sc[name]), name  # the maximum
    assert n_float > 10  # weights, biases and BatchNorm statistics
    assert "optimizer" not in avg


def test_the_cli_writes_a_checkpoint_eval_reads(tmp_path, tiny_config):
    cfg = load_config(tiny_config)
    (a, sa), (b, sb) = _run(tmp_path, cfg, "a.pt", 1), _run(tmp_path, cfg, "b.pt", 2)
    out = tmp_path / "soup.pt"
    r = CliRunner().invoke(mmstn, ["average-weights", str(a), str(b), "-o", str(out)])
    assert r.exit_code == 0, r.output
    _, loc, _ = load_for_inference(out)
    name = next(k for k, v in sa.items() if v.is_floating_point() and v.numel() > 1)
    got = loc.state_dict()[name]
    assert torch.allclose(got, (sa[name] + sb[name]) / 2, atol=1e-6)
    assert not torch.allclose(got, sa[name], atol=1e-3)
    r = CliRunner().invoke(mmstn, ["average-weights", str(a), str(b), "-o", str(out)])
    assert r.exit_code == 1 and f"Error: {out}: exists" in r.output  # never replaced unasked
    r = CliRunner().invoke(mmstn, ["average-weights", str(b), str(a), "-o", str(out), "--overwrite"])
    assert r.exit_code == 0, r.output  # replaced when asked
    missing = tmp_path / "no" / "such" / "folder" / "x.pt"
    r = CliRunner().invoke(mmstn, ["average-weights", str(a), str(b), "-o", str(missing)])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and lines[0].startswith("Error: "), r.output
    r = CliRunner().invoke(mmstn, ["average-weights", str(a), str(a), "-o", str(tmp_path / "twice.pt")])
    assert r.exit_code == 1 and "given twice" in r.output and not (tmp_path / "twice.pt").exists()
    r = CliRunner().invoke(mmstn, ["average-weights", str(a), "-o", str(tmp_path / "one.pt")])
    assert r.exit_code == 1 and "at least two" in r.output and not (tmp_path / "one.pt").exists()


@pytest.mark.parametrize("change", ["model", "architecture", "localiser setting", "input",
                                    "validation split", "tensor layout"])
def test_other_kinds_of_run_are_refused_with_one_line(change, tmp_path, tiny_config):
    cfg = load_config(tiny_config)
    a, sa = _run(tmp_path, cfg, "a.pt", 1)
    other = copy.deepcopy(cfg)
    if change == "model":
        other["model"]["landmark_set"] = "aflw21"
    elif change == "architecture":  # other tensors
        other["localiser"]["pool"] = "avg" if cfg["localiser"]["pool"] != "avg" else "spatial"
    elif change == "localiser setting":  # the same tensors, another [localiser] key: refused too
        other["localiser"]["fill"] = cfg["localiser"]["fill"] * 1.5
    elif change == "input":
        other["data"]["input_size"] = cfg["data"]["input_size"] * 2
    elif change == "validation split":  # another run.seed without data.split_seed
        other["run"]["seed"] = cfg["run"]["seed"] + 1
    drop = None
    if change == "tensor layout":  # the same config, one tensor less
        drop = next(k for k in sa if k.endswith("running_mean"))
    b, _ = _run(tmp_path, other, "b.pt", 2, drop=drop)
    with pytest.raises(CheckpointError) as e:
        average_checkpoints([a, b])
    assert str(e.value).startswith(f"{b}: ") and "\n" not in str(e.value)
    r = CliRunner().invoke(mmstn, ["average-weights", str(a), str(b), "-o", str(tmp_path / "x.pt")])
    assert r.exit_code == 1 and r.output.startswith(f"Error: {b}: ") and not (tmp_path / "x.pt").exists()


def test_seeds_with_one_split_seed_are_averaged(tmp_path, tiny_config):
    cfg = load_config(tiny_config)
    a, _ = _run(tmp_path, cfg, "a.pt", 1)  # run.seed 0, split_seed -1: the split of seed 0
    other = copy.deepcopy(cfg)
    other["run"]["seed"], other["data"]["split_seed"] = 1, 0
    b, _ = _run(tmp_path, other, "b.pt", 2)
    assert len(average_checkpoints([a, b])["averaged_from"]) == 2


def test_init_from_may_differ(tmp_path, tiny_config):
    """Runs fine-tuned from different files are still one architecture."""
    cfg = load_config(tiny_config)
    a, _ = _run(tmp_path, cfg, "a.pt", 1)
    other = copy.deepcopy(cfg)
    other["localiser"]["init_from"] = str(a)
    b, _ = _run(tmp_path, other, "b.pt", 2)
    assert len(average_checkpoints([a, b])["averaged_from"]) == 2
