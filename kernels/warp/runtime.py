"""Warp device selection from the project-wide backend name."""
from __future__ import annotations

import warp as wp

from kernels.common.errors import BackendUnavailable

_initialised = False


def device(backend: str = "cpu") -> str:
    """Warp device string for `backend` ('cpu' -> 'cpu', 'gpu' -> 'cuda:0'); initialises Warp once."""
    global _initialised
    if backend not in ("cpu", "gpu"):
        raise ValueError(f"backend must be 'cpu' or 'gpu', got {backend!r}")
    if not _initialised:
        wp.init()
        _initialised = True
    if backend == "gpu":
        if not wp.is_cuda_available():
            raise BackendUnavailable("--backend gpu asked for CUDA, but Warp found no CUDA device")
        return "cuda:0"
    return "cpu"
