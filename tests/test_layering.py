"""The package rules of the brief: mmstn_assets never imports torch; mmstn_runtime never imports mmstn_assets."""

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


def test_runtime_does_not_import_assets():
    loaded = _modules_after(
        "import pkgutil, importlib, mmstn_runtime\n"
        "for m in pkgutil.walk_packages(mmstn_runtime.__path__, 'mmstn_runtime.'):\n"
        "    importlib.import_module(m.name)")
    assert "mmstn_runtime.core.stn" in loaded
    assert not any(name.startswith("mmstn_assets") for name in loaded)
