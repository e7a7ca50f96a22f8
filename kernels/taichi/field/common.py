"""The small ti.funcs every pass of the neural-field kernels uses, built once per float type, and
the kernels' argument types."""
import functools
import typing

import taichi as ti


class PointFuncs(typing.NamedTuple):
    to_cube: typing.Callable
    """(world_to_cube: template, slot, p) -> x = A p + b, the object's cube coordinates."""
    inside: typing.Callable
    """(x) -> whether x lies in the closed unit cube (points outside have occupancy 0)."""
    sigmoid: typing.Callable


class ArrayTypes(typing.NamedTuple):
    """Kernel argument annotations: float ndarrays of 1-3 dims in the kernel set's type, int32 indices."""

    arr1: typing.Any
    arr2: typing.Any
    arr3: typing.Any
    idx1: typing.Any


def array_types(dt) -> ArrayTypes:
    return ArrayTypes(ti.types.ndarray(dtype=dt, ndim=1), ti.types.ndarray(dtype=dt, ndim=2),
                      ti.types.ndarray(dtype=dt, ndim=3), ti.types.ndarray(dtype=ti.i32, ndim=1))


@functools.lru_cache(maxsize=None)
def point_funcs(dt) -> PointFuncs:
    zero = 0.0

    @ti.func
    def to_cube(world_to_cube: ti.template(), slot, p):
        q = ti.Vector([zero, zero, zero], dt=dt)
        for row in ti.static(range(3)):
            q[row] = (world_to_cube[slot, row, 0] * p[0] + world_to_cube[slot, row, 1] * p[1]
                      + world_to_cube[slot, row, 2] * p[2] + world_to_cube[slot, row, 3])
        return q

    @ti.func
    def inside(x):
        return (x[0] >= 0.0 and x[0] <= 1.0 and x[1] >= 0.0 and x[1] <= 1.0
                and x[2] >= 0.0 and x[2] <= 1.0)

    @ti.func
    def sigmoid(x):
        return 1.0 / (1.0 + ti.exp(-x))

    return PointFuncs(to_cube, inside, sigmoid)
