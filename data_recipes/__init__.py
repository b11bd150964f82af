"""Data recipes: one TOML file per data source (files, sha256, URL or manual steps, licence).

Standard library only (tqdm is imported lazily for download progress); no torch, no numpy.

>>> from data_recipes import fetch
>>> paths = fetch("sfm")              # {"sfm_shape_3448.bin": Path(...), ...}

See docs/data.md for the recipes and the lookup order (mirror, cache, download).
"""

from .recipe import (
    Archive,
    Recipe,
    RecipeError,
    RecipeFile,
    default_cache,
    default_mirror,
    fetch,
    list_recipes,
    load_recipe,
    recipe_from_dict,
    resolve,
    sha256_file,
)

__all__ = [
    "Archive",
    "Recipe",
    "RecipeError",
    "RecipeFile",
    "default_cache",
    "default_mirror",
    "fetch",
    "list_recipes",
    "load_recipe",
    "recipe_from_dict",
    "resolve",
    "sha256_file",
]
