"""The mirror map of theta (core/mirror.py) and test-time flip averaging (learning/flip_average.py).

A model whose basis is mirror-closed by construction (symmetric and antisymmetric fields, mixed
by a random non-orthogonal matrix, so the map A is neither diagonal nor symmetric) gives exact
checks: the grid of the mirrored theta is the mirror of the grid, texel for texel. The real SFM
build (not closed) is checked on its landmarks at the accuracy its span allows.
"""
from __future__ import annotations

import math

import pytest
import torch

from mmstn_runtime.core.grid import theta_to_points
from mmstn_runtime.core.mirror import average_theta, mirror_theta, theta_mirror
from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.learning.flip_average import FlipAveraged

from .fixture_model import fixture_surface, grid_faces

H, W, S = 20, 24, 96  # grid rows, grid columns (even and odd sizes differ), image side px
SIGN = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)


def closed_model(n_sym=3, n_anti=2, seed=0) -> GeometryImageModel:
    """A symmetric mean with a mirror-closed basis: D = n_sym + n_anti fields mixed at random."""
    g = torch.Generator().manual_seed(seed)
    mean, _ = fixture_surface(H, W, 0)
    fields = torch.randn(n_sym + n_anti, H, W, 3, generator=g, dtype=torch.float64) * 3.0
    mirrored = fields.flip(2) * SIGN
    parts = torch.cat([(fields[:n_sym] + mirrored[:n_sym]) / 2,
                       (fields[n_sym:] - mirrored[n_sym:]) / 2])
    mix = torch.eye(n_sym + n_anti, dtype=torch.float64) + 0.6 * torch.randn(
        n_sym + n_anti, n_sym + n_anti, generator=g, dtype=torch.float64)
    basis = torch.einsum("kd,khwc->dhwc", mix, parts)
    return GeometryImageModel(torch.from_numpy(mean).double(), basis,
                              torch.from_numpy(grid_faces(H, W)).long())


def random_theta(D, B=5, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    r = (torch.rand(B, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([0.6, 1.8, 0.5], dtype=dtype)
    t = torch.rand(B, 2, generator=g, dtype=dtype) * 40 + 20  # off centre: t_x != (S - 1) / 2
    log_s = torch.full((B, 1), math.log(0.4), dtype=dtype)
    alpha = torch.randn(B, D, generator=g, dtype=dtype)
    return torch.cat([r, t, log_s, alpha], 1)


def test_mirrored_theta_draws_the_mirrored_grid_exactly():
    model = closed_model()
    mirror = theta_mirror(model)
    theta = random_theta(model.n_basis)
    p, _ = theta_to_points(theta, model.mean, model.basis)  # (B, H, W, 2)
    q, _ = theta_to_points(mirror_theta(theta, mirror, S), model.mean, model.basis)
    want = torch.stack([(S - 1) - p[..., 0], p[..., 1]], -1).flip(2)  # texel j <-> W - 1 - j
    err = float((q - want).abs().max())
    assert err < 1e-9, err  # achieved 2.8e-14 px
    assert float(mirror.residual.max()) < 1e-9  # the basis is closed (achieved 1.3e-15)
    assert not torch.allclose(mirror.A, mirror.A.T, atol=1e-3)  # a transposed A would show
    # mirroring twice is the identity
    back = mirror_theta(mirror_theta(theta, mirror, S), mirror, S)
    assert float((back - theta).abs().max()) < 1e-9


def test_refuses_an_asymmetric_model():
    mean, _ = fixture_surface(H, W, 0)
    mean = mean.copy()
    mean[..., 0] += 20.0  # symmetric about x = 20 mm, not about the model's x = 0
    model = GeometryImageModel(torch.from_numpy(mean), torch.zeros(1, H, W, 3),
                               torch.from_numpy(grid_faces(H, W)).long())
    with pytest.raises(ValueError, match="mirror"):
        theta_mirror(model)


def test_average_theta():
    theta = random_theta(3, B=4, dtype=torch.float64)
    assert float((average_theta(theta, theta) - theta).abs().max()) < 1e-12
    a, b = theta.clone(), theta.clone()
    a[:, :3] = torch.tensor([0.0, 0.2, 0.0], dtype=torch.float64)
    b[:, :3] = torch.tensor([0.0, 0.6, 0.0], dtype=torch.float64)
    b[:, 3:] += 2.0
    m = average_theta(a, b)
    assert torch.allclose(m[:, :3], torch.tensor([0.0, 0.4, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(m[:, 3:], theta[:, 3:] + 1.0, atol=1e-12)
    assert torch.allclose(average_theta(b, a), m, atol=1e-12)


class _AnyLocaliser(torch.nn.Module):
    """Not flip-equivariant: theta from a fixed random linear map of the image."""

    def __init__(self, D, seed=3):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.w = torch.nn.Parameter(torch.randn(6 + D, 3 * 16 * 16, generator=g, dtype=torch.float64) * 0.05)
        self.b = torch.nn.Parameter(random_theta(D, B=1)[0])

    def forward(self, images):
        x = torch.nn.functional.adaptive_avg_pool2d(images, 16).flatten(1)
        return x @ self.w.T + self.b


def test_flip_averaged_localiser_is_flip_equivariant():
    """Whatever the localiser, its flip average predicts the mirror image for the mirrored
    image: it fails if the flipped half is not mirrored back, or the wrong half is."""
    model = closed_model()
    loc = _AnyLocaliser(model.n_basis)
    fa = FlipAveraged(loc, model)
    g = torch.Generator().manual_seed(4)
    images = torch.rand(3, 3, S, S, generator=g, dtype=torch.float64)
    th = fa(images)
    th_flip = fa(images.flip(-1))
    err = float((th_flip - mirror_theta(th, fa.mirror, S)).abs().max().detach())
    assert err < 1e-9, err  # achieved 1.8e-15
    plain = loc(images)
    assert float((th - plain).abs().max().detach()) > 1e-2  # the average is not the plain prediction (20.7 apart)


@pytest.mark.slow
def test_sfm_mirror_map_moves_the_landmarks_with_the_mirror(sfm_300w_model):
    """On the real 10 + 6 SFM build, whose span holds its mirror images only approximately,
    the landmarks of the mirrored theta are the flipped, re-labelled landmarks of theta."""
    from mmstn_runtime.core.stn import MorphableSTN
    from mmstn_runtime.learning.data import flip_permutation

    model = GeometryImageModel.from_file(sfm_300w_model)
    mirror = theta_mirror(model)
    assert mirror.asymmetry < 0.01  # measured 0.004
    stn = MorphableSTN(model, landmark_set="ibug68", jaw="3d")
    g = torch.Generator().manual_seed(5)
    B = 6
    r = (torch.rand(B, 3, generator=g) - 0.5) * torch.tensor([0.4, 1.6, 0.3])
    t = torch.rand(B, 2, generator=g) * 20 + 54
    log_s = torch.full((B, 1), math.log(0.9))
    alpha = torch.randn(B, model.n_basis, generator=g) * 0.7
    theta = torch.cat([r, t, log_s, alpha], 1)
    img = torch.zeros(B, 3, 128, 128)
    lm = stn(img, theta).landmarks
    lm_m = stn(img, mirror_theta(theta, mirror, 128)).landmarks
    perm = torch.from_numpy(flip_permutation("ibug68"))
    want = lm[:, perm].clone()
    want[..., 0] = 127 - want[..., 0]
    err = (lm_m - want).norm(dim=-1)  # px, on a face about 135 px wide
    # achieved: mean 0.79 px, max 2.21 px; with alpha = 0 (no closure error) mean 0.32, max
    # 1.55 px, which is the landmark definitions' own asymmetry on the SFM; alpha' = alpha
    # instead of A alpha gives mean 0.99, max 4.63 px and fails both bounds (seen), as does a
    # sign error in yaw or roll
    assert float(err.mean()) < 0.85 and float(err.max()) < 2.5, (float(err.mean()), float(err.max()))
