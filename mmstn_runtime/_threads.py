"""Intra-op thread control for stretches of many small CPU tensor operations."""
from __future__ import annotations

import contextlib

import torch

__all__ = ["intra_op_threads"]


@contextlib.contextmanager
def intra_op_threads(n: int, device=None):
    """Run the block with ``n`` torch intra-op threads (CPU only), then restore the setting.

    Many small operations in a row (the fit's 16 x 16 systems, the visibility mask's per-chunk
    slices) gain nothing from the thread pool, and on a busy machine each parallel region can
    wait a scheduler slice for its second thread: on 2 shared cores a batched 16 x 16 solve
    took 16-68 ms on 2 threads and 0.5 ms on 1, and the chunked normals mask 900 ms instead of
    9 ms. Switching costs about 5 us. ``torch.set_num_threads`` is process-wide: this is meant
    for the main thread's own work.
    """
    if device is not None and torch.device(device).type != "cpu":
        yield
        return
    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if old != n:
            torch.set_num_threads(old)
