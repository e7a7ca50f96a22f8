"""Block memory of the fused training pass: how its threads address it.

A block of `threads` threads owns one region of memory: CUDA shared memory (`shared`), or on the
CPU one row of a scratch array per block, whose threads then run one after another between the
barriers (the same code, so the CPU tests check the CUDA algorithm). `get`/`set` hide which.
"""
import functools
import typing

import taichi as ti


class BlockMemory(typing.NamedTuple):
    threads: int
    shared: bool
    """CUDA shared memory (`mem[i]`) rather than a scratch row per block (`mem[blk, i]`)."""
    get: typing.Callable
    """(mem: template, blk, i) -> value."""
    set: typing.Callable
    """(mem: template, blk, i, value)."""
    rounds: typing.Callable
    """(count, tid) -> iterations of `for e in range(tid, count, threads)` (Taichi ranges take no step)."""


@functools.lru_cache(maxsize=None)
def block_memory(dt, threads: int, shared: bool) -> BlockMemory:
    zero = 0.0

    @ti.func
    def mget(mem: ti.template(), blk, i):
        value = ti.cast(zero, dt)
        if ti.static(shared):
            value = mem[i]
        else:
            value = mem[blk, i]
        return value

    @ti.func
    def mset(mem: ti.template(), blk, i, value):
        if ti.static(shared):
            mem[i] = value
        else:
            mem[blk, i] = value

    @ti.func
    def rounds(count, tid):
        return (count - tid + threads - 1) // threads

    return BlockMemory(threads, shared, mget, mset, rounds)
