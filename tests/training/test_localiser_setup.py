"""The localiser as a training run builds it: the [localiser] input-normalisation keys, old
checkpoints without them, the optimiser's weight decay, and bad backbone weights at the CLI."""
from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mmstn_runtime.learning.builders import build_localiser, load_model, make_optimizer
from mmstn_runtime.learning.checkpoint import load_for_inference
from mmstn_runtime.learning.config import ConfigError, DEFAULT_CONFIG, load_config, merge_config
from mmstn_runtime.learning.localiser import KNOWN_INPUT_NORMALISATIONS as KNOWN

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
NORM_KEYS = ("channel_order", "input_range", "input_mean", "input_std")


def test_defaults_are_the_identity():
    assert {k: DEFAULT_CONFIG["localiser"][k] for k in NORM_KEYS} == KNOWN["identity"]


def test_paper_aflw_uses_vgg_face_normalisation():
    """The AFLW recipe: VGG-16 with MatConvNet's VGG-Face weights, RGB 0-255 minus the
    averageImage; SGD at the original's step (docs/training.md); no head-bias decay."""
    cfg = load_config(CONFIGS / "paper-aflw.toml")
    assert cfg["localiser"]["backbone"] == "vgg16"
    assert {k: cfg["localiser"][k] for k in NORM_KEYS} == KNOWN["vgg-face-matconvnet"]
    oc = cfg["optim"]
    assert oc["name"] == "sgd" and oc["momentum"] == 0.9 and oc["schedule"] == "constant"
    # MatConvNet: lr 1e-10 on (summed gradient / 32 + 5e-4 w); torch SGD on the summed loss
    assert oc["lr"] == pytest.approx(1e-10 / 32, rel=1e-12)
    assert oc["weight_decay"] == pytest.approx(5e-4 * 32, rel=1e-12)
    assert oc["epochs"] == 1000 and oc["batch_size"] == 32
    assert (oc["head_lr_mult"], oc["head_bias_lr_mult"]) == (4.0, 8.0)
    assert cfg["loss"]["normalisation"] == "original"


@pytest.mark.parametrize("text, message", [
    ("input_mean = [0.5, 0.5]", "localiser.input_mean must be a list of 3 numbers, got [0.5, 0.5]"),
    ("input_std = ['a', 1, 1]", "localiser.input_std must be a list of 3 numbers"),
    ("input_mean = 0.5", "localiser.input_mean must be a list of 3 numbers, got 0.5"),
    ("channel_order = 'grb'", "localiser.channel_order must be one of rgb, bgr, got 'grb'"),
    ("input_range = 100", "localiser.input_range must be one of 1.0, 255.0, got 100.0"),
])
def test_bad_keys_are_one_line_errors(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(f"[localiser]\n{text}\n")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(e.value) == f"{path}: {message}" or str(e.value).startswith(f"{path}: {message}")
    assert "\n" not in str(e.value)


def test_integers_are_accepted():
    cfg = merge_config({"localiser": {"input_range": 255, "input_mean": [129, 104, 93]}})
    assert cfg["localiser"]["input_range"] == 255.0 and cfg["localiser"]["input_mean"] == [129.0, 104.0, 93.0]


def _vgg_face_cfg(model_path):
    cfg = merge_config({"model": {"path": model_path}, "data": {"input_size": 32},
                        "localiser": dict(KNOWN["vgg-face-caffe"])})
    return cfg


def test_old_checkpoint_config_gives_the_identity(tiny_model_path, tmp_path):
    """A checkpoint whose config predates the keys loads with the old behaviour (identity),
    and one with them gets its normalisation back."""
    cfg = _vgg_face_cfg(tiny_model_path)
    model = load_model(cfg)
    old_cfg = copy.deepcopy(cfg)
    for k in NORM_KEYS:
        del old_cfg["localiser"][k]
    torch.manual_seed(0)
    old = build_localiser(old_cfg, model).eval()
    assert old.normalise.identity
    x = torch.rand(2, 3, 32, 32)
    path = tmp_path / "old.pt"
    torch.save({"localiser": old.state_dict(), "config": old_cfg}, path)
    _, loaded, _ = load_for_inference(path)
    assert loaded.normalise.identity
    with torch.no_grad():
        assert torch.equal(loaded(x), old(x))
    # the same weights under the new config's normalisation
    torch.save({"localiser": old.state_dict(), "config": cfg}, path)
    _, new, _ = load_for_inference(path)
    assert not new.normalise.identity and new.normalise.channel_order == "bgr"
    expected = x.flip(1) * 255 - torch.tensor(cfg["localiser"]["input_mean"]).view(1, 3, 1, 1)
    with torch.no_grad():
        assert torch.allclose(new(x), old(expected), atol=1e-4)


@pytest.mark.parametrize("name", ["sgd", "adam"])
def test_no_weight_decay_on_the_head_bias(tiny_model_path, name):
    """One step with zero loss gradient: only weight decay moves the parameters. The head's
    weight and the backbone shrink, the head's bias stays (the original's thetab_weightDecay
    = 0)."""
    cfg = merge_config({"model": {"path": tiny_model_path}, "data": {"input_size": 32},
                        "localiser": {"init_std": 0.1},
                        "optim": {"name": name, "lr": 1e-2, "weight_decay": 0.5}})
    loc = build_localiser(cfg, load_model(cfg))
    opt = make_optimizer(cfg, loc)
    bias, weight = loc.head.bias.detach().clone(), loc.head.weight.detach().clone()
    conv = loc.backbone[1].weight.detach().clone()  # after the CoordConv channels
    for p in loc.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    assert torch.equal(loc.head.bias, bias)
    towards_zero = lambda new, old: ((new.detach() - old) * old < 0).float().mean() > 0.99  # noqa: E731
    assert towards_zero(loc.head.weight, weight) and towards_zero(loc.backbone[1].weight, conv)
    if name == "sgd":  # w <- w - lr * mult * wd * w
        assert torch.allclose(loc.head.weight, weight * (1 - 1e-2 * 4 * 0.5), atol=1e-7)
        assert torch.allclose(loc.backbone[1].weight, conv * (1 - 1e-2 * 0.5), atol=1e-7)


def test_bad_backbone_weights_at_the_cli(tmp_path, tiny_config, tiny_synth):
    """``mmstn train`` with a weights file that does not fit: one Error line naming the file
    and keys, exit 1, no checkpoint."""
    from mmstn_runtime.cli.main import main

    weights = tmp_path / "w.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc9.weight": torch.zeros(2)}, weights)
    cfg = Path(tiny_config)
    cfg.write_text(cfg.read_text() + f'\n[localiser]\nbackbone = "resnet18"\nweights = "{weights}"\n')
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", str(cfg), "--data", tiny_synth, "--out", str(run_dir),
                                       "--max-steps", "1"])
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {weights}: does not fit the resnet18: ")
    assert "unexpected key(s) (fc9.weight)" in lines[0] and "missing key(s) (bn1.bias," in lines[0]
    assert not (run_dir / "checkpoint.pt").exists()


def test_paper_sgd_takes_the_original_steps(tiny_model_path):
    """paper-aflw.toml's [optim] through make_optimizer takes the steps of MatConvNet's
    cnn_train_dag SGD with the original's settings (transcribed here: parDer = der / 32 +
    5e-4 * paramDecay * w; v = 0.9 v - parDer; w += 1e-10 * paramLR * v; theta weights LR 4,
    bias LR 8 and decay 0), on a batch-summed loss, for three steps."""
    cfg = load_config(CONFIGS / "paper-aflw.toml")
    cfg["model"].update(path=tiny_model_path, source="")  # the fixture stands in for the BFM
    cfg["data"]["input_size"] = 32
    cfg["localiser"].update(backbone="compact", weights="", init_std=0.1)
    torch.manual_seed(0)
    loc = build_localiser(cfg, load_model(cfg)).double().eval()
    ref = copy.deepcopy(loc)
    x = torch.rand(4, 3, 32, 32, dtype=torch.float64)
    target = torch.randn(4, loc.head.out_features, dtype=torch.float64) * 5
    loss_of = lambda net: ((net(x) - target) ** 2).sum()  # noqa: E731  summed over the batch
    start = {k: v.detach().clone() for k, v in loc.named_parameters()}
    opt = make_optimizer(cfg, loc)
    mult = {"head.weight": (4.0, 1.0), "head.bias": (8.0, 0.0)}  # (learningRate, weightDecay)
    velocity = {k: torch.zeros_like(v) for k, v in ref.named_parameters()}
    for _ in range(3):
        opt.zero_grad()
        loss_of(loc).backward()
        opt.step()
        ref.zero_grad()
        loss_of(ref).backward()
        with torch.no_grad():
            for k, w in ref.named_parameters():
                lr_mult, decay = mult.get(k, (1.0, 1.0))
                der = w.grad / 32 + 5e-4 * decay * w
                velocity[k] = 0.9 * velocity[k] - der
                w += 1e-10 * lr_mult * velocity[k]
    for (k, w), (_, r) in zip(loc.named_parameters(), ref.named_parameters()):
        moved, expected = w.detach() - start[k], r.detach() - start[k]
        assert expected.abs().max() > 0, k
        assert torch.allclose(moved, expected, rtol=1e-6, atol=1e-6 * float(expected.abs().max())), k


def test_model_source_is_checked(tmp_path, tiny_model_path):
    """model.source names the source the file must be built from (paper-aflw.toml: bfm2009);
    another source is one line naming the file and both sources; empty accepts any."""
    import shutil

    import h5py

    from mmstn_runtime.core.model import ModelFormatError

    assert load_config(CONFIGS / "paper-aflw.toml")["model"]["source"] == "bfm2009"
    bfm = tmp_path / "bfm.h5"
    shutil.copy(tiny_model_path, bfm)
    with h5py.File(bfm, "r+") as f:
        f.attrs["source"] = "bfm2009"
    cfg = merge_config({"model": {"path": str(bfm), "source": "bfm2009"}})
    assert load_model(cfg).attrs["source"] == "bfm2009"
    for path, have in ((tiny_model_path, "fixture"), (str(bfm), "bfm2009")):
        cfg = merge_config({"model": {"path": path, "source": "sfm"}})
        with pytest.raises(ModelFormatError) as e:
            load_model(cfg)
        assert str(e.value) == (f"{path}: built from {have}, but the config's model.source asks "
                                f"for sfm (build that model, or set model.path to it)")
    load_model(merge_config({"model": {"path": tiny_model_path}}))  # "": any source
    with pytest.raises(ConfigError, match="model.source must be one of"):
        merge_config({"model": {"source": "bfm"}})


def test_wrong_model_source_at_the_cli(tmp_path, tiny_config, tiny_synth):
    """``mmstn train`` on a model of another source: one Error line, exit 1, no checkpoint."""
    from mmstn_runtime.cli.main import main

    cfg = Path(tiny_config)
    cfg.write_text(cfg.read_text().replace('landmark_set = "ibug68"',
                                           'landmark_set = "ibug68"\nsource = "bfm2009"', 1))
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", str(cfg), "--data", tiny_synth, "--out", str(run_dir),
                                       "--max-steps", "1"])
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(lines) == 1 and lines[0].endswith("built from fixture, but the config's model.source "
                                                 "asks for bfm2009 (build that model, or set "
                                                 "model.path to it)"), result.output
    assert not (run_dir / "checkpoint.pt").exists()
