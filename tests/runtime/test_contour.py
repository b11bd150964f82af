"""The marching jaw contour (core/contour.py) on the real SFM build (224 x 224, 5 + 5)."""
import math
import os
import shutil

import h5py
import numpy as np
import pytest
import torch

from mmstn_runtime.core.contour import contour_landmarks, select_nodes
from mmstn_runtime.core.grid import theta_to_points2d
from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.core.visibility import yaw_pitch_to_axis_angle
from mmstn_runtime.fitting.fit import fit_landmarks

D64 = torch.float64
JAW_RIGHT = list(range(0, 8))  # iBUG 1..8, 0-based


@pytest.fixture(scope="module")
def sfm64(sfm_model_path):
    return GeometryImageModel.from_file(sfm_model_path, dtype=D64)


def _poses(model, yaw_deg, pitch_deg, seed=0, log_s=math.log(2.0), centre=250.0):
    """theta (B, 6 + D) at the given yaw/pitch (degrees) with seeded random shapes."""
    yaw, pitch = (torch.tensor(a, dtype=D64) for a in (yaw_deg, pitch_deg))
    theta = torch.zeros(len(yaw), model.n_params, dtype=D64)
    theta[:, :3] = yaw_pitch_to_axis_angle(torch.deg2rad(yaw), torch.deg2rad(pitch))
    theta[:, 3:5] = centre
    theta[:, 5] = log_s
    g = torch.Generator().manual_seed(seed)
    theta[:, 6:] = torch.randn(len(yaw), model.n_basis, generator=g, dtype=D64)
    return theta


def _outline_depth(points2d, faces, query, canvas=500, up=4):
    """Distance (px) from each ``query (K, 2)`` point to the outside of the projected mesh
    (every triangle rasterised with PIL at ``up`` x supersampling; 0 outside)."""
    from PIL import Image, ImageDraw
    from scipy import ndimage

    img = Image.new("1", (canvas * up, canvas * up), 0)
    draw = ImageDraw.Draw(img)
    q = points2d * up
    for f in faces:
        draw.polygon([tuple(q[i]) for i in f], fill=1)
    depth = ndimage.distance_transform_edt(np.array(img)) / up
    idx = np.rint(query * up).astype(int)
    return depth[idx[:, 1], idx[:, 0]]


class TestSilhouette:
    def test_yaw_sweep_on_the_projected_outline(self, sfm64):
        """Yaw -40..40 deg x pitch -15, 0, 15 deg, random shapes: every jaw point lies within one
        projected grid cell (+ 0.5 px rasterisation) of the outline of the projected model.
        (Beyond about 45 deg the nose and brow can hide far-side points; see docs/runtime.md.)"""
        yaws, pitches = np.meshgrid([-40, -25, -10, 0, 10, 25, 40], [-15, 0, 15], indexing="ij")
        theta = _poses(sfm64, yaws.ravel().tolist(), pitches.ravel().tolist())
        stacked = sfm64.stacked_basis()
        curves = sfm64.contour("ibug68")
        points, nodes = contour_landmarks(theta, stacked, curves)
        grid = theta_to_points2d(theta, stacked, sfm64.height, sfm64.width)  # (B, H, W, 2)
        faces = sfm64.faces.numpy()
        moved = 0
        for b in range(len(theta)):
            g = grid[b].numpy()
            cell = float(np.median(np.linalg.norm(g[:, 1:] - g[:, :-1], axis=-1)))
            depth = _outline_depth(g.reshape(-1, 2), faces, points[b].detach().numpy())
            assert depth.max() <= cell + 0.5, (yaws.ravel()[b], pitches.ravel()[b], depth.round(2), cell)
            moved += int((nodes[b] != curves.frontal).sum())
        # the sweep really marches: far-side points leave their frontal node
        assert moved > 100

    def test_far_side_marches_inwards(self, sfm64):
        """At yaw +30 deg the subject's left (far) side moves along its curves, the right
        (near) side stays at the outer end; at -30 deg the other way round."""
        curves = sfm64.contour("ibug68")
        theta = _poses(sfm64, [30.0, -30.0], [0.0, 0.0])
        theta[:, 6:] = 0
        nodes = select_nodes(theta, sfm64.stacked_basis(), curves)
        step = (curves.nodes[None] == nodes[..., None]).int().argmax(-1)  # (2, K) position on curve
        right, left = step[:, :8], step[:, 8:]
        assert (right[0] <= 3).all() and (left[0] >= 10).all()
        assert (left[1] <= 3).all() and (right[1] >= 10).all()


class TestFrontal:
    def test_frontal_pose_gives_the_stored_frontal_contour(self, sfm64):
        """r = 0, alpha = 0: the runtime's choice is the file's ``frontal`` node of every curve
        (computed by mmstn_assets.contour with the same rule, without torch)."""
        theta = _poses(sfm64, [0.0], [0.0])
        theta[:, 6:] = 0
        nodes = select_nodes(theta, sfm64.stacked_basis(), sfm64.contour("ibug68"))
        assert torch.equal(nodes[0], sfm64.contour("ibug68").frontal)

    def test_frontal_contour_is_the_documented_one(self, sfm64):
        """docs/model-format.md: jaw01 at the height of the outer eye corners, jaw points in
        order down the outline, mirror-symmetric, within 1 mm of the model's outer
        boundary (eos's contour) in the image plane, 3.5 mm in 3D."""
        curves = sfm64.contour("ibug68")
        mean = sfm64.mean.reshape(-1, 3)
        at = {int(p): i for i, p in enumerate(curves.point)}
        order = [at[i] for i in range(8)] + [at[16 - i] for i in range(8)]  # iBUG 1..8, 17..10
        assert sorted(at) == list(range(8)) + list(range(9, 17))  # every jaw point but the chin
        X = mean[curves.frontal[order]]  # (16, 3)
        uv, _ = sfm64.landmarks("ibug68")
        H, W = sfm64.height, sfm64.width
        eye = [mean[int(round(uv[i, 1].item() * (H - 1))) * W + int(round(uv[i, 0].item() * (W - 1)))]
               for i in (36, 45)]
        eye_y = 0.5 * (eye[0][1] + eye[1][1])
        assert abs(float(X[0, 1] - eye_y)) < 1.5 and abs(float(X[8, 1] - eye_y)) < 1.5
        for side in (X[:8], X[8:]):
            assert (side[1:, 1] < side[:-1, 1]).all()  # downwards
        assert (X[:8, 0] < -15).all() and (X[8:, 0] > 15).all()  # iBUG 1-8: the subject's right (-x)
        assert torch.allclose(X[:8, 0], -X[8:, 0], atol=1.5) and torch.allclose(X[:8, 1], X[8:, 1], atol=1.5)
        outer = mean[curves.nodes[order, 0]]  # the boundary end of each curve (eos's contour)
        assert float((X - outer)[:, :2].norm(dim=-1).max()) < 1.0  # in the image plane
        assert float((X - outer).norm(dim=-1).max()) < 3.5  # in depth: at most a few nodes in


class TestGradient:
    def test_gradcheck_through_the_chosen_point(self, sfm64):
        curves = sfm64.contour("ibug68")
        stacked = sfm64.stacked_basis()
        theta = _poses(sfm64, [20.0, -35.0], [10.0, -5.0], log_s=0.3, centre=100.0)
        nodes = select_nodes(theta, stacked, curves)

        def jaw(th):
            points, chosen = contour_landmarks(th, stacked, curves)
            assert torch.equal(chosen, nodes)  # finite differences stay on the same nodes
            return points

        assert torch.autograd.gradcheck(jaw, (theta.clone().requires_grad_(),), eps=1e-6, atol=1e-6)

    def test_stn_landmarks_use_the_contour(self, sfm64):
        """MorphableSTN's landmarks: the jaw from the contour, all 66 defined points available
        (68 minus the SFM's inner-lip corners 61, 65); the fixed points unchanged."""
        stn = MorphableSTN(sfm64, landmark_set="ibug68")
        theta = _poses(sfm64, [30.0], [0.0], log_s=0.0, centre=60.0)
        out = stn(torch.rand(1, 3, 120, 120, dtype=D64), theta)
        curves = sfm64.contour("ibug68")
        points, nodes = contour_landmarks(theta, sfm64.stacked_basis(), curves)
        assert torch.allclose(out.landmarks[0, curves.point], points[0])
        assert int(stn.landmark_available.sum()) == 68
        assert stn.landmark_available[[60, 64]].all()  # the derived inner mouth corners
        assert not torch.equal(nodes[0], curves.frontal)


class TestFit:
    def test_recovers_a_turned_face_with_its_contour(self, sfm64, sfm_model_path):
        """Landmarks of the model itself at yaw 30 deg (jaw from the marching contour):
        fit_landmarks re-selects the contour and reaches them (prior 0) to < 0.01 px; with
        the jaw fixed at the frontal nodes it cannot."""
        theta = _poses(sfm64, [30.0, -20.0], [5.0, -10.0], log_s=0.0, centre=150.0)
        stn = MorphableSTN(sfm64, landmark_set="ibug68")
        target = stn(torch.zeros(2, 1, 300, 300, dtype=D64), theta).landmarks
        conf = stn.landmark_available.to(D64).expand(2, 68).clone()
        target = torch.where(conf[..., None] > 0, target, torch.zeros_like(target))
        res = fit_landmarks(sfm64, target, conf, prior_weight=0.0)
        assert int(res.usable[0].sum()) == 68
        assert float(res.mean_error.max()) < 0.01
        assert torch.allclose(res.landmarks[:, conf[0] > 0], target[:, conf[0] > 0], atol=0.05)
        fixed = GeometryImageModel.from_file(sfm_model_path, dtype=D64)
        curves = fixed.contour("ibug68")
        curves.nodes.copy_(curves.frontal[:, None].expand_as(curves.nodes))  # jaw = frontal nodes
        frozen = fit_landmarks(fixed, target, conf, prior_weight=0.0)
        assert float(frozen.mean_error.min()) > 0.1

    def test_without_contour_the_jaw_is_unavailable(self, sfm64):
        lm = torch.full((1, 68, 2), 50.0, dtype=D64) + torch.randn(1, 68, 2, dtype=D64)
        res = fit_landmarks(sfm64, lm, contour=False)
        assert int(res.usable.sum()) == 52 and torch.isnan(res.landmarks[0, :8]).all()


class TestOldFiles:
    def _without_contour(self, src, dst):
        """A file as written before the contour (and before the datasets checksum)."""
        shutil.copy(src, dst)
        with h5py.File(dst, "a") as f:
            del f["landmarks/ibug68/contour"]
            del f.attrs["datasets_sha256"]
        return dst

    def test_file_without_the_dataset_loads_with_the_jaw_unavailable(self, sfm_model_path, tmp_path):
        path = self._without_contour(sfm_model_path, tmp_path / "old.h5")
        model = GeometryImageModel.from_file(path, dtype=D64)
        assert model.contour("ibug68") is None
        assert int(model.available("ibug68").sum()) == 52
        stn = MorphableSTN(model, landmark_set="ibug68")
        assert int(stn.landmark_available.sum()) == 52
        assert not stn.landmark_available[:8].any()
        from mmstn_assets import geometry_image

        assert geometry_image.validate_file(path) == []
        assert geometry_image.read_model(path).contours == {}

    def test_broken_contour_is_a_one_line_error(self, sfm_model_path, tmp_path):
        path = tmp_path / "broken.h5"
        shutil.copy(sfm_model_path, path)
        with h5py.File(path, "a") as f:
            count = f["landmarks/ibug68/contour/count"]
            count[0] = 10_000
            del f.attrs["datasets_sha256"]  # else the checksum refuses the file first
        with pytest.raises(ModelFormatError) as err:
            GeometryImageModel.from_file(path)
        message = str(err.value)
        assert "\n" not in message and os.fspath(path) in message and "count" in message
        from mmstn_assets import geometry_image

        assert any("count" in p for p in geometry_image.validate_file(path))


class TestObjective:
    """The jaw rows reach the training objective (learning/objective.py) through the STN."""

    @staticmethod
    def _landmark_term(stn, theta, target):
        from mmstn_runtime.learning.config import DEFAULT_CONFIG
        from mmstn_runtime.learning.objective import loss_terms

        images = torch.zeros(1, 3, 500, 500, dtype=D64)
        out = stn(images, theta)
        batch = {"n": 1, "landmarks": target, "confidence": torch.ones(1, 68, dtype=D64)}
        terms, _ = loss_terms(out, batch, stn.landmark_available, DEFAULT_CONFIG["loss"])
        return float(terms[0]), out.landmarks.detach()

    @pytest.mark.parametrize("jaw", [2, 13])
    def test_a_jaw_point_moves_the_landmark_term(self, sfm64, sfm_model_path, tmp_path, jaw):
        theta = _poses(sfm64, [30.0], [5.0], seed=4)
        stn = MorphableSTN(sfm64, landmark_set="ibug68")
        assert bool(stn.landmark_available[jaw])
        _, predicted = self._landmark_term(stn, theta, torch.zeros(1, 68, 2, dtype=D64))
        target = predicted.clone()
        zero, _ = self._landmark_term(stn, theta, target)
        target[0, jaw] += torch.tensor([3.0, -4.0], dtype=D64)
        moved, _ = self._landmark_term(stn, theta, target)
        assert zero == pytest.approx(0.0, abs=1e-9) and moved == pytest.approx(25.0, rel=1e-9)
        # the same file without the contour: the jaw row does not count
        old = GeometryImageModel.from_file(TestOldFiles()._without_contour(sfm_model_path, tmp_path / "old.h5"),
                                           dtype=D64)
        stn_old = MorphableSTN(old, landmark_set="ibug68")
        _, predicted = self._landmark_term(stn_old, theta, torch.zeros(1, 68, 2, dtype=D64))
        target = torch.nan_to_num(predicted.clone())
        target[0, jaw] += torch.tensor([3.0, -4.0], dtype=D64)
        assert self._landmark_term(stn_old, theta, target)[0] == pytest.approx(0.0, abs=1e-9)


class TestSynthLabels:
    """``mmstn synth`` labels the jaw of a contour model by the marching contour at the true theta."""

    def test_jaw_labels_are_the_stns_contour(self, sfm_model_path, tmp_path):
        from mmstn_runtime.learning.data.resample import resample_model
        from mmstn_runtime.learning.synth import SynthSettings, synthesize

        model = GeometryImageModel.from_file(sfm_model_path)
        st = SynthSettings(size=64, render_size=64, vis_size=32, max_yaw=60)
        synthesize(model, 6, tmp_path / "jaw", seed=3, settings=st, progress=False)
        synthesize(model, 2, tmp_path / "fixed", seed=3, settings=st._replace(contour=False),
                   progress=False)
        with h5py.File(tmp_path / "jaw" / "labels.h5", "r") as f:
            theta = torch.from_numpy(f["theta"][()])
            points = torch.from_numpy(f["landmarks/ibug68/points"][()])
            avail = f["landmarks/ibug68/available"][()].astype(bool)
            visible = f["landmarks/ibug68/visible"][()].astype(bool)
            yaw = f["pose_deg"][()][:, 0]
        with h5py.File(tmp_path / "fixed" / "labels.h5", "r") as f:
            avail_fixed = f["landmarks/ibug68/available"][()].astype(bool)
            fixed_points = f["landmarks/ibug68/points"][()]
        jaw = np.r_[0:8, 9:17]
        assert avail[jaw].all() and not avail_fixed[jaw].any() and int(avail.sum()) == 68
        # the STN on the render grid, at the stored theta, puts the jaw where the labels are
        stn = MorphableSTN(resample_model(GeometryImageModel.from_file(sfm_model_path, dtype=D64), 64),
                           landmark_set="ibug68")
        out = stn(torch.zeros(len(theta), 3, 64, 64, dtype=D64), theta)
        err = (out.landmarks[:, jaw] - points[:, jaw]).norm(dim=-1)
        assert float(err.max()) < 1e-4  # float32 render model; one node off is ~0.5 px
        # the fixed points are labelled as without the contour
        np.testing.assert_allclose(fixed_points[:, avail_fixed], points[:2][:, avail_fixed].numpy(),
                                   atol=1e-9)
        assert np.abs(yaw).max() > 20 and visible[:, jaw].mean() > 0.7

    def test_cli_no_contour(self, sfm_model_path, tmp_path):
        from click.testing import CliRunner

        from mmstn_runtime.cli.main import main

        counts = {}
        for flag in ("--contour", "--no-contour"):
            out = tmp_path / flag.strip("-")
            res = CliRunner().invoke(main, ["synth", sfm_model_path, "-n", "1", "-o", str(out), "--size", "32",
                                            "--render-size", "32", "--vis-size", "16", flag, "--no-progress"])
            assert res.exit_code == 0, res.output
            with h5py.File(out / "labels.h5", "r") as f:
                counts[flag] = int(f["landmarks/ibug68/available"][()].sum())
        assert counts == {"--contour": 68, "--no-contour": 52}

    def test_merge_refuses_renders_with_and_without_the_jaw(self, sfm_model_path, tmp_path):
        """bench/merge_synth.py: one labels.h5 of two folders; folders whose available flags
        differ (with and without --no-contour) are refused, nothing written."""
        import importlib.util
        import pathlib

        from mmstn_runtime.learning.synth import SynthSettings, synthesize

        spec = importlib.util.spec_from_file_location(
            "merge_synth", pathlib.Path(__file__).resolve().parents[2] / "bench" / "merge_synth.py")
        merge_synth = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(merge_synth)
        model = GeometryImageModel.from_file(sfm_model_path)
        st = SynthSettings(size=32, render_size=32, vis_size=16)
        for name, seed, contour in (("a", 0, True), ("b", 2, True), ("c", 2, False)):
            synthesize(model, 2, tmp_path / name, seed=seed, settings=st._replace(contour=contour),
                       progress=False)
        assert merge_synth.merge(str(tmp_path / "ab"), [str(tmp_path / "a"), str(tmp_path / "b")]) == 4
        with h5py.File(tmp_path / "ab" / "labels.h5", "r") as f:
            assert f["theta"].shape[0] == 4 and int(f["landmarks/ibug68/available"][()].sum()) == 68
        with pytest.raises(SystemExit, match="available differs"):
            merge_synth.merge(str(tmp_path / "ac"), [str(tmp_path / "a"), str(tmp_path / "c")])
        assert not (tmp_path / "ac").exists()


class TestCompiledChoice:
    """contour_compiled.select_positions_compiled (the fit's node choice) against
    contour.select_positions_np: the same rule, on random rows and columns (float64)."""

    def test_same_choice_with_ties_and_hidden_curves(self):
        from mmstn_runtime.core.contour import select_positions_np
        from mmstn_runtime.core.contour_compiled import select_positions_compiled
        rng = np.random.default_rng(11)
        N, K, C, Q = 12, 5, 17, 13
        columns = rng.normal(size=(Q, 3, K, C))
        rows = rng.normal(size=(N, 2, Q))
        outward = rng.normal(size=(K, 3))
        direction = rows[:, :, :3] @ outward.T  # (N, 2, K)
        # curve 1: nodes 4 and 9 equal and the best scored (row Q - 2 projects on the direction)
        rows[:, :, Q - 2] = direction[:, :, 1]
        columns[:, :, 1, 9] = columns[:, :, 1, 4]
        columns[Q - 2, 0, 1, [4, 9]] = 1e3
        # curve 3: nothing visible (zero cross products); node 0 the best scored
        rows[:, :, Q - 1] = direction[:, :, 3]
        columns[:, 2, 3] = 0.0
        columns[Q - 1, 0, 3, 0] = 1e3
        columns = columns.reshape(Q, 3 * K * C)
        expect = select_positions_np(rows, outward, columns, K, C)
        got = select_positions_compiled(rows, outward, columns, K, C)
        assert got.shape == (N, K) and got.dtype == np.int64
        assert np.array_equal(got, expect), (got, expect)
        # the inputs reach every branch
        p = np.einsum("nrq,qm->nrm", rows, columns).reshape(N, 2, 3, K, C)
        score = (p[:, :, 0] * direction[..., None]).sum(1)  # (N, K, C)
        assert (got != score.argmax(-1)).any()  # the best score hidden somewhere
        assert (got[:, 3] == 0).all()  # no visible node: the best scored
        assert (got[:, 1] == 4).any() and not (got[:, 1] == 9).any()  # equal and visible: the first
        assert len(np.unique(got)) > 3
