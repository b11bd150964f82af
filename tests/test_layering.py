"""The package rules of the brief: mmstn_assets never imports torch; mmstn_runtime never imports
mmstn_assets; the file contract both share (mmstn_format) imports neither of them nor torch,
and mmstn_assets does not import mmstn_runtime."""

import subprocess
import sys


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint('\\n'.join(sys.modules))"],
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_assets_do_not_import_torch():
    loaded = _modules_after(
        "import pkgutil, importlib, mmstn_assets\n"
        "for m in pkgutil.walk_packages(mmstn_assets.__path__, 'mmstn_assets.'):\n"
        "    importlib.import_module(m.name)\n"
        "import mmstn_assets.cli")
    assert "mmstn_assets.pipeline" in loaded and "torch" not in loaded


def test_assets_do_not_import_the_runtime():
    loaded = _modules_after(
        "import pkgutil, importlib, mmstn_assets\n"
        "for m in pkgutil.walk_packages(mmstn_assets.__path__, 'mmstn_assets.'):\n"
        "    importlib.import_module(m.name)\n"
        "import mmstn_assets.cli")
    assert "mmstn_format.atomic" in loaded and "mmstn_format.safe_hdf5" in loaded
    assert not any(name.startswith("mmstn_runtime") for name in loaded), \
        sorted(n for n in loaded if n.startswith("mmstn_runtime"))


def test_the_format_package_stands_alone():
    loaded = _modules_after(
        "import pkgutil, importlib, mmstn_format\n"
        "for m in pkgutil.walk_packages(mmstn_format.__path__, 'mmstn_format.'):\n"
        "    importlib.import_module(m.name)")
    assert {"mmstn_format.atomic", "mmstn_format.safe_hdf5", "mmstn_format.schema"} <= loaded
    assert "torch" not in loaded
    assert not any(n.startswith(("mmstn_runtime", "mmstn_assets")) for n in loaded)


def test_runtime_does_not_import_assets():
    loaded = _modules_after(
        "import pkgutil, importlib, mmstn_runtime\n"
        "for m in pkgutil.walk_packages(mmstn_runtime.__path__, 'mmstn_runtime.'):\n"
        "    importlib.import_module(m.name)")
    assert "mmstn_runtime.core.stn" in loaded
    assert not any(name.startswith("mmstn_assets") for name in loaded)


def test_require_data_covers_every_file_a_test_skips_on():
    """MMSTN_REQUIRE_DATA=1 checks every required file of the recipes the tests read; the
    files the skip conditions name are among them."""
    from pathlib import Path

    from tests.bfm_fixtures import BFM_DIR
    from tests.conftest import FACES_DIR, SFM_DIR, required_data_files
    from tests.runtime.test_fit import FACES, PHOTOS

    required = set(required_data_files())
    skipped_on = {SFM_DIR / "sfm_shape_3448.bin", BFM_DIR / "BFM_UV.mat", BFM_DIR / "Landmarks68_BFM.anl",
                  BFM_DIR / "map_tddfa_to_basel.mat", FACES_DIR / "image_0010.pts"}
    skipped_on |= {Path(FACES) / f"{p}.pts" for p in PHOTOS}
    assert skipped_on <= required, sorted(map(str, skipped_on - required))
