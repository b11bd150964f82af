"""A new user's first hour (issue 16): `make model` then `mmstn normalize` with no other step,
the README's Python as written, the one-photo API, and an installed wheel outside the repo."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import FACES_DIR, require_module, skip_without

REPO = Path(__file__).resolve().parents[1]
PHOTOS = ["image_0010.png", "einstein.jpg", "breakingbad.jpg", "takeo.ppm"]


def _needs_dlib():
    require_module("dlib", "dlib (the optional extra mmstn[detect]) is not installed")


def _shipped():
    from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS

    skip_without(DEFAULT_WEIGHTS)
    return DEFAULT_WEIGHTS


def readme_python_blocks():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_make_model_builds_the_shipped_localisers_model():
    """`make model` (the README's set-up) also builds build/model-10-6.h5."""
    if shutil.which("make") is None:
        pytest.fail("make is not installed")
    out = subprocess.run(["make", "-n", "-B", "model"], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert re.search(r"mmstn-assets build .*-o build/model-10-6\.h5", out.stdout), out.stdout


def test_the_readme_has_python_blocks():
    blocks = readme_python_blocks()
    assert len(blocks) >= 2 and any("normalize_photo" in b for b in blocks)


@pytest.mark.parametrize("index", range(len(readme_python_blocks())))
def test_every_python_block_of_the_readme_runs_as_written(index, user_workdir):
    _needs_dlib()
    _shipped()
    block = readme_python_blocks()[index]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", block], cwd=user_workdir, capture_output=True,
                       text=True, env=env, timeout=600)
    assert r.returncode == 0, f"README block {index} failed:\n{block}\n{r.stderr[-3000:]}"


def test_normalize_after_make_model_writes_a_texture_per_face(user_workdir, monkeypatch, tmp_path):
    """From the set-up alone (the models `make model` builds), `mmstn normalize
    ../shared/data/faces --out X`: every detected face of the four photos gets a texture, each
    photo its annotated face, with 68 finite points."""
    import json

    from click.testing import CliRunner

    from mmstn_runtime.cli.main import main as mmstn

    _needs_dlib()
    _shipped()
    monkeypatch.chdir(user_workdir)
    out = tmp_path / "normalized"
    r = CliRunner().invoke(mmstn, ["normalize", "../shared/data/faces", "--out", str(out),
                                   "--crop", "detect", "--threads", "1"])
    assert r.exit_code == 0, r.output
    docs = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}
    stems = {os.path.splitext(p)[0] for p in PHOTOS}
    # breakingbad: its two faces (the car seat HOG also finds is dropped by the CNN check)
    assert sorted(docs) == sorted([f"{s}_0" for s in stems] + ["breakingbad_1"])
    from PIL import Image

    assert (out / "contact_sheet.png").is_file()
    for stem, doc in docs.items():  # the same files as `mmstn fit` writes, the same texture size
        assert Image.open(out / f"{stem}_texture.png").size == (224, 224)
        assert (out / f"{stem}_mask.png").is_file() and (out / f"{stem}_overlay.png").is_file()
        points = np.array(doc["landmarks"], float)
        assert points.shape == (68, 2) and np.isfinite(points).all()
        assert isinstance(doc["detection"]["score"], float)


def test_normalize_photo_from_a_path_and_from_an_array(monkeypatch, user_workdir):
    """`normalize_photo` on a path and on its decoded array give the same faces; given
    landmarks crop one face; the 68 points are in the photo's pixels."""
    from mmstn_runtime import NormalisedFace, load_localiser, normalize_photo, read_image, read_pts
    from mmstn_runtime.fitting.detect import box_iou, landmark_box

    _needs_dlib()
    _shipped()
    monkeypatch.chdir(user_workdir)
    path = FACES_DIR / "breakingbad.jpg"
    faces = normalize_photo(path)
    assert len(faces) == 2 and all(isinstance(f, NormalisedFace) for f in faces)
    assert faces[0].score is not None and faces[0].detection_box is not None
    stn, localiser = load_localiser()
    assert load_localiser() is load_localiser()  # loaded once
    again = normalize_photo(np.asarray(read_image(path).image), stn, localiser)
    for a, b in zip(faces, again):
        np.testing.assert_allclose(a.landmarks, b.landmarks, atol=1e-4)
        np.testing.assert_allclose(a.texture.numpy(), b.texture.numpy(), atol=1e-5)
        assert tuple(a.texture.shape)[0] == 3 and a.mask.shape[0] == 1
    gt = read_pts(FACES_DIR / "breakingbad.pts")
    face = max(faces, key=lambda f: box_iou(landmark_box(f.landmarks), landmark_box(gt)))
    assert face.landmarks.shape == (68, 2) and np.isfinite(face.landmarks).all()
    assert box_iou(landmark_box(face.landmarks), landmark_box(gt)) > 0.5
    # given landmarks: one face, cropped from them, no detection
    given = normalize_photo(path, stn, localiser, landmarks=gt)
    assert len(given) == 1 and given[0].score is None
    assert box_iou(landmark_box(given[0].landmarks), landmark_box(gt)) > 0.5
    # in photo pixels: takeo's 68 points by the manual ones (NME / outer-eye distance measured
    # 5.5 % from the detected crop; image_0010 6.0 %, einstein 11.1 %, breakingbad 14.4 %)
    gt = read_pts(FACES_DIR / "takeo.pts")
    (face,) = normalize_photo(FACES_DIR / "takeo.ppm", stn, localiser)
    nme = np.linalg.norm(face.landmarks - gt, axis=1).mean() / np.linalg.norm(gt[36] - gt[45])
    assert nme < 0.07, nme


def test_normalize_photo_errors(user_workdir, monkeypatch, tmp_path):
    from mmstn_runtime import normalize_photo

    _shipped()
    monkeypatch.chdir(user_workdir)
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="bad.jpg"):
        normalize_photo(bad)
    with pytest.raises(ValueError, match="8-bit"):
        normalize_photo(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(68, 2\)"):
        normalize_photo(np.zeros((64, 64, 3), np.uint8), landmarks=np.zeros((5, 2)))


def _source_copy(dest: Path) -> Path:
    """The repository's tracked files (a clean clone's content) copied to ``dest``."""
    if (REPO / ".git").exists() and shutil.which("git"):
        names = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO,
                               capture_output=True, text=True, check=True).stdout.split("\n")
    else:  # pragma: no cover - a source archive
        names = [str(p.relative_to(REPO)) for p in REPO.rglob("*") if p.is_file()]
    for name in filter(None, names):
        if name.startswith(("tests/", "bench/", "docs/")) or not (REPO / name).is_file():
            continue
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, target)
    return dest


def test_an_installed_wheel_normalises_photos_outside_the_repository(tmp_path, sfm_300w_model):
    """`make wheel`'s recipe (the localiser and its model staged as package data), installed
    into a fresh environment, run from another folder: the package comes from that
    environment, finds both files by package resources, and normalises the four photos."""
    _needs_dlib()
    weights = _shipped()
    skip_without(FACES_DIR / "takeo.pts")
    src = _source_copy(tmp_path / "src")
    resources = src / "mmstn_runtime" / "resources"
    shutil.copy2(weights, resources / "mmstn-300w-sfm.pt")
    shutil.copy2(sfm_300w_model, resources / "model-10-6.h5")
    dist = tmp_path / "dist"
    run = lambda *a, **k: subprocess.run(a, capture_output=True, text=True, timeout=600, **k)  # noqa: E731
    r = run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
            "-w", str(dist), str(src))
    assert r.returncode == 0, r.stderr[-3000:]
    wheel = next(dist.glob("mmstn-*.whl"))
    env_dir = tmp_path / "env"
    r = run(sys.executable, "-m", "venv", "--without-pip", str(env_dir))
    assert r.returncode == 0, r.stderr
    python = env_dir / "bin" / "python"
    site_dir = Path(run(str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])")
                    .stdout.strip())
    # the dependencies (torch, dlib, ...) from this environment's site-packages; its .pth files
    # (the editable mmstn) are not processed from a path added this way
    import site

    (site_dir / "_test_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    r = run(sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
            "--no-index", str(wheel))
    assert r.returncode == 0, r.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = run(str(python), "-c", "import mmstn_runtime.learning.shipped as s; import mmstn_runtime; "
            "print(mmstn_runtime.__file__); print(s.default_weights())", cwd=elsewhere, env=env)
    assert r.returncode == 0, r.stderr
    where, found = r.stdout.split()
    assert where.startswith(str(site_dir)) and found.startswith(str(site_dir)), r.stdout
    mmstn = env_dir / "bin" / "mmstn"
    r = run(str(mmstn), "--version", cwd=elsewhere, env=env)
    assert r.returncode == 0 and "0.1.0" in r.stdout, r.stdout + r.stderr
    r = run(str(mmstn), "normalize", str(FACES_DIR), "--out", "out", "--crop", "detect",
            "--threads", "1", cwd=elsewhere, env=env)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    textures = sorted(p.name for p in (elsewhere / "out").glob("*_texture.png"))
    assert len(textures) == 5, textures  # the four photos' faces, breakingbad's two
    assert "using the shipped localiser" in r.stderr
