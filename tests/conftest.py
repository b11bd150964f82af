"""Shared fixtures: the shared data folder, a synthetic symmetric disk, a real SFM build."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SFM_DIR = SHARED_DATA / "sfm"
FACES_DIR = SHARED_DATA / "faces"

#: the recipes whose mirrored files the tests read (every real-data skip is on one of them)
TEST_DATA_RECIPES = ("sfm", "faces", "3dmmasstn", "eos-bfm")


def required_data_files() -> list[Path]:
    """Every required file of TEST_DATA_RECIPES, at its place in ../shared/data."""
    from data_recipes import load_recipe

    paths = []
    for name in TEST_DATA_RECIPES:
        recipe = load_recipe(name)
        paths += [SHARED_DATA / recipe.mirror_subdir / f.name for f in recipe.files if not f.optional]
    return paths


def pytest_sessionstart(session):
    """With MMSTN_REQUIRE_DATA=1 (set by .ci/run) missing shared data fails the run instead of
    skipping tests: every required file of the recipes the tests read is checked."""
    import os

    if os.environ.get("MMSTN_REQUIRE_DATA") == "1":
        w300 = SHARED_DATA / "300w"  # the 300-W mirror (its own recipe format: SHA256SUMS)
        needed = required_data_files() + [w300 / "SHA256SUMS", w300 / "trainset" / "lfpw" / "image_0001.pts",
                                          w300 / "testset" / "helen"]
        missing = [str(p) for p in needed if not p.exists()]
        if missing:
            raise pytest.UsageError(f"MMSTN_REQUIRE_DATA=1 but shared data is missing: {', '.join(missing)}")


def require_data() -> bool:
    """True under MMSTN_REQUIRE_DATA=1 (set by .ci/run): nothing a test needs may be missing."""
    import os

    return os.environ.get("MMSTN_REQUIRE_DATA") == "1"


def require(condition, reason: str) -> None:
    """In a test or fixture: the one gate on a missing dependency or file. When ``condition`` is
    false the test is skipped with ``reason``, or fails under MMSTN_REQUIRE_DATA=1 (CI), where
    nothing may be skipped for want of a file, a module or a tool. Skips that are genuinely
    conditional (a CUDA device, FIFOs on the platform) stay plain ``skipif``."""
    if condition:
        return
    if require_data():
        pytest.fail(f"MMSTN_REQUIRE_DATA=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def require_module(name: str, reason: str | None = None):
    """``require`` for an importable module: returns the module (``importorskip`` that fails in CI)."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        require(False, reason or f"the module {name} is not installed")


def skip_without(*paths) -> None:
    """``require`` for files: skip when one of ``paths`` is missing (fail under
    MMSTN_REQUIRE_DATA=1, which pytest_sessionstart normally reports first)."""
    missing = [str(p) for p in paths if not Path(p).exists()]
    require(not missing, f"{', '.join(missing)} is not present")


def requires(condition, reason: str):
    """``require`` as a mark (for a test, a class or a module's ``pytestmark``), checked before
    the test's fixtures are set up; the condition is evaluated once, at import."""
    return pytest.mark.requires(bool(condition), reason)


def pytest_configure(config):
    config.addinivalue_line("markers", "requires(condition, reason): skip, or fail under MMSTN_REQUIRE_DATA=1, "
                                       "when condition is false (tests/conftest.py require)")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    for mark in item.iter_markers("requires"):
        require(*mark.args, **mark.kwargs)


needs_sfm = requires((SFM_DIR / "sfm_shape_3448.bin").is_file(), "../shared/data/sfm is not present")


def symmetric_disk(n: int = 13, hole: bool = True, curved: bool = True):
    """A mirror-symmetric square grid mesh on [-1, 1]² (×50 mm) with an optional central hole.

    ``n`` (odd) vertices a side; cell diagonals mirrored across x = 0; the hole removes the
    cells of the central 2 × 4 block so its rim has two mirror-fixed vertices. Returns
    ``vertices (N, 3)`` mm, ``faces (M, 3)`` with +z normals, ``mirror (N,)``.
    """
    assert n % 2 == 1
    coords = np.linspace(-1.0, 1.0, n)
    gx, gy = np.meshgrid(coords, coords[::-1])  # row 0 at the top (+y)
    x, y = gx.ravel() * 50.0, gy.ravel() * 50.0
    z = -0.004 * (x**2 + 0.5 * y**2) if curved else np.zeros_like(x)
    vertices = np.column_stack([x, y, z])
    faces = []
    mid = n // 2
    for r in range(n - 1):
        for c in range(n - 1):
            if hole and mid - 2 <= c < mid + 2 and mid - 1 <= r < mid:
                continue
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            if c < mid:
                faces += [(a, d, e), (a, e, b)]
            else:
                faces += [(a, d, b), (b, d, e)]
    rows, cols = np.divmod(np.arange(n * n), n)
    mirror = rows * n + (n - 1 - cols)
    return vertices, np.asarray(faces, dtype=np.int64), mirror


def build_sfm(path, n_identity: int = 5, n_expression: int = 5, size: int = 224):
    """Build the real SFM model file at ``path``; returns (path, GeometryImage, PreparedModel)."""
    skip_without(SFM_DIR / "sfm_shape_3448.bin")
    from mmstn_assets import geometry_image, pipeline

    prepared = pipeline.run_prepare("sfm", n_identity, n_expression, show_progress=False, folder=SFM_DIR)
    image = pipeline.to_geometry_image(prepared, size)
    geometry_image.write_model(path, image)
    return path, image, prepared


@pytest.fixture(scope="session")
def sfm_build(tmp_path_factory):
    """(path, GeometryImage, PreparedModel) of the real SFM at 224×224, 5 + 5, built once."""
    return build_sfm(tmp_path_factory.mktemp("sfm") / "model.h5")


@pytest.fixture(scope="session")
def sfm_300w_model(tmp_path_factory):
    """The model of the shipped localiser (`make model-300w`: SFM, 10 + 6, 224), built once."""
    return build_sfm(tmp_path_factory.mktemp("m300w") / "model-10-6.h5", 10, 6)[0]


@pytest.fixture(scope="session")
def user_workdir(tmp_path_factory, sfm_build, sfm_300w_model):
    """A folder laid out as a clone after `make model`: ``build/model.h5`` and
    ``build/model-10-6.h5`` (links to models built here), and ``../shared/data`` (a link to the
    shared data), so that the README's commands and examples run in it as written."""
    import os

    skip_without(FACES_DIR / "takeo.pts")
    root = tmp_path_factory.mktemp("user")
    work = root / "mmstn"
    (work / "build").mkdir(parents=True)
    os.symlink(sfm_build[0], work / "build" / "model.h5")
    os.symlink(sfm_300w_model, work / "build" / "model-10-6.h5")
    os.symlink(SHARED_DATA.parent, root / "shared")
    return work
