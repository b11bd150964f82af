import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mmstn_runtime.core.geometry import (axis_angle_to_matrix, axis_angle_to_matrix_np, landmarks_2d,
                                         matrix_to_axis_angle, matrix_to_axis_angle_np, morphable,
                                         project_orthographic, rotate, scale, skew, translate,
                                         vertex_normals)

from .conftest import cuda

D64 = torch.float64


def _r(n, seed=0, max_angle=math.pi):
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=D64), dim=-1)
    return axis * torch.rand(n, 1, generator=g, dtype=D64) * max_angle


def gallego_yezzi(r: torch.Tensor) -> torch.Tensor:
    """dR/dr_i = (r_i [r]x + [r x (I - R) e_i]x) R / |r|², stacked as (3 (i), 3, 3)."""
    R = axis_angle_to_matrix(r)
    I = torch.eye(3, dtype=r.dtype)
    out = []
    for i in range(3):
        v = torch.linalg.cross(r, (I - R) @ I[i])
        out.append((r[i] * skew(r) + skew(v)) @ R / (r @ r))
    return torch.stack(out)


@pytest.mark.parametrize("n", [1, 3, 4, 5, 40])
def test_numpy_rotation_equals_torch(n):
    """axis_angle_to_matrix_np, the Python-float form (n <= 4, the fit's steps) and the array
    form: the torch function's values to 1e-15 (measured 1.1e-16 at angles up to pi), across
    the Taylor branch (angles from 1e-6 rad); the rows are not transposed (asymmetric r)."""
    r = _r(n, seed=n)
    r[0] *= 1e-6  # the series
    got = axis_angle_to_matrix_np(r.numpy())
    assert got.shape == (n, 3, 3)
    assert np.abs(got - axis_angle_to_matrix(r).numpy()).max() < 1e-15


def test_numpy_axis_angle_equals_matrix_to_axis_angle():
    """theta's rotation comes from a NumPy port of matrix_to_axis_angle (arrays, or Python
    floats for up to 4): equal on rotations of every size up to pi (each of Shepperd's four
    branches) and at the identity."""
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=D64), dim=1)
    angle = torch.cat([torch.rand(396, generator=g, dtype=D64) * math.pi,
                       torch.tensor([0.0, 1e-9, math.pi - 1e-9, math.pi], dtype=D64)])
    R = axis_angle_to_matrix(axis * angle[:, None])
    ref = matrix_to_axis_angle(R)
    arrays = torch.from_numpy(matrix_to_axis_angle_np(R.numpy()))
    floats = torch.from_numpy(np.concatenate([matrix_to_axis_angle_np(R[i:i + 4].numpy()) for i in range(0, 400, 4)]))
    for got in (arrays, floats):  # the array form and, 4 at a time, the Python-float one
        ok = (got - ref).abs().max(1).values < 1e-12
        # at exactly pi the sign of the axis is a tie: the rotation is what must agree
        assert ok[:-1].all() and torch.allclose(axis_angle_to_matrix(got), R, atol=1e-12)


class TestAxisAngleToMatrix:
    def test_shapes(self):
        assert axis_angle_to_matrix(torch.zeros(3)).shape == (3, 3)
        assert axis_angle_to_matrix(torch.zeros(2, 5, 3)).shape == (2, 5, 3, 3)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"^r must be \(\.\.\., 3\), got \(4, 2\)$"):
            axis_angle_to_matrix(torch.zeros(4, 2))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_vs_scipy_random(self, dtype):
        """Matches scipy's from_rotvec at random axis-angles up to pi."""
        r = _r(200)
        ref = Rotation.from_rotvec(r.numpy()).as_matrix()
        got = axis_angle_to_matrix(r.to(dtype)).double().numpy()
        assert np.abs(got - ref).max() < (1e-6 if dtype == torch.float32 else 1e-14)

    @pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, math.sqrt(1e-3), math.pi - 1e-6, math.pi])
    def test_vs_scipy_special(self, angle):
        """Exact at 0, 1e-6, at the Taylor switch and near pi."""
        r = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.8]], dtype=D64), dim=-1) * angle
        ref = Rotation.from_rotvec(r.numpy()).as_matrix()
        assert np.abs(axis_angle_to_matrix(r).numpy() - ref).max() < 1e-15

    def test_zero_is_identity(self):
        assert torch.equal(axis_angle_to_matrix(torch.zeros(3, dtype=D64)), torch.eye(3, dtype=D64))

    def test_orthonormal(self):
        """R R^T = I and det R = 1."""
        R = axis_angle_to_matrix(_r(100, 1, 4.0))
        assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=D64).expand(100, 3, 3), atol=1e-14)
        assert torch.allclose(torch.linalg.det(R), torch.ones(100, dtype=D64), atol=1e-14)

    def test_right_hand_rule(self):
        """A positive angle about +y turns +z towards +x."""
        R = axis_angle_to_matrix(torch.tensor([0.0, math.pi / 2, 0.0], dtype=D64))
        assert torch.allclose(R @ torch.tensor([0.0, 0.0, 1.0], dtype=D64),
                              torch.tensor([1.0, 0.0, 0.0], dtype=D64), atol=1e-15)

    def test_derivative_vs_gallego_yezzi(self):
        """The autograd Jacobian equals the closed form of Gallego & Yezzi (2015)."""
        for r in list(_r(10, 2)) + [torch.tensor([0.0, 0.0, math.pi - 1e-4], dtype=D64)]:
            J = torch.autograd.functional.jacobian(axis_angle_to_matrix, r)  # (3, 3, 3 (i))
            assert torch.allclose(J.permute(2, 0, 1), gallego_yezzi(r), atol=1e-10)

    def test_derivative_at_zero(self):
        """At r = 0, dR/dr_i = [e_i]x, and the gradient is finite."""
        J = torch.autograd.functional.jacobian(axis_angle_to_matrix, torch.zeros(3, dtype=D64))
        assert torch.isfinite(J).all()
        assert torch.allclose(J.permute(2, 0, 1), skew(torch.eye(3, dtype=D64)), atol=0)

    @pytest.mark.parametrize("angle", [0.0, 1e-6, math.pi - 1e-3])
    def test_finite_gradients(self, angle):
        r = (torch.tensor([1.0, 2.0, 2.0], dtype=D64) / 3 * angle).requires_grad_()
        axis_angle_to_matrix(r).sum().backward()
        assert torch.isfinite(r.grad).all()

    @pytest.mark.parametrize("angle", [0.0, 1e-6, 0.02, 1.0, 3.0])
    def test_gradcheck(self, angle):
        r = (torch.tensor([[0.6, -0.48, 0.64]], dtype=D64) * angle).requires_grad_()
        assert torch.autograd.gradcheck(axis_angle_to_matrix, (r,))

    def test_vmap(self):
        """The function composes with torch.func.vmap (used by the fitter)."""
        r = _r(4)
        assert torch.allclose(torch.func.vmap(axis_angle_to_matrix)(r), axis_angle_to_matrix(r))

    @cuda
    def test_cuda(self):
        r = _r(8).cuda()
        assert torch.allclose(axis_angle_to_matrix(r).cpu(), axis_angle_to_matrix(r.cpu()))


class TestMatrixToAxisAngle:
    def test_round_trip(self):
        """matrix_to_axis_angle inverts axis_angle_to_matrix for angles in [0, pi)."""
        r = _r(300, 3, math.pi - 1e-3)
        assert torch.allclose(matrix_to_axis_angle(axis_angle_to_matrix(r)), r, atol=1e-10)

    def test_vs_scipy(self):
        R = Rotation.random(50, random_state=0)
        got = matrix_to_axis_angle(torch.tensor(R.as_matrix()))
        assert np.allclose(Rotation.from_rotvec(got.numpy()).as_matrix(), R.as_matrix(), atol=1e-12)

    def test_zero(self):
        assert torch.equal(matrix_to_axis_angle(torch.eye(3, dtype=D64)), torch.zeros(3, dtype=D64))

    def test_exception(self):
        with pytest.raises(ValueError, match=r"^R must be \(\.\.\., 3, 3\), got \(3, 2\)$"):
            matrix_to_axis_angle(torch.zeros(3, 2))


class TestMorphableAndProjection:
    def test_morphable(self, small64):
        m = small64
        a = torch.tensor([[0.0, 0.0], [1.0, -2.0]], dtype=D64)
        out = morphable(m.mean, m.basis, a)
        assert out.shape == (2, 6, 7, 3)
        assert torch.equal(out[0], m.mean)
        assert torch.allclose(out[1], m.mean + m.basis[0] - 2 * m.basis[1])

    def test_morphable_exceptions(self, small64):
        with pytest.raises(ValueError, match=r"^alpha must be \(B, 2\), got \(1, 3\)$"):
            morphable(small64.mean, small64.basis, torch.zeros(1, 3, dtype=D64))

    def test_gradcheck_morphable(self, small64):
        a = torch.randn(2, 2, dtype=D64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda x: morphable(small64.mean, small64.basis, x), (a,))

    def test_project_known(self):
        """Drop z and flip y: model +y (up) is image -y."""
        p = project_orthographic(torch.tensor([[1.0, 2.0, 3.0]]))
        assert torch.equal(p, torch.tensor([[1.0, -2.0]]))

    def test_scale_translate_known(self):
        p = torch.ones(2, 3, 2)
        out = translate(scale(p, torch.log(torch.tensor([2.0, 3.0]))), torch.tensor([[1.0, 0.0], [0.0, 5.0]]))
        assert torch.allclose(out[0], torch.tensor([3.0, 2.0]).expand(3, 2))
        assert torch.allclose(out[1], torch.tensor([3.0, 8.0]).expand(3, 2))

    def test_exceptions(self):
        with pytest.raises(ValueError, match=r"^t must be \(2, 2\), got \(2, 3\)$"):
            translate(torch.zeros(2, 4, 2), torch.zeros(2, 3))
        with pytest.raises(ValueError, match=r"^log_s must be \(2,\) or \(2, 1\), got \(3,\)$"):
            scale(torch.zeros(2, 4, 2), torch.zeros(3))
        with pytest.raises(ValueError, match=r"^points must be \(\.\.\., 3\), got \(4, 2\)$"):
            project_orthographic(torch.zeros(4, 2))
        with pytest.raises(ValueError, match=r"^R must be \(2, 3, 3\), got \(1, 3, 3\)$"):
            rotate(torch.zeros(2, 4, 3), torch.eye(3)[None])

    def test_gradcheck_layers(self):
        g = torch.Generator().manual_seed(0)
        pts = torch.randn(2, 3, 4, 3, generator=g, dtype=D64, requires_grad=True)
        R = axis_angle_to_matrix(torch.randn(2, 3, generator=g, dtype=D64)).requires_grad_()
        ls = torch.randn(2, generator=g, dtype=D64, requires_grad=True)
        t = torch.randn(2, 2, generator=g, dtype=D64, requires_grad=True)
        assert torch.autograd.gradcheck(rotate, (pts, R))
        assert torch.autograd.gradcheck(project_orthographic, (pts,))
        p2 = pts[..., :2].detach().clone().requires_grad_()
        assert torch.autograd.gradcheck(scale, (p2, ls))
        assert torch.autograd.gradcheck(translate, (p2, t))

    def test_rotate_matches_matmul(self):
        R = axis_angle_to_matrix(_r(2))
        pts = torch.randn(2, 5, 3, dtype=D64)
        assert torch.allclose(rotate(pts, R), torch.einsum("bij,bnj->bni", R, pts))


class TestVertexNormals:
    def test_plane(self):
        """A flat grid in the xy plane (rows = -y, cols = +x) has normals +z."""
        H, W = 3, 4
        y, x = torch.meshgrid(-torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij")
        pts = torch.stack([x, y, torch.zeros_like(x)], -1)[None]
        from .fixture_model import grid_faces
        n = vertex_normals(pts, torch.from_numpy(grid_faces(H, W)).long())
        assert torch.allclose(n, torch.tensor([0.0, 0.0, 1.0], dtype=D64).expand_as(n))

    def test_rotates_with_points(self, model64):
        """normals(R X) = R normals(X)."""
        R = axis_angle_to_matrix(torch.tensor([[0.3, 0.8, -0.2]], dtype=D64))
        n0 = vertex_normals(model64.mean[None], model64.faces)
        n1 = vertex_normals(rotate(model64.mean[None], R), model64.faces)
        assert torch.allclose(n1, rotate(n0, R), atol=1e-12)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"^faces must be \(F, 3\), got \(2, 4\)$"):
            vertex_normals(torch.zeros(1, 2, 2, 3), torch.zeros(2, 4, dtype=torch.long))


class TestLandmarks2d:
    def test_at_vertices(self):
        """uv on grid vertices returns those vertices exactly."""
        pts = torch.randn(2, 5, 6, 2, dtype=D64)
        uv = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.4, 0.25], [1.0, 0.0]], dtype=D64)
        out = landmarks_2d(pts, uv)
        assert out.shape == (2, 4, 2)
        assert torch.allclose(out[:, 0], pts[:, 0, 0])
        assert torch.allclose(out[:, 1], pts[:, 4, 5])
        assert torch.allclose(out[:, 2], pts[:, 1, 2])
        assert torch.allclose(out[:, 3], pts[:, 0, 5])

    def test_bilinear_of_affine_field(self):
        """Bilinear interpolation reproduces an affine function of (col, row)."""
        H, W = 5, 7
        r, c = torch.meshgrid(torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij")
        pts = torch.stack([2 * c + 1, -3 * r + 0.5 * c], -1)[None]
        uv = torch.rand(10, 2, dtype=D64)
        col, row = uv[:, 0] * (W - 1), uv[:, 1] * (H - 1)
        ref = torch.stack([2 * col + 1, -3 * row + 0.5 * col], -1)
        assert torch.allclose(landmarks_2d(pts, uv)[0], ref)

    def test_gradcheck(self):
        pts = torch.randn(2, 4, 5, 2, dtype=D64, requires_grad=True)
        uv = torch.tensor([[0.33, 0.71], [0.9, 0.05]], dtype=D64)
        assert torch.autograd.gradcheck(lambda p: landmarks_2d(p, uv), (pts,))


def cell_faces(main):
    """Two triangles per cell, cell diagonal (r, c)-(r+1, c+1) where ``main`` (H-1, W-1) is True,
    else (r, c+1)-(r+1, c); triangles t and t + (H-1)(W-1) cover cell t (the assets' layout)."""
    Hc, Wc = main.shape
    W = Wc + 1
    r, c = np.meshgrid(np.arange(Hc), np.arange(Wc), indexing="ij")
    k = (r * W + c).reshape(-1)
    m = main.reshape(-1)
    k00, k01, k10, k11 = k, k + 1, k + W, k + W + 1
    t1 = np.where(m[:, None], np.stack([k00, k10, k11], -1), np.stack([k00, k10, k01], -1))
    t2 = np.where(m[:, None], np.stack([k00, k11, k01], -1), np.stack([k01, k10, k11], -1))
    return torch.from_numpy(np.concatenate([t1, t2])).long()


def scatter_normals(points, faces):
    """Straightforward reference: face normals (cross products) summed per vertex in a loop."""
    B, H, W, _ = points.shape
    v = points.reshape(B, H * W, 3)
    n = torch.zeros_like(v)
    for a, b, c in faces.tolist():
        fn = torch.linalg.cross(v[:, b] - v[:, a], v[:, c] - v[:, a])
        n[:, a] += fn
        n[:, b] += fn
        n[:, c] += fn
    return n.reshape(B, H, W, 3)


class TestFastNormals:
    """vertex_normals / vertex_normal_z on the regular grid equal a scatter reference."""

    def layouts(self, H, W, g):
        half = np.zeros((H - 1, W - 1), bool)
        half[:, : (W - 1) // 2] = True  # the SFM build: main diagonal left of the midline
        rnd = torch.rand(H - 1, W - 1, generator=g).numpy() < 0.5
        return {"fixture": np.zeros((H - 1, W - 1), bool), "midline": half, "random": rnd,
                "all-main": np.ones((H - 1, W - 1), bool)}

    def test_layout_detection(self):
        from mmstn_runtime.core.geometry import grid_layout
        g = torch.Generator().manual_seed(0)
        for name, main in self.layouts(6, 9, g).items():
            faces = cell_faces(main)
            lay = grid_layout(faces, 6, 9)
            assert lay is not None and torch.equal(lay.main, torch.from_numpy(main)), name
            rolled = faces[:, [1, 2, 0]]  # a cyclic rotation is the same triangle
            assert torch.equal(grid_layout(rolled, 6, 9).main, torch.from_numpy(main))
        from .fixture_model import grid_faces
        f = torch.from_numpy(grid_faces(6, 9)).long()
        assert grid_layout(f, 6, 9).blocks == ((0, 8, False),)
        assert grid_layout(f[:, [0, 2, 1]], 6, 9) is None  # flipped orientation
        assert grid_layout(f[:-1], 6, 9) is None  # a cell with one triangle
        assert grid_layout(f, 9, 6) is None

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_random_grids(self, dtype):
        """Random surfaces and every layout: same normals as the per-face reference."""
        from mmstn_runtime.core.geometry import vertex_normal_z, vertex_normals_scatter
        g = torch.Generator().manual_seed(1)
        H, W = 7, 10
        for name, main in self.layouts(H, W, g).items():
            faces = cell_faces(main)
            y, x = torch.meshgrid(-torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij")
            pts = torch.stack([x, y, torch.zeros_like(x)], -1)[None] + 0.4 * torch.randn(3, H, W, 3, generator=g, dtype=D64)
            pts = pts.to(dtype)
            ref = scatter_normals(pts.double(), faces)
            tol = 1e-12 if dtype == torch.float64 else 1e-4
            assert torch.allclose(vertex_normals_scatter(pts, faces).double(), ref, atol=tol), name
            fast = vertex_normals(pts, faces)
            assert fast.dtype == dtype
            assert torch.allclose(fast.double(), torch.nn.functional.normalize(ref, dim=-1), atol=tol), name
            assert torch.allclose(vertex_normal_z(pts, faces).double(), ref[..., 2], atol=tol), name
            assert torch.allclose(vertex_normal_z(pts[..., :2], faces).double(), ref[..., 2], atol=tol)
            # any other triangle list goes through the scatter path
            assert torch.allclose(vertex_normal_z(pts, faces[:-1]).double(), scatter_normals(pts.double(), faces[:-1])[..., 2], atol=tol)

    def test_gradcheck(self):
        g = torch.Generator().manual_seed(2)
        faces = cell_faces(self.layouts(4, 5, g)["midline"])
        pts = torch.randn(2, 4, 5, 3, generator=g, dtype=D64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p: vertex_normals(p, faces), (pts,))
