"""numba's ``njit`` for the runtime's compiled kernels (fitting/lm_compiled.py, core/mask_compiled.py).

Cached on disk where numba finds a writable place (next to the module, else the user's cache
directory, or ``NUMBA_CACHE_DIR``); where it finds none (a read-only installation run by a user
without a writable home) numba refuses ``cache=True`` with a RuntimeError at decoration time,
and the kernels are then compiled in every process instead.
"""
from __future__ import annotations

from numba import njit

__all__ = ["compiled"]


def compiled(**options):
    """``numba.njit(cache=True, nogil=True, **options)``, uncached where numba cannot cache."""
    def decorate(function):
        try:
            return njit(cache=True, nogil=True, **options)(function)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return njit(cache=False, nogil=True, **options)(function)
    return decorate
