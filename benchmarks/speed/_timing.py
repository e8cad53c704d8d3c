"""A wall clock for the benchmarks that waits for queued CUDA work first."""

from __future__ import annotations

import time

import torch


def clock() -> float:
    """``time.perf_counter()`` (seconds) once every queued CUDA kernel has finished.

    CUDA kernels run asynchronously, so a clock read right after a call on the GPU can
    stop before the work is done. On a CPU-only run (CUDA never initialised) this is
    ``time.perf_counter()`` itself.
    """
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()
    return time.perf_counter()
