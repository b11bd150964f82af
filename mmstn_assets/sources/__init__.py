"""Source readers: one module per distribution format, each returning a ``LinearFaceModel``.

- ``sfm``: the Surrey Face Model in eos's cereal format (read with eos-py).
- ``generic``: a mean mesh (OBJ/PLY/... via trimesh) plus a basis in ``.npz``.
"""

from .generic import read_generic
from .sfm import read_sfm

READERS = {"sfm": read_sfm, "generic": read_generic}

__all__ = ["READERS", "read_generic", "read_sfm"]
