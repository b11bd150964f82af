"""Value ranges of a model file's arrays (docs/model-format.md, "Checksum and what a reader
refuses"), checked by both readers: ``mmstn_assets.geometry_image.validate_arrays`` (and so
``validate_file`` / ``mmstn-assets inspect``) and ``mmstn_runtime.core.model.from_file``.

A finite but absurd value (3e38 in ``mean`` or ``basis``) passes a NaN/Inf check and breaks
training at its first step (float32 overflow), so lengths are bounded too.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["MAX_ABS_MM", "length_problem", "unit_square_problem", "attr_text", "units_problem"]

#: the largest |coordinate| in mm a model may hold in ``mean``, ``basis`` (mm per unit
#: coefficient) and ``source/vertices``: 10 m. A head is about 0.25 m across (an SFM build
#: holds |mean| <= 105 mm, |basis| <= 12.8 mm), so anything larger is a wrong unit
#: (micrometres stored as mm reach about 1e5) or a damaged value.
MAX_ABS_MM = 1.0e4


def length_problem(label: str, values, bound: float = MAX_ABS_MM) -> Optional[str]:
    """None when every value of ``values`` is finite and ``|value| <= bound`` (mm), else the
    problem in a few words, starting with ``label``."""
    a = np.asarray(values)
    if a.size == 0:
        return None
    if not np.issubdtype(a.dtype, np.number):
        return f"{label} has dtype {a.dtype}, expected numbers"
    finite = np.isfinite(a)
    bad = int(a.size - np.count_nonzero(finite))
    if bad:
        return f"{label} has {bad} NaN/Inf value(s)"
    top = float(np.abs(a).max())
    if top > bound:
        return f"{label} holds |value| {top:.3g} mm, over the {bound:g} mm a face model may hold"
    return None


def unit_square_problem(label: str, uv) -> Optional[str]:
    """None when every finite value of ``uv`` lies in [0, 1] (grid coordinates), else the
    problem (NaN marks an undefined point, which the readers treat on their own)."""
    a = np.asarray(uv, dtype=np.float64)
    finite = a[np.isfinite(a)]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        return f"{label} must lie in [0, 1], holds {finite.min():.4g}..{finite.max():.4g}"
    return None


def attr_text(value) -> Optional[str]:
    """An HDF5 attribute that must be one string (``units``, ``provenance``, ``quality``,
    ``format``, ``source``) as ``str``, or None when it is anything else (an array, a number)."""
    if isinstance(value, np.ndarray):
        if value.shape != ():
            return None
        value = value[()]
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", "replace")
    if isinstance(value, str):
        return str(value)
    return None


def units_problem(attrs) -> Optional[str]:
    """None when the root attributes ``attrs`` hold ``units`` = :data:`~mmstn_format.schema.MODEL_UNITS`
    (str or bytes), else the problem: missing, not one string, or another unit (the writer and
    both readers, the asset checker and the runtime loader, apply this one rule)."""
    from mmstn_format.schema import MODEL_UNITS

    if "units" not in attrs:
        return f"the units attribute is missing, expected {MODEL_UNITS!r}"
    units = attr_text(attrs["units"])
    if units is None:
        return f"the units attribute is not a string, expected {MODEL_UNITS!r}"
    if units != MODEL_UNITS:
        return (f"units are {units!r}, expected {MODEL_UNITS!r} (the runtime reads every "
                f"length in {MODEL_UNITS})")
    return None
