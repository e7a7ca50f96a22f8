"""The one backend switch: `--backend cpu|gpu` selects Taichi's arch and Warp's device together."""
from __future__ import annotations

import dataclasses

from kernels.taichi import runtime as taichi_runtime
from kernels.warp import runtime as warp_runtime

BACKENDS = ("cpu", "gpu")


@dataclasses.dataclass(frozen=True)
class Backend:
    name: str
    """'cpu' (Taichi x64, Warp 'cpu') or 'gpu' (Taichi CUDA, Warp 'cuda:0')."""
    warp_device: str
    """Warp device string used for every Warp launch."""


def select(name: str, *, taichi: bool = True, warp: bool = True) -> Backend:
    """Initialise the requested runtimes; 'gpu' without CUDA raises
    `kernels.common.errors.BackendUnavailable`."""
    if name not in BACKENDS:
        raise ValueError(f"--backend must be one of {BACKENDS}, got {name!r}")
    warp_device = "cpu" if name == "cpu" else "cuda:0"
    if taichi:
        taichi_runtime.init(name)
    if warp:
        warp_device = warp_runtime.device(name)
    return Backend(name=name, warp_device=warp_device)
