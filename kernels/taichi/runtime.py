"""One Taichi runtime per process, initialised once with fixed options so the offline cache stays valid."""
from __future__ import annotations

import os

import taichi as ti

from kernels.common.errors import BackendUnavailable

_initialised_backend: str | None = None


def init(backend: str = "cpu") -> str:
    """Initialise Taichi for `backend` ('cpu' -> x64, 'gpu' -> CUDA); idempotent.

    Asking for a different backend after the first call is an error: Taichi cannot hold two archs,
    and re-initialising would drop every allocated array.
    """
    global _initialised_backend
    if backend not in ("cpu", "gpu"):
        raise ValueError(f"backend must be 'cpu' or 'gpu', got {backend!r}")
    if _initialised_backend is not None:
        if _initialised_backend != backend:
            raise BackendUnavailable(
                f"Taichi already runs on {_initialised_backend!r}; cannot switch to {backend!r} in one process")
        return backend
    arch = ti.x64 if backend == "cpu" else ti.cuda
    options = dict(offline_cache=True, default_fp=ti.f32, default_ip=ti.i32, log_level=ti.WARN)
    if os.environ.get("PRIORMAP_TAICHI_PROFILE") == "1":
        # Per-offloaded-task timings for `ti.profiler.print_kernel_profiler_info()` (CUDA and x64).
        options["kernel_profiler"] = True
    if backend == "gpu":
        options["device_memory_fraction"] = 0.5
    ti.init(arch=arch, **options)
    if backend == "gpu" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise BackendUnavailable("--backend gpu asked for CUDA, but Taichi found no CUDA device")
    _initialised_backend = backend
    return backend


def current_backend() -> str | None:
    return _initialised_backend
