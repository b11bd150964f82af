"""The localiser switches to the original's network (issue 18): ``localiser.dropout`` (0: the
VGG-16 without its fc6/fc7 Dropout, the original's ``x36``) and ``localiser.head_init =
"original"`` (MatConvNet's ``xavier(1, 1, 4096, 16)`` x 0.001, ``dagnn_3dmmasstn_init.m``)."""
from __future__ import annotations

import copy
import math

import pytest
import torch

from mmstn_runtime.learning.builders import build_localiser, load_model
from mmstn_runtime.learning.config import merge_config
from mmstn_runtime.learning.localiser import original_head_std, theta_bias

SIZE = 32


def _cfg(model_path, **localiser):
    return merge_config({"model": {"path": model_path}, "data": {"input_size": SIZE},
                         "localiser": {"backbone": "vgg16", **localiser}})


def matconvnet_xavier_std(h: int, w: int, c: int) -> float:
    """MatConvNet's ``xavier(h, w, c, n)``: ``randn(h, w, c, n) * sqrt(2 / (h w c))``, zero
    biases; the original scales the filters by 0.001 (``dagnn_3dmmasstn_init.m`` lines 7-8)."""
    return math.sqrt(2.0 / (h * w * c))


@pytest.fixture(scope="module")
def vgg(tiny_model_path):
    """VGG-16 localisers of the tiny model: the default, and the original's switches."""
    torch.manual_seed(0)
    cfg = _cfg(tiny_model_path)
    model = load_model(cfg)
    default = build_localiser(cfg, model)
    torch.manual_seed(0)
    original = build_localiser(_cfg(tiny_model_path, dropout=0.0, head_init="original"), model)
    return default, original, model


def _features(loc, x):
    with torch.no_grad():
        return loc.backbone(loc.normalise(x)), loc(x)


def test_dropout_zero_is_deterministic_in_training(vgg):
    default, original, _ = vgg
    x = torch.rand(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(1))
    default.train(), original.train()
    f1, t1 = _features(original, x)
    f2, t2 = _features(original, x)
    assert torch.equal(f1, f2) and torch.equal(t1, t2)
    assert not any(isinstance(m, torch.nn.Dropout) for m in original.modules())
    g1, s1 = _features(default, x)
    g2, s2 = _features(default, x)
    assert not torch.equal(g1, g2) and not torch.equal(s1, s2)
    assert sum(isinstance(m, torch.nn.Dropout) for m in default.modules()) == 1  # fc6 -> fc7
    assert isinstance(default.backbone.classifier[2], torch.nn.Dropout)
    assert default.backbone.classifier[2].p == 0.5


def test_state_dict_keys_unchanged_and_weights_load(vgg):
    """The same keys (classifier.0 / .3 stay where VGG-Face's converted weights put them): a
    state dict of one loads strictly into the other, and in eval mode the two agree."""
    default, original, _ = vgg
    assert list(original.state_dict()) == list(default.state_dict())
    assert [k for k in original.backbone.state_dict() if k.startswith("classifier")] == \
        ["classifier.0.weight", "classifier.0.bias", "classifier.3.weight", "classifier.3.bias"]
    other = copy.deepcopy(original)
    other.load_state_dict(default.state_dict(), strict=True)
    x = torch.rand(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(2))
    default.eval(), other.eval()
    assert torch.equal(_features(other, x)[1], _features(default, x)[1])


def test_original_head_init_std(vgg):
    """xavier(1, 1, 4096, 16) x 0.001: std sqrt(2 / 4096) 1e-3 = 2.2e-5 on the 4096 features,
    mean 0; the bias is our theta_bias (the original's t = 112 start, in our parameters)."""
    default, original, model = vgg
    w = original.head.weight.detach().double()
    n_in = original.backbone.out_features
    assert n_in == 4096 and w.shape == (6 + model.n_basis, 4096)
    want = 1e-3 * matconvnet_xavier_std(1, 1, n_in)
    assert want == pytest.approx(2.2097e-5, rel=1e-4)
    assert original_head_std(n_in) == pytest.approx(want)
    sigma_rel = 1 / math.sqrt(2 * w.numel())  # the standard error of a std estimate, relative
    assert float(w.std()) == pytest.approx(want, rel=0.03) and 0.03 > 6 * sigma_rel
    assert abs(float(w.mean())) < 6 * want / math.sqrt(w.numel())
    bias = theta_bias(model.n_basis, SIZE, model.width_mm(), 0.6)
    assert torch.equal(original.head.bias.detach(), bias)
    assert torch.equal(default.head.bias.detach(), bias)


def test_normal_head_init_is_unchanged(tiny_model_path):
    """"normal" (the default): N(0, init_std²), the same draws as before the key existed."""
    from mmstn_runtime.learning.localiser import Localiser

    cfg = merge_config({"model": {"path": tiny_model_path}, "data": {"input_size": SIZE},
                        "localiser": {"init_std": 0.01}})
    model = load_model(cfg)
    torch.manual_seed(3)
    ours = build_localiser(cfg, model)
    torch.manual_seed(3)
    before = Localiser.for_model(model, SIZE, backbone="compact", fill=0.6, init_std=0.01,
                                 pool="spatial")
    assert torch.equal(ours.head.weight, before.head.weight)
    w = ours.head.weight.detach().double()
    assert float(w.std()) == pytest.approx(0.01, rel=0.05)
    # an old checkpoint's config (no such keys) builds the same localiser
    old = copy.deepcopy(cfg)
    del old["localiser"]["head_init"], old["localiser"]["dropout"]
    torch.manual_seed(3)
    assert torch.equal(build_localiser(old, model).head.weight, before.head.weight)


def test_original_head_init_on_the_compact_backbone(tiny_model_path):
    """The formula follows the head's input width (1,024 spatial features here)."""
    cfg = merge_config({"model": {"path": tiny_model_path}, "data": {"input_size": SIZE},
                        "localiser": {"head_init": "original"}})
    torch.manual_seed(4)
    loc = build_localiser(cfg, load_model(cfg))
    n_in = loc.backbone.out_features
    w = loc.head.weight.detach().double()
    assert float(w.std()) == pytest.approx(math.sqrt(2 / n_in) * 1e-3, rel=0.03)
