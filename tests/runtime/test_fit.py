import math

import numpy as np
import pytest
import torch

from mmstn_runtime.fit import fit_landmarks
from mmstn_runtime.geometry import landmarks_2d
from mmstn_runtime.grid import theta_to_points
from mmstn_runtime.io import read_pts

from .conftest import cuda

D64 = torch.float64
FACES = "../shared/data/faces"


def synthetic(model, B=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    th = torch.zeros(B, model.n_params, dtype=D64)
    th[:, :3] = (torch.rand(B, 3, generator=g, dtype=D64) - 0.5) * torch.tensor([0.6, 1.4, 0.3], dtype=D64)
    th[:, 3:5] = 100 + 20 * torch.rand(B, 2, generator=g, dtype=D64)
    th[:, 5] = math.log(0.8)
    th[:, 6:] = torch.randn(B, model.n_basis, generator=g, dtype=D64)
    pts, _ = theta_to_points(th, model.mean.double(), model.basis.double())
    return th, landmarks_2d(pts, model.landmarks("ibug68")[0].double())


class TestFitLandmarks:
    def test_recovers_theta(self, model64):
        """Noise-free landmarks, no prior: theta is recovered exactly."""
        th, lm = synthetic(model64)
        res = fit_landmarks(model64, lm, prior_weight=0.0)
        assert res.theta.shape == (4, 10) and res.per_point.shape == (4, 68)
        assert (res.theta - th).abs().max() < 1e-6
        assert float(res.mean_error.max()) < 1e-6
        assert bool(torch.isnan(res.per_point[:, 0]).all())  # unavailable in the model

    def test_float32(self, model32):
        """float32 in, float32 out; the paper's prior costs well under a pixel here."""
        th, lm = synthetic(model32)
        res = fit_landmarks(model32, lm.float())
        assert res.theta.dtype == torch.float32
        assert float(res.mean_error.max()) < 0.1
        assert (res.theta[:, :3].double() - th[:, :3]).abs().max() < 0.01  # rad
        assert (res.theta[:, 3:5].double() - th[:, 3:5]).abs().max() < 0.5  # px

    def test_confidence_and_nan(self, model64):
        th, lm = synthetic(model64, 1)
        conf = torch.ones(1, 68, dtype=D64)
        lm[0, 30] = float("nan")
        conf[0, 30] = 0
        res = fit_landmarks(model64, lm, conf, prior_weight=0.0)
        assert (res.theta - th).abs().max() < 1e-6 and not bool(res.usable[0, 30])

    def test_exceptions(self, model64):
        _, lm = synthetic(model64, 2)
        bad = lm.clone()
        bad[1, 40, 0] = float("nan")
        with pytest.raises(ValueError, match=r"^landmarks contain NaN or inf at batch item 1, point 40 \(give such points confidence 0\)$"):
            fit_landmarks(model64, bad)
        conf = torch.zeros(2, 68, dtype=D64)
        conf[:, 40:43] = 1
        with pytest.raises(ValueError, match=r"^batch item 0 has 3 usable landmarks \(confidence > 0 and available in the model\), need at least 4$"):
            fit_landmarks(model64, lm, conf)
        with pytest.raises(ValueError, match=r"^landmarks must be \(B, 68, 2\) for landmark set 'ibug68', got \(2, 21, 2\)$"):
            fit_landmarks(model64, lm[:, :21])

    def test_real_landmarks(self, model64):
        """Real iBUG landmarks (takeo): finite result, error of a few pixels with the fixture."""
        lm = torch.tensor(read_pts(f"{FACES}/takeo.pts"))[None]
        res = fit_landmarks(model64, lm)
        assert torch.isfinite(res.theta).all() and float(res.mean_error[0]) < 10.0

    @cuda
    def test_cuda(self, model_path):
        from mmstn_runtime.model import GeometryImageModel
        m = GeometryImageModel.from_file(model_path, device="cuda", dtype=D64)
        th, lm = synthetic(m.cpu(), 2)
        res = fit_landmarks(m.cuda(), lm.cuda(), prior_weight=0.0)
        assert (res.theta.cpu() - th).abs().max() < 1e-6
