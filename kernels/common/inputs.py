"""Checks every geometry kernel (Warp and its numpy twin) runs on its inputs, so bad input never
reaches a kernel: each raises one `ValueError` naming the field, and returns the array in the
dtype and layout the kernels take. Conventions: `kernels.common.camera`, docs/conventions.md.
"""
from __future__ import annotations

import numpy as np

from kernels.common.camera import Intrinsics, check_rigid
from kernels.common.instances import MAX_INSTANCE_ID

_FOCAL_AND_CENTRE = ("fx", "fy", "cx", "cy")


def as_intrinsics(intrinsics, field: str = "intrinsics") -> Intrinsics:
    """`Intrinsics` from an `Intrinsics` (returned as is), an object or mapping with fx, fy, cx, cy,
    a 3x3 K matrix, or a 4-sequence (fx, fy, cx, cy); the last three carry no image size (kernels
    take it from their images)."""
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, dict):
        try:
            values = tuple(intrinsics[name] for name in _FOCAL_AND_CENTRE)
        except KeyError as error:
            raise ValueError(f"{field}: missing key {error.args[0]!r} (need fx, fy, cx, cy)") from None
    elif all(hasattr(intrinsics, name) for name in _FOCAL_AND_CENTRE):
        values = tuple(getattr(intrinsics, name) for name in _FOCAL_AND_CENTRE)
    else:
        array = np.asarray(intrinsics, dtype=np.float64)
        if array.shape == (3, 3):
            values = (array[0, 0], array[1, 1], array[0, 2], array[1, 2])
        elif array.shape == (4,):
            values = tuple(array)
        else:
            raise ValueError(
                f"{field}: expected fx/fy/cx/cy, a 3x3 K matrix or (fx, fy, cx, cy), got shape {array.shape}"
            )
    fx, fy, cx, cy = (float(value) for value in values)
    if not all(np.isfinite((fx, fy, cx, cy))) or fx <= 0 or fy <= 0:
        raise ValueError(f"{field}: fx, fy must be positive and all values finite, got {(fx, fy, cx, cy)}")
    return Intrinsics(fx, fy, cx, cy)


def as_pose(T_wc, field: str = "T_wc") -> np.ndarray:
    """A rigid 4x4 camera-to-world matrix as float64: `check_rigid` under the name of the field."""
    return check_rigid(T_wc, field)


def as_depth(depth, field: str = "depth") -> np.ndarray:
    """A 2D float32 depth image in metres; 0 marks invalid pixels; negative or NaN values are errors."""
    image = np.asarray(depth)
    if image.ndim != 2:
        raise ValueError(f"{field}: expected an HxW depth image, got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"{field}: expected float metres, got dtype {image.dtype} (convert millimetres first)")
    image = np.ascontiguousarray(image, dtype=np.float32)
    bad = ~np.isfinite(image) | (image < 0)
    if bad.any():
        raise ValueError(f"{field}: {int(bad.sum())} pixels are negative or non-finite (use 0 for invalid depth)")
    return image


def as_label_image(labels, shape: tuple[int, int], field: str) -> np.ndarray:
    """A 2D int32 label image (instance ids or a boolean mask) of the given shape, values in [0, 65535]."""
    image = np.asarray(labels)
    if image.shape != tuple(shape):
        raise ValueError(f"{field}: expected shape {tuple(shape)} (same as depth), got {image.shape}")
    if image.dtype == bool:
        return image.astype(np.int32)
    if not np.issubdtype(image.dtype, np.integer):
        raise ValueError(f"{field}: expected integer ids or a bool mask, got dtype {image.dtype}")
    if image.size and (image.min() < 0 or image.max() > MAX_INSTANCE_ID):
        raise ValueError(f"{field}: ids must lie in [0, {MAX_INSTANCE_ID}], got [{image.min()}, {image.max()}]")
    return np.ascontiguousarray(image, dtype=np.int32)


def as_points(points, field: str = "points") -> np.ndarray:
    """A finite [N, 3] float64 point array."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{field}: expected shape [N, 3], got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{field}: contains non-finite values")
    return np.ascontiguousarray(array)
