"""Evaluation figures against hand-computed values and scipy: NME, pose error, CED, resampling."""

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mmstn_runtime.learning.data.resample import resample_model
from mmstn_runtime.learning.evaluate import ced_curve, evaluate, pose_errors
from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.learning.synth import euler_matrix, matrix_to_euler


def _rotvec(yaw, pitch, roll):
    """scipy's R = R_z(roll) R_x(pitch) R_y(yaw) (intrinsic Z, X, Y) as an axis-angle vector."""
    return Rotation.from_euler("ZXY", [roll, pitch, yaw]).as_rotvec()


def test_euler_convention_matches_scipy():
    rng = np.random.default_rng(0)
    for yaw, pitch, roll in rng.uniform(-1.2, 1.2, size=(20, 3)):
        expected = Rotation.from_euler("ZXY", [roll, pitch, yaw]).as_matrix()
        np.testing.assert_allclose(euler_matrix(yaw, pitch, roll), expected, atol=1e-12)
        back = matrix_to_euler(torch.from_numpy(expected)).numpy()
        np.testing.assert_allclose(back, [yaw, pitch, roll], atol=1e-10)


def test_pose_errors_are_the_angle_differences_in_degrees():
    """A prediction 3° off in yaw and −2° in roll gives (3, 0, 2); wrap-around is handled."""
    true = np.array([[20.0, -10.0, 5.0], [179.0, 0.0, 0.0]])
    pred = np.array([[23.0, -10.0, 3.0], [-179.0, 0.0, 0.0]])
    r_pred = torch.tensor(np.stack([_rotvec(*np.deg2rad(p)) for p in pred]))
    errors = pose_errors(r_pred, torch.tensor(true)).numpy()
    np.testing.assert_allclose(errors, [[3.0, 0.0, 2.0], [2.0, 0.0, 0.0]], atol=1e-8)


def test_ced_curve_counts_images_below_each_threshold():
    x, fraction = ced_curve(np.array([0.01, 0.05, 0.1, np.nan]), max_nme=0.2, n=5)  # x = 0, .05, .1, .15, .2
    np.testing.assert_allclose(x, [0, 0.05, 0.1, 0.15, 0.2])
    np.testing.assert_allclose(fraction, [0, 2 / 3, 1, 1, 1])


def test_resample_model_is_exact_for_bilinear_fields_and_keeps_corners(tiny_model_path):
    model = GeometryImageModel.from_file(tiny_model_path, dtype=torch.float64)
    small = resample_model(model, 9)
    assert resample_model(model, model.height) is model
    np.testing.assert_allclose(small.mean[[0, 0, -1, -1], [0, -1, 0, -1]].numpy(),
                               model.mean[[0, 0, -1, -1], [0, -1, 0, -1]].numpy(), atol=1e-12)
    # a field bilinear in (row, col) survives resampling exactly
    h, w = model.height, model.width
    rows, cols = torch.meshgrid(torch.linspace(0, 1, h, dtype=torch.float64), torch.linspace(0, 1, w, dtype=torch.float64), indexing="ij")
    field = torch.stack([rows, cols, rows * cols], -1)
    probe = GeometryImageModel.from_file(tiny_model_path, dtype=torch.float64)
    probe.mean.copy_(field)
    r9, c9 = torch.meshgrid(torch.linspace(0, 1, 9, dtype=torch.float64), torch.linspace(0, 1, 9, dtype=torch.float64), indexing="ij")
    np.testing.assert_allclose(resample_model(probe, 9).mean.numpy(), torch.stack([r9, c9, r9 * c9], -1).numpy(), atol=1e-12)


class _FixedLocaliser(torch.nn.Module):
    def __init__(self, theta):
        super().__init__()
        self.theta = torch.nn.Parameter(theta.clone())

    def forward(self, images):
        return self.theta.expand(images.shape[0], -1)


class _OneBatch:
    def __init__(self, batch):
        self.batch, self.dataset = batch, []

    def __iter__(self):
        return iter([self.batch])


def test_evaluate_reports_a_known_offset_as_error_and_nme(tiny_model_path):
    """Targets = the STN's own landmarks shifted by (3, 4) px: error 5 px, NME = 5 / outer-eye distance."""
    model = GeometryImageModel.from_file(tiny_model_path, dtype=torch.float64)
    stn = MorphableSTN(model, landmark_set="ibug68")
    theta = torch.zeros(1, model.n_params, dtype=torch.float64)
    theta[0, 3:5] = 32.0
    theta[0, 5] = math.log(0.3)
    images = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    predicted = stn(images, theta).landmarks.detach()
    target = predicted + torch.tensor([3.0, 4.0], dtype=torch.float64)
    available = stn.landmark_available
    batch = {"n": 1, "images": images, "landmarks": target, "confidence": available[None].double(),
             "theta": torch.full((1, model.n_params), float("nan")), "index": torch.tensor([0]),
             "box": torch.tensor([[0.0, 0.0, 64.0, 64.0]])}
    result = evaluate(stn, _FixedLocaliser(theta), _OneBatch(batch), scheme="ibug68")
    row = result["per_image"][0]
    assert math.isclose(row["landmark_px"], 5.0, abs_tol=1e-5)
    assert available[[36, 45]].all()  # the outer eye corners define the NME
    iod = float(torch.linalg.vector_norm(target[0, 36] - target[0, 45]))
    assert math.isclose(row["nme"], 5.0 / iod, rel_tol=1e-6)  # evaluate measures in float32
    np.testing.assert_allclose(result["per_landmark"][available.numpy()], 5.0, atol=1e-5)  # float32


def test_a_missing_prediction_is_a_failure_not_a_smaller_denominator():
    """Writing the bad half of the predictions as NaN must not score better than writing them
    (issue 18: 58.6 % -> 24.4 % failures before): a face missing a placed point is a failure
    (NME inf), counted, and in the AUC as 0."""
    import math

    from mmstn_runtime.learning.landmark_metrics import score_landmarks, summary_rows

    rng = np.random.default_rng(0)
    gt = rng.uniform(50, 150, (6, 68, 2))
    gt[:, 36], gt[:, 45] = [60.0, 80.0], [140.0, 80.0]  # outer-eye distance 80 px
    pred = gt + rng.normal(0, 1.0, gt.shape)  # about 1.6 % NME: good faces
    bad = pred.copy()
    bad[3:] += 20.0  # 35 % NME: failures
    hidden = bad.copy()
    hidden[3:] = np.nan  # the same failures, written as "nan nan"
    hidden_one = bad.copy()
    hidden_one[3:] = pred[3:]
    hidden_one[5, 61] = np.nan  # one good face missing one point
    s_bad, s_hidden = (score_landmarks(p, gt)["subsets"]["68"] for p in (bad, hidden))
    f_bad, f_hidden = s_bad["outer_eye"], s_hidden["outer_eye"]
    assert f_bad["failure_0.08"] == f_hidden["failure_0.08"] == 0.5
    assert f_hidden["auc_0.08"] <= f_bad["auc_0.08"] + 1e-12
    assert math.isinf(f_hidden["mean"]) and s_hidden["incomplete_faces"] == 3
    assert f_hidden["n_faces"] == 6 and s_hidden["n_points"] == 68
    one = score_landmarks(hidden_one, gt)
    assert one["subsets"]["68"]["incomplete_faces"] == 1 and one["subsets"]["51"]["incomplete_faces"] == 1
    assert one["subsets"]["68"]["outer_eye"]["failure_0.08"] == 1 / 6
    assert math.isinf(one["per_face"]["68_outer_eye"][5])
    text = dict(summary_rows(score_landmarks(hidden, gt)))
    assert any("3 face(s) missing a prediction count as failures" in k for k in text)
    # a point no face has (a model without that landmark) is still left out, not a failure
    absent = pred.copy()
    absent[:, 60] = np.nan
    s = score_landmarks(absent, gt)["subsets"]["68"]
    assert s["n_points"] == 67 and s["incomplete_faces"] == 0 and s["missing_points"] == [61]
