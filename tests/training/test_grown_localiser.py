"""localiser.compact_blocks: residual blocks in the compact backbone, grown from a plain
localiser through localiser.init_from (the capacity experiment of issue 15)."""
import pytest
import torch

from mmstn_runtime.learning.checkpoint import CheckpointError, load_localiser_state
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.localiser import Localiser
from mmstn_runtime.learning.train import main


def _pair(blocks=1):
    torch.manual_seed(0)
    plain = Localiser(16, 128, 150.0, pool="spatial")
    grown = Localiser(16, 128, 150.0, pool="spatial", compact_blocks=blocks)
    return plain, grown


def test_blocks_add_the_stated_parameters_and_keep_the_plain_names():
    plain, grown = _pair()
    p = sum(t.numel() for t in plain.parameters())
    g = sum(t.numel() for t in grown.parameters())
    assert g - p == 1_568_640  # the docstring of compact_backbone
    new = [k for k in grown.state_dict() if k not in plain.state_dict()]
    assert all(k.startswith("backbone.refine.") for k in new) and len(new) == 4 * 12
    assert set(plain.state_dict()) <= set(grown.state_dict())


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_a_grown_localiser_starts_as_the_plain_one(mode):
    """Exactly the same features and theta (measured 0.0; bound 1e-6) in both BatchNorm modes;
    the blocks' zero-scale init is what makes it so (with the scale at 1 the features differ
    by 3.6 in train mode; bound 0.5)."""
    plain, grown = _pair()
    assert load_localiser_state(grown, plain.state_dict(), "plain.pt", grow=True) == 4 * 12
    getattr(plain, mode)(), getattr(grown, mode)()
    x = torch.rand(3, 3, 128, 128, generator=torch.Generator().manual_seed(1))
    assert (plain(x) - grown(x)).abs().max() < 1e-6
    assert (plain.backbone(x) - grown.backbone(x)).abs().max() < 1e-6
    for m in grown.backbone.refine.modules():
        if hasattr(m, "bn2"):
            torch.nn.init.ones_(m.bn2.weight)
    plain.train(), grown.train()
    assert (plain.backbone(x) - grown.backbone(x)).abs().max() > 0.5


def test_the_blocks_learn_and_a_plain_load_stays_strict():
    plain, grown = _pair()
    load_localiser_state(grown, plain.state_dict(), "plain.pt", grow=True)
    grown.train()
    grown(torch.rand(2, 3, 128, 128)).square().sum().backward()
    scales = [m.bn2.weight.grad for m in grown.backbone.refine.modules() if hasattr(m, "bn2")]
    assert len(scales) == 4 and all(s.abs().max() > 0 for s in scales)
    with pytest.raises(CheckpointError, match=r"plain.pt: the localiser does not match \(missing backbone.refine"):
        load_localiser_state(grown, plain.state_dict(), "plain.pt")
    with pytest.raises(CheckpointError, match=r"grown.pt: the localiser does not match \(unexpected backbone.refine"):
        load_localiser_state(plain, grown.state_dict(), "grown.pt", grow=True)


def test_init_from_grows_a_trained_run(tmp_path, tiny_config, tiny_synth):
    """A run with compact_blocks = 1 started from a plain run's checkpoint: after one step at
    lr 1e-12 the plain tensors are the checkpoint's (1e-6) and its own checkpoint reloads."""
    from mmstn_runtime.learning.checkpoint import load_for_inference

    main(load_config(tiny_config), tiny_synth, tmp_path / "a", max_steps=2)
    cfg = load_config(tiny_config, [f"localiser.init_from={tmp_path / 'a' / 'checkpoint.pt'}",
                                    "localiser.compact_blocks=1", "optim.lr=1e-12",
                                    "log.val_at_start=false"])
    main(cfg, tiny_synth, tmp_path / "b", max_steps=1)
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["localiser"]
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["localiser"]
    floats = [k for k, v in a.items() if v.is_floating_point() and "running" not in k]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in floats)
    assert any(k.startswith("backbone.refine.") for k in b)
    _, localiser, loaded = load_for_inference(tmp_path / "b" / "checkpoint.pt")
    assert loaded["localiser"]["compact_blocks"] == 1 and hasattr(localiser.backbone, "refine")
