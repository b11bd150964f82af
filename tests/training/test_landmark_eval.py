"""300-W figures (NME by three normalisers, 68 / 51 points, failure rates, AUC), predictions
in the original image's pixels, and `mmstn eval` / `mmstn eval --predictions` round trips."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from mmstn_runtime.cli.train import cli
from mmstn_runtime.io import read_pts, write_pts
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.data.dataset import transform_points
from mmstn_runtime.learning.landmark_metrics import auc_ced, normalisers, score_landmarks
from mmstn_runtime.learning.predictions import crop_to_image
from mmstn_runtime.learning.train import main

from .conftest import TINY_CONFIG, write_image

RIGHT_EYE = [(30, 40), (34, 37), (38, 37), (42, 40), (38, 43), (34, 43)]  # 37-42, mean (36, 40)
LEFT_EYE = [(58, 40), (62, 37), (66, 37), (70, 40), (66, 43), (62, 43)]   # 43-48, mean (64, 40)


def hand_face():
    """68 points (px): outer eye corners 37 (30, 40) and 46 (70, 40): 40 px apart; eye
    centres (36, 40) and (64, 40): 28 px; box [20, 80] x [20, 100]: sqrt(60 * 80) px."""
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(25, 75, 68), rng.uniform(25, 95, 68)])
    p[36:42] = RIGHT_EYE
    p[42:48] = LEFT_EYE
    p[0], p[16], p[8], p[20] = (20, 50), (80, 50), (50, 100), (45, 20)
    return p


BOX = math.sqrt(60 * 80)


def test_normalisers_by_hand():
    n = normalisers(hand_face()[None])
    np.testing.assert_allclose([n["outer_eye"][0], n["pupil"][0], n["box"][0]], [40, 28, BOX])


def test_ground_truth_as_prediction_scores_zero():
    gt = np.stack([hand_face(), hand_face() * 1.7 + 3])
    s = score_landmarks(gt.copy(), gt)
    for sub in ("68", "51"):
        assert s["subsets"][sub]["n_points"] == (68 if sub == "68" else 51)
        for norm in ("outer_eye", "pupil", "box"):
            f = s["subsets"][sub][norm]
            assert f["mean"] == 0 and f["failure_0.08"] == 0 and f["failure_0.10"] == 0
            assert f["auc_0.08"] == 1
    assert np.all(s["per_landmark_px"] == 0)


def test_known_offsets_give_the_known_nme_under_each_normalisation():
    """Face A moved by (3, 4) = 5 px, face B by (0.6, 0.8) = 1 px."""
    gt = np.stack([hand_face(), hand_face()])
    pred = gt + np.array([[[3.0, 4.0]], [[0.6, 0.8]]])
    s = score_landmarks(pred, gt)
    for sub in ("68", "51"):
        for norm, d in (("outer_eye", 40.0), ("pupil", 28.0), ("box", BOX)):
            np.testing.assert_allclose(s["per_face"][f"{sub}_{norm}"], [5 / d, 1 / d], rtol=1e-12)
            f = s["subsets"][sub][norm]
            np.testing.assert_allclose(f["mean"], 3 / d, rtol=1e-12)
            np.testing.assert_allclose(f["failure_0.08"], np.mean(np.array([5, 1]) / d > 0.08))
            np.testing.assert_allclose(
                f["auc_0.08"], np.mean(np.maximum(0, 0.08 - np.array([5, 1]) / d)) / 0.08)
    f = s["subsets"]["68"]["outer_eye"]  # NME 0.125 and 0.025
    assert f["failure_0.08"] == 0.5 and f["failure_0.10"] == 0.5
    np.testing.assert_allclose(f["auc_0.08"], (0.08 - 0.025) / 2 / 0.08, rtol=1e-12)
    np.testing.assert_allclose(s["per_landmark_px"], 3.0)
    np.testing.assert_allclose(s["per_landmark_nme"], 3.0 / 40)


def test_jaw_only_error_separates_68_from_51():
    gt = hand_face()[None]
    pred = gt.copy()
    pred[0, :17] += (6.0, 8.0)  # 10 px on the 17 jaw points
    s = score_landmarks(pred, gt)
    np.testing.assert_allclose(s["subsets"]["68"]["outer_eye"]["mean"], 10 * 17 / 68 / 40)
    assert s["subsets"]["51"]["outer_eye"]["mean"] == 0


def test_points_the_model_cannot_place_are_reported_not_hidden():
    gt = np.stack([hand_face(), hand_face()])
    pred = gt + (3.0, 4.0)
    pred[:, :17] = np.nan  # no jaw
    s = score_landmarks(pred, gt)
    sub = s["subsets"]["68"]
    assert sub["n_points"] == 51 and sub["missing_points"] == list(range(1, 18))
    np.testing.assert_allclose(sub["outer_eye"]["mean"], 5 / 40)  # over the 51 placed points
    assert s["subsets"]["51"]["missing_points"] == []
    assert np.isnan(s["per_landmark_px"][:17]).all()


def test_auc_is_the_exact_integral():
    e = np.array([0.0, 0.02, 0.05, 0.09])
    x = np.linspace(0, 0.08, 80001)
    ced = (e[None] <= x[:, None]).mean(1)
    np.testing.assert_allclose(auc_ced(e), np.trapezoid(ced, x) / 0.08, atol=1e-4)


def test_crop_to_image_inverts_the_crop():
    rng = np.random.default_rng(1)
    p = rng.uniform(-20, 300, (68, 2))
    box = (13.25, -7.5, 171.0)
    np.testing.assert_allclose(crop_to_image(transform_points(p, box, 48), box, 48), p, atol=1e-9)


# --- the command ------------------------------------------------------------------------------


def _faces_folder(root):
    """group.png (80 x 60) with two faces (group_1.pts, group_2.pts) and solo.png (70 x 90)."""
    root.mkdir()
    base = hand_face() / 2.5
    write_image(root / "group.png", (80, 60), seed=1)
    write_pts(root / "group_1.pts", base + (1, 2))
    write_pts(root / "group_2.pts", base * 0.8 + (40, 10))
    write_image(root / "solo.png", (70, 90), seed=2)
    write_pts(root / "solo.pts", base * 1.3 + (3, 5))
    return {"group_1": base + (1, 2), "group_2": base * 0.8 + (40, 10), "solo": base * 1.3 + (3, 5)}


def _run(args):
    return CliRunner().invoke(cli, ["eval"] + [str(a) for a in args])


def test_eval_predictions_round_trip(tmp_path):
    gt = _faces_folder(tmp_path / "data")
    pred = tmp_path / "pred"
    for name, p in gt.items():
        write_pts(pred / f"{name}.pts", p)
    r = _run(["--predictions", pred, tmp_path / "data", "--out", tmp_path / "e0"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "e0" / "metrics.json").read_text())["landmarks_300w"]
    assert doc["n_faces"] == 3 and doc["subsets"]["68"]["outer_eye"]["mean"] == 0
    assert [f["stem"] for f in doc["per_face"]] == ["group_1.pts", "group_2.pts", "solo.pts"]
    for name, p in gt.items():  # a known offset of 2 px
        write_pts(pred / f"{name}.pts", p + (1.2, -1.6))
    r = _run(["--predictions", pred, tmp_path / "data", "--out", tmp_path / "e1"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "e1" / "metrics.json").read_text())["landmarks_300w"]
    iod = np.array([np.linalg.norm(p[36] - p[45]) for p in gt.values()])
    np.testing.assert_allclose([f["68_outer_eye"] for f in doc["per_face"]], 2 / iod, rtol=1e-6)
    assert "NME 68 / outer_eye (68 of 68 points)" in r.output
    # the signed offset (+1.2, -1.6) px over the outer-eye distances, not its magnitude
    np.testing.assert_allclose(json.loads((tmp_path / "e1" / "metrics.json").read_text())
                               ["landmarks_300w"]["mean_offset_outer_eye"],
                               [np.mean(1.2 / iod), np.mean(-1.6 / iod)], rtol=1e-6)
    for f in ("ced.png", "per_landmark.csv"):
        assert (tmp_path / "e1" / f).is_file()


def test_eval_predictions_missing_file_is_one_line(tmp_path, monkeypatch):
    gt = _faces_folder(tmp_path / "data")
    (tmp_path / "pred").mkdir()
    write_pts(tmp_path / "pred" / "solo.pts", gt["solo"])
    r = _run(["--predictions", tmp_path / "pred", tmp_path / "data", "--out", tmp_path / "e"])
    assert r.exit_code == 1
    assert r.output.strip() == (f"Error: {tmp_path / 'pred'}: no prediction for 2 of 3 faces "
                                f"(first: group_1.pts)")
    assert not (tmp_path / "e").exists()
    r = _run(["--predictions", tmp_path / "pred", "--checkpoint", tmp_path / "pred" / "solo.pts",
              tmp_path / "data"])
    assert r.exit_code == 2 and "give --checkpoint or --predictions, not both" in r.output
    import mmstn_runtime.learning.shipped as shipped
    monkeypatch.setattr(shipped, "DEFAULT_WEIGHTS", str(tmp_path / "none.pt"))
    r = _run([tmp_path / "data"])
    assert r.exit_code == 2 and "no --checkpoint given and no shipped localiser" in r.output


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_synth, tiny_model_path):
    d = tmp_path_factory.mktemp("run")
    (d / "tiny.toml").write_text(TINY_CONFIG.format(model=tiny_model_path))
    main(load_config(d / "tiny.toml"), tiny_synth, d / "run", max_steps=2)
    return d / "run"


def test_eval_checkpoint_writes_predictions_in_the_photos_pixels(tiny_run, tmp_path):
    """The NME of the written predictions, scored in photo pixels by --predictions, equals the
    NME evaluate() measured in crop pixels: the crop map is undone exactly."""
    gt = _faces_folder(tmp_path / "data")
    write_image(tmp_path / "data" / "unlabelled.png", (50, 50), seed=3)  # predicted, not scored
    out = tmp_path / "ev"
    r = _run(["--checkpoint", tiny_run / "checkpoint.pt", tmp_path / "data", "--out", out,
              "--crop", "auto", "--margin", "1.7"])  # auto: landmarks where annotated
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "metrics.json").read_text())
    sub = doc["landmarks_300w"]["subsets"]["68"]
    # the fixture model has no contour points but the chin: reported, not hidden
    assert sub["n_points"] == 52 and sub["missing_points"] == [i for i in range(1, 18) if i != 9]
    assert "(52 of 68 points)" in r.output
    assert doc["landmarks_300w"]["n_faces"] == 3
    for name in list(gt) + ["unlabelled"]:
        p = read_pts(out / "predictions" / f"{name}.pts")
        assert p.shape == (68, 2) and np.isnan(p[0]).all() and np.isfinite(p[17:]).all()
    r2 = _run(["--predictions", out / "predictions", tmp_path / "data", "--out", tmp_path / "re"])
    assert r2.exit_code == 0, r2.output
    again = json.loads((tmp_path / "re" / "metrics.json").read_text())["landmarks_300w"]
    crop_nme = [row["nme"] for row in doc["per_image"] if not row["path"].endswith("unlabelled.png")]
    np.testing.assert_allclose([f["68_outer_eye"] for f in again["per_face"]], crop_nme, rtol=1e-5)
    assert min(crop_nme) > 0.01  # an untrained localiser: the round trip is not trivially 0


def test_yaw_bins_and_balanced_nme():
    """The AFLW2000-3D protocol: bins [0, 30), [30, 60), [60, 90] (a face above 90 deg in the
    last), unequal counts, the balanced figure the mean of the three bin means."""
    from mmstn_runtime.learning.landmark_metrics import yaw_bin_scores

    nme = np.array([0.01, 0.03, 0.05, 0.10, 0.20, 0.40, np.nan])
    yaw = np.array([0.0, -29.9, 30.0, 59.0, 60.0, 95.0, 10.0])  # |yaw|; the NaN face is left out
    f = yaw_bin_scores(nme, yaw)
    assert [b["n_faces"] for b in f["bins"]] == [2, 2, 2]
    np.testing.assert_allclose([b["mean"] for b in f["bins"]], [0.02, 0.075, 0.30])
    np.testing.assert_allclose(f["balanced"], (0.02 + 0.075 + 0.30) / 3)


def test_eval_predictions_reports_yaw_bins_with_a_yaw_file(tmp_path):
    gt = _faces_folder(tmp_path / "data")
    (tmp_path / "data" / "yaw.json").write_text(json.dumps({"group": 70.0, "solo": -10.0}))
    pred = tmp_path / "pred"
    for name, p in gt.items():
        write_pts(pred / f"{name}.pts", p + (1.2, -1.6))  # 2 px everywhere
    r = _run(["--predictions", pred, tmp_path / "data", "--out", tmp_path / "e"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "e" / "metrics.json").read_text())
    box = {n: np.sqrt(np.prod(p.max(0) - p.min(0))) for n, p in gt.items()}
    # group_1 and group_2 are faces of group.png: their stem group_k has no yaw entry
    bins = doc["by_yaw_68_box"]["bins"]
    assert [b["n_faces"] for b in bins] == [1, 0, 0] and doc["by_yaw_68_box"]["n_without_yaw"] == 2
    np.testing.assert_allclose(bins[0]["mean"], 2 / box["solo"], rtol=1e-6)
    assert "NME 68 / box by |yaw|" in r.output and (tmp_path / "e" / "ced_yaw.png").is_file()


def test_eval_predictions_never_share_one_file_between_faces(tmp_path):
    """Issue 18: lfpw/x.pts and helen/x.pts are two faces: the top-level x.pts fallback scores
    neither (it scored both with one file); y.png and y.jpg beside one y.pts are one face
    counted twice: refused, naming both images."""
    base = hand_face() / 2.5
    data = tmp_path / "data"
    for sub, shift in (("helen", 0), ("lfpw", 3)):
        (data / sub).mkdir(parents=True)
        write_image(data / sub / "x.png", (80, 60), seed=1)
        write_pts(data / sub / "x.pts", base + shift)
    (tmp_path / "pred").mkdir()
    write_pts(tmp_path / "pred" / "x.pts", base)
    r = _run(["--predictions", tmp_path / "pred", data, "--out", tmp_path / "e"])
    assert r.exit_code == 1 and r.output.strip() == (
        f"Error: {tmp_path / 'pred'}: no prediction for 2 of 2 faces (first: helen/x.pts)")
    (tmp_path / "pred" / "lfpw").mkdir()  # one face found by its own path, the other by none
    write_pts(tmp_path / "pred" / "lfpw" / "x.pts", base + 3)
    r = _run(["--predictions", tmp_path / "pred", data, "--out", tmp_path / "e"])
    assert r.exit_code == 1 and "no prediction for 1 of 2 faces (first: helen/x.pts)" in r.output
    gt = _faces_folder(tmp_path / "single")  # a base-name fallback that is unambiguous still works
    for name, p in gt.items():
        write_pts(tmp_path / "flat" / f"{name}.pts", p)
    assert _run(["--predictions", tmp_path / "flat", tmp_path / "single", "--out",
                 tmp_path / "e1"]).exit_code == 0
    write_image(tmp_path / "single" / "solo.jpg", (70, 90), seed=2)  # beside solo.png and solo.pts
    r = _run(["--predictions", tmp_path / "flat", tmp_path / "single", "--out", tmp_path / "e2"])
    assert r.exit_code == 1 and r.output.strip() == (
        f"Error: {tmp_path / 'single' / 'solo.jpg'} and {tmp_path / 'single' / 'solo.png'}: both "
        f"map to the prediction solo.pts (one face would be scored twice): keep one image")
    assert not (tmp_path / "e2").exists()


def test_eval_checkpoint_refuses_two_images_of_one_face_before_evaluating(tiny_run, tmp_path,
                                                                          monkeypatch):
    import mmstn_runtime.learning.evaluate as evaluate_module

    _faces_folder(tmp_path / "data")
    write_image(tmp_path / "data" / "solo.jpg", (70, 90), seed=2)

    def no_evaluation(*args, **kwargs):
        raise AssertionError("evaluated before the check")

    monkeypatch.setattr(evaluate_module, "evaluate", no_evaluation)
    r = _run(["--checkpoint", tiny_run / "checkpoint.pt", tmp_path / "data", "--out", tmp_path / "ev"])
    assert r.exit_code == 1 and r.output.strip().endswith(
        "solo.png: both map to the prediction solo.pts (one face would be scored twice): keep one image")
    assert not (tmp_path / "ev").exists()


def test_eval_checkpoint_names_an_unreadable_image_and_counts_its_face_as_a_failure(tiny_run, tmp_path):
    _faces_folder(tmp_path / "data")
    (tmp_path / "data" / "solo.png").write_bytes(b"not a png")
    out = tmp_path / "ev"
    r = _run(["--checkpoint", tiny_run / "checkpoint.pt", tmp_path / "data", "--out", out])
    assert r.exit_code == 0, r.output
    assert r.stderr.strip() == f"skipped {tmp_path / 'data' / 'solo.png'}: unreadable image"
    assert " 2 (1 unreadable skipped; their annotated faces count as failures)" in r.stdout
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["skipped"] == [str(tmp_path / "data" / "solo.png")]
    lm = doc["landmarks_300w"]
    for sub in ("68", "51"):  # the unreadable face is a failure, never a smaller denominator
        assert lm["n_faces"] == 3 and lm["subsets"][sub]["incomplete_faces"] == 1
    assert np.isnan(read_pts(out / "predictions" / "solo.pts")).all()
