import pytest
import torch

from mmstn_runtime.core.losses import landmark_loss, prior_loss, siamese_loss, symmetry_loss

D64 = torch.float64


def _tex(seed=0, B=2, C=3, H=4, W=5):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, C, H, W, generator=g, dtype=D64)
    m = (torch.rand(B, 1, H, W, generator=g, dtype=D64) > 0.3).to(D64)
    return x * m, m


class TestSymmetry:
    def test_symmetric_is_zero(self):
        x = torch.rand(1, 3, 4, 6, dtype=D64)
        x = x + x.flip(-1)
        assert float(symmetry_loss(x)) == 0.0

    def test_known_value(self):
        """Matches the MATLAB form sum((x - fliplr x)² [x≠0 & fliplr x≠0]) / nnz(x)."""
        x, m = _tex()
        both = (x != 0) & (x.flip(-1) != 0)
        ref = (((x - x.flip(-1)) * both) ** 2).sum() / (x != 0).sum()
        assert torch.allclose(symmetry_loss(x, m), ref)

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^mask must be \(1, 1, 4, 6\), got \(1, 3, 4, 6\)$"):
            symmetry_loss(torch.zeros(1, 3, 4, 6), torch.zeros(1, 3, 4, 6))
        with pytest.raises(ValueError, match=r"^texture must be \(B, C, H, W\), got \(3, 4, 6\)$"):
            symmetry_loss(torch.zeros(3, 4, 6))

    def test_gradcheck(self):
        x, m = _tex()
        assert torch.autograd.gradcheck(lambda t: symmetry_loss(t, m), (x.requires_grad_(),))


class TestSiamese:
    def test_known_value(self):
        """Matches the MATLAB form on interleaved pairs: nnz counts both textures."""
        a, ma = _tex(1)
        b, mb = _tex(2)
        both = (a != 0) & (b != 0)
        ref = (((a - b) * both) ** 2).sum() / ((a != 0).sum() + (b != 0).sum())
        assert torch.allclose(siamese_loss(a, b, ma, mb), ref)

    def test_equivariant(self):
        """Mirroring the flipped texture first: a texture and its mirror give zero."""
        a, ma = _tex(3)
        assert float(siamese_loss(a, a.flip(-1), ma, ma.flip(-1), equivariant=True)) == 0.0
        assert float(siamese_loss(a, a.flip(-1), ma, ma.flip(-1))) > 0.0

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^texture_flipped must be \(1, 3, 4, 6\), got \(1, 3, 4, 5\)$"):
            siamese_loss(torch.zeros(1, 3, 4, 6), torch.zeros(1, 3, 4, 5))

    @pytest.mark.parametrize("equivariant", [False, True])
    def test_gradcheck(self, equivariant):
        a, ma = _tex(4)
        b, mb = _tex(5)
        assert torch.autograd.gradcheck(lambda x, y: siamese_loss(x, y, ma, mb, equivariant),
                                        (a.requires_grad_(), b.requires_grad_()))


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
