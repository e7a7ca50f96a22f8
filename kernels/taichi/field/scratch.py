"""Per-sample scratch of the staged pass, render and query: its layout on the device (feature-major
or sample-major, a build option) and the host-side cache of work arrays of one kernel set.

Feature-major (consecutive samples of one feature contiguous) coalesces on CUDA; sample-major was
3x faster on the CPU in an earlier measurement, and both are kept and tested.
"""
import functools
import typing

import numpy as np
import taichi as ti

MAX_FLAT_INDEX = 2**31 - 1
"""Taichi linearises ndarray indices in int32: every array's element count must stay below this."""


def check_elements(name: str, shape) -> None:
    if int(np.prod(shape)) > MAX_FLAT_INDEX:
        raise ValueError(f"{name} of shape {tuple(shape)} exceeds Taichi's int32 indexing "
                         f"({MAX_FLAT_INDEX} elements); train fewer objects or rays per launch")


class ScratchAccess(typing.NamedTuple):
    get: typing.Callable
    """(array: template, batch, sample, feature) -> value."""
    set: typing.Callable
    """(array: template, batch, sample, feature, value)."""


@functools.lru_cache(maxsize=None)
def scratch_access(dt, feature_major: bool) -> ScratchAccess:
    zero = 0.0

    @ti.func
    def sget(a: ti.template(), k, n, f):
        value = ti.cast(zero, dt)
        if ti.static(feature_major):
            value = a[k, f, n]
        else:
            value = a[k, n, f]
        return value

    @ti.func
    def sset(a: ti.template(), k, n, f, value):
        if ti.static(feature_major):
            a[k, f, n] = value
        else:
            a[k, n, f] = value

    return ScratchAccess(sget, sset)


class Buffers:
    """Work arrays of one kernel set, cached by (name, shape): steady-state calls allocate nothing."""

    def __init__(self, dtype, feature_major: bool):
        self.dtype, self.feature_major = dtype, feature_major
        self._arrays: dict = {}

    def has(self, name: str, shape: tuple) -> bool:
        return (name, tuple(int(s) for s in shape)) in self._arrays

    def get(self, name: str, shape: tuple, dtype=None):
        key = (name, tuple(int(s) for s in shape))
        if key not in self._arrays:
            check_elements(name, shape)
            self._arrays[key] = ti.ndarray(dtype or self.dtype, key[1])
        return self._arrays[key]

    def samples(self, name: str, batch: int, samples: int, features: int):
        """A per-sample scratch array in this kernel set's layout."""
        shape = (batch, features, samples) if self.feature_major else (batch, samples, features)
        return self.get(name, shape)
