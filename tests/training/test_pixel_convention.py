"""The .pts pixel convention, end to end (issue 15, item 1).

A synthetic photo carries one small Gaussian blob per landmark at known 0-based pixel centres;
its ``.pts`` holds those centres + 1 (the 1-based iBUG / 300-W convention). Through the reader,
the crop and resize, the batch's horizontal flip and the predictions writer, every label must
sit on its blob's centroid, and the written predictions must be the file's values again. The
blob layout is asymmetric, so a convention error in the flip (x -> S - 1 - x on 1-based values)
shows as a 1 px (x crop scale) shift of opposite sign in the two halves of the batch.
"""
import numpy as np
import pytest
import torch
from PIL import Image

from mmstn_runtime.io import read_pts, write_pts
from mmstn_runtime.learning.data.dataset import FaceDataset, collate_with_flips
from mmstn_runtime.learning.data.readers import read_ibug_folder
from mmstn_runtime.learning.predictions import crop_to_image, write_predictions

SIGMA = 1.6  # px, blob width in the photo


def _blob_photo(tmp_path, size=(300, 260), seed=3):
    """A grey photo with 68 blobs on a jittered 9 x 8 lattice (asymmetric); returns the blobs'
    0-based centres ``(68, 2)``."""
    rng = np.random.default_rng(seed)
    W, H = size
    cols, rows = np.meshgrid(np.arange(9), np.arange(8))
    centres = np.stack([40 + 21.0 * cols.ravel(), 45 + 19.0 * rows.ravel()], 1)[:68]
    centres += rng.uniform(-3, 3, centres.shape)
    centres[:, 0] += 0.3 * centres[:, 1] - 20  # a shear: no mirror symmetry
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.zeros((H, W))
    for x, y in centres:
        img += np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * SIGMA ** 2))
    Image.fromarray((20 + 220 * np.clip(img, 0, 1)).astype(np.uint8)).convert("RGB").save(tmp_path / "face.png")
    # the annotators' file: 1-based values
    body = "\n".join(f"{x + 1:.6f} {y + 1:.6f}" for x, y in centres)
    (tmp_path / "face.pts").write_text(f"version: 1\nn_points: 68\n{{\n{body}\n}}\n")
    return centres


def _centroid(img: np.ndarray, p, radius: int = 4) -> np.ndarray:
    """Intensity centroid (x, y) of ``img (H, W)`` (background removed) in a window around p."""
    x0, y0 = int(round(p[0])), int(round(p[1]))
    win = img[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1].astype(np.float64)
    win = np.clip(win - np.median(img), 0, None)
    yy, xx = np.mgrid[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1]
    return np.array([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])


def test_read_pts_is_zero_based_and_write_pts_inverts_it(tmp_path):
    centres = _blob_photo(tmp_path)
    np.testing.assert_allclose(read_pts(tmp_path / "face.pts"), centres, atol=1e-6)
    write_pts(tmp_path / "again.pts", read_pts(tmp_path / "face.pts"))
    assert (tmp_path / "again.pts").read_text() == (tmp_path / "face.pts").read_text()


@pytest.mark.parametrize("S", [128, 200])
def test_labels_sit_on_the_content_through_crop_flip_and_writer(tmp_path, S):
    centres = _blob_photo(tmp_path)
    recs = read_ibug_folder(tmp_path)
    ds = FaceDataset(recs, size=S, crop="landmarks", margin=1.25)
    batch = collate_with_flips([ds[0]], "ibug68")
    images = batch["images"][:, 0].numpy() * 255  # (2, S, S) grey
    lms = batch["landmarks"].numpy()  # (2, 68, 2) crop px
    scale = S / float(batch["box"][0, 2])
    for half, name in ((0, "original"), (1, "flipped")):
        err = np.array([_centroid(images[half], p) - p for p in lms[half]])
        # achieved: mean |dx|, |dy| <= 0.0015 px, max 0.069 px at S = 128 and 200 (the blob
        # centroid after the antialiased resize); reading the 1-based values as 0-based puts
        # the labels `scale` px off (0.50 and 0.77 px), in x with opposite signs per half
        assert np.abs(err.mean(0)).max() < 0.02, (name, err.mean(0), scale)
        assert np.abs(err).max() < 0.15, (name, np.abs(err).max())
    # predictions at the labels, mapped back to the photo and written, are the file's values
    box = batch["box"][0].numpy()
    back = crop_to_image(lms[0].astype(np.float64), box, S)
    np.testing.assert_allclose(back, centres, atol=1e-4)  # float32 crop labels
    rel = write_predictions(tmp_path / "pred", recs, back[None], tmp_path)
    written = np.array([[float(v) for v in ln.split()] for ln in
                        (tmp_path / "pred" / rel[0]).read_text().splitlines()[3:-1]])
    np.testing.assert_allclose(written, centres + 1, atol=1e-4)


def test_flip_of_a_label_is_the_flip_of_its_pixel(tmp_path):
    """The flipped image's blob of point k lies at the flipped label: S - 1 - x in 0-based px."""
    _blob_photo(tmp_path)
    ds = FaceDataset(read_ibug_folder(tmp_path), size=128, crop="landmarks", margin=1.25)
    s = ds[0]
    b = collate_with_flips([s], "ibug68")
    S = 128
    orig = s["landmarks"].numpy()
    flipped_img = b["images"][1, 0].numpy() * 255
    for k in (0, 20, 40, 67):
        mirrored = np.array([S - 1 - orig[k, 0], orig[k, 1]])
        c = _centroid(flipped_img, mirrored)
        assert np.abs(c - mirrored).max() < 0.1, (k, c, mirrored)
    assert torch.isfinite(b["landmarks"]).all()
