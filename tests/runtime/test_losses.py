import numpy as np
import pytest
import torch

from mmstn_runtime.core.losses import (PAPER_WEIGHTS, landmark_loss, prior_loss, siamese_loss,
                                       symmetry_loss)

D64 = torch.float64


def _tex(seed=0, B=2, C=3, H=4, W=5):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, C, H, W, generator=g, dtype=D64)
    m = (torch.rand(B, 1, H, W, generator=g, dtype=D64) > 0.3).to(D64)
    return x * m, m


def _to_matlab(texture: torch.Tensor) -> np.ndarray:
    """(2B, C, H, W) [0, 1], B images then their B flips -> the original's (H, W, C, 2B) array
    in 0-255 units with each image followed by its flip (``getDagNNBatch``'s interleaving)."""
    B = texture.shape[0] // 2
    order = np.stack([np.arange(B), np.arange(B) + B], 1).reshape(-1)
    return 255.0 * texture.detach().numpy()[order].transpose(2, 3, 1, 0)


def _from_matlab(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_to_matlab` (no unit change): (H, W, C, 2B) -> (2B, C, H, W)."""
    y = x.transpose(3, 2, 0, 1)
    return np.concatenate([y[0::2], y[1::2]])


def matlab_symmetry_backward(x: np.ndarray, p: float) -> np.ndarray:
    """``layer/vl_nnsymmetry.m``, backward branch, transcribed: fliplr flips dimension 2."""
    fx = x[:, ::-1]
    return 2 * p * ((x - fx) * ((x != 0) & (fx != 0)))


def matlab_siamese_backward(x: np.ndarray, p: float) -> np.ndarray:
    """``layer/vl_nnsiamese.m``, backward branch, transcribed (``repelem(y, 1, 1, 1, 2)``)."""
    a, b = x[..., 0::2], x[..., 1::2]
    y = 2 * p * ((a - b) * ((a != 0) & (b != 0)))
    return np.repeat(y, 2, axis=3)


def _pairs(seed=0, B=2, C=3, H=4, W=6):
    """A masked (2B, C, H, W) texture, not its own mirror, values never exactly 0 where the
    mask is 1, with a mask that is not mirror-symmetric either."""
    g = torch.Generator().manual_seed(seed)
    x = 0.05 + 0.95 * torch.rand(2 * B, C, H, W, generator=g, dtype=D64)
    m = (torch.rand(2 * B, 1, H, W, generator=g, dtype=D64) > 0.3).to(D64)
    return x * m, m


class TestSymmetry:
    def test_symmetric_is_zero(self):
        x = torch.rand(1, 3, 4, 6, dtype=D64)
        x = x + x.flip(-1)
        assert float(symmetry_loss(x)) == 0.0
        assert float(symmetry_loss(x, normalisation="mean")) == 0.0

    def test_mean_known_value(self):
        """"mean" is the original's forward sum((x - fliplr x)² [x≠0 & fliplr x≠0]) / nnz(x)."""
        x, m = _tex()
        both = (x != 0) & (x.flip(-1) != 0)
        ref = (((x - x.flip(-1)) * both) ** 2).sum() / (x != 0).sum()
        assert torch.allclose(symmetry_loss(x, m, "mean"), ref)

    @pytest.mark.parametrize("p", [1.0, 1e-4])
    def test_original_gradient_is_the_matlab_backward(self, p):
        """d(p · symmetry)/dX, X the 0-255 texture, equals the transcribed backward."""
        t, m = _pairs(1)
        t.requires_grad_(True)
        (p * symmetry_loss(t, m)).backward()
        ours = t.grad.numpy() / 255.0  # d/dX = d/dt / 255
        ref = _from_matlab(matlab_symmetry_backward(_to_matlab(t), p))
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        assert np.abs(ref).max() > 0

    def test_original_backward_is_half_the_forward_gradient(self):
        """The documented deviation: the original's backward is half the true gradient of its
        (un-normalised) forward sum; our loss is that sum halved."""
        t, m = _pairs(2)
        X = (255.0 * t).detach().requires_grad_(True)
        both = m * m.flip(-1)
        forward = (((X - X.flip(-1)) * both) ** 2).sum()
        forward.backward()
        ref = _from_matlab(matlab_symmetry_backward(_to_matlab(t), 1.0))
        np.testing.assert_allclose(X.grad.numpy(), 2 * ref, rtol=1e-12, atol=1e-9)
        assert torch.allclose(symmetry_loss(t, m), 0.5 * forward.detach())

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^mask must be \(1, 1, 4, 6\), got \(1, 3, 4, 6\)$"):
            symmetry_loss(torch.zeros(1, 3, 4, 6), torch.zeros(1, 3, 4, 6))
        with pytest.raises(ValueError, match=r"^texture must be \(B, C, H, W\), got \(3, 4, 6\)$"):
            symmetry_loss(torch.zeros(3, 4, 6))
        with pytest.raises(ValueError, match=r"^normalisation must be one of original, mean, got 'sum'$"):
            symmetry_loss(torch.zeros(1, 3, 4, 6), normalisation="sum")

    @pytest.mark.parametrize("norm", ["original", "mean"])
    def test_gradcheck(self, norm):
        x, m = _tex()
        assert torch.autograd.gradcheck(lambda t: symmetry_loss(t, m, norm), (x.requires_grad_(),))


class TestSiamese:
    def test_mean_known_value(self):
        """"mean" is the original's forward on interleaved pairs: nnz counts both textures."""
        a, ma = _tex(1)
        b, mb = _tex(2)
        both = (a != 0) & (b != 0)
        ref = (((a - b) * both) ** 2).sum() / ((a != 0).sum() + (b != 0).sum())
        assert torch.allclose(siamese_loss(a, b, ma, mb, normalisation="mean"), ref)

    @pytest.mark.parametrize("p", [1.0, 1e-4])
    def test_original_gradient_vs_matlab_backward(self, p):
        """Images: our gradient is the original's backward. Flips: the original's ``repelem``
        gives them the same sign; the true gradient (ours) has the opposite one."""
        t, m = _pairs(3)
        B = t.shape[0] // 2
        t.requires_grad_(True)
        (p * siamese_loss(t[:B], t[B:], m[:B], m[B:])).backward()
        ours = t.grad.numpy() / 255.0
        ref = _from_matlab(matlab_siamese_backward(_to_matlab(t), p))
        tol = 1e-12 * np.abs(ref).max()
        np.testing.assert_allclose(ours[:B], ref[:B], rtol=1e-12, atol=tol)
        np.testing.assert_allclose(ours[B:], -ref[B:], rtol=1e-12, atol=tol)
        assert np.abs(ref[B:]).max() > 0

    def test_equivariant(self):
        """Mirroring the flipped texture first: a texture and its mirror give zero."""
        a, ma = _tex(3)
        for norm in ("original", "mean"):
            assert float(siamese_loss(a, a.flip(-1), ma, ma.flip(-1), True, norm)) == 0.0
            assert float(siamese_loss(a, a.flip(-1), ma, ma.flip(-1), False, norm)) > 0.0

    def test_equivariant_mirrors_the_mask(self):
        """An asymmetric mask on the flipped side: only mirrored-mask texels count."""
        a, ma = _tex(6)
        b, mb = _tex(7)
        bm = b.flip(-1)
        ref = 255.0 ** 2 * (((a - bm) * ma * mb.flip(-1)) ** 2).sum()
        assert torch.allclose(siamese_loss(a, b, ma, mb, equivariant=True), ref)
        assert not torch.allclose(mb, mb.flip(-1))

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^texture_flipped must be \(1, 3, 4, 6\), got \(1, 3, 4, 5\)$"):
            siamese_loss(torch.zeros(1, 3, 4, 6), torch.zeros(1, 3, 4, 5))

    @pytest.mark.parametrize("equivariant", [False, True])
    @pytest.mark.parametrize("norm", ["original", "mean"])
    def test_gradcheck(self, equivariant, norm):
        a, ma = _tex(4)
        b, mb = _tex(5)
        assert torch.autograd.gradcheck(lambda x, y: siamese_loss(x, y, ma, mb, equivariant, norm),
                                        (a.requires_grad_(), b.requires_grad_()))


class TestSiameseOriginalSign:
    """``sign="original"``: the backward of ``layer/vl_nnsiamese.m`` (``repelem``), both halves."""

    @pytest.mark.parametrize("p", [1.0, 1e-4])
    def test_both_halves_are_the_matlab_backward(self, p):
        t, m = _pairs(3)
        B = t.shape[0] // 2
        t.requires_grad_(True)
        (p * siamese_loss(t[:B], t[B:], m[:B], m[B:], sign="original")).backward()
        ours = t.grad.numpy() / 255.0  # d/dX, X the 0-255 texture
        ref = _from_matlab(matlab_siamese_backward(_to_matlab(t), p))
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        assert np.abs(ref[B:]).max() > 0 and not np.allclose(ref[:B], 0)

    @pytest.mark.parametrize("equivariant", [False, True])
    @pytest.mark.parametrize("norm", ["original", "mean"])
    def test_same_value_and_the_flip_gets_the_images_gradient(self, equivariant, norm):
        """The value is that of "true"; b's gradient is a's (after the equivariant mirror),
        where "true" gives its negative."""
        a, ma = _tex(4)
        b, mb = _tex(5)
        grads = {}
        for sign in ("true", "original"):
            x, y = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
            v = siamese_loss(x, y, ma, mb, equivariant, norm, sign=sign)
            v.backward()
            grads[sign] = (float(v.detach()), x.grad, y.grad)
        assert grads["true"][0] == grads["original"][0]
        back = (lambda g: g.flip(-1)) if equivariant else (lambda g: g)  # noqa: E731
        ga = grads["true"][1]
        assert torch.equal(grads["original"][1], ga)
        assert torch.allclose(grads["true"][2], -back(ga), rtol=1e-14, atol=0)
        assert torch.allclose(grads["original"][2], back(ga), rtol=1e-14, atol=0)
        assert float(ga.abs().max()) > 0

    def test_flip_consistent_fit_cancels_on_the_flip_half(self):
        """The issue's measure, exact: textures of a flip-consistent localiser (the flip's
        texture is the image's mirror, masks too), paper weights (Siamese = symmetry) in the
        original's normalisation.
        The original's sign cancels the symmetry gradient on the flipped half; the true sign
        doubles it there, as on the image half."""
        x, m = _tex(8, B=3, W=6)
        t0 = torch.cat([x, x.flip(-1)])
        mm = torch.cat([m, m.flip(-1)])
        B = x.shape[0]
        g = {}
        for sign in ("none", "true", "original"):
            t = t0.clone().requires_grad_(True)
            loss = PAPER_WEIGHTS["symmetry"] * symmetry_loss(t, mm)
            if sign != "none":
                loss = loss + PAPER_WEIGHTS["siamese"] * siamese_loss(
                    t[:B], t[B:], mm[:B], mm[B:], sign=sign)
            loss.backward()
            g[sign] = t.grad
        n = lambda v: float(v.norm())  # noqa: E731
        sym_image = n(g["none"][:B])
        assert sym_image > 0 and n(g["none"][B:]) == pytest.approx(sym_image, rel=1e-12)
        # equal weights and the same sums: on the image half the two terms' gradients agree
        for sign in ("true", "original"):
            assert n(g[sign][:B]) == pytest.approx(2 * sym_image, rel=1e-12)
        assert n(g["true"][B:]) == pytest.approx(2 * sym_image, rel=1e-12)
        assert n(g["original"][B:]) <= 1e-12 * n(g["original"][:B])
        torch.testing.assert_close(g["true"][B:], -g["true"][:B], rtol=1e-12, atol=0)

    def test_unknown_sign(self):
        with pytest.raises(ValueError, match=r"^sign must be one of true, original, got 'repelem'$"):
            siamese_loss(torch.zeros(1, 3, 4, 6), torch.zeros(1, 3, 4, 6), sign="repelem")


class TestLandmark:
    def test_known_value(self):
        p = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]], dtype=D64)
        y = torch.tensor([[[3.0, 4.0], [1.0, 1.0], [float("nan"), 0.0]]], dtype=D64)
        c = torch.tensor([[2.0, 1.0, 0.0]], dtype=D64)
        assert float(landmark_loss(p, y, c)) == 50.0

    def test_missing_nan_keeps_gradient_finite(self):
        p = torch.zeros(1, 2, 2, dtype=D64, requires_grad=True)
        y = torch.tensor([[[1.0, 1.0], [float("nan"), float("nan")]]], dtype=D64)
        landmark_loss(p, y, torch.tensor([[1.0, 0.0]], dtype=D64)).backward()
        assert torch.isfinite(p.grad).all() and float(p.grad[0, 1].abs().sum()) == 0.0

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^confidence must be \(1, 3\), got \(3,\)$"):
            landmark_loss(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), torch.ones(3))

    def test_gradcheck(self):
        p = torch.randn(2, 5, 2, dtype=D64, requires_grad=True)
        y = torch.randn(2, 5, 2, dtype=D64)
        c = torch.rand(2, 5, dtype=D64)
        assert torch.autograd.gradcheck(lambda x: landmark_loss(x, y, c), (p,))


class TestPrior:
    def test_known(self):
        assert float(prior_loss(torch.tensor([[1.0, 2.0], [0.0, 3.0]]))) == 14.0

    def test_gradcheck(self):
        assert torch.autograd.gradcheck(prior_loss, (torch.randn(2, 4, dtype=D64, requires_grad=True),))
