"""The 300w folder recipe: the mirror verified file by file, crops prepared from an
official-style folder (two faces in one photo), the 1-based convention, no half output."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from data_recipes import RecipeError, load_recipe
from data_recipes.__main__ import main
from data_recipes.ibug300w import (crop_box_1based, fetch_300w, mirror_sums_sha256,
                                   prepare_from_official, read_sums, verify_folder)
from mmstn_runtime.io import read_pts, write_pts
from mmstn_runtime.learning.data.readers import read_ibug_folder
from tests.conftest import requires

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
MIRROR_300W = SHARED / "300w"
needs_300w = requires(MIRROR_300W.is_dir(), "../shared/data/300w is not present")


@pytest.fixture(autouse=True)
def _isolated_env(monkeypatch, tmp_path):
    monkeypatch.delenv("MMSTN_DATA_MIRROR", raising=False)
    monkeypatch.setenv("MMSTN_CACHE", str(tmp_path / "default-cache"))


def _face_points(x0, y0, w, h, seed):
    """68 points (1-based values) spanning exactly [x0, x0 + w] x [y0, y0 + h]; point 1 at
    (x0, y0), point 2 at (x0 + w, y0 + h), the rest inside (asymmetric, seeded)."""
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(x0 + 1, x0 + w - 1, 68), rng.uniform(y0 + 1, y0 + h - 1, 68)])
    p[0] = (x0, y0)
    p[1] = (x0 + w, y0 + h)
    return p


def _official_copy(root: Path) -> dict:
    """afw/group.png (two faces, group_1.pts and group_2.pts) and lfpw/testset/solo.png
    (solo.pts); a white pixel marks point 1 of every face."""
    (root / "afw").mkdir(parents=True)
    (root / "lfpw" / "testset").mkdir(parents=True)
    faces = {"group_1": _face_points(31, 21, 20, 20, 1),   # box 0-based [30, 50] x [20, 40]
             "group_2": _face_points(131, 31, 30, 16, 2),
             "solo": _face_points(41, 36, 24, 24, 3)}
    for photo, size, names in (("afw/group.png", (200, 100), ["group_1", "group_2"]),
                               ("lfpw/testset/solo.png", (90, 90), ["solo"])):
        a = np.full((size[1], size[0], 3), 40, np.uint8)
        for n in names:
            x, y = faces[n][0] - 1  # 0-based pixel of point 1
            a[int(y), int(x)] = 255
            write_pts(root / os.path.dirname(photo) / f"{n}.pts", faces[n] - 1)  # file: faces[n]
        Image.fromarray(a).save(root / photo)
    return faces


def test_recipe_metadata_and_terms():
    r = load_recipe("300w")
    assert "research" in r.licence and r.mirror_subdir == "300w"
    assert {f.name for f in r.files} == {"SHA256SUMS", "trainset", "testset"}
    assert len(mirror_sums_sha256()) == 64


def test_crop_box_protocol_by_hand():
    # 0-based box [30, 50] x [20, 40]: centre (40, 30), longer edge 20 -> [20, 60) x [10, 50)
    assert crop_box_1based(_face_points(31, 21, 20, 20, 0), 200, 100) == (20, 10, 60, 50)
    # clipped at the photo's border: not square
    assert crop_box_1based(_face_points(3, 21, 20, 20, 0), 200, 100) == (0, 10, 32, 50)


def test_official_layout_two_faces_in_one_photo(tmp_path):
    faces = _official_copy(tmp_path / "official")
    out = tmp_path / "crops"
    assert prepare_from_official(tmp_path / "official", out, progress=False) == 3
    listed = read_sums(out / "SHA256SUMS")
    assert sorted(listed) == ["testset/lfpw/solo.jpg", "testset/lfpw/solo.pts",
                              "trainset/afw/group_1.jpg", "trainset/afw/group_1.pts",
                              "trainset/afw/group_2.jpg", "trainset/afw/group_2.pts"]
    assert verify_folder(out) == 6
    # against a hand-made file: face 1's crop starts at photo pixel (20, 10), no resizing, so
    # every point moves by exactly (-20, -10) (the 1-based convention: the half-scale test)
    expected = out / "hand.pts"
    expected.write_text("version: 1\nn_points: 68\n{\n"
                        + "\n".join(f"{x - 20:.3f} {y - 10:.3f}" for x, y in faces["group_1"])
                        + "\n}\n")
    np.testing.assert_allclose(read_pts(out / "trainset/afw/group_1.pts"), read_pts(expected), atol=1e-9)
    assert tuple(read_pts(expected)[0]) == (10.0, 10.0)  # the file's 1-based (11, 11)
    for name in ("trainset/afw/group_1", "trainset/afw/group_2", "testset/lfpw/solo"):
        a = np.asarray(Image.open(out / f"{name}.jpg").convert("L"), float)
        p = read_pts(out / f"{name}.pts")[0]  # 0-based pixel of point 1 in the crop
        row, col = np.unravel_index(np.argmax(a), a.shape)
        assert (col, row) == (round(p[0]), round(p[1])), name
    # the reader takes the crops as one face per image
    recs = read_ibug_folder(out)
    assert len(recs) == 3 and all(r.confidence.sum() == 68 for r in recs)


def test_reader_reads_the_official_layout(tmp_path):
    faces = _official_copy(tmp_path)
    recs = read_ibug_folder(tmp_path / "afw")
    assert [(os.path.basename(r.path), r.extra.get("face")) for r in recs] == \
        [("group.png", 1), ("group.png", 2)]
    np.testing.assert_allclose(recs[0].landmarks, faces["group_1"] - 1, atol=1e-6)  # 0-based
    np.testing.assert_allclose(recs[1].landmarks, faces["group_2"] - 1, atol=1e-6)
    # NAME_1.pts beside its own image NAME_1.jpg belongs to that image, not to NAME.jpg
    shutil.copy(tmp_path / "afw" / "group.png", tmp_path / "afw" / "group_1.png")
    recs = read_ibug_folder(tmp_path / "afw")
    assert [(os.path.basename(r.path), r.extra.get("face")) for r in recs] == \
        [("group.png", 2), ("group_1.png", None)]


def test_hand_made_file_at_half_scale(tmp_path):
    """Box [240, 880)^2 of a 1000 px photo -> 320 px (scale exactly 1/2). In 1-based values
    x' = (x - 0.5 - 240) / 2 + 0.5: point 1 (401, 401) -> (80.75, 80.75), point 2 (721, 721) ->
    (240.75, 240.75); ignoring the 1-based convention would give 80.5 and 240.5."""
    src = tmp_path / "o" / "helen" / "testset"
    src.mkdir(parents=True)
    pts = _face_points(401, 401, 320, 320, 7)
    Image.fromarray(np.zeros((1000, 1000, 3), np.uint8)).save(src / "h.png")
    write_pts(src / "h.pts", pts - 1)  # the file holds pts (1-based)
    prepare_from_official(tmp_path / "o", tmp_path / "c", progress=False)
    got = read_pts(tmp_path / "c/testset/helen/h.pts")
    assert Image.open(tmp_path / "c/testset/helen/h.jpg").size == (320, 320)
    hand = ["80.750 80.750", "240.750 240.750"]
    hand += [f"{(x - 240.5) / 2 + 0.5:.3f} {(y - 240.5) / 2 + 0.5:.3f}" for x, y in pts[2:]]
    (tmp_path / "hand.pts").write_text("version: 1\nn_points: 68\n{\n" + "\n".join(hand) + "\n}\n")
    np.testing.assert_allclose(got, read_pts(tmp_path / "hand.pts"), atol=1e-9)


def test_downscaled_crop_maps_points_with_pixel_centres(tmp_path):
    """A 600 px box downsized to 320: the mapped point 1 sits on the centroid of its blob."""
    src = tmp_path / "o" / "afw"
    src.mkdir(parents=True)
    pts = _face_points(301, 201, 300, 280, 5)
    a = np.zeros((900, 1000, 3), np.uint8)
    x, y = (pts[0] - 1).astype(int)
    a[y - 3:y + 4, x - 3:x + 4] = 255  # 7 x 7 blob centred on point 1
    Image.fromarray(a).save(src / "big.png")
    write_pts(src / "big.pts", pts - 1)  # pts are the file's 1-based values
    prepare_from_official(tmp_path / "o", tmp_path / "c", progress=False)
    im = np.asarray(Image.open(tmp_path / "c/trainset/afw/big.jpg").convert("L"), float)
    assert max(im.shape) == 320
    p = read_pts(tmp_path / "c/trainset/afw/big.pts")[0]  # 0-based
    r0, c0 = int(round(p[1])), int(round(p[0]))
    win = im[r0 - 6:r0 + 7, c0 - 6:c0 + 7]
    win = np.clip(win - 20, 0, None)
    rr, cc = np.mgrid[r0 - 6:r0 + 7, c0 - 6:c0 + 7]
    centroid = np.array([(cc * win).sum(), (rr * win).sum()]) / win.sum()
    np.testing.assert_allclose(centroid, p, atol=0.12)  # a 1-px slip would be 0.53 px here


def test_bad_official_copies_leave_nothing(tmp_path):
    with pytest.raises(RecipeError, match="no 300-W folders"):
        prepare_from_official(tmp_path, tmp_path / "out", progress=False)
    _official_copy(tmp_path / "o")
    (tmp_path / "o" / "afw" / "group_2.pts").write_text("version: 1\nn_points: 3\n{\n1 2\n}\n")
    with pytest.raises(RecipeError, match="group_2.pts: has 1 points, iBUG needs 68"):
        prepare_from_official(tmp_path / "o", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    assert [p for p in os.listdir(tmp_path) if p.startswith(".out")] == []
    (tmp_path / "o" / "afw" / "group_2.pts").unlink()
    (tmp_path / "out").mkdir()
    with pytest.raises(RecipeError, match="already exists"):
        prepare_from_official(tmp_path / "o", tmp_path / "out", progress=False)


def test_cli_from_dir_then_cache_is_verified(tmp_path, capsys):
    _official_copy(tmp_path / "o")
    cache = tmp_path / "cache"
    assert main(["fetch", "300w", "--from", str(tmp_path / "o"), "--cache", str(cache),
                 "--mirror", "", "--no-progress"]) == 0
    assert capsys.readouterr().out == f"300w\t{cache / '300w'}\n"
    assert fetch_300w(mirror=False, cache=cache, progress=False) == cache / "300w"
    with open(cache / "300w" / "trainset" / "afw" / "group_1.pts", "a") as f:
        f.write("\n")
    assert main(["fetch", "300w", "--cache", str(cache), "--mirror", "", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "group_1.pts: sha256 mismatch" in err and "\n" not in err


def test_nothing_anywhere_names_the_manual_steps(tmp_path):
    with pytest.raises(RecipeError, match=r"not found in cache .*ibug.doc.ic.ac.uk.*--from DIR"):
        fetch_300w(mirror=False, cache=tmp_path, progress=False)


def test_a_tampered_mirror_is_rejected(tmp_path):
    m = tmp_path / "mirror" / "300w" / "testset"
    m.mkdir(parents=True)
    (m / "a.pts").write_text("x")
    (m.parent / "SHA256SUMS").write_text(f"{'0' * 64}  ./testset/a.pts\n")
    with pytest.raises(RecipeError, match="SHA256SUMS: sha256 mismatch"):
        fetch_300w(mirror=tmp_path / "mirror", cache=tmp_path / "c", progress=False)


@needs_300w
def test_mirror_is_verified_file_by_file():
    assert fetch_300w(mirror=SHARED, progress=False) == MIRROR_300W
    sums = read_sums(MIRROR_300W / "SHA256SUMS")
    assert len(sums) == 2 * 2566
    recs = read_ibug_folder(MIRROR_300W / "testset")
    assert len(recs) == 554 and all(r.confidence.sum() == 68 for r in recs)


@needs_300w
def test_official_photo_gives_the_mirrors_crop_byte_for_byte(tmp_path):
    """image_0010 (the full LFPW photo in ../shared/data/faces) cropped by the recipe equals the
    mirror's trainset/lfpw/image_0010 crop, JPEG and .pts."""
    src = tmp_path / "o" / "lfpw" / "trainset"
    src.mkdir(parents=True)
    for ext in (".png", ".pts"):
        shutil.copy(SHARED / "faces" / f"image_0010{ext}", src)
    prepare_from_official(tmp_path / "o", tmp_path / "c", progress=False)
    for ext in (".jpg", ".pts"):
        assert (tmp_path / "c/trainset/lfpw" / f"image_0010{ext}").read_bytes() == \
            (MIRROR_300W / "trainset/lfpw" / f"image_0010{ext}").read_bytes()
