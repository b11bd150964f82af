"""The plain-torch backbones: torchvision's parameter names and shapes, strict weight loading.

torchvision cannot be imported beside this torch build, so the expected names and shapes are
written out here from torchvision's published architectures (``torchvision/models/vgg.py``
configuration "D" and ``resnet.py``: BasicBlock, Bottleneck with the stride on conv2, v1.5).
Networks that are only inspected are built on the meta device (no memory, no init time).
"""
from __future__ import annotations

import argparse

import pytest
import torch

from mmstn_runtime.learning import backbones as B
from mmstn_runtime.learning.localiser import Localiser


def _meta(fn, *args, **kwargs):
    with torch.device("meta"):
        return fn(*args, **kwargs)


def _shapes(net):
    return {k: tuple(v.shape) for k, v in net.state_dict().items()}


# torchvision vgg16: features.<i> convs at these indices (ReLU after each, max pools at 4, 9,
# 16, 23, 30), classifier.0 / .3 / .6 Linear layers
VGG16_CONVS = [(0, 3, 64), (2, 64, 64), (5, 64, 128), (7, 128, 128), (10, 128, 256),
               (12, 256, 256), (14, 256, 256), (17, 256, 512), (19, 512, 512), (21, 512, 512),
               (24, 512, 512), (26, 512, 512), (28, 512, 512)]


def vgg16_expected(num_classes=1000):
    out = {}
    for i, cin, cout in VGG16_CONVS:
        out[f"features.{i}.weight"] = (cout, cin, 3, 3)
        out[f"features.{i}.bias"] = (cout,)
    out["classifier.0.weight"], out["classifier.0.bias"] = (4096, 25088), (4096,)
    out["classifier.3.weight"], out["classifier.3.bias"] = (4096, 4096), (4096,)
    if num_classes:
        out["classifier.6.weight"], out["classifier.6.bias"] = (num_classes, 4096), (num_classes,)
    return out


def _bn(prefix, c):
    return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
            f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}


def resnet18_expected(num_classes=1000):
    """torchvision resnet18: conv1 7x7, bn1, layer1..4 of two BasicBlocks (64, 128, 256, 512),
    a 1x1 downsample (conv + bn) in the first block of layer2..4, fc."""
    out = {"conv1.weight": (64, 3, 7, 7), **_bn("bn1", 64)}
    cin = 64
    for li, width in enumerate((64, 128, 256, 512), start=1):
        for b in range(2):
            p = f"layer{li}.{b}"
            out[f"{p}.conv1.weight"] = (width, cin if b == 0 else width, 3, 3)
            out.update(_bn(f"{p}.bn1", width))
            out[f"{p}.conv2.weight"] = (width, width, 3, 3)
            out.update(_bn(f"{p}.bn2", width))
            if b == 0 and li > 1:
                out[f"{p}.downsample.0.weight"] = (width, cin, 1, 1)
                out.update(_bn(f"{p}.downsample.1", width))
        cin = width
    if num_classes:
        out["fc.weight"], out["fc.bias"] = (num_classes, 512), (num_classes,)
    return out


class TestArchitectures:
    def test_vgg16_names_and_shapes(self):
        net = _meta(B.vgg16)
        assert _shapes(net) == vgg16_expected()
        assert list(net.state_dict()) == list(vgg16_expected())  # torchvision's order too
        assert sum(p.numel() for p in net.parameters()) == 138_357_544
        assert [i for i, m in enumerate(net.features) if isinstance(m, torch.nn.MaxPool2d)] == \
            [4, 9, 16, 23, 30]
        assert net(torch.empty(2, 3, 224, 224, device="meta")).shape == (2, 1000)

    def test_resnet18_names_and_shapes(self):
        net = _meta(B.resnet18)
        assert _shapes(net) == resnet18_expected()
        assert sum(p.numel() for p in net.parameters()) == 11_689_512
        assert net(torch.empty(2, 3, 224, 224, device="meta")).shape == (2, 1000)

    def test_resnet50(self):
        net = _meta(B.resnet50)
        assert sum(p.numel() for p in net.parameters()) == 25_557_032
        s = _shapes(net)
        assert len([k for k in s if k.endswith(".conv1.weight")]) == 16  # 3 + 4 + 6 + 3 blocks
        assert s["layer1.0.conv1.weight"] == (64, 64, 1, 1)
        assert s["layer1.0.conv3.weight"] == (256, 64, 1, 1)
        assert s["layer1.0.downsample.0.weight"] == (256, 64, 1, 1)
        assert s["layer2.0.conv1.weight"] == (128, 256, 1, 1)
        assert s["layer3.5.conv2.weight"] == (256, 256, 3, 3)
        assert s["layer4.2.conv3.weight"] == (2048, 512, 1, 1)
        assert s["fc.weight"] == (1000, 2048)
        # v1.5: the stride of a downsampling bottleneck is in its 3 x 3 conv
        assert net.layer2[0].conv1.stride == (1, 1) and net.layer2[0].conv2.stride == (2, 2)
        assert net.layer2[0].downsample[0].stride == (2, 2)

    @pytest.mark.parametrize("name, features, head", [("vgg16", 4096, "classifier.6"),
                                                      ("resnet18", 512, "fc"),
                                                      ("resnet50", 2048, "fc")])
    def test_backbone_drops_the_classifier(self, name, features, head):
        net = _meta(B.build_backbone, name)
        assert net.out_features == features == B.BACKBONE_FEATURES[name]
        full = set(_shapes(_meta(getattr(B, name))))
        assert full - set(_shapes(net)) == {f"{head}.weight", f"{head}.bias"}
        assert net(torch.empty(1, 3, 64, 64, device="meta")).shape == (1, features)


@pytest.fixture()
def resnet18_file(tmp_path):
    """A full torchvision-named resnet18 state dict (with its fc), random weights and
    BatchNorm statistics, and the network it came from."""
    torch.manual_seed(1)
    src = B.resnet18()
    with torch.no_grad():
        for m in src.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
    path = tmp_path / "resnet18.pth"
    torch.save(src.state_dict(), path)
    return path, src


def _error(net, path, name):
    with pytest.raises(B.WeightsError) as e:
        B.load_backbone_weights(net, path, name)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{path}: ")
    return msg


class TestWeights:
    def test_strict_load_changes_the_output(self, resnet18_file):
        path, src = resnet18_file
        x = torch.rand(2, 3, 40, 40)
        torch.manual_seed(0)
        plain = Localiser(3, 40, backbone="resnet18", init_std=0.1).eval()
        torch.manual_seed(0)  # the same head: only the backbone's weights differ
        loaded = Localiser(3, 40, backbone="resnet18", init_std=0.1, weights=str(path)).eval()
        assert torch.equal(plain.head.weight, loaded.head.weight)
        for k, v in loaded.backbone.state_dict().items():
            assert torch.equal(v, src.state_dict()[k]), k
        with torch.no_grad():
            assert not torch.allclose(plain(x), loaded(x), atol=1e-3)
            src.eval()
            feats = torch.flatten(src.avgpool(src.layer4(src.layer3(src.layer2(src.layer1(
                src.maxpool(src.relu(src.bn1(src.conv1(x))))))))), 1)
            assert torch.allclose(loaded.backbone(x), feats, atol=1e-6)

    def test_under_state_dict_and_without_counters(self, resnet18_file, tmp_path):
        path, src = resnet18_file
        state = {k: v for k, v in src.state_dict().items() if not k.endswith("num_batches_tracked")}
        p = tmp_path / "wrapped.pth"
        torch.save({"state_dict": state, "epoch": torch.tensor(3)}, p)
        net = B.build_backbone("resnet18", str(p))
        assert torch.equal(net.state_dict()["layer4.1.bn2.running_var"], state["layer4.1.bn2.running_var"])

    def test_missing_key(self, resnet18_file, tmp_path):
        path, src = resnet18_file
        state = src.state_dict()
        del state["layer3.1.bn2.weight"]
        p = tmp_path / "missing.pth"
        torch.save(state, p)
        net = B.build_backbone("resnet18")
        before = {k: v.clone() for k, v in net.state_dict().items()}
        msg = _error(net, p, "resnet18")
        assert "1 missing key(s) (layer3.1.bn2.weight)" in msg and "unexpected" not in msg
        assert all(torch.equal(v, before[k]) for k, v in net.state_dict().items())  # untouched

    def test_unexpected_key(self, resnet18_file, tmp_path):
        path, src = resnet18_file
        state = src.state_dict()
        state["layer5.0.conv1.weight"] = torch.zeros(1)
        state["module.conv1.weight"] = torch.zeros(1)
        p = tmp_path / "unexpected.pth"
        torch.save(state, p)
        msg = _error(B.build_backbone("resnet18"), p, "resnet18")
        assert "2 unexpected key(s) (layer5.0.conv1.weight, module.conv1.weight)" in msg
        assert "missing" not in msg

    def test_wrong_shape(self, resnet18_file, tmp_path):
        path, src = resnet18_file
        state = src.state_dict()
        state["layer2.0.conv2.weight"] = torch.zeros(128, 128, 1, 1)
        p = tmp_path / "shape.pth"
        torch.save(state, p)
        msg = _error(B.build_backbone("resnet18"), p, "resnet18")
        assert "layer2.0.conv2.weight is (128, 128, 1, 1), expected (128, 128, 3, 3)" in msg

    def test_vgg_keys_named(self, tmp_path):
        """A VGG-16 file with its convs only: the classifier's keys are named as missing (on a
        meta-device network: the check runs before anything is copied); the 2622-way VGG-Face
        classifier is ignored, not unexpected."""
        state = {k: torch.zeros(1) for k in vgg16_expected(2622) if k.startswith("features")
                 or k.startswith("classifier.6")}
        p = tmp_path / "vgg.pth"
        torch.save(state, p)
        msg = _error(_meta(B.build_backbone, "vgg16"), p, "vgg16")
        assert "4 missing key(s) (classifier.0.bias, classifier.0.weight, classifier.3.bias, ... " \
               "(4 in all))" in msg and "unexpected" not in msg

    def test_not_tensors(self, tmp_path):
        p = tmp_path / "mixed.pth"
        torch.save({"conv1.weight": torch.zeros(1), "epoch": 3}, p)
        msg = _error(B.build_backbone("resnet18"), p, "resnet18")
        assert "1 entries are not tensors (e.g. 'epoch': int)" in msg
        torch.save([torch.zeros(1)], p)
        assert "holds a list, not a state dict" in _error(B.build_backbone("resnet18"), p, "resnet18")

    def test_no_code_from_the_file(self, tmp_path):
        """A pickle of an arbitrary object is refused by weights_only=True."""
        p = tmp_path / "pickled.pth"
        torch.save({"state_dict": argparse.Namespace(a=1)}, p)
        msg = _error(B.build_backbone("resnet18"), p, "resnet18")
        assert "weights_only=True" in msg
        msg = _error(B.build_backbone("resnet18"), tmp_path / "absent.pth", "resnet18")
        assert msg.endswith("no such file")
        (tmp_path / "junk.pth").write_bytes(b"not a torch file")
        assert "not a torch state dict" in _error(B.build_backbone("resnet18"), tmp_path / "junk.pth", "resnet18")


def test_mobilenet_v2_is_torchvisions_layout():
    """Parameter count and key names / shapes of torchvision.models.mobilenet_v2 (width 1.0):
    3,504,872 parameters; a block's depthwise conv groups equal its channels."""
    net = B.mobilenet_v2()
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert sum(p.numel() for p in net.parameters()) == 3_504_872
    assert shapes["features.0.0.weight"] == (32, 3, 3, 3)
    assert shapes["features.1.conv.0.0.weight"] == (32, 1, 3, 3)  # t = 1: no expansion
    assert shapes["features.2.conv.0.0.weight"] == (96, 16, 1, 1)  # t = 6
    assert shapes["features.2.conv.1.0.weight"] == (96, 1, 3, 3)
    assert shapes["features.17.conv.2.weight"] == (320, 960, 1, 1)
    assert shapes["features.18.0.weight"] == (1280, 320, 1, 1)
    assert shapes["classifier.1.weight"] == (1000, 1280)
    assert len([k for k in shapes if k.endswith("running_mean")]) == 52
    feats = B.build_backbone("mobilenet_v2")
    assert feats.out_features == 1280 and feats(torch.zeros(2, 3, 64, 64)).shape == (2, 1280)
