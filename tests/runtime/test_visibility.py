import math

import pytest
import torch

from mmstn_runtime.core.geometry import axis_angle_to_matrix, rotate, vertex_normals
from mmstn_runtime.core.visibility import (normals_visibility, visibility_disagreement, visibility_mask,
                                      yaw_pitch_to_axis_angle, zbuffer_visibility)

D64 = torch.float64


def rotated_mean(model, yaw_deg, pitch_deg=0.0):
    r = yaw_pitch_to_axis_angle(torch.tensor([math.radians(yaw_deg)], dtype=D64),
                                torch.tensor([math.radians(pitch_deg)], dtype=D64))
    return rotate(model.mean[None], axis_angle_to_matrix(r))


def brute_force_occluded(pts, faces, margin, offset=(0.0, 0.0)):
    """A vertex is occluded if a front-facing triangle not touching it covers its (x, y) +
    offset at a depth more than `margin` mm in front of it (O(N F) reference)."""
    v = pts.reshape(-1, 3)
    f = faces
    a, b, c = v[f[:, 0], :2], v[f[:, 1], :2], v[f[:, 2], :2]

    def cross(u, w):
        return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]

    d = cross(b - a, c - a)  # (F,)
    front = d > 0
    p = v[:, None, :2] + torch.tensor(offset, dtype=v.dtype)  # (N, 1, 2)
    wb = cross(p - a, c - a) / d
    wc = cross(b - a, p - a) / d
    wa = 1 - wb - wc  # (N, F)
    own = (f[None] == torch.arange(len(v))[:, None, None]).any(-1)  # (N, F)
    inside = front & (wa >= 0) & (wb >= 0) & (wc >= 0) & ~own
    z = wa * v[f[:, 0], 2] + wb * v[f[:, 1], 2] + wc * v[f[:, 2], 2]
    out = (inside & (z > v[:, None, 2] + margin)).any(1)
    return out.reshape(pts.shape[1:3])


class TestNormals:
    def test_frontal_all_visible(self, model64):
        assert bool(normals_visibility(model64.mean[None], model64.faces).all())

    def test_turned_away_invisible(self, model64):
        """Turned by pi about y, every normal points away from the camera."""
        pts = rotate(model64.mean[None], axis_angle_to_matrix(torch.tensor([[0.0, math.pi, 0.0]], dtype=D64)))
        assert not bool(normals_visibility(pts, model64.faces).any())

    def test_matches_normal_z(self, model64):
        pts = rotated_mean(model64, 60)
        n = vertex_normals(pts, model64.faces)
        assert torch.equal(normals_visibility(pts, model64.faces), n[..., 2] > 0)
        # yaw +60 turns +z towards +x: the face looks to image right, its +x side turns away
        vis = normals_visibility(pts, model64.faces)[0]
        assert vis[:, :3].float().mean() > vis[:, -3:].float().mean()

    def test_no_gradient(self, model64):
        pts = model64.mean[None].clone().requires_grad_()
        assert not visibility_mask(pts, model64.faces).requires_grad

    def test_exception(self, model64):
        with pytest.raises(ValueError, match=r"^rotated must be \(B, H, W, 3\), got \(32, 32, 3\)$"):
            normals_visibility(model64.mean, model64.faces)


class TestZBuffer:
    def test_frontal_all_visible(self, model64):
        assert bool(zbuffer_visibility(model64.mean[None], model64.faces).all())

    def test_subset_of_normals(self, model64):
        pts = rotated_mean(model64, 50, 20)
        assert not bool((zbuffer_visibility(pts, model64.faces) & ~normals_visibility(pts, model64.faces)).any())

    @pytest.mark.parametrize("yaw, pitch", [(60.0, 0.0), (-70.0, 20.0), (45.0, -25.0)])
    def test_vs_brute_force(self, tmp_path_factory, yaw, pitch):
        """Occlusion found by the z-buffer agrees with an O(N F) ray test, beyond the slack
        (at most (ZBUFFER_TOLERANCE_CELLS + 0.75 ZBUFFER_SLOPE_CAP) cells)."""
        from mmstn_runtime.core import tolerances as tol
        from mmstn_runtime.core.model import GeometryImageModel

        from .fixture_model import write_fixture_model
        m = GeometryImageModel.from_file(
            write_fixture_model(tmp_path_factory.mktemp("z") / "m.h5", 40, 40, 1), dtype=D64)
        pts = rotated_mean(m, yaw, pitch)
        cell = 140.0 / 39
        slack = (tol.ZBUFFER_TOLERANCE_CELLS + 0.75 * tol.ZBUFFER_SLOPE_CAP) * cell
        nv = normals_visibility(pts, m.faces)[0]
        zv = zbuffer_visibility(pts, m.faces)[0]
        # deep behind a surface, and well inside its outline (one cell in every direction)
        clearly = nv.clone()
        for off in [(0, 0), (cell, 0), (-cell, 0), (0, cell), (0, -cell)]:
            clearly &= brute_force_occluded(pts, m.faces, slack + 0.5, off)
        not_at_all = ~brute_force_occluded(pts, m.faces, margin=0.0) & nv
        assert bool(clearly.any()) or yaw == 45.0
        assert not bool((zv & clearly).any()), "a clearly occluded vertex was marked visible"
        frac_false = float((~zv & not_at_all).sum()) / float(not_at_all.sum())
        assert frac_false < 0.02  # errs towards 'occluded' near silhouettes (docs/runtime.md)

    def test_nose_occludes_cheek(self, model64):
        """At yaw +60 the nose (centre) hides vertices on the subject's left of it (+x, columns > 16)."""
        pts = rotated_mean(model64, 60)
        occluded = normals_visibility(pts, model64.faces)[0] & ~zbuffer_visibility(pts, model64.faces)[0]
        cols = torch.nonzero(occluded)[:, 1]
        assert len(cols) > 0 and bool((cols > 16).all())

    def test_mask_modes(self, model64):
        pts = rotated_mean(model64, 60)
        mn = visibility_mask(pts, model64.faces, model64.valid, "normals")
        mz = visibility_mask(pts, model64.faces, model64.valid, "zbuffer")
        assert mn.shape == (1, 1, 32, 32) and mn.dtype == D64
        assert float(mz.sum()) < float(mn.sum())
        with pytest.raises(ValueError, match=r"^visibility must be one of normals, zbuffer, none, got 'x'$"):
            visibility_mask(pts, model64.faces, mode="x")


def test_disagreement(model32):
    d = visibility_disagreement(model32, n_poses=8, seed=0)
    assert set(d) >= {"mislabelled", "disagreement", "n_poses"}
    # the fixture face mislabels 2.3 % (SFM model: 2.9 %, docs/runtime.md); frontal-ish poses none
    assert 0.005 < d["mislabelled"] < 0.05 and len(d["mislabelled_per_pose"]) == 8
    assert min(d["mislabelled_per_pose"]) == 0.0 and max(d["mislabelled_per_pose"]) > 0.02


class TestCompiledSamplingMask:
    """sampling_mask's compiled pass (core/mask_compiled.py, eager CPU) against its torch form
    and a per-face reference, on every grid layout, with valid, seen and hide."""

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_against_torch_form_and_reference(self, dtype, monkeypatch):
        from mmstn_runtime.core import visibility as V
        from .test_geometry import TestFastNormals, cell_faces, scatter_normals
        g = torch.Generator().manual_seed(7)
        B, H, W = 3, 9, 13
        seen = torch.rand(B, 1, H, W, generator=g) < 0.9
        valid = (torch.rand(H, W, generator=g) < 0.85).to(dtype)
        y, x = torch.meshgrid(torch.linspace(-1.2, 1.2, H, dtype=torch.float64),
                              torch.linspace(-1.1, 1.1, W, dtype=torch.float64), indexing="ij")
        n_checked = 0
        for name, main in TestFastNormals().layouts(H, W, g).items():
            faces = cell_faces(main)
            planes = torch.stack([x, y])[None] + 0.08 * torch.randn(B, 2, H, W, generator=g, dtype=torch.float64)
            planes[1, :, 2:5] = planes[1, :, 2:5].flip(-1)  # a fold: back faces in the middle
            planes = planes.to(dtype)
            # reference: inside, valid, seen and the per-face normal's z < 0 (the image frame)
            pts = torch.cat([planes.permute(0, 2, 3, 1), torch.zeros(B, H, W, 1, dtype=dtype)], -1).double()
            nz = scatter_normals(pts, faces)[..., 2]
            ref = ((planes.double().abs().amax(1) <= 1) & (nz < 0) & (valid > 0) & seen[:, 0])[:, None]
            p_fast, p_torch = planes.clone(), planes.clone()
            assert V._compiled_mask_applies(p_fast, faces, V.grid_layout(faces, H, W), seen, valid), name
            fast = V.sampling_mask(p_fast, faces, valid, seen, hide=-4.0)
            with monkeypatch.context() as mp:
                mp.setattr(V, "_compiled_mask_applies", lambda *a: False)
                slow = V.sampling_mask(p_torch, faces, valid, seen, hide=-4.0)
            assert fast.dtype == dtype and fast.shape == (B, 1, H, W)
            assert torch.equal(fast, slow), name
            assert torch.equal(fast.bool(), ref), name
            assert torch.equal(p_fast, p_torch), name  # hidden samples moved, the rest kept
            assert 0.2 < float(fast.mean()) < 0.8, name  # both values present
            n_checked += 1
        assert n_checked == 4

    def test_without_faces_and_hide(self):
        from mmstn_runtime.core import visibility as V
        g = torch.Generator().manual_seed(8)
        planes = 1.3 * (2 * torch.rand(2, 2, 5, 6, generator=g) - 1)
        before = planes.clone()
        mask = V.sampling_mask(planes, None, None, None, None)
        assert torch.equal(mask[:, 0], (before.abs().amax(1) <= 1).float())
        assert torch.equal(planes, before)  # no hide: unchanged
        assert V._compiled_mask_applies(planes, None, None, None)
        assert not V._compiled_mask_applies(planes.transpose(2, 3), None, None, None)  # strided: torch form

    def test_gate_and_autograd(self):
        from mmstn_runtime.core import visibility as V
        g = torch.Generator().manual_seed(9)
        planes = 1.3 * (2 * torch.rand(2, 2, 5, 6, generator=g) - 1)
        # a valid of another shape: the torch form (which refuses this one, as before)
        assert not V._compiled_mask_applies(planes, None, None, None, torch.ones(5, 4))
        with pytest.raises(RuntimeError):
            V.sampling_mask(planes.clone(), None, torch.ones(5, 4), None, -4.0)
        # planes saved for backward and then hidden in place: autograd refuses, as for the torch form
        leaf = planes.clone().requires_grad_()
        p = leaf * 1.0
        y = (p ** 2).sum()  # saves p
        assert V._compiled_mask_applies(p, None, None, None)
        V.sampling_mask(p, None, None, None, hide=-4.0)
        with pytest.raises(RuntimeError, match="modified by an inplace operation"):
            y.backward()


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")  # torch 2.13 deprecates jit.trace
def test_plain_eager_refuses_traces_transforms_and_tangents():
    """core/eager.plain_eager, the guard of the NumPy / compiled paths (stn.numpy_path and the
    compiled mask): True in plain eager torch only."""
    import torch.autograd.forward_ad as fwAD

    from mmstn_runtime.core import visibility as V
    from mmstn_runtime.core.eager import plain_eager
    t = torch.rand(1, 2, 3, 4)
    assert plain_eager(t) and V._compiled_mask_applies(t, None, None, None)
    with fwAD.dual_level():
        dual = fwAD.make_dual(t, torch.ones_like(t))
        assert not plain_eager(dual) and not V._compiled_mask_applies(dual, None, None, None)
    seen = []
    torch.func.vmap(lambda x: (seen.append(plain_eager(x)), x * 2)[1])(t)
    torch.jit.trace(lambda x: (seen.append(plain_eager(x)), x * 2)[1], (t,), check_trace=False)
    assert seen == [False, False]
    assert plain_eager(t)  # after them
