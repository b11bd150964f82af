"""Dataset readers, crops and flips."""
from __future__ import annotations

import sqlite3

import numpy as np
import pytest
import torch
from PIL import Image

from mmstn_runtime.learning.data import (AFLW_TABLES, DatasetError, FaceDataset, FLIP_PERMUTATIONS,
                                collate_with_flips, crop_box, crop_image, flip_landmarks,
                                flip_permutation, open_records, read_aflw_sqlite,
                                read_ibug_folder, read_unlabelled_folder, transform_points)
from mmstn_runtime.learning.data.readers import Record
from mmstn_runtime.io import write_pts

from .conftest import write_image


def _aflw_db(path, with_pose=True):
    """A database in exactly the AFLW schema: 2 faces, face 2 misses points 2 and 13 (not
    each other's mirror: the flip moves them to 5 and 17, so a flip that forgets to permute
    the confidences is seen)."""
    con = sqlite3.connect(path)
    con.executescript("""
        CREATE TABLE Faces (face_id INTEGER PRIMARY KEY, file_id TEXT, db_id TEXT);
        CREATE TABLE FaceImages (image_id INTEGER PRIMARY KEY, db_id TEXT, file_id TEXT,
                                 filepath TEXT, bw INTEGER, width INTEGER, height INTEGER);
        CREATE TABLE FeatureCoords (face_id INTEGER, feature_id INTEGER, x REAL, y REAL,
                                    annot_type_id INTEGER);
        CREATE TABLE FaceRect (face_rect_id INTEGER PRIMARY KEY, face_id INTEGER, x INTEGER,
                               y INTEGER, w INTEGER, h INTEGER, annot_type_id INTEGER);
    """)
    if with_pose:
        con.execute("CREATE TABLE FacePose (face_id INTEGER, roll REAL, pitch REAL, yaw REAL, "
                    "annot_type_id INTEGER)")
    for face_id, file_id in ((1, "img0.png"), (2, "img1.png")):
        con.execute("INSERT INTO Faces VALUES (?, ?, 'flickr')", (face_id, file_id))
        con.execute("INSERT INTO FaceImages VALUES (?, 'flickr', ?, ?, 0, 40, 30)",
                    (face_id, file_id, f"0/{file_id}"))
        con.execute("INSERT INTO FaceRect VALUES (?, ?, 5, 4, 20, 18, 1)", (face_id, face_id))
        if with_pose:
            con.execute("INSERT INTO FacePose VALUES (?, 0.1, -0.2, 0.5, 1)", (face_id,))
        for fid in range(1, 22):
            if face_id == 2 and fid in (2, 13):
                continue  # missing points have no row
            con.execute("INSERT INTO FeatureCoords VALUES (?, ?, ?, ?, 1)",
                        (face_id, fid, 5.0 + fid, 4.0 + 0.5 * fid))
    con.commit()
    con.close()


class TestAFLW:
    def test_reads_faces_points_rect_pose(self, tmp_path):
        """Every face becomes a record with 21 points, its rectangle and pose in degrees."""
        (tmp_path / "0").mkdir()
        write_image(tmp_path / "0" / "img0.png")
        write_image(tmp_path / "0" / "img1.png", seed=1)
        _aflw_db(tmp_path / "aflw.sqlite")
        recs = read_aflw_sqlite(tmp_path / "aflw.sqlite")
        assert len(recs) == 2
        assert recs[0].scheme == "aflw21" and recs[0].landmarks.shape == (21, 2)
        assert recs[0].confidence.sum() == 21
        np.testing.assert_allclose(recs[0].landmarks[0], [6.0, 4.5])
        np.testing.assert_allclose(recs[0].rect, [5, 4, 20, 18])
        np.testing.assert_allclose(recs[0].extra["pose_deg"], np.degrees([0.5, -0.2, 0.1]))

    def test_missing_points_confidence_zero(self, tmp_path):
        """A point without a FeatureCoords row is NaN with confidence 0."""
        (tmp_path / "0").mkdir()
        write_image(tmp_path / "0" / "img0.png")
        write_image(tmp_path / "0" / "img1.png", seed=1)
        _aflw_db(tmp_path / "aflw.sqlite")
        rec = read_aflw_sqlite(tmp_path / "aflw.sqlite")[1]
        assert rec.confidence[1] == 0 and rec.confidence[12] == 0
        assert np.isnan(rec.landmarks[[1, 12]]).all()
        assert rec.confidence.sum() == 19
        ds = FaceDataset([rec], size=24)
        s = ds[0]
        assert s["ok"] and s["confidence"][12] == 0 and torch.isnan(s["landmarks"][12]).all()
        b = collate_with_flips([s], "aflw21")
        # the flip sends point 2 (0-based 1) to point 5 (0-based 4), 13 (12) to 17 (16)
        assert torch.nonzero(b["confidence"][0] == 0).flatten().tolist() == [1, 12]
        assert torch.nonzero(b["confidence"][1] == 0).flatten().tolist() == [4, 16]
        perm = torch.from_numpy(flip_permutation("aflw21"))
        assert torch.equal(b["confidence"][1], b["confidence"][0][perm])
        assert torch.isnan(b["landmarks"][1, [4, 16]]).all() and not torch.isnan(b["landmarks"][1, [1, 12]]).any()

    def test_bad_schema_one_line_error(self, tmp_path):
        """A database without the AFLW tables fails with one line naming the table."""
        _aflw_db(tmp_path / "aflw.sqlite", with_pose=False)
        with pytest.raises(DatasetError) as e:
            read_aflw_sqlite(tmp_path / "aflw.sqlite")
        msg = str(e.value)
        assert "\n" not in msg and "not an AFLW database" in msg and "'FacePose'" in msg

    def test_not_sqlite(self, tmp_path):
        (tmp_path / "x.sqlite").write_text("hello" * 100)
        with pytest.raises(DatasetError, match="not an SQLite database"):
            read_aflw_sqlite(tmp_path / "x.sqlite")

    def test_schema_constant(self):
        assert set(AFLW_TABLES) == {"Faces", "FaceImages", "FeatureCoords", "FaceRect", "FacePose"}


class TestIbugAndUnlabelled:
    def test_ibug_folder(self, tmp_path):
        """Images with .pts get 68 confident points; an image without .pts gets confidence 0."""
        write_image(tmp_path / "a.png")
        pts = np.stack([np.linspace(5, 35, 68), np.linspace(5, 25, 68)], 1)
        write_pts(tmp_path / "a.pts", pts)
        write_image(tmp_path / "b.jpg", seed=2)
        kind, recs = open_records(tmp_path)
        assert kind == "ibug" and len(recs) == 2
        a, b = recs
        np.testing.assert_allclose(a.landmarks, pts, atol=1e-6)
        assert a.confidence.sum() == 68 and b.confidence.sum() == 0

    def test_ibug_wrong_count(self, tmp_path):
        write_image(tmp_path / "a.png")
        write_pts(tmp_path / "a.pts", np.zeros((5, 2)))
        with pytest.raises(DatasetError, match="has 5 points, iBUG needs 68"):
            read_ibug_folder(tmp_path)

    def test_unlabelled(self, tmp_path):
        write_image(tmp_path / "x.png")
        (tmp_path / "sub").mkdir()
        write_image(tmp_path / "sub" / "y.ppm", seed=3)
        kind, recs = open_records(tmp_path, landmark_set="ibug68")
        assert kind == "unlabelled" and len(recs) == 2
        assert all(r.confidence.sum() == 0 for r in recs)
        ds = FaceDataset(recs, size=16)
        assert ds[1]["image"].shape == (3, 16, 16)

    def test_unreadable_skipped_and_counted(self, tmp_path):
        """A corrupt image is marked, dropped from the batch and counted; strict raises."""
        write_image(tmp_path / "good.png")
        (tmp_path / "bad.png").write_bytes(b"not an image")
        recs = read_unlabelled_folder(tmp_path, "ibug68")
        ds = FaceDataset(recs, size=16)
        batch = collate_with_flips([ds[0], ds[1]], ds.scheme)
        assert batch["n"] == 1 and batch["n_skipped"] == 1
        assert batch["images"].shape == (2, 3, 16, 16)
        with pytest.raises(ValueError, match="bad.png: not a readable image"):
            FaceDataset(recs, size=16, strict=True)[0]


class TestCrop:
    def test_crop_maps_points(self):
        """A bright pixel lands where transform_points puts it."""
        a = np.zeros((50, 60, 3), np.uint8)
        a[20, 33] = 255
        im = Image.fromarray(a)
        rec = Record("x", "ibug68", np.array([[33.0, 20.0]] * 68), np.ones(68, np.float32))
        rec.landmarks[0] = (10, 10)
        rec.landmarks[1] = (50, 40)
        box = crop_box(rec, im.size, "landmarks", margin=1.3)
        out = np.asarray(crop_image(im, box, 40)).astype(float)[..., 0]
        y, x = np.unravel_index(out.argmax(), out.shape)
        p = transform_points(np.array([33.0, 20.0]), box, 40)
        assert abs(p[0] - x) <= 0.5 and abs(p[1] - y) <= 0.5

    def test_crop_outside_is_black(self):
        im = Image.fromarray(np.full((10, 10, 3), 200, np.uint8))
        out = np.asarray(crop_image(im, (-10.0, -10.0, 30.0), 30))
        assert out[0, 0].max() == 0 and out[15, 15].min() == 200


class TestFlip:
    @pytest.mark.parametrize("scheme", sorted(FLIP_PERMUTATIONS))
    def test_flip_twice_identity(self, scheme):
        """Flipping the landmarks twice gives them back (the permutation is an involution)."""
        perm = flip_permutation(scheme)
        assert sorted(perm.tolist()) == list(range(len(perm)))
        assert (perm[perm] == np.arange(len(perm))).all()
        p = np.random.default_rng(0).uniform(0, 50, (len(perm), 2))
        np.testing.assert_allclose(flip_landmarks(flip_landmarks(p, 64, scheme), 64, scheme), p)

    def test_known_pairs(self):
        """The pairs named in the issue (1-based)."""
        ib = flip_permutation("ibug68") + 1
        for a, b in [(1, 17), (18, 27), (32, 36), (37, 46), (38, 45), (39, 44), (40, 43),
                     (41, 48), (42, 47), (49, 55), (50, 54), (51, 53), (56, 60), (57, 59),
                     (61, 65), (62, 64), (66, 68)]:
            assert ib[a - 1] == b and ib[b - 1] == a
        for fixed in (9, 28, 29, 30, 31, 34, 52, 58, 63, 67):
            assert ib[fixed - 1] == fixed
        af = flip_permutation("aflw21") + 1
        assert af.tolist() == [6, 5, 4, 3, 2, 1, 12, 11, 10, 9, 8, 7, 17, 16, 15, 14, 13, 20,
                               19, 18, 21]

    def test_mirrored_synthetic_image(self, tiny_model_path):
        """Rendering the mirrored pose gives the mirrored image, and its landmarks are the
        flipped landmarks of the original (symmetric fixture model, alpha = 0)."""
        from mmstn_runtime.core.model import GeometryImageModel
        from mmstn_runtime.learning.synth import SynthSettings, _ModelArrays, render_one

        m = GeometryImageModel.from_file(tiny_model_path)
        A = _ModelArrays(m, None)
        st = SynthSettings(size=48, noise=0.0)
        S = 48
        common = dict(alpha=np.zeros(2), pitch=5.0, background=np.full((S, S, 3), 0.5))
        a = render_one(A, np.random.default_rng(3), st,
                       dict(common, yaw=25.0, roll=10.0, t=[20.0, 24.0], light=[0.3, 0.2, 0.93]))
        b = render_one(A, np.random.default_rng(3), st,
                       dict(common, yaw=-25.0, roll=-10.0, t=[S - 1 - 20.0, 24.0],
                            light=[-0.3, 0.2, 0.93]))
        pa, _ = a.landmarks["ibug68"]
        pb, _ = b.landmarks["ibug68"]
        np.testing.assert_allclose(flip_landmarks(pa, S, "ibug68"), pb, atol=1e-6)
        # the images agree with the mirror (symmetric texture, mirrored light, plain background)
        diff = np.abs(a.image[:, ::-1].astype(int) - b.image.astype(int)).max(-1)
        face = (a.image[:, ::-1] != 128).any(-1)
        assert face.mean() > 0.2
        assert np.median(diff[face]) <= 3 and np.mean(diff[face] <= 12) > 0.95


class TestPhotoMask:
    """Crops that reach past the photo: which crop pixels are photo content (image_mask)."""

    def test_plain_crop(self):
        from mmstn_runtime.learning.data.augment import crop_similarity
        from mmstn_runtime.learning.data.dataset import photo_mask

        # 40 x 30 photo; box from (-10, -5), side 40, to 40 px: crop px q = photo px + (10, 5)
        m = photo_mask(crop_similarity((-10.0, -5.0, 40.0), 40), (40, 30), 40)[0].numpy()
        want = np.zeros((40, 40), np.float32)
        want[5:35, 10:40] = 1  # rows = y (30 photo rows), columns = x (from 10 on)
        np.testing.assert_array_equal(m, want)

    def _white_dataset(self, tmp_path, augment=None):
        from mmstn_runtime.learning.data.augment import AugmentSettings

        path = tmp_path / "white.png"
        Image.new("RGB", (40, 30), (255, 255, 255)).save(path)
        # a rectangle near the top-left corner: the crop (margin 1.3) reaches past two borders
        rec = Record(str(path), None, rect=np.array([0.0, 2.0, 16.0, 16.0]))
        aug = None if augment is None else AugmentSettings.from_config(
            {"enabled": True, "brightness": 0.0, "contrast": 0.0, "saturation": 0.0,
             "grayscale": 0.0, "occlusion": 0.0, **augment})
        return FaceDataset([rec], size=32, crop="rect", margin=1.6, n_landmarks=68, augment=aug)

    def test_padding_is_masked_in_the_sample_and_the_flip(self, tmp_path):
        ds = self._white_dataset(tmp_path)
        s = ds[0]
        pix = (s["image"] * 255).round()
        m = s["image_mask"][0]
        assert 0.2 < float(1 - m.mean()) < 0.8  # some padding, some photo
        assert bool((pix[:, m == 1] == 255).all())  # photo content is white
        assert bool((pix[0][m == 0] < 255).all())  # padding (or blended with it) is not
        b = collate_with_flips([s, s], None)
        assert b["image_mask"].shape == (4, 1, 32, 32)
        assert torch.equal(b["image_mask"][2], s["image_mask"].flip(-1))

    def test_shrinking_plain_crop_masks_what_the_resize_blends(self, tmp_path):
        """A 400-px box reduced to 100 px (antialiased): the pixels the reduction blends with
        the padding are not photo content, though their centres map inside the photo."""
        from mmstn_runtime.learning.data.augment import crop_similarity
        from mmstn_runtime.learning.data.dataset import photo_mask

        path = tmp_path / "big.png"
        Image.new("RGB", (200, 150), (255, 255, 255)).save(path)
        rec = Record(str(path), None, rect=np.array([-50.3, -40.7, 400.0, 400.0]))
        ds = FaceDataset([rec], size=100, crop="rect", margin=1.0, n_landmarks=68, cache=True)
        for _ in range(2):  # the read, then the cache
            s = ds[0]
            pix, m = (s["image"] * 255).round()[0], s["image_mask"][0]
            assert bool((pix[m == 1] == 255).all())
            assert bool((m[pix < 255] == 0).all())
        centres = photo_mask(crop_similarity((-50.3, -40.7, 400.0), 100), (200, 150), 100)[0]
        assert 0 < int((centres - m).sum()) < 200  # one blended band along the two borders
        inside = Record(str(path), None, rect=np.array([20.0, 10.0, 100.0, 100.0]))
        s = FaceDataset([inside], size=50, crop="rect", margin=1.0, n_landmarks=68)[0]
        assert bool((s["image_mask"] == 1).all())

    def test_augmented_crops_mask_the_padding(self, tmp_path):
        torch.manual_seed(0)
        ds = self._white_dataset(tmp_path, {"rotate_deg": 30.0, "scale": 0.2, "translate": 0.1})
        for _ in range(5):
            s = ds[0]
            pix, m = (s["image"] * 255).round()[0], s["image_mask"][0]
            assert 0.05 < float(1 - m.mean()) < 0.95
            assert bool((pix[m == 1] >= 254).all())  # inside the photo: white (bilinear edge)
            assert bool((m[pix == 0] == 0).all())  # pure padding: masked
