"""One Taichi runtime per process, initialised once with fixed options so the offline cache stays valid.

Also the small host-side vocabulary the engine needs without importing Taichi: element types by
name (`dtype("f32")`), host arrays to device arrays (`as_ndarray`), `sync()` and the kernel profile.
"""
from __future__ import annotations

import os

import numpy as np
import taichi as ti

_initialised_backend: str | None = None

_DTYPES = {"f32": ti.f32, "f64": ti.f64, "i32": ti.i32, "u8": ti.u8}
_NUMPY_DTYPES = {ti.f32: np.float32, ti.f64: np.float64, ti.i32: np.int32, ti.u8: np.uint8}


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run on this machine."""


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
        # Several processes may share one card (the device checks compile kernel variants in
        # parallel before timing them one by one): PRIORMAP_TAICHI_MEMORY_FRACTION lowers the share.
        options["device_memory_fraction"] = float(os.environ.get("PRIORMAP_TAICHI_MEMORY_FRACTION", "0.5"))
    ti.init(arch=arch, **options)
    if backend == "gpu" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise BackendUnavailable("--backend gpu asked for CUDA, but Taichi found no CUDA device")
    _initialised_backend = backend
    return backend


def current_backend() -> str | None:
    return _initialised_backend


def dtype(name):
    """The Taichi element type called `name` ('f32', 'f64', 'i32', 'u8'); a Taichi type passes through."""
    if isinstance(name, str):
        if name not in _DTYPES:
            raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {name!r}")
        return _DTYPES[name]
    if name not in _NUMPY_DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)} or their Taichi types, got {name!r}")
    return name


def numpy_dtype(element_type) -> type:
    """The numpy twin of a Taichi element type (or of its name)."""
    return _NUMPY_DTYPES[dtype(element_type)]


def twin_of(kind):
    """The Taichi element type of a numpy dtype (float32, float64, int32 or uint8)."""
    for taichi_type, numpy_type in _NUMPY_DTYPES.items():
        if np.dtype(numpy_type) == np.dtype(kind):
            return taichi_type
    raise ValueError(f"no Taichi element type for numpy dtype {np.dtype(kind)}")


def as_ndarray(host: np.ndarray, element_type=None):
    """A new Taichi ndarray holding `host`, of `element_type` (a name or Taichi type; default the
    twin of host's numpy dtype: float32, float64, int32 or uint8)."""
    element_type = twin_of(np.asarray(host).dtype) if element_type is None else dtype(element_type)
    array = ti.ndarray(element_type, np.shape(host))
    array.from_numpy(np.ascontiguousarray(host, dtype=_NUMPY_DTYPES[element_type]))
    return array


def sync() -> None:
    """Wait for every launched kernel to finish (timings, host reads of device work)."""
    ti.sync()


def print_kernel_profile() -> None:
    """Print Taichi's per-kernel profile (needs PRIORMAP_TAICHI_PROFILE=1 before `init`)."""
    ti.profiler.print_kernel_profiler_info("count")
