"""The small ti.funcs every pass of the neural-field kernels uses, built once per float type."""
import functools
import typing

import taichi as ti


class PointFuncs(typing.NamedTuple):
    to_cube: typing.Callable
    """(world_to_cube: template, slot, p) -> x = A p + b, the object's cube coordinates."""
    inside: typing.Callable
    """(x) -> whether x lies in the closed unit cube (points outside have occupancy 0)."""
    sigmoid: typing.Callable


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
