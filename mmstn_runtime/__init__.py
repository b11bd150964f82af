"""mmstn_runtime: the differentiable 3DMM-STN (torch + h5py + numpy).

The public API, importable from the top level::

    from mmstn_runtime import GeometryImageModel, MorphableSTN, fit_landmarks, Localiser
    from mmstn_runtime import normalize_photo, load_localiser    # one photo -> its faces

Names are resolved lazily (PEP 562 module ``__getattr__``): ``import mmstn_runtime`` imports
neither torch nor dlib; the first use of a name imports its module. ``FaceDetector`` needs the
optional extra ``mmstn[detect]`` (dlib) and imports it only when a detector is made.
"""

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "GeometryImageModel": "mmstn_runtime.core.model",
    "ModelFormatError": "mmstn_runtime.core.model",
    "MorphableSTN": "mmstn_runtime.core.stn",
    "STNOutput": "mmstn_runtime.core.stn",
    "symmetry_loss": "mmstn_runtime.core.losses",
    "siamese_loss": "mmstn_runtime.core.losses",
    "landmark_loss": "mmstn_runtime.core.losses",
    "prior_loss": "mmstn_runtime.core.losses",
    "PAPER_WEIGHTS": "mmstn_runtime.core.losses",
    "fit_landmarks": "mmstn_runtime.fitting.fit",
    "FitResult": "mmstn_runtime.fitting.fit",
    "FaceDetector": "mmstn_runtime.fitting.detect",
    "Face": "mmstn_runtime.fitting.detect",
    "Localiser": "mmstn_runtime.learning.localiser",
    "normalize_photo": "mmstn_runtime.learning.one_photo",
    "load_localiser": "mmstn_runtime.learning.one_photo",
    "NormalisedFace": "mmstn_runtime.learning.one_photo",
    "read_pts": "mmstn_runtime.io",
    "write_pts": "mmstn_runtime.io",
    "read_image": "mmstn_runtime.io",
    "load_image": "mmstn_runtime.io",
    "save_image": "mmstn_runtime.io",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mmstn_runtime' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # resolved once
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
