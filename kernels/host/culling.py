"""Visibility-culling settings shared by `kernels.warp.culling` and its float64 twin
`kernels.reference.culling` (whose docstring specifies the rule)."""
from __future__ import annotations

OBJECT_TAU = 0.02
SCENE_TAU = 0.03


def check_stride(stride: int) -> int:
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer number of frames, got {stride}")
    return int(stride)
