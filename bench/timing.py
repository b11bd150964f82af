"""Small helpers the benchmarks share: the best of repeated calls, the commit measured."""
from __future__ import annotations

import os
import subprocess
import time

__all__ = ["best_of", "commit"]

HERE = os.path.dirname(os.path.abspath(__file__))


def best_of(fn, repeat: int) -> float:
    """The fastest of ``repeat`` calls of ``fn()``, seconds."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def commit() -> str:
    """The short hash of HEAD of this checkout ("unknown" outside git)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True,
                              text=True).stdout.strip() or "unknown"
    except OSError:
        return "unknown"
