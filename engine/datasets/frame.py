"""`Frame`: one RGB-D frame with masks and pose, in the engine's units (docs/conventions.md)."""
from __future__ import annotations

import dataclasses

import numpy as np

from kernels.common.camera import Intrinsics


@dataclasses.dataclass
class Frame:
    """One video frame, every array at the resolution of `intrinsics`."""

    index: int
    """Frame number as named on disk (rgb_<index>.png, <index>.jpg); increasing along the video.
    Equals the position in the sequence unless frames were skipped (ScanNet frame_skip or
    skip_invalid_poses)."""
    rgb: np.ndarray
    """float32 [H, W, 3], linear scale of the 8-bit file values into [0, 1]."""
    depth: np.ndarray
    """float32 [H, W], planar z-depth in metres; 0 = invalid."""
    instance: np.ndarray
    """int32 [H, W] instance ids, consistent across the video; 0 = background / unannotated."""
    semantic: np.ndarray | None
    """int32 [H, W] class ids, or None when the dataset has no class images."""
    T_wc: np.ndarray
    """float64 [4, 4] camera-to-world pose (OpenCV camera axes), rigid."""
    intrinsics: Intrinsics
    """Pinhole intrinsics of these images."""

    def __post_init__(self) -> None:
        shape = self.intrinsics.shape
        expectations = [("rgb", self.rgb, np.float32, shape + (3,)), ("depth", self.depth, np.float32, shape),
                        ("instance", self.instance, np.int32, shape), ("T_wc", self.T_wc, np.float64, (4, 4))]
        if self.semantic is not None:
            expectations.append(("semantic", self.semantic, np.int32, shape))
        for name, array, dtype, expected_shape in expectations:
            if not isinstance(array, np.ndarray) or array.dtype != dtype or array.shape != expected_shape:
                got = f"{array.dtype} {array.shape}" if isinstance(array, np.ndarray) else type(array).__name__
                raise ValueError(f"Frame {self.index}: {name} must be {np.dtype(dtype)} {expected_shape}, got {got}")
