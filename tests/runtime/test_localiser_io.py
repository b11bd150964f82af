import math

import numpy as np
import pytest
import torch

from mmstn_runtime.io import load_image, read_pts, write_pts
from mmstn_runtime.learning.localiser import Localiser, theta_bias

from tests.conftest import FACES_DIR

FACES = str(FACES_DIR)  # not relative to the current folder: pytest may run from anywhere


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
        with pytest.raises(ValueError, match=r"^backbone must be one of compact, vgg16, resnet18, resnet50, got 'x'$"):
            Localiser(4, backbone="x")

    def test_torchvision_optional(self):
        import importlib

        try:
            importlib.import_module("torchvision")
        except ImportError:
            with pytest.raises(ImportError, match="needs torchvision"):
                Localiser(4, backbone="resnet18")
        else:
            assert Localiser(4, backbone="resnet18")(torch.rand(1, 3, 64, 64)).shape == (1, 10)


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
