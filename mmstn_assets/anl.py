"""Landmark ``.anl`` files of the original 3DMM-STN code: one 1-based vertex index a line.

Lines starting with ``%`` are comments (MATLAB ``textscan(..., 'CommentStyle', '%')``), blank
lines are ignored. The indices are 1-based vertex numbers of whatever mesh the file belongs to:
BFM 2009 vertices for ``Landmarks*_BFM.anl``, grid vertices (row-major, ``k = row·res + col``)
for ``Landmarks*_<res>.anl``.

Our extension: a comment ``% mmstn unavailable: 13 17`` lists 1-based *positions in the list*
whose point the model cannot define (``available = 0`` in a model file); the original code
ignores it like any comment.
"""

from __future__ import annotations

import numpy as np

from mmstn_format.atomic import atomic_path
from .errors import AssetError
from .linear_model import require_file

UNAVAILABLE_TAG = "% mmstn unavailable:"


def read_anl(path, n_vertices: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``index (L,) int64`` 0-based vertex of each landmark and ``available (L,) bool``.

    Raises AssetError naming the file and line for a non-integer or out-of-range entry
    (``n_vertices``: the mesh's vertex count, indices must lie in 1..n_vertices).
    """
    path = require_file(path)
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise AssetError("not a text .anl landmark file", path) from None
    index, unavailable = [], set()
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text:
            continue
        if text.startswith("%"):
            if text.lower().startswith(UNAVAILABLE_TAG):
                try:
                    unavailable |= {int(t) for t in text[len(UNAVAILABLE_TAG):].split()}
                except ValueError:
                    raise AssetError(f"line {number}: bad unavailable list {text!r}", path) from None
            continue
        try:
            value = float(text.split()[0])
        except ValueError:
            raise AssetError(f"line {number}: expected a vertex index, got {text!r}", path) from None
        if value != int(value) or value < 1 or (n_vertices is not None and value > n_vertices):
            limit = f"1..{n_vertices}" if n_vertices is not None else "a positive integer"
            raise AssetError(f"line {number}: vertex {text} is outside {limit} (.anl indices are 1-based)", path)
        index.append(int(value) - 1)
    if not index:
        raise AssetError("no landmark indices in file", path)
    available = np.ones(len(index), dtype=bool)
    for position in unavailable:
        if not 1 <= position <= len(index):
            raise AssetError(f"unavailable position {position} is outside 1..{len(index)}", path)
        available[position - 1] = False
    return np.asarray(index, dtype=np.int64), available


def write_anl(path, index: np.ndarray, header: list[str] = (), available: np.ndarray | None = None) -> None:
    """Write 0-based ``index (L,)`` as 1-based lines, ``header`` lines as ``%`` comments, atomically."""
    index = np.asarray(index, dtype=np.int64)
    lines = [f"%{h}" for h in header]
    if available is not None and not np.all(available):
        lines.append(f"{UNAVAILABLE_TAG} " + " ".join(str(i + 1) for i in np.flatnonzero(~np.asarray(available))))
    lines += [str(int(i) + 1) for i in index]
    with atomic_path(path) as temporary:
        temporary.write_text("\n".join(lines) + "\n")
