"""Data recipes: one TOML file per data source (files, sha256, URL or manual steps, licence).

Standard library only (tqdm is imported lazily for download progress); no torch, no numpy.

>>> from data_recipes import fetch
>>> paths = fetch("sfm")              # {"sfm_shape_3448.bin": Path(...), ...}

See docs/data.md for the recipes and the lookup order (mirror, cache, download).
"""

from . import recipe as _recipe
from .recipe import *  # noqa: F401,F403  (the public names are recipe.__all__)

__all__ = list(_recipe.__all__)
