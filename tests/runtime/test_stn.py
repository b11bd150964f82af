import math

import pytest
import torch

from mmstn_runtime.core.geometry import landmarks_2d
from mmstn_runtime.core.grid import GridGenerator, check_theta, split_theta, theta_to_points
from mmstn_runtime.core.sampling import bilinear_sample, pixels_to_normalized
from mmstn_runtime.core.stn import MorphableSTN, STNOutput

from .conftest import cuda

D64 = torch.float64


def make_theta(model, B=2, seed=0, dtype=D64):
    g = torch.Generator().manual_seed(seed)
    th = torch.zeros(B, model.n_params, dtype=D64)
    th[:, 0:3] = (torch.rand(B, 3, generator=g, dtype=D64) - 0.5) * torch.tensor([0.5, 1.0, 0.3], dtype=D64)
    th[:, 3:5] = 30 + 4 * torch.rand(B, 2, generator=g, dtype=D64)
    th[:, 5] = math.log(0.3)
    th[:, 6:] = 0.5 * torch.randn(B, model.n_basis, generator=g, dtype=D64)
    return th.to(dtype)


def position_image(H, W, dtype=D64):
    """Channel 0 = x, channel 1 = y of each pixel."""
    y, x = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    return torch.stack([x, y])[None]


class TestGrid:
    def test_split(self):
        th = torch.arange(20.0).reshape(2, 10)
        r, t, ls, a = split_theta(th)
        assert r.shape == (2, 3) and t.shape == (2, 2) and ls.shape == (2,) and a.shape == (2, 4)
        assert float(ls[1]) == 15.0 and float(a[0, 0]) == 6.0

    def test_known_frontal(self, model64):
        """r = 0, log s = 0: x_img = X + t_x, y_img = -Y + t_y."""
        th = torch.zeros(1, model64.n_params, dtype=D64)
        th[0, 3:5] = torch.tensor([10.0, 20.0])
        p, rot = theta_to_points(th, model64.mean, model64.basis)
        assert p.shape == (1, 32, 32, 2) and rot.shape == (1, 32, 32, 3)
        assert torch.allclose(p[0, ..., 0], model64.mean[..., 0] + 10)
        assert torch.allclose(p[0, ..., 1], -model64.mean[..., 1] + 20)

    def test_orientation(self, model64):
        """Frontal: column 0 is image left, row 0 is image top."""
        th = torch.zeros(1, model64.n_params, dtype=D64)
        p, _ = theta_to_points(th, model64.mean, model64.basis)
        assert float(p[0, 16, 0, 0]) < float(p[0, 16, -1, 0])
        assert float(p[0, 0, 16, 1]) < float(p[0, -1, 16, 1])

    def test_check_theta(self, model64):
        with pytest.raises(ValueError, match=r"^theta must be \(B, 10\) = \(B, 6 \+ D\) with D = 4, got \(2, 9\)$"):
            check_theta(torch.zeros(2, 9), 4)
        th = torch.zeros(3, 10)
        th[1, 2] = float("nan")
        with pytest.raises(ValueError, match=r"^theta contains NaN or inf \(batch items \[1\]\)$"):
            check_theta(th, 4)

    def test_gradcheck(self, small64):
        th = make_theta(small64).requires_grad_()
        gen = GridGenerator(small64)
        assert torch.autograd.gradcheck(lambda x: gen(x), (th,))


class TestPoints2d:
    """The STN's fast grid generator: one matrix product over the stacked model."""

    def test_matches_theta_to_points(self, model64):
        from mmstn_runtime.core.grid import stack_basis, theta_to_points2d
        th = make_theta(model64, 3)
        ref, _ = theta_to_points(th, model64.mean, model64.basis)
        st = stack_basis(model64.mean, model64.basis)
        assert st.shape == (3 * (model64.n_basis + 1) + 1, 32 * 32)
        p = theta_to_points2d(th, st, 32, 32)
        assert p.shape == (3, 32, 32, 2) and torch.allclose(p, ref, atol=1e-10)
        f, o = torch.tensor([0.5, 2.0], dtype=D64), torch.tensor([-1.0, 3.0], dtype=D64)
        assert torch.allclose(theta_to_points2d(th, st, 32, 32, f, o), ref * f + o, atol=1e-10)
        with pytest.raises(ValueError, match=r"^stacked must be \(16, 1024\), got \(15, 1024\)$"):
            theta_to_points2d(th, st[:-1], 32, 32)

    def test_gradcheck(self, small64):
        from mmstn_runtime.core.grid import stack_basis, theta_to_points2d
        th = make_theta(small64).requires_grad_()
        st = stack_basis(small64.mean, small64.basis).requires_grad_()
        f = torch.tensor([0.3, 0.2], dtype=D64)
        assert torch.autograd.gradcheck(lambda t, s: theta_to_points2d(t, s, 6, 7, f, -f), (th, st))

    def test_stacked_cache(self, model_path):
        from mmstn_runtime.core.model import GeometryImageModel
        m = GeometryImageModel.from_file(model_path, dtype=D64)
        a = m.stacked_basis()
        assert m.stacked_basis() is a
        m.basis.add_(1.0)  # in place: a new version, a new stack
        b = m.stacked_basis()
        assert b is not a and torch.allclose(b[3:6], a[3:6] + 1)
        t = GeometryImageModel.from_file(model_path, dtype=D64, trainable_basis=True)
        stn = MorphableSTN(t, visibility="none")
        stn(torch.rand(1, 3, 64, 64, dtype=D64), make_theta(t, 1)).texture.sum().backward()
        assert t.basis.grad is not None and float(t.basis.grad.abs().sum()) > 0


class TestSampling:
    def test_normalise(self):
        p = torch.tensor([[0.0, 0.0], [9.0, 4.0], [4.5, 2.0]])
        assert torch.allclose(pixels_to_normalized(p, 5, 10), torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))

    def test_position_image(self):
        """Sampling the position image returns the sample positions (align_corners=True)."""
        img = position_image(20, 30)
        pts = torch.rand(1, 4, 5, 2, dtype=D64) * torch.tensor([29.0, 19.0], dtype=D64)
        out = bilinear_sample(img, pts)
        assert torch.allclose(out.permute(0, 2, 3, 1), pts, atol=1e-12)

    def test_outside_is_zero(self):
        out = bilinear_sample(torch.ones(1, 1, 4, 4), torch.tensor([[[[-5.0, 1.0]]]]))
        assert float(out) == 0.0

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^images must be \(B, C, H, W\), got \(3, 4, 4\)$"):
            bilinear_sample(torch.zeros(3, 4, 4), torch.zeros(1, 2, 2, 2))
        with pytest.raises(ValueError, match=r"^points must be \(1, H', W', 2\), got \(2, 2, 2, 2\)$"):
            bilinear_sample(torch.zeros(1, 1, 4, 4), torch.zeros(2, 2, 2, 2))

    def test_gradcheck(self):
        """Gradient to image and points at non-integer positions."""
        g = torch.Generator().manual_seed(0)
        img = torch.rand(2, 2, 6, 7, generator=g, dtype=D64, requires_grad=True)
        pts = (0.3 + torch.rand(2, 3, 3, 2, generator=g, dtype=D64) * 4.4).requires_grad_()
        assert torch.autograd.gradcheck(bilinear_sample, (img, pts))


class TestMorphableSTN:
    def test_output(self, model32):
        stn = MorphableSTN(model32)
        th = make_theta(model32, 3, dtype=torch.float32)
        out = stn(torch.rand(3, 3, 64, 64), th)
        assert isinstance(out, STNOutput)
        assert out.texture.shape == (3, 3, 32, 32) and out.sampled.shape == (3, 3, 32, 32)
        assert out.mask.shape == (3, 1, 32, 32) and out.points.shape == (3, 32, 32, 2)
        assert out.landmarks.shape == (3, 68, 2) and out.theta.shape == (3, 10)
        assert torch.equal(out.texture, out.sampled * out.mask)
        assert set(out.mask.unique().tolist()) <= {0.0, 1.0}

    def test_convention(self, model64):
        """Sampling a position-encoding image returns the projected vertex positions (1e-3 px)."""
        stn = MorphableSTN(model64, visibility="none")
        th = make_theta(model64, 2)
        out = stn(position_image(64, 64).expand(2, 2, 64, 64), th)
        p, _ = theta_to_points(th, model64.mean, model64.basis)
        inside = ((p >= 0) & (p <= 63)).all(-1)
        assert bool(inside.all())
        assert (out.sampled.permute(0, 2, 3, 1) - p).abs().max() < 1e-3
        assert torch.allclose(out.landmarks, landmarks_2d(p, model64.landmarks("ibug68")[0]))

    def test_with_localiser(self, model32):
        from mmstn_runtime.learning.localiser import Localiser
        loc = Localiser.for_model(model32, input_size=48)
        stn = MorphableSTN(model32, loc)
        out = stn(torch.rand(2, 3, 48, 48))
        assert out.theta.shape == (2, 10)
        assert torch.allclose(out.theta[:, 3:5], torch.tensor([23.5, 23.5]), atol=0.5)

    def test_exceptions(self, model32):
        stn = MorphableSTN(model32)
        th = torch.zeros(1, 10)
        with pytest.raises(ValueError, match=r"^images must be \(B, C, H, W\), got \(3, 8, 8\)$"):
            stn(torch.zeros(3, 8, 8), th)
        with pytest.raises(ValueError, match=r"^images must be a float tensor, got torch.uint8$"):
            stn(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), th)
        with pytest.raises(ValueError, match=r"^theta must be \(B, 10\) = \(B, 6 \+ D\) with D = 4, got \(1, 7\)$"):
            stn(torch.zeros(1, 3, 8, 8), torch.zeros(1, 7))
        with pytest.raises(ValueError, match=r"^theta contains NaN or inf \(batch items \[0\]\)$"):
            stn(torch.zeros(1, 3, 8, 8), torch.full((1, 10), float("nan")))
        with pytest.raises(ValueError, match=r"^theta must be \(2, 10\), got \(1, 10\)$"):
            stn(torch.zeros(2, 3, 8, 8), th)
        with pytest.raises(ValueError, match="has no localiser"):
            stn(torch.zeros(1, 3, 8, 8))
        with pytest.raises(ValueError, match=r"^visibility must be one of normals, zbuffer, none, got 'x'$"):
            MorphableSTN(model32, visibility="x")

    def test_matches_composition(self, model64):
        """Texture, mask, landmarks and their gradients equal the plain composition
        theta_to_points -> bilinear_sample -> visibility_mask x inside the image -> multiply."""
        from mmstn_runtime.core.visibility import visibility_mask
        stn = MorphableSTN(model64)
        th = make_theta(model64, 4, seed=5)
        th[:, 1] *= 2.5
        g = torch.Generator().manual_seed(0)
        img = torch.rand(4, 3, 64, 60, generator=g, dtype=D64)
        w = torch.rand(4, 3, 32, 32, generator=g, dtype=D64)
        wl = torch.rand(4, 68, 2, generator=g, dtype=D64)
        results = []
        for fast in (True, False):
            t = th.clone().requires_grad_()
            i = img.clone().requires_grad_()
            if fast:
                out = stn(i, t)
                tex, mask, lms = out.texture, out.mask, out.landmarks
            else:
                p, rot = theta_to_points(t, model64.mean, model64.basis)
                mask = visibility_mask(rot.detach(), model64.faces, model64.valid, "normals")
                inside = (p[..., 0] >= 0) & (p[..., 0] <= 59) & (p[..., 1] >= 0) & (p[..., 1] <= 63)
                mask = mask * inside.detach()[:, None].to(mask.dtype)
                tex = bilinear_sample(i, p) * mask
                lms = landmarks_2d(p, model64.landmarks("ibug68")[0])
            ((tex * w).sum() + (lms * wl).sum()).backward()
            results.append((tex, mask, lms, t.grad, i.grad))
        for a, b in zip(*results):
            assert torch.allclose(a, b, atol=1e-9)
        assert 0 < float(results[0][1].mean()) < 1

    @pytest.mark.parametrize("visibility", ["none", "normals", "zbuffer"])
    def test_valid_masked(self, small_model_path, visibility):
        """Vertices off the surface (valid = 0) are masked in every mode."""
        from mmstn_runtime.core.model import GeometryImageModel
        m = GeometryImageModel.from_file(small_model_path, dtype=D64)
        m.valid[0, :3] = 0
        th = torch.zeros(2, m.n_params, dtype=D64)
        th[:, 0:3] = torch.tensor([[0.1, 0.2, 0.05], [-0.1, -0.3, 0.0]])
        th[:, 3:5] = 5.3
        th[:, 5] = math.log(0.05)
        out = MorphableSTN(m, visibility=visibility)(torch.rand(2, 3, 12, 12, dtype=D64) + 0.5, th)
        assert bool((out.mask[:, 0, 0, :3] == 0).all()) and bool((out.texture[:, :, 0, :3] == 0).all())
        assert float(out.sampled[:, :, 0, :3].min()) >= 0.5  # inside the image
        assert float(out.mask.mean()) > 0.5
        assert torch.equal(out.texture, out.sampled * out.mask)

    def test_lazy_fields(self, model64):
        """sampled and points are computed on first access, with gradients; the output
        unpacks like a tuple of its six fields."""
        stn = MorphableSTN(model64)
        th = make_theta(model64, 2).requires_grad_()
        out = stn(position_image(64, 64).expand(2, 2, 64, 64), th)
        texture, sampled, mask, points, lms, theta = out
        assert len(out) == 6 and out[3] is points and out.points is points
        assert torch.equal(texture, sampled * mask)
        p, _ = theta_to_points(th, model64.mean, model64.basis)
        assert torch.allclose(points, p)
        points.sum().backward()
        assert th.grad is not None and bool(th.grad[:, 3:5].eq(32 * 32).all())

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_mask_matches_visibility(self, model_path, dtype):
        """The STN's mask (from the projected grid) is visibility_mask(rotated, "normals")
        for a face inside the image."""
        from mmstn_runtime.core.grid import theta_to_points
        from mmstn_runtime.core.model import GeometryImageModel
        from mmstn_runtime.core.visibility import visibility_mask
        m = GeometryImageModel.from_file(model_path, dtype=dtype)
        th = make_theta(m, 16, seed=3, dtype=dtype)
        th[:, 1] *= 2.5  # yaw up to +-72 degrees: a good part of the face turns away
        out = MorphableSTN(m)(torch.rand(16, 3, 64, 64, dtype=dtype), th)
        ref = visibility_mask(theta_to_points(th, m.mean, m.basis)[1], m.faces, m.valid, "normals")
        assert 0.02 < float(1 - ref.mean()) < 0.5
        # float32: the sign of a z within rounding of 0 may differ
        assert int((out.mask != ref).sum()) <= (0 if dtype == torch.float64 else 2)

    @pytest.mark.parametrize("visibility", ["normals", "zbuffer"])
    def test_gradcheck(self, small64, visibility):
        """The whole STN (grid generator + sampler + mask) in float64."""
        stn = MorphableSTN(small64, visibility=visibility)
        g = torch.Generator().manual_seed(1)
        img = torch.rand(2, 2, 12, 12, generator=g, dtype=D64, requires_grad=True)
        th = torch.zeros(2, small64.n_params, dtype=D64)
        th[:, 0:3] = torch.tensor([[0.1, 0.2, 0.05], [-0.1, -0.3, 0.0]])
        th[:, 3:5] = 5.3
        th[:, 5] = math.log(0.05)
        th[:, 6:] = torch.tensor([[0.2, -0.1], [0.5, 0.3]])
        th.requires_grad_()
        assert torch.autograd.gradcheck(lambda i, t: stn(i, t).texture, (img, th))

    @cuda
    def test_cuda(self, model_path):
        from mmstn_runtime.core.model import GeometryImageModel
        m = GeometryImageModel.from_file(model_path, device="cuda")
        out = MorphableSTN(m, visibility="zbuffer")(torch.rand(2, 3, 64, 64, device="cuda"),
                                                     make_theta(m, 2, dtype=torch.float32).cuda())
        assert out.texture.is_cuda


def test_inference_mode_first_call_does_not_break_training(model_path):
    """The model's stacked-basis cache built under inference_mode still serves a backward pass."""
    from mmstn_runtime.core.model import GeometryImageModel
    from mmstn_runtime.core.stn import MorphableSTN

    model = GeometryImageModel.from_file(model_path)
    stn = MorphableSTN(model, landmark_set=None)
    images = torch.rand(2, 3, 64, 64)
    theta = torch.zeros(2, model.n_params)
    theta[:, 3:5] = 32.0
    theta[:, 5] = -1.0
    with torch.inference_mode():
        stn(images, theta)
    theta.requires_grad_(True)
    stn(images, theta).texture.sum().backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()


class TestInImageMask:
    """Texels whose sample point lies outside the image are masked out (texture, losses,
    counts), as the original's losses skip texels whose value is 0."""

    def _half_out(self, model64):
        th = torch.zeros(1, model64.n_params, dtype=D64)
        th[0, 1] = 0.3  # some yaw, so visibility alone would keep most of the face
        th[0, 3:5] = torch.tensor([2.0, 31.0])  # centred on the left border: half outside
        th[0, 5] = math.log(0.3)
        return th

    @pytest.mark.parametrize("visibility", ["normals", "none", "zbuffer"])
    def test_half_outside(self, model64, visibility):
        from mmstn_runtime.core.losses import siamese_loss, symmetry_loss

        H = W = 64
        th = self._half_out(model64)
        img = 0.2 + position_image(H, W).repeat(1, 2, 1, 1)[:, :3] / 64.0
        out = MorphableSTN(model64, None, "ibug68", visibility)(img, th)
        p = out.points[0]
        inside = (p[..., 0] >= 0) & (p[..., 0] <= W - 1) & (p[..., 1] >= 0) & (p[..., 1] <= H - 1)
        assert 0.3 < float(inside.double().mean()) < 0.7
        m = out.mask[0, 0]
        assert not bool(m[~inside].any())  # outside: masked out
        # inside, the mask is the visibility mask: compare with the face moved fully inside
        th_in = th.clone()
        th_in[0, 3] += 30.0
        seen = MorphableSTN(model64, None, "ibug68", visibility)(img.new_zeros(1, 3, H, W + 80), th_in).mask[0, 0]
        assert torch.equal(m[inside], seen[inside])
        assert bool((out.texture[0][:, ~inside] == 0).all())
        assert bool((out.texture[0][:, inside & (m > 0)] > 0).all())
        # the losses see only the inside texels: equal to the losses of the masked texture
        t, mm = out.texture, out.mask
        assert float(symmetry_loss(t, mm, "mean")) == pytest.approx(
            float((((t - t.flip(-1)) * mm * mm.flip(-1)) ** 2).sum() / (3 * (mm * inside).sum())))
        assert float(siamese_loss(t, t.flip(-1), mm, mm.flip(-1))) > 0

    def test_image_mask_excludes_the_padding(self, model64):
        """A crop padded on its left 20 columns and top 7 rows (image_mask 0 there): texels whose
        bilinear sample touches a padding pixel are masked out; the others keep the mask of
        the unpadded call."""
        H, W = 64, 64
        th = torch.zeros(1, model64.n_params, dtype=D64)
        th[0, 1] = 0.3
        th[0, 3:5] = torch.tensor([30.0, 31.0])
        th[0, 5] = math.log(0.3)
        img = 0.2 + position_image(H, W).repeat(1, 2, 1, 1)[:, :3] / 64.0
        content = torch.ones(1, 1, H, W, dtype=D64)
        content[..., :, :20] = 0
        content[..., :7, :] = 0
        stn = MorphableSTN(model64, None, "ibug68", "normals")
        plain = stn(img, th)
        padded = stn(img * content, th, content)
        p = plain.points[0]
        clear = (p[..., 0] >= 20) & (p[..., 1] >= 7)  # all four bilinear pixels are content
        m0, m1 = plain.mask[0, 0], padded.mask[0, 0]
        assert 0.2 < float((m0 * ~clear).sum() / m0.sum()) < 0.8
        assert not bool(m1[~clear].any())
        assert torch.equal(m1[clear], m0[clear])
        assert torch.equal(padded.texture[0][:, m1 > 0], plain.texture[0][:, m1 > 0])
        with pytest.raises(ValueError, match=r"^image_mask must be \(1, 1, 64, 64\), got \(1, 64, 64\)$"):
            stn(img, th, content[0])
