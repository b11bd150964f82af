"""Intra-op thread control for stretches of many small CPU tensor operations."""
from __future__ import annotations

import contextlib

import numpy as np
import torch

__all__ = ["intra_op_threads", "matmul_one_thread"]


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


def matmul_one_thread(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` of NumPy arrays, computed by torch on one intra-op thread.

    NumPy's OpenBLAS starts its own thread pool (which ``torch.set_num_threads`` does not
    govern) for large enough products (above about 2.6e5 multiply-adds for its gemm, by its
    threading threshold); on a busy machine its threads wait for cores: the STN at batch 1 took
    4.7-8.0 ms with the contour's ``(2, 52) @ (52, 6336)`` product in NumPy, 1.35-1.47 ms with
    OpenBLAS on one thread (2 cores running two trainings). Used for the fit's node choices
    (``contour.select_positions_np``); any size goes through it."""
    with intra_op_threads(1):
        return (torch.from_numpy(a) @ torch.from_numpy(b)).numpy()
