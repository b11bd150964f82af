"""Source readers: one module per distribution format, each returning a ``LinearFaceModel``.

- ``sfm``: the Surrey Face Model in eos's cereal format (read with eos-py).
- ``generic``: a mean mesh (OBJ/PLY/... via trimesh) plus a basis in ``.npz``.
- ``bfm2009``: the Basel Face Model 2009 ``01_MorphableModel.mat``, optionally with 3DDFA or
  Deep3DFaceRecon expressions (``tddfa``) transferred onto it as the original code does.
- ``bfm2017``: the Basel Face Model 2017 Statismo HDF5 (identity and expression in one file).
"""

from .bfm2009 import read_bfm2009
from .bfm2017 import read_bfm2017
from .generic import read_generic
from .sfm import read_sfm

READERS = {"sfm": read_sfm, "generic": read_generic, "bfm2009": read_bfm2009, "bfm2017": read_bfm2017}

__all__ = ["READERS", "read_bfm2009", "read_bfm2017", "read_generic", "read_sfm"]
