"""The one backend switch: `--backend cpu|gpu` selects Taichi's arch and Warp's device together."""
from __future__ import annotations

import dataclasses

BACKENDS = ("cpu", "gpu")


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run on this machine (e.g. --backend gpu without CUDA)."""


@dataclasses.dataclass(frozen=True)
class Backend:
    name: str
    """'cpu' (Taichi x64, Warp 'cpu') or 'gpu' (Taichi CUDA, Warp 'cuda:0')."""
    warp_device: str
    """Warp device string used for every Warp launch."""


def select(name: str, *, taichi: bool = True, warp: bool = True) -> Backend:
    """Initialise the requested runtimes; 'gpu' without CUDA raises `BackendUnavailable`."""
    if name not in BACKENDS:
        raise ValueError(f"--backend must be one of {BACKENDS}, got {name!r}")
    warp_device = "cpu" if name == "cpu" else "cuda:0"
    try:
        if taichi:
            from kernels.taichi import runtime as taichi_runtime
            taichi_runtime.init(name)
        if warp:
            from kernels.warp import runtime as warp_runtime
            warp_device = warp_runtime.device(name)
    except RuntimeError as error:
        if type(error).__name__ == "BackendUnavailable":
            raise BackendUnavailable(str(error)) from error
        raise
    return Backend(name=name, warp_device=warp_device)
