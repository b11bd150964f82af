"""The top-level API of mmstn_runtime: every name of __all__ resolves; the import stays light."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

import mmstn_runtime

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", [n for n in mmstn_runtime.__all__ if n != "__version__"])
def test_every_name_resolves_to_its_module_object(name):
    import importlib
    obj = getattr(mmstn_runtime, name)
    assert obj is getattr(importlib.import_module(mmstn_runtime._EXPORTS[name]), name)


def test_documented_names():
    from mmstn_runtime import GeometryImageModel, Localiser, MorphableSTN, fit_landmarks
    from mmstn_runtime import landmark_loss, prior_loss, siamese_loss, symmetry_loss
    from mmstn_runtime.core.losses import symmetry_loss as direct
    assert symmetry_loss is direct and callable(landmark_loss) and callable(prior_loss)
    assert callable(siamese_loss) and callable(fit_landmarks)
    assert all(isinstance(c, type) for c in (GeometryImageModel, Localiser, MorphableSTN))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mmstn_runtime.nope  # noqa: B018


def test_import_loads_neither_torch_nor_dlib():
    code = ("import sys, mmstn_runtime; a = 'torch' in sys.modules; "
            "from mmstn_runtime import MorphableSTN, fit_landmarks, FaceDetector; "
            "print(a, 'torch' in sys.modules, 'dlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=str(ROOT.parent))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True", "False"]
