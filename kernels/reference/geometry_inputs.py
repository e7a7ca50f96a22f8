"""Camera conventions and input checks shared by the Warp geometry kernels and their numpy twins.

One place for the project conventions (DESIGN §2): OpenCV camera axes, camera-to-world poses
`T_wc`, planar depth in metres with 0 = invalid, pixel (u, v) back-projecting through
((u - cx) / fx, (v - cy) / fy, 1), and projection to the nearest pixel centre floor(u + 0.5).
Every check raises one `ValueError` naming the field, so bad input never reaches a kernel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A point this close to the camera plane (metres) is treated as behind the camera: projecting it
# would divide by ~0.
MIN_PROJECTION_DEPTH = 1e-6
# Instance ids are stored as uint16 PNGs on disk.
MAX_INSTANCE_ID = 65535


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (integer pixel-centre convention)."""

    fx: float
    fy: float
    cx: float
    cy: float


def as_intrinsics(intrinsics, field: str = "intrinsics") -> Intrinsics:
    """Accepts an object/mapping with fx, fy, cx, cy, a 3x3 K matrix, or a 4-sequence (fx, fy, cx, cy)."""
    if isinstance(intrinsics, Intrinsics):
        values = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    elif isinstance(intrinsics, dict):
        try:
            values = tuple(intrinsics[name] for name in ("fx", "fy", "cx", "cy"))
        except KeyError as error:
            raise ValueError(f"{field}: missing key {error.args[0]!r} (need fx, fy, cx, cy)") from None
    elif all(hasattr(intrinsics, name) for name in ("fx", "fy", "cx", "cy")):
        values = tuple(getattr(intrinsics, name) for name in ("fx", "fy", "cx", "cy"))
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
    """A finite rigid 4x4 camera-to-world matrix as float64 (rotation orthonormal to 1e-4)."""
    pose = np.asarray(T_wc, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{field}: expected a 4x4 matrix, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"{field}: contains non-finite values")
    if not np.allclose(pose[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"{field}: last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    rotation = pose[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4) or np.linalg.det(rotation) <= 0:
        raise ValueError(f"{field}: the 3x3 block is not a rotation")
    return pose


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


def backproject(depth: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] float64 of the valid-depth pixels, and their flat pixel indices (row-major)."""
    height, width = depth.shape
    flat = np.flatnonzero(depth.reshape(-1) > 0)
    v, u = np.divmod(flat, width)
    z = depth.reshape(-1)[flat].astype(np.float64)
    camera = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1
    )
    return camera @ T_wc[:3, :3].T + T_wc[:3, 3], flat


def project_to_pixels(points_world: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray, shape: tuple[int, int]):
    """Camera depth z [N], nearest pixel (u, v) int64 [N], and whether the point is in front and in the image."""
    rotation, translation = T_wc[:3, :3], T_wc[:3, 3]
    camera = (points_world - translation) @ rotation
    z = camera[:, 2]
    in_front = z > MIN_PROJECTION_DEPTH
    safe_z = np.where(in_front, z, 1.0)
    u = np.floor(intrinsics.fx * camera[:, 0] / safe_z + intrinsics.cx + 0.5)
    v = np.floor(intrinsics.fy * camera[:, 1] / safe_z + intrinsics.cy + 0.5)
    height, width = shape
    inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u = np.where(inside, u, 0).astype(np.int64)
    v = np.where(inside, v, 0).astype(np.int64)
    return z, u, v, inside


def count_mask_pixels(instance: np.ndarray, min_pixels: int) -> tuple[dict[int, int], np.ndarray]:
    """(pixels per instance id present, background excluded; sorted ids with >= min_pixels)."""
    histogram = np.bincount(instance.reshape(-1), minlength=1)
    present = np.flatnonzero(histogram)
    pixel_counts = {int(i): int(histogram[i]) for i in present if i != 0}
    counted = np.array(sorted(i for i, n in pixel_counts.items() if n >= min_pixels), dtype=np.int64)
    return pixel_counts, counted
