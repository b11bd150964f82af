"""The flatten stage's output file (``build/embedding-*.h5``): a ``PreparedModel`` in HDF5.

Layout: root attrs ``format = "mmstn-embedding"``, ``format_version = 1``, ``source``,
``n_identity``, ``n_expression``, ``n_original``, ``provenance`` and ``report`` (JSON);
datasets ``vertices (N, 3)``, ``basis (D, N, 3)``, ``basis_names (D,)``, ``faces (M, 3)``,
``fill_face (M,)``, ``mirror (N,)``, ``uv (N, 2)`` (float64, the stage is exact) and
``landmarks/<set>/{names, vertex, uv, available}``; optional ``contours/right``, ``contours/left``
(int64, eos outline vertex indices, see ``mmstn_assets.contour``).
"""

from __future__ import annotations

import json

import h5py
import numpy as np

from mmstn_format.atomic import atomic_path
from .errors import AssetError
from mmstn_format.safe_hdf5 import unsafe_object
from .prepare import PreparedLandmarks, PreparedModel

FORMAT = "mmstn-embedding"
FORMAT_VERSION = 1
_ARRAYS = ("vertices", "basis", "faces", "fill_face", "mirror", "uv")


def write_prepared(path, prepared: PreparedModel) -> None:
    """Write ``prepared`` (arrays over the closed mesh's N' vertices, mm) to ``path`` atomically."""
    with atomic_path(path) as temporary, h5py.File(temporary, "w") as f:
        f.attrs.update({
            "format": FORMAT, "format_version": FORMAT_VERSION, "source": prepared.source,
            "n_identity": prepared.n_identity, "n_expression": prepared.n_expression, "n_original": prepared.n_original,
            "provenance": json.dumps(prepared.provenance, sort_keys=True), "report": json.dumps(prepared.report, sort_keys=True),
        })
        for key in _ARRAYS:
            f.create_dataset(key, data=getattr(prepared, key))
        f.create_dataset("basis_names", data=np.array(prepared.basis_names, dtype=h5py.string_dtype("utf-8")))
        for name, marks in prepared.landmarks.items():
            group = f.create_group(f"landmarks/{name}")
            group.create_dataset("names", data=np.array(marks.names, dtype=h5py.string_dtype("utf-8")))
            group.create_dataset("vertex", data=marks.vertex)
            group.create_dataset("uv", data=marks.uv)
            group.create_dataset("available", data=marks.available.astype(np.uint8))
        for side, index in (prepared.contours or {}).items():
            f.create_dataset(f"contours/{side}", data=np.asarray(index, dtype=np.int64))


def read_prepared(path) -> PreparedModel:
    """Read an embedding file; AssetError naming ``path`` when it is not one (format, version, datasets)."""
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise AssetError("file not found", path) from None
    except OSError:
        raise AssetError("not an HDF5 file", path) from None
    with f:
        unsafe = unsafe_object(f)
        if unsafe:
            raise AssetError(unsafe, path)
        if f.attrs.get("format") != FORMAT:
            raise AssetError(f"not an embedding file (format {f.attrs.get('format')!r}, expected {FORMAT!r})", path)
        if int(f.attrs["format_version"]) != FORMAT_VERSION:
            raise AssetError(f"embedding format_version {int(f.attrs['format_version'])} is not supported", path)
        missing = [k for k in _ARRAYS if k not in f]
        if missing:
            raise AssetError(f"missing datasets {', '.join(missing)}", path)
        arrays = {key: f[key][()] for key in _ARRAYS}
        decode = lambda values: [v.decode() if isinstance(v, bytes) else str(v) for v in values]  # noqa: E731
        landmarks = {
            name: PreparedLandmarks(decode(g["names"][()]), g["vertex"][()], g["uv"][()], g["available"][()].astype(bool))
            for name, g in (f["landmarks"].items() if "landmarks" in f else [])
        }
        contours = {side: f[f"contours/{side}"][()] for side in ("right", "left")} if "contours" in f else None
        return PreparedModel(
            **arrays, basis_names=decode(f["basis_names"][()]), n_identity=int(f.attrs["n_identity"]),
            n_expression=int(f.attrs["n_expression"]), n_original=int(f.attrs["n_original"]), landmarks=landmarks,
            source=str(f.attrs["source"]), provenance=json.loads(f.attrs["provenance"]), report=json.loads(f.attrs["report"]),
            contours=contours,
        )
