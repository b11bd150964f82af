import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mmstn_runtime.io import load_image, read_pts, write_pts
from mmstn_runtime.learning.localiser import KNOWN_INPUT_NORMALISATIONS as KNOWN
from mmstn_runtime.learning.localiser import InputNormalisation, Localiser, theta_bias

FACES = str(Path(__file__).resolve().parents[3] / "shared" / "data" / "faces")  # ../shared/data/faces


class TestLocaliser:
    def test_shapes_and_init(self):
        loc = Localiser(4, input_size=64, model_width_mm=140.0)
        th = loc(torch.rand(2, 3, 64, 64))
        assert th.shape == (2, 10)
        assert torch.allclose(th[:, 3:5], torch.tensor(31.5), atol=0.5)
        assert torch.allclose(th[:, 5], torch.tensor(math.log(0.6 * 64 / 140.0)), atol=0.05)

    def test_bias(self):
        b = theta_bias(2, (100, 200), 150.0)
        assert b.tolist()[:5] == [0, 0, 0, 99.5, 49.5] and math.isclose(float(b[5]), math.log(0.6 * 200 / 150), rel_tol=1e-6)

    def test_parameter_groups(self):
        loc = Localiser(4, input_size=64)
        groups = loc.parameter_groups(0.01)
        assert [g["lr"] for g in groups] == [0.01, 0.04, 0.08]
        n = sum(p.numel() for g in groups for p in g["params"])
        assert n == sum(p.numel() for p in loc.parameters())
        # the head's bias has no weight decay (the original's thetab_weightDecay = 0); the
        # other groups take the optimiser's
        assert groups[2]["params"] == [loc.head.bias] and groups[2]["weight_decay"] == 0.0
        assert "weight_decay" not in groups[0] and "weight_decay" not in groups[1]

    def test_gradcheck_head(self):
        """The localiser in float64 (eval mode, BatchNorm frozen)."""
        loc = Localiser(1, input_size=16, init_std=0.1).double().eval()
        x = torch.rand(1, 3, 16, 16, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(loc, (x,), atol=1e-5)

    @pytest.mark.parametrize("size", [16, 64, 128])
    def test_spatial_pool(self, size):
        """The compact backbone's spatial variant: CoordConv input, 4 x 4 x 64 features
        flattened, the same initial theta as the global-average one."""
        torch.manual_seed(0)  # the last layer's small random weights move theta by a few 0.01
        loc = Localiser(4, input_size=size, model_width_mm=140.0, pool="spatial")
        assert loc.backbone.out_features == 64 * 4 * 4
        th = loc(torch.rand(2, 3, size, size))
        assert th.shape == (2, 10)
        # the bias is exactly the paper's start (face centred, model width filling 60 %) ...
        expected = torch.tensor([(size - 1) / 2.0, (size - 1) / 2.0, math.log(0.6 * size / 140.0)])
        assert torch.allclose(loc.head.bias.detach()[3:6], expected, atol=1e-6)
        # ... and the small weights (std 1e-3 over 1024 features) move theta only a little
        assert torch.allclose(th[:, 3:5], expected[:2], atol=0.5)
        assert torch.allclose(th[:, 5], expected[2], atol=0.15)

    def test_gradcheck_spatial(self):
        loc = Localiser(1, input_size=16, init_std=0.1, pool="spatial").double().eval()
        x = torch.rand(1, 3, 16, 16, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(loc, (x,), atol=1e-5)

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^pool must be one of avg, spatial, got 'max'$"):
            Localiser(4, pool="max")
        with pytest.raises(ValueError, match=r"^backbone must be one of compact, vgg16, resnet18, resnet50, mobilenet_v2, got 'x'$"):
            Localiser(4, backbone="x")

    def test_no_torchvision_needed(self):
        """The vgg16 / resnet backbones are plain torch (torchvision's names): they build and
        run where torchvision does not import."""
        import sys

        loc = Localiser(4, input_size=32, backbone="resnet18")
        assert loc(torch.rand(2, 3, 32, 32)).shape == (2, 10)
        assert loc.backbone.out_features == 512 and "torchvision" not in sys.modules
        with pytest.raises(ValueError, match=r"^backbone 'resnet18' takes 3 channels, got in_channels=1$"):
            Localiser(4, backbone="resnet18", in_channels=1)

    def test_vgg16_localiser(self):
        """VGG-16 to relu7 (4096 features) at a small input, with VGG-Face's normalisation.
        The one VGG-16 built on the CPU in the test suite (0.5 GB)."""
        torch.manual_seed(0)
        loc = Localiser(4, input_size=32, backbone="vgg16", **KNOWN["vgg-face-matconvnet"]).eval()
        assert loc.backbone.out_features == 4096 and loc.head.in_features == 4096
        assert sum(p.numel() for p in loc.backbone.parameters()) == 138_357_544 - 4096 * 1000 - 1000
        with torch.no_grad():
            th = loc(torch.rand(2, 3, 32, 32))
        assert th.shape == (2, 10) and torch.isfinite(th).all()
        del loc


class TestInputNormalisation:
    # distinct values per channel, so a swapped channel or mean shows
    RGB = (0.9, 0.5, 0.1)

    def image(self):
        x = torch.rand(2, 3, 5, 7)
        x[:, :, 0, 0] = torch.tensor(self.RGB)
        return x

    def test_identity_is_the_default(self):
        n = InputNormalisation()
        x = self.image()
        assert n.identity and n(x) is x
        assert Localiser(2).normalise.identity
        assert not any(k.startswith("normalise") for k in Localiser(2).state_dict())

    def test_vgg_face_matconvnet(self):
        """RGB 0-255 minus averageImage [129.1863, 104.7624, 93.5940], std 1."""
        n = InputNormalisation(3, **_args(KNOWN["vgg-face-matconvnet"]))
        y = n(self.image())
        assert torch.allclose(y[0, :, 0, 0], torch.tensor([0.9 * 255 - 129.1863, 0.5 * 255 - 104.7624,
                                                           0.1 * 255 - 93.5940]), atol=1e-4)
        mean_rgb = torch.tensor([129.1863, 104.7624, 93.5940]).view(1, 3, 1, 1) / 255
        assert torch.allclose(n(mean_rgb), torch.zeros(3).view(1, 3, 1, 1), atol=1e-4)

    def test_vgg_face_caffe_is_bgr(self):
        """The Caffe release takes BGR: channel 0 is blue minus 93.5940."""
        n = InputNormalisation(3, **_args(KNOWN["vgg-face-caffe"]))
        y = n(self.image())
        assert torch.allclose(y[0, :, 0, 0], torch.tensor([0.1 * 255 - 93.5940, 0.5 * 255 - 104.7624,
                                                           0.9 * 255 - 129.1863]), atol=1e-4)
        mean_rgb = torch.tensor([129.1863, 104.7624, 93.5940]).view(1, 3, 1, 1) / 255
        assert torch.allclose(n(mean_rgb), torch.zeros(1, 3, 1, 1), atol=1e-4)

    def test_imagenet(self):
        n = InputNormalisation(3, **_args(KNOWN["imagenet-torchvision"]))
        y = n(self.image())
        expected = [(0.9 - 0.485) / 0.229, (0.5 - 0.456) / 0.224, (0.1 - 0.406) / 0.225]
        assert torch.allclose(y[0, :, 0, 0], torch.tensor(expected), atol=1e-5)

    def test_inside_the_localiser(self):
        """forward applies it: the normalised localiser on x equals the identity one (same
        weights) on the normalised x."""
        cfg = KNOWN["vgg-face-caffe"]
        torch.manual_seed(0)
        plain = Localiser(2, input_size=16, init_std=0.1).eval()
        torch.manual_seed(0)
        norm = Localiser(2, input_size=16, init_std=0.1, **cfg).eval()
        x = self.image()
        manual = (x.flip(1) * 255 - torch.tensor(cfg["input_mean"]).view(1, 3, 1, 1))
        with torch.no_grad():
            assert torch.allclose(norm(x), plain(manual), atol=1e-5)
            assert not torch.allclose(norm(x), plain(x), atol=1e-3)
        assert norm.normalise.mean.device == norm.head.weight.device

    def test_old_state_dict_loads(self):
        """The buffers are not in the state dict: a localiser's state dict from before the
        keys loads strictly into a normalised one, and back."""
        # what a localiser saved before the normalisation existed holds: backbone + head
        old = {k: v for k, v in Localiser(2, input_size=16).state_dict().items()
               if k.startswith(("backbone.", "head."))}
        Localiser(2, input_size=16, **KNOWN["vgg-face-matconvnet"]).load_state_dict(old, strict=True)

    @pytest.mark.parametrize("kwargs, msg", [
        ({"channel_order": "grb"}, "channel_order must be one of rgb, bgr, got 'grb'"),
        ({"input_range": 100}, "input_range must be 1 or 255, got 100"),
        ({"mean": [0.0, 0.0]}, "input_mean and input_std need 3 values (one per channel), got 2 and 3"),
        ({"std": [1.0, 0.0, 1.0]}, "input_mean must be finite and input_std positive"),
    ])
    def test_errors(self, kwargs, msg):
        with pytest.raises(ValueError) as e:
            InputNormalisation(3, **kwargs)
        assert str(e.value).startswith(msg)


def _args(cfg):
    return {"mean": cfg["input_mean"], "std": cfg["input_std"],
            "channel_order": cfg["channel_order"], "input_range": cfg["input_range"]}


class TestIO:
    def test_read_pts(self):
        p = read_pts(f"{FACES}/image_0010.pts")
        assert p.shape == (68, 2) and np.isfinite(p).all()

    def test_round_trip(self, tmp_path):
        pts = np.random.default_rng(0).random((5, 2)) * 100
        write_pts(tmp_path / "a.pts", pts)
        assert np.allclose(read_pts(tmp_path / "a.pts"), pts)

    @pytest.mark.parametrize("text, msg", [
        ("n_points: 1\n{\n1 2\n", "no closing '}'"),
        ("version: 1\n{\n1 2\n}\n", "no 'n_points:' header"),
        ("n_points: 1\n{\n1 x\n}\n", "point 1 must be 'x y', got '1 x'"),
        ("foo\n", "expected 'version:', 'n_points:' or '{', got 'foo'"),
    ])
    def test_pts_errors(self, tmp_path, text, msg):
        p = tmp_path / "x.pts"
        p.write_text(text)
        with pytest.raises(ValueError) as e:
            read_pts(p)
        assert str(e.value) == f"{p}: {msg}"

    def test_load_image(self):
        x = load_image(f"{FACES}/takeo.ppm")
        assert x.ndim == 4 and x.shape[:2] == (1, 3) and x.dtype == torch.float32
        assert 0.0 <= float(x.min()) and float(x.max()) <= 1.0
