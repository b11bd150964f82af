"""Flip consistency and bilateral symmetry of normalised textures."""
from __future__ import annotations

import math

import pytest
import torch

from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.learning.texture_metrics import bilateral_symmetry, flip_consistency, texture_figures
from tests.runtime.fixture_model import write_fixture_model

D64 = torch.float64


def test_bilateral_symmetry_known_value():
    x = torch.zeros(1, 1, 2, 4, dtype=D64)
    x[0, 0, 0] = torch.tensor([0.1, 0.5, 0.5, 0.1])  # symmetric row
    x[0, 0, 1] = torch.tensor([0.0, 0.2, 0.6, 0.3])  # |d| = 0.3, 0.4, 0.4, 0.3
    m = torch.ones(1, 1, 2, 4, dtype=D64)
    expect = math.sqrt((2 * 0.3 ** 2 + 2 * 0.4 ** 2) / 8)
    assert float(bilateral_symmetry(x, m)) == pytest.approx(expect)
    m[0, 0, 1, 0] = 0  # masks out the pair (1, 0) <-> (1, 3)
    assert float(bilateral_symmetry(x, m)) == pytest.approx(math.sqrt(2 * 0.4 ** 2 / 6))
    assert math.isnan(float(bilateral_symmetry(x, torch.zeros_like(m))))


class _PoseLookup(torch.nn.Module):
    """A 'localiser' returning theta for the first half of a batch and theta_flip for the
    second half."""

    def __init__(self, theta, theta_flip):
        super().__init__()
        self.theta, self.theta_flip = theta, theta_flip

    def forward(self, images):
        B = images.shape[0] // 2
        return torch.cat([self.theta.expand(B, -1), self.theta_flip.expand(B, -1)])


def test_flip_consistency_of_the_mirrored_pose(tmp_path):
    """The fixture model is mirror-symmetric: the flipped photo seen with the mirrored pose
    gives the mirrored texture, so consistency is 0 (to sampling precision); the same pose for
    both is not consistent on an asymmetric photo."""
    model = GeometryImageModel.from_file(write_fixture_model(tmp_path / "m.h5", 24, 24, 4),
                                         dtype=D64)
    stn = MorphableSTN(model)
    W = H = 60
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 3, H, W, generator=g, dtype=D64)
    th = torch.zeros(1, model.n_params, dtype=D64)
    th[0, :3] = torch.tensor([0.1, 0.35, 0.15])
    th[0, 3:5] = torch.tensor([27.0, 31.0])
    th[0, 5] = math.log(0.3)
    th[0, 6:] = torch.tensor([0.0, -0.5, 0.3, 0.0])  # components 0, 3 move x symmetrically: off
    mirrored = th.clone()
    mirrored[0, 1:3] = -th[0, 1:3]  # yaw and roll change sign, pitch does not
    mirrored[0, 3] = (W - 1) - th[0, 3]
    good = texture_figures(stn, _PoseLookup(th, mirrored), img)
    bad = texture_figures(stn, _PoseLookup(th, th), img)
    assert float(good["flip_consistency"]) < 1e-9
    assert float(bad["flip_consistency"]) > 0.1
    assert float(good["bilateral_symmetry"]) == pytest.approx(float(bad["bilateral_symmetry"]))
    assert float(good["bilateral_symmetry"]) > 0.1  # a random photo is not symmetric


def test_flip_consistency_uses_both_masks():
    a = torch.rand(1, 3, 4, 6, dtype=D64)
    ma = torch.ones(1, 1, 4, 6, dtype=D64)
    mb = torch.ones(1, 1, 4, 6, dtype=D64)
    b = a.flip(-1).clone()
    b[..., 0] += 1.0  # column 0 of the flip = column 5 after mirroring
    assert float(flip_consistency(a, ma, b, mb)) > 0.3
    mb[..., 0] = 0
    assert float(flip_consistency(a, ma, b, mb)) == pytest.approx(0.0, abs=1e-12)
    # the image's own mask counts too: masking column 5 of the image (the same physical texel)
    # instead of the flip's column 0 hides the difference as well
    mb[..., 0] = 1
    ma[..., 5] = 0
    assert float(flip_consistency(a, ma, b, mb)) == pytest.approx(0.0, abs=1e-12)
    ma[..., 5] = 1
    ma[..., 4] = 0  # another column: the difference stays
    assert float(flip_consistency(a, ma, b, mb)) > 0.3
