"""One Taichi runtime per process, initialised once with fixed options so the offline cache stays valid.

Also the small host-side vocabulary the engine needs without importing Taichi: element types by
name (`dtype("f32")`), host arrays to device arrays (`as_ndarray`), `sync()` and the kernel profile.
"""
from __future__ import annotations

import atexit
import collections
import ctypes
import functools
import os
import typing
import warnings
import weakref

import numpy as np
import taichi as ti

from kernels.common.errors import BackendUnavailable
from kernels.taichi.source_positions import memoise_source_positions

_initialised_backend: str | None = None

_DTYPES = {"f32": ti.f32, "f64": ti.f64, "i32": ti.i32, "u8": ti.u8}
_NUMPY_DTYPES = {ti.f32: np.float32, ti.f64: np.float64, ti.i32: np.int32, ti.u8: np.uint8}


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
    options["advanced_optimization"] = advanced_optimization(backend)
    if os.environ.get("PRIORMAP_TAICHI_PROFILE") == "1":
        # Per-offloaded-task timings for `ti.profiler.print_kernel_profiler_info()` (CUDA and x64).
        options["kernel_profiler"] = True
    if backend == "gpu":
        # Several processes may share one card (the device checks compile kernel variants in
        # parallel before timing them one by one): PRIORMAP_TAICHI_MEMORY_FRACTION lowers the share.
        options["device_memory_fraction"] = float(os.environ.get("PRIORMAP_TAICHI_MEMORY_FRACTION", "0.5"))
    memoise_source_positions()
    ti.init(arch=arch, **options)
    atexit.register(_write_offline_cache)
    if backend == "gpu" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise BackendUnavailable("--backend gpu asked for CUDA, but Taichi found no CUDA device")
    _initialised_backend = backend
    return backend


def _write_offline_cache() -> None:
    """Finalise Taichi's program at exit, which is when it writes the kernels it compiled to its offline
    cache. Interpreter shutdown alone does not always destroy the program: a process that ran the mapper
    exited without writing anything, so its next run compiled every kernel again."""
    if ti.lang.impl.get_runtime().prog is not None:
        ti.reset()


def advanced_optimization(backend: str) -> bool:
    """Whether Taichi runs its own IR optimisation passes before LLVM's.

    Off on the CPU: LLVM's x64 pipeline gives kernels of the same speed without them (fused
    training step, 10 objects x 2400 rays, 2-core CPU: 994 vs 1009 ms) while a cold compile of the
    fused pass takes 17 s instead of 139 s. On by default on CUDA, where it is not yet measured.
    $PRIORMAP_TAICHI_ADVANCED_OPTIMIZATION = 1 | 0 overrides either default.
    """
    override = os.environ.get("PRIORMAP_TAICHI_ADVANCED_OPTIMIZATION")
    if override is None or override == "":
        return backend == "gpu"
    if override not in ("0", "1"):
        raise ValueError(f"PRIORMAP_TAICHI_ADVANCED_OPTIMIZATION must be 0 or 1, got {override!r}")
    return override == "1"


def current_backend() -> str | None:
    return _initialised_backend


class CudaLimits(typing.NamedTuple):
    """Limits of CUDA device 0 that block plans are checked against (bytes, counts)."""

    name: str
    multiprocessors: int
    shared_per_block_optin: int
    """Shared memory one block may use once it opts in (Taichi opts in for shared arrays > 48 KB)."""
    shared_per_multiprocessor: int
    reserved_shared_per_block: int
    """Shared memory the driver keeps per resident block (1 KB on sm_80 and later)."""
    threads_per_multiprocessor: int
    blocks_per_multiprocessor: int

    def resident_blocks(self, shared_bytes: int, threads: int) -> int:
        """Blocks of `threads` threads and `shared_bytes` of shared memory one multiprocessor holds
        at once (0 if one does not fit), as far as shared memory and thread counts decide."""
        if shared_bytes > self.shared_per_block_optin:
            return 0
        by_shared = self.shared_per_multiprocessor // (shared_bytes + self.reserved_shared_per_block)
        return max(0, min(by_shared, self.threads_per_multiprocessor // threads, self.blocks_per_multiprocessor))


_CUDA_ATTRIBUTES = {"multiprocessors": 16, "shared_per_block_optin": 97, "shared_per_multiprocessor": 81,
                    "reserved_shared_per_block": 111, "threads_per_multiprocessor": 39,
                    "blocks_per_multiprocessor": 106}
"""CUdevice_attribute values of the CudaLimits fields (cuda.h)."""


@functools.lru_cache(maxsize=None)
def cuda_limits() -> CudaLimits | None:
    """CudaLimits of device 0 read through the CUDA driver, or None when no driver answers (the
    CPU backend; a machine without CUDA)."""
    try:
        driver = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return None
    device = ctypes.c_int()
    if driver.cuInit(0) != 0 or driver.cuDeviceGet(ctypes.byref(device), 0) != 0:
        return None
    values = {}
    for field, attribute in _CUDA_ATTRIBUTES.items():
        value = ctypes.c_int()
        if driver.cuDeviceGetAttribute(ctypes.byref(value), attribute, device) != 0:
            return None
        values[field] = value.value
    name = ctypes.create_string_buffer(256)
    driver.cuDeviceGetName(name, 256, device)
    return CudaLimits(name.value.decode(errors="replace"), **values)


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


def data_pointer(array) -> int:
    """Address of a Taichi ndarray's data (a device pointer on CUDA, host memory on the CPU)."""
    return int(ti.lang.impl.get_runtime().prog.get_ndarray_data_ptr_as_int(array.arr))


class _PinnedUploads:
    """Host -> device copies that do not wait for the device: each goes through a page-locked
    staging buffer (cuMemAllocHost) and cuMemcpyHtoDAsync on the legacy default stream, the one
    Taichi launches on, so it lands after the kernels launched before it and before those after.
    A staging buffer is reused once the event recorded after its copy has completed."""

    BUFFERS = 8

    def __init__(self):
        self.driver = ctypes.CDLL("libcuda.so.1")
        self.ring = collections.deque()  # [pointer, bytes, event]

    def _check(self, result: int, what: str) -> None:
        if result != 0:
            raise RuntimeError(f"CUDA driver call {what} failed with error {result}")

    def _buffer(self, nbytes: int):
        if len(self.ring) < self.BUFFERS:
            entry = [ctypes.c_void_p(), 0, ctypes.c_void_p()]
            self._check(self.driver.cuEventCreate(ctypes.byref(entry[2]), 2), "cuEventCreate")  # no timing
        else:
            entry = self.ring.popleft()
            self._check(self.driver.cuEventSynchronize(entry[2]), "cuEventSynchronize")
        if entry[1] < nbytes:
            if entry[1]:
                self._check(self.driver.cuMemFreeHost(entry[0]), "cuMemFreeHost")
            size = max(nbytes, 1 << 16)
            self._check(self.driver.cuMemAllocHost_v2(ctypes.byref(entry[0]), ctypes.c_size_t(size)),
                        "cuMemAllocHost")
            entry[1] = size
        self.ring.append(entry)
        return entry

    def copy(self, device_pointer: int, host: np.ndarray) -> None:
        entry = self._buffer(host.nbytes)
        ctypes.memmove(entry[0], host.ctypes.data, host.nbytes)
        self._check(self.driver.cuMemcpyHtoDAsync_v2(ctypes.c_uint64(device_pointer), entry[0],
                                                     ctypes.c_size_t(host.nbytes), None), "cuMemcpyHtoDAsync")
        self._check(self.driver.cuEventRecord(entry[2], None), "cuEventRecord")


_pinned_uploads: _PinnedUploads | None = None
_upload_checked = False
_uploads_verified = True
_remembered: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def upload(array, host, remember: bool = False) -> None:
    """Copy `host` into the Taichi ndarray `array` (same shape; cast to its element type) without
    waiting for the device. `from_numpy` launches a kernel on host memory, which on CUDA copies
    it up and back and so waits for every kernel launched before; this one only orders the copy
    after them (a page-locked staging copy on CUDA, a memory copy on the CPU). The first CUDA
    upload of a process is read back and compared; should it differ, every later upload falls
    back to from_numpy (with a warning).

    remember: keep a host copy for `uploaded(array)`; valid while only `upload` writes `array`.
    $PRIORMAP_SYNC_UPLOADS=1 restores from_numpy (and no host copies): the behaviour benchmarks
    compare against.
    """
    global _pinned_uploads, _upload_checked, _uploads_verified
    host = np.ascontiguousarray(host, dtype=_NUMPY_DTYPES[array.dtype])
    if tuple(host.shape) != tuple(array.shape):
        raise ValueError(f"upload of a {host.shape} array into an ndarray of shape {tuple(array.shape)}")
    if os.environ.get("PRIORMAP_SYNC_UPLOADS") == "1":
        array.from_numpy(host)
        return
    if remember:
        _remembered[array] = host.copy()
    if host.size == 0:
        return
    if _initialised_backend == "cpu":
        destination = np.ctypeslib.as_array((ctypes.c_ubyte * host.nbytes).from_address(data_pointer(array)))
        destination[:] = host.reshape(-1).view(np.uint8)
        return
    if not _uploads_verified:
        array.from_numpy(host)
        return
    if _pinned_uploads is None:
        _pinned_uploads = _PinnedUploads()
    _pinned_uploads.copy(data_pointer(array), host)
    if not _upload_checked:
        _upload_checked = True
        if not np.array_equal(array.to_numpy(), host):
            _uploads_verified = False
            warnings.warn("asynchronous uploads read back different values on this device: using from_numpy")
            array.from_numpy(host)


def uploaded(array) -> np.ndarray | None:
    """The host copy of the last `upload(array, ..., remember=True)`, or None."""
    return _remembered.get(array)


def sync() -> None:
    """Wait for every launched kernel to finish (timings, host reads of device work)."""
    ti.sync()


def print_kernel_profile() -> None:
    """Print Taichi's per-kernel profile (needs PRIORMAP_TAICHI_PROFILE=1 before `init`)."""
    ti.profiler.print_kernel_profiler_info("count")
