"""The validation split is by photo (faces of one photo stay together), seeded, deterministic."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from mmstn_runtime.io import write_pts
from mmstn_runtime.learning.builders import make_datasets
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.data.readers import Record, read_ibug_folder
from mmstn_runtime.learning.data.split import image_key, split_by_image
from tests.conftest import requires

from .conftest import write_image

SHARED_300W = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "300w"


def _rec(path, **extra):
    return Record(path, "ibug68", np.zeros((68, 2)), np.ones(68, np.float32), extra=extra)


def test_image_key():
    assert image_key(_rec("/d/2968560214_1.jpg")) == "/d/2968560214"
    assert image_key(_rec("/d/4538917191_15.jpg")) == "/d/4538917191"
    assert image_key(_rec("/d/image_0010.jpg")) == "/d/image_0010"  # leading zero: not a face
    assert image_key(_rec("/d/group.jpg", face=2)) == "/d/group"
    assert image_key(_rec("/e/2968560214_1.jpg")) != image_key(_rec("/d/2968560214_2.jpg"))


def _photos(n_photos=40, seed=0):
    """Records of photos with 1 to 6 faces (crop names NAME_k.jpg), in sorted order."""
    rng = np.random.default_rng(seed)
    recs = []
    for p in range(n_photos):
        for k in range(1, int(rng.integers(1, 7)) + 1):
            recs.append(_rec(f"/d/{1000 + p}_{k}.jpg"))
    return recs


def test_split_keeps_the_faces_of_a_photo_together_and_is_deterministic():
    recs = _photos()
    faces_per_photo = Counter(image_key(r) for r in recs)
    assert len(set(faces_per_photo.values())) > 3  # unequal group sizes
    splits = set()
    for seed in range(6):
        train, val = split_by_image(recs, 0.25, seed)
        assert sorted(r.path for r in train + val) == sorted(r.path for r in recs)
        t, v = {image_key(r) for r in train}, {image_key(r) for r in val}
        assert not t & v
        assert len(v) == round(0.25 * 40)
        assert all(sum(image_key(r) == k for r in val) == faces_per_photo[k] for k in v)
        again = split_by_image(recs, 0.25, seed)
        assert [r.path for r in again[1]] == [r.path for r in val]
        splits.add(tuple(r.path for r in val))
    assert len(splits) == 6  # the seed matters


def test_one_face_per_photo_is_the_former_per_record_split():
    recs = [_rec(f"/d/image_{i:04d}.jpg") for i in range(30)]
    perm = np.random.default_rng(3).permutation(30)
    train, val = split_by_image(recs, 0.2, 3)
    assert [r.path for r in val] == [recs[i].path for i in sorted(perm[:6])]
    assert [r.path for r in train] == [recs[i].path for i in sorted(perm[6:])]


_PTS = np.stack([np.linspace(5, 35, 68), np.linspace(5, 25, 68)], 1)


def _ibug_folder(folder, tiny_config, n_single: int):
    """``n_single`` one-face photos ``img{i}.png`` + ``.pts`` in ``folder``; the tiny config
    reading it as iBUG with 30 % of the photos held out."""
    for i in range(n_single):
        write_image(folder / f"img{i}.png", seed=i)
        write_pts(folder / f"img{i}.pts", _PTS)
    cfg = load_config(tiny_config)
    cfg["data"]["kind"] = "ibug"
    cfg["data"]["val_fraction"] = 0.3
    return cfg


def test_make_datasets_splits_an_ibug_folder_by_photo(tmp_path, tiny_config):
    """Official layout: group.jpg with 3 faces (group_1..3.pts) and 9 single-face photos."""
    write_image(tmp_path / "group.jpg")
    for k in (1, 2, 3):
        write_pts(tmp_path / f"group_{k}.pts", _PTS + k)
    cfg = _ibug_folder(tmp_path, tiny_config, 9)
    sides = set()
    for seed in range(8):
        cfg["run"]["seed"] = seed
        train, val = make_datasets(cfg, str(tmp_path))
        assert len(train) + len(val) == 12
        assert len({image_key(r) for r in val.records}) == 3  # round(0.3 * 10 photos)
        n_group = [sum(r.path.endswith("group.jpg") for r in d.records) for d in (train, val)]
        assert sorted(n_group) == [0, 3]
        sides.add(n_group[1] == 3)
        again = make_datasets(cfg, str(tmp_path))[1]
        assert [(r.path, r.extra.get("face")) for r in again.records] == \
            [(r.path, r.extra.get("face")) for r in val.records]
    assert sides == {True, False}  # the group lands on either side, depending on the seed


def test_split_seed_keeps_one_validation_split_across_run_seeds(tmp_path, tiny_config):
    """``data.split_seed``: runs of different ``run.seed`` hold out the same photos; -1 (the
    default) follows run.seed."""
    cfg = _ibug_folder(tmp_path, tiny_config, 10)

    def held_out(run_seed, split_seed):
        cfg["run"]["seed"], cfg["data"]["split_seed"] = run_seed, split_seed
        return sorted(r.path for r in make_datasets(cfg, str(tmp_path))[1].records)

    fixed = {tuple(held_out(s, 2)) for s in range(6)}
    assert len(fixed) == 1 and fixed == {tuple(held_out(2, -1))}
    assert len({tuple(held_out(s, -1)) for s in range(6)}) > 1  # the default follows run.seed


@requires(SHARED_300W.is_dir(), "../shared/data/300w is not present")
def test_300w_trainset_split_keeps_afw_photos_together():
    recs = read_ibug_folder(SHARED_300W / "trainset" / "afw")
    train, val = split_by_image(recs, 0.1, 0)
    assert {image_key(r) for r in train}.isdisjoint({image_key(r) for r in val})
    assert len({image_key(r) for r in recs}) < len(recs)  # several faces per photo exist
