"""loss.landmark_form = "wing": the wing penalty of the point distance (Feng et al. 2018)."""
import math

import pytest
import torch

from mmstn_runtime.core.losses import landmark_loss, wing


def test_wing_is_the_papers_formula_and_continuous_at_its_width():
    """w ln(1 + d / eps) below w, d - C beyond with C = w - w ln(1 + w / eps); the two parts
    meet at d = w (the gap measured 0 in float64, bound 1e-9)."""
    w, eps = 10.0, 2.0
    d = torch.tensor([0.0, 0.5, 3.0, 9.999, 10.0, 10.001, 25.0], dtype=torch.float64)
    c = w - w * math.log1p(w / eps)
    want = [w * math.log1p(x / eps) if x < w else x - c for x in d.tolist()]
    assert torch.allclose(wing(d, w, eps), torch.tensor(want, dtype=torch.float64), atol=1e-12)
    left, right = w * math.log1p(w / eps), w - c
    assert abs(left - right) < 1e-9
    # slope: w / (eps + d) below w (5 at 0, 0.83 at w), 1 beyond
    x = torch.tensor([0.0, 4.0, 20.0], dtype=torch.float64, requires_grad=True)
    wing(x, w, eps).sum().backward()
    assert torch.allclose(x.grad, torch.tensor([w / eps, w / (eps + 4.0), 1.0], dtype=torch.float64))


def test_landmark_loss_wing_is_the_wing_of_each_points_distance():
    """Unequal offsets per point (3-4-5 triangles and one far outlier) and a zero-confidence
    point with a NaN target: the sum of c * wing(|p - y|), which differs from the square's."""
    pred = torch.zeros(1, 4, 2, dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[[3.0, 4.0], [0.6, 0.8], [30.0, 40.0], [float("nan"), 1.0]]],
                          dtype=torch.float64)
    conf = torch.tensor([[1.0, 0.5, 2.0, 0.0]], dtype=torch.float64)
    got = landmark_loss(pred, target, conf, form="wing", wing_width=10.0, wing_curvature=2.0)
    d = torch.tensor([5.0, 1.0, 50.0], dtype=torch.float64)
    want = (conf[0, :3] * wing(d, 10.0, 2.0)).sum()
    assert torch.allclose(got, want, atol=1e-9)
    square = landmark_loss(pred, target, conf)
    assert torch.allclose(square, torch.tensor(25.0 + 0.5 + 2 * 2500.0, dtype=torch.float64))
    got.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[0, 3].abs().max() == 0
    # the outlier's pull is its confidence times the linear part's slope 1, along the offset
    assert torch.allclose(pred.grad[0, 2], -2.0 * torch.tensor([0.6, 0.8], dtype=torch.float64))


def test_wing_gradient_is_finite_at_a_perfect_prediction():
    pred = torch.ones(2, 3, 2, dtype=torch.float64, requires_grad=True)
    landmark_loss(pred, pred.detach().clone(), form="wing").backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().max() < 1e-3


def test_landmark_loss_rejects_an_unknown_form():
    with pytest.raises(ValueError, match="form must be one of squared, wing"):
        landmark_loss(torch.zeros(1, 2, 2), torch.zeros(1, 2, 2), form="l1")


def test_the_objective_uses_the_configured_form():
    """learning.objective.loss_terms reads loss.landmark_form / wing_width / wing_curvature
    (a config without them: the square, as every run before the keys)."""
    from types import SimpleNamespace

    from mmstn_runtime.learning.config import DEFAULT_CONFIG
    from mmstn_runtime.learning.objective import loss_terms

    B, L = 2, 3
    target = torch.arange(2 * B * L * 2, dtype=torch.float32).reshape(2 * B, L, 2)
    out = SimpleNamespace(landmarks=torch.zeros(2 * B, L, 2), theta=torch.zeros(2 * B, 8),
                          texture=torch.zeros(2 * B, 3, 4, 4), mask=torch.ones(2 * B, 1, 4, 4))
    batch = {"n": B, "landmarks": target, "confidence": torch.ones(2 * B, L)}
    avail = torch.ones(L, dtype=torch.bool)
    d = target.norm(dim=-1)
    cfg = dict(DEFAULT_CONFIG["loss"], landmark_form="wing", wing_width=7.0, wing_curvature=1.5)
    terms, _ = loss_terms(out, batch, avail, cfg)
    assert torch.allclose(terms[0], wing(d, 7.0, 1.5).sum())
    old = {k: v for k, v in DEFAULT_CONFIG["loss"].items()
           if k not in ("landmark_form", "wing_width", "wing_curvature")}
    terms, _ = loss_terms(out, batch, avail, old)
    assert torch.allclose(terms[0], (d ** 2).sum())
