"""numba's ``njit`` for the runtime's compiled kernels (fitting/lm_compiled.py, core/mask_compiled.py).

Cached on disk where numba finds a writable place (next to the module, else the user's cache
directory, or ``NUMBA_CACHE_DIR``); where it finds none (a read-only installation run by a user
without a writable home) numba refuses ``cache=True`` with a RuntimeError at decoration time,
and the kernels are then compiled in every process instead.
"""
from __future__ import annotations

from numba import njit

__all__ = ["compiled", "warm_up"]


def compiled(**options):
    """``numba.njit(cache=True, nogil=True, **options)``, uncached where numba cannot cache."""
    def decorate(function):
        try:
            return njit(cache=True, nogil=True, **options)(function)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return njit(cache=False, nogil=True, **options)(function)
    return decorate


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now: the fit's LM loop and node choice,
    the STN's mask (``make venv`` runs this; else the first fit and STN call wait for it)."""
    from mmstn_runtime.core import contour_compiled, mask_compiled
    from mmstn_runtime.fitting import lm_compiled
    for module in (lm_compiled, contour_compiled, mask_compiled):
        module.warm_up()
