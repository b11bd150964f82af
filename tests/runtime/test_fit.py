import math

import numpy as np
import pytest
import torch

from mmstn_runtime.fitting.fit import fit_landmarks
from mmstn_runtime.core.geometry import landmarks_2d
from mmstn_runtime.core.grid import theta_to_points
from mmstn_runtime.io import read_pts

from .conftest import cuda

D64 = torch.float64
FACES = str(__import__("pathlib").Path(__file__).resolve().parents[3] / "shared" / "data" / "faces")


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

    def test_pose_only(self, model64):
        """fit_shape=False: alpha stays 0 and a pose-only target is recovered exactly."""
        th, _ = synthetic(model64)
        th[:, 6:] = 0
        pts, _ = theta_to_points(th, model64.mean, model64.basis)
        lm = landmarks_2d(pts, model64.landmarks("ibug68")[0])
        res = fit_landmarks(model64, lm, fit_shape=False, prior_weight=0.0)
        assert bool((res.theta[:, 6:] == 0).all()) and (res.theta - th).abs().max() < 1e-6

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
        from mmstn_runtime.core.model import GeometryImageModel
        m = GeometryImageModel.from_file(model_path, device="cuda", dtype=D64)
        th, lm = synthetic(m.cpu(), 2)
        res = fit_landmarks(m.cuda(), lm.cuda(), prior_weight=0.0)
        assert (res.theta.cpu() - th).abs().max() < 1e-6


PHOTOS = ["image_0010", "einstein", "breakingbad", "takeo"]


def _rodrigues(r):
    th = np.linalg.norm(r)
    K = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K


@pytest.fixture(scope="module")
def fitted(sfm_model):
    from tests.conftest import skip_without

    skip_without(*(f"{FACES}/{p}.pts" for p in PHOTOS))
    lm = torch.tensor(np.stack([read_pts(f"{FACES}/{p}.pts") for p in PHOTOS]))
    conf = torch.ones(lm.shape[:2], dtype=lm.dtype)
    conf[:, [60, 64]] = 0  # the 50 fixed points eos-py maps (not the derived inner corners 61, 65)
    return lm, fit_landmarks(sfm_model, lm, conf, contour=False)


class TestRealPhotos:
    """The real SFM geometry image (224 x 224, 5 + 5 components) on the four photos."""

    def test_optimal(self, sfm_model, fitted):
        """fit_landmarks' objective is within 2e-6 (relative) of the best that scipy's least_squares
        finds from 21 starts (Procrustes, its mirror and 19 random starts around it)."""
        from scipy.optimize import least_squares

        from mmstn_runtime.fitting.fit import model_landmarks, procrustes_pose

        lm, res = fitted
        X0, Xb = (x.numpy() for x in model_landmarks(sfm_model, "ibug68"))
        avail = sfm_model.landmarks("ibug68")[1].numpy() & (res.usable[0].numpy())  # as fitted
        X0, Xb = X0[avail], Xb[:, avail]
        a_ld, a_pr = math.sqrt(0.8998), math.sqrt(0.1)
        rng = np.random.default_rng(0)
        for i, name in enumerate(PHOTOS):
            y = lm[i].numpy()[avail]

            def residuals(th):
                X = X0 + np.einsum("d,dlc->lc", th[6:], Xb)
                Y = X @ _rodrigues(th[:3]).T
                p = np.exp(th[5]) * np.stack([Y[:, 0], -Y[:, 1]], 1) + th[3:5]
                return np.concatenate([a_ld * (p - y).ravel(), a_pr * th[6:]])

            R, t, ls = procrustes_pose(torch.from_numpy(X0), torch.from_numpy(y)[None],
                                       torch.ones(1, len(y), dtype=D64))
            from mmstn_runtime.core.geometry import matrix_to_axis_angle
            flip = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=D64))
            starts = []
            for k, Rk in enumerate([R[0], flip @ R[0] @ flip] + [R[0]] * 19):
                th0 = np.zeros(16)
                th0[:3] = matrix_to_axis_angle(Rk[None])[0].numpy()
                th0[3:5], th0[5] = t[0].numpy(), float(ls[0])
                if k >= 2:
                    th0[:3] += rng.normal(0, 0.3, 3)
                    th0[3:5] += rng.normal(0, 5, 2)
                    th0[5] += rng.normal(0, 0.1)
                    th0[6:] = rng.normal(0, 1, 10)
                starts.append(th0)
            best = min(2 * least_squares(residuals, th0, method="lm", xtol=1e-12, ftol=1e-12).cost
                       for th0 in starts)
            ours = float(res.cost[i])
            print(f"{name}: fit_landmarks {ours:.4f}, least_squares best of 21 {best:.4f}, "
                  f"relative excess {(ours - best) / best:.2e}")
            assert ours <= (1 + 2e-6) * best, (name, ours, best)  # measured: at most 3.3e-7 (takeo)
            assert abs(float((residuals(res.theta[i].numpy()) ** 2).sum()) - ours) < 1e-6 * ours

    def test_image_0010_error_beats_eos(self, fitted):
        """Mean error over the 50 mapped inner points of image_0010 (measured 5.65 px) is below
        eos-py's fit_shape_and_pose (63 + 6 coefficients, contour fitting), run here on the same points."""
        import importlib.util
        from pathlib import Path

        from PIL import Image

        bench = Path(__file__).resolve().parents[2] / "bench" / "bench_fit.py"
        spec = importlib.util.spec_from_file_location("bench_fit", bench)
        bench_fit = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench_fit)
        sfm = str(Path(FACES).parent / "sfm")
        eos_fit, eos_project, mapping = bench_fit.load_eos(sfm)
        lm, res = fitted
        width, height = Image.open(f"{FACES}/{PHOTOS[0]}.png").size
        points = lm[0].numpy()
        mesh, pose, _, _ = eos_fit(points, width, height)
        common = np.array(sorted(i - 1 for i in mapping))
        eos_error = float(np.linalg.norm(eos_project(mesh, pose, width, height)[common] - points[common], axis=1).mean())
        ours = float(res.mean_error[0])
        print(f"image_0010 mean error: fit_landmarks {ours:.3f} px, eos-py {eos_error:.3f} px")
        assert int(res.usable[0].sum()) == 50 and len(common) == 50
        assert 5.5 < eos_error < 6.6  # the shared README's figure for eos-py is 6.1 px
        assert ours < eos_error
        # measured 5.654 px; the optimum is pinned by test_optimal (least_squares), so a bound
        # that lets a better fit pass: at most the measured value plus rounding
        assert ours < 5.654 + 0.005, ours


def _without_basis(src, dst):
    """A copy of model file ``src`` with D = 0 components (the mean shape only)."""
    import shutil

    import h5py

    from mmstn_format.safe_hdf5 import CHECKSUM_ATTR, datasets_sha256

    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        shape, dtype = f["basis"].shape, f["basis"].dtype
        del f["basis"]
        f.create_dataset("basis", shape=(0,) + shape[1:], dtype=dtype)
        if "basis_names" in f:
            del f["basis_names"]
            f.create_dataset("basis_names", data=np.array([], dtype="S8"))
        if CHECKSUM_ATTR in f.attrs:
            f.attrs[CHECKSUM_ATTR] = datasets_sha256(f)
    return dst


class TestZeroComponents:
    """D = 0 (a model of the mean shape only) is meaningful: a pose fit (issue 18: with the jaw
    contour it was a traceback, the projection rows' ones column was empty)."""

    def test_fit_is_the_pose_only_fit(self, sfm_model_path, tmp_path):
        from mmstn_runtime.core.model import GeometryImageModel
        from tests.conftest import skip_without

        skip_without(f"{FACES}/takeo.pts")
        full = GeometryImageModel.from_file(sfm_model_path, dtype=D64)
        zero = GeometryImageModel.from_file(_without_basis(sfm_model_path, tmp_path / "d0.h5"), dtype=D64)
        assert zero.n_basis == 0 and zero.contour("ibug68") is not None
        lm = torch.tensor(np.stack([read_pts(f"{FACES}/{p}.pts") for p in PHOTOS]))
        for contour in (True, False):
            res = fit_landmarks(zero, lm, contour=contour)
            ref = fit_landmarks(full, lm, contour=contour, fit_shape=False)
            assert res.theta.shape == (4, 6) and bool(torch.isfinite(res.theta).all())
            assert (res.theta - ref.theta[:, :6]).abs().max() < 1e-8
            assert (res.landmarks - ref.landmarks).nan_to_num().abs().max() < 1e-6

    def test_cli_fit(self, sfm_model_path, tmp_path):
        from click.testing import CliRunner

        from mmstn_runtime.cli.main import main
        from tests.conftest import skip_without

        skip_without(f"{FACES}/takeo.pts")
        model = _without_basis(sfm_model_path, tmp_path / "d0.h5")
        r = CliRunner().invoke(main, ["fit", str(model), "--image", f"{FACES}/takeo.ppm",
                                      "--landmarks", f"{FACES}/takeo.pts", "--out", str(tmp_path / "out")])
        assert r.exit_code == 0, r.output
        assert (tmp_path / "out" / "takeo.json").exists()


@pytest.mark.parametrize("shape, rank", [((68, 4), 4), ((3, 4), 3), ((10, 4), 3), ((6, 4), 0)])
def test_lstsq_equals_numpy(shape, rank):
    """The Procrustes start's affine fit (LAPACK's dgelsd called directly) gives
    np.linalg.lstsq(rcond=None)'s solution: full rank, underdetermined, rank deficient (two
    equal columns), all zero (the minimum-norm solution 0). Measured: equal to the bit."""
    from mmstn_runtime.fitting.fit import _lstsq

    rng = np.random.default_rng(rank + shape[0])
    a = rng.normal(size=shape)
    if rank == 3 and shape[0] > shape[1]:
        a[:, 3] = a[:, 2]
    if rank == 0:
        a[:] = 0.0
    b = rng.normal(size=(shape[0], 2))
    assert np.linalg.matrix_rank(a) == rank
    assert np.array_equal(_lstsq(a, b), np.linalg.lstsq(a, b, rcond=None)[0])


def test_procrustes_of_a_batch_keeps_the_finite_items():
    """One item with an inf weight falls back to the frontal pose alone; the others keep their
    rotations (the batched SVD would fail for all)."""
    from mmstn_runtime.fitting.fit import procrustes_pose_np
    from mmstn_runtime.core.geometry import axis_angle_to_matrix_np

    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3)) * 50
    Rt = axis_angle_to_matrix_np(np.array([[0.1, 0.4, -0.2], [0.0, -0.3, 0.1], [0.2, 0.2, 0.0]]))
    y = 0.5 * np.einsum("bij,lj->bli", Rt[:, :2] * np.array([1.0, -1.0])[:, None], X) + 40.0
    w = np.ones((3, 20))
    alone, _, _ = procrustes_pose_np(X, y, w)
    w[1, 4] = np.inf
    R, _, _ = procrustes_pose_np(X, y, w)
    assert np.abs(alone - Rt).max() < 1e-9  # exact points: the true rotations
    assert np.array_equal(R[[0, 2]], alone[[0, 2]]) and np.array_equal(R[1], np.eye(3))

