"""Pinhole camera geometry in the project's one convention, numpy float64 (docs/conventions.md).

OpenCV axes (x right, y down, z forward); poses are camera-to-world `T_wc`; depth is planar z in
metres with 0 = invalid; pixel centres sit at integer coordinates, so pixel (u, v) looks along
((u - cx) / fx, (v - cy) / fy, 1) in the camera frame and a camera-frame point projects to the
nearest pixel floor(u + 0.5). MuJoCo cameras look along -z with y up (`CV_TO_MJ`). These functions
are what readers, evaluation and the scene generator use directly, and the reference the Warp and
Taichi kernels are checked against.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

RIGID_TOLERANCE = 1e-4
"""Largest |R^T R - I| entry (and |det R - 1|) accepted as a rotation; poses stored as float32
text (ScanNet writes 6 decimals) sit around 1e-6, a scaled or sheared matrix far above."""
MIN_PROJECTION_DEPTH = 1e-6
"""A point this close to the camera plane (metres) counts as behind the camera when projected to a
pixel: projecting it would divide by ~0."""
DEPTH_PNG_SCALE = 1000.0
"""Depth PNG value per metre in the priormap layout: uint16 millimetres, 0 = invalid."""
CV_TO_MJ = np.diag([1.0, -1.0, -1.0])
"""R_mj = R_cv @ CV_TO_MJ: MuJoCo cameras look along -z with y up, OpenCV along +z with y down."""


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (integer pixel centres) of an image of `width` x `height` pixels.

    The image size is optional only for kernel inputs, whose images carry it (`as_intrinsics`);
    everything that needs it (`shape`, `scaled`, frames, renders) refuses intrinsics without one.
    """

    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point x, pixels (pixel centres at integers: 319.5 is the middle of 640 columns)."""
    cy: float
    """Principal point y, pixels."""
    width: int | None = None
    """Image width, pixels."""
    height: int | None = None
    """Image height, pixels."""

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                    or not np.isfinite(value):
                raise ValueError(f"intrinsics {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics fx, fy must be positive, got fx={self.fx}, fy={self.fy}")
        if (self.width is None) != (self.height is None):
            raise ValueError(f"intrinsics need both width and height or neither, got width={self.width!r}, "
                             f"height={self.height!r}")
        if self.width is None:
            return
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer, float)) \
                    or float(value) != int(value) or int(value) <= 0:
                raise ValueError(f"intrinsics {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        """From a 3x3 (or the top-left of a 4x4) camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape not in ((3, 3), (4, 4)):
            raise ValueError(f"camera matrix must be 3x3 or 4x4, got shape {K.shape}")
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width): the numpy shape of an image taken with these intrinsics."""
        if self.width is None:
            raise ValueError(f"intrinsics {self.fx, self.fy, self.cx, self.cy} carry no image size (width, height)")
        return (self.height, self.width)

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the same camera with the image resized by `factor` (0.5 = half size).

        Pixel edges scale, pixel centres do not: a centre at u maps to (u + 0.5) * factor - 0.5.
        The new size is rounded to whole pixels; use factors that divide the size exactly.
        """
        if not np.isfinite(factor) or factor <= 0:
            raise ValueError(f"scale factor must be positive and finite, got {factor!r}")
        height, width = self.shape
        return Intrinsics(fx=self.fx * factor, fy=self.fy * factor,
                          cx=(self.cx + 0.5) * factor - 0.5, cy=(self.cy + 0.5) * factor - 0.5,
                          width=max(1, round(width * factor)), height=max(1, round(height * factor)))


def mujoco_intrinsics(width: int, height: int, fovy_deg: float) -> Intrinsics:
    """Intrinsics of a MuJoCo camera with vertical field of view `fovy_deg` (degrees): square pixels,
    fx = fy = (H / 2) / tan(fovy / 2), principal point at the image centre (W/2 - 0.5, H/2 - 0.5)."""
    focal = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return Intrinsics(fx=focal, fy=focal, cx=width / 2 - 0.5, cy=height / 2 - 0.5, width=width, height=height)


def mujoco_camera_from_opencv(T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, 3x3 MuJoCo camera rotation) of an OpenCV camera-to-world pose."""
    return T_wc[:3, 3].copy(), T_wc[:3, :3] @ CV_TO_MJ


def opencv_from_mujoco_camera(position: np.ndarray, R_mj: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world pose of a MuJoCo camera at `position` with rotation `R_mj` (3x3 or 9 values)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R_mj).reshape(3, 3) @ CV_TO_MJ
    T[:3, 3] = position
    return T


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """`T` with its rotation block replaced by the nearest rotation (poses that went through float32
    or a product of several poses drift off orthonormal; check_rigid would reject them)."""
    u, _, vt = np.linalg.svd(np.asarray(T, np.float64)[:3, :3])
    out = np.array(T, np.float64)
    out[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def check_rigid(T: np.ndarray, what: str) -> np.ndarray:
    """Return `T` as float64 [4, 4] if it is a rigid transform; else raise ValueError naming `what`.

    Rigid: finite, rotation block orthonormal within RIGID_TOLERANCE with determinant +1
    (no reflection), last row exactly (0, 0, 0, 1).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: pose has non-finite entries (NaN or inf):\n{T}")
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{what}: last row of the pose must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    orthonormality = float(np.abs(R.T @ R - np.eye(3)).max())
    if orthonormality > RIGID_TOLERANCE:
        raise ValueError(f"{what}: rotation block is not orthonormal (max |R^T R - I| = "
                         f"{orthonormality:.3g} > {RIGID_TOLERANCE}); poses must be rigid, unscaled")
    determinant = float(np.linalg.det(R))
    if abs(determinant - 1.0) > RIGID_TOLERANCE:
        raise ValueError(f"{what}: rotation determinant is {determinant:.6f}, not +1 (a reflection)")
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) of a camera at `eye` looking at `target` with `up` roughly up
    (no roll: the image's x axis is horizontal in the plane normal to `up`)."""
    eye, target, up = (np.asarray(x, np.float64) for x in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking along `up`: any right vector will do (world x looking down z)
        right = np.cross(forward, [0.0, 1.0, 0.0] if abs(forward[1]) < 0.9 else [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward], axis=1)
    T[:3, 3] = eye
    return T


def camera_rays(intrinsics: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame directions ((u - cx) / fx, (v - cy) / fy, 1) through pixel coordinates (u, v): [N, 3].

    z = 1, so a ray scaled by planar depth z is the surface point."""
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if u.shape != v.shape:
        raise ValueError(f"u and v must have the same number of entries, got {u.size} and {v.size}")
    return np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                     np.ones_like(u)], axis=-1)


def image_rays(intrinsics: Intrinsics, height: int, width: int) -> np.ndarray:
    """`camera_rays` of every pixel of a height x width image: [H, W, 3]."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return camera_rays(intrinsics, u, v).reshape(height, width, 3)


def backproject_with_pixels(depth: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray | None = None,
                            mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(points [N, 3] float64, their flat row-major pixel indices [N]) of the valid pixels of a planar
    depth image [H, W] in metres.

    Valid: depth finite and > 0, and `mask` true where given. Camera frame when `T_wc` is None,
    else world frame. Intrinsics without an image size take the depth image's.
    """
    depth = np.asarray(depth)
    if intrinsics.width is not None and depth.shape != intrinsics.shape:
        raise ValueError(f"depth has shape {depth.shape}, intrinsics expect {intrinsics.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth.shape:
            raise ValueError(f"mask has shape {mask.shape}, depth has {depth.shape}")
        valid &= mask.astype(bool)
    flat = np.flatnonzero(valid.reshape(-1))
    v, u = np.divmod(flat, depth.shape[1])
    points = camera_rays(intrinsics, u, v) * depth.reshape(-1)[flat].astype(np.float64)[:, None]
    if T_wc is None:
        return points, flat
    T_wc = check_rigid(T_wc, "T_wc")
    return points @ T_wc[:3, :3].T + T_wc[:3, 3], flat


def backproject(depth: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray | None = None,
                mask: np.ndarray | None = None) -> np.ndarray:
    """3D points [N, 3] (float64) of the valid pixels of a planar depth image [H, W] in metres.

    Points come in row-major pixel order, so `image[valid]` with the same `valid` lines up with
    them (see `backproject_with_pixels`, which also returns the pixel indices).
    """
    return backproject_with_pixels(depth, intrinsics, T_wc, mask)[0]


def project(points_world: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points [N, 3] into the camera: (uv [N, 2] pixels, z [N] planar depth, metres).

    uv is NaN where z <= 0 (behind or on the camera plane); points outside the image keep their
    coordinates, so callers test bounds themselves.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    if points_world.ndim != 2 or points_world.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {points_world.shape}")
    T_wc = check_rigid(T_wc, "T_wc")
    R_wc, t_wc = T_wc[:3, :3], T_wc[:3, 3]
    points_camera = (points_world - t_wc) @ R_wc  # R_wc^T (p - t), row-wise
    z = points_camera[:, 2]
    uv = np.full((points_world.shape[0], 2), np.nan)
    in_front = z > 0
    uv[in_front, 0] = intrinsics.fx * points_camera[in_front, 0] / z[in_front] + intrinsics.cx
    uv[in_front, 1] = intrinsics.fy * points_camera[in_front, 1] / z[in_front] + intrinsics.cy
    return uv, z


def project_to_pixels(points_world: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray, shape: tuple[int, int]):
    """Nearest-pixel projection: (z [N] planar depth, u [N], v [N] int64 pixel, inside [N] bool).

    inside: z > MIN_PROJECTION_DEPTH and pixel (u, v) = floor(projection + 0.5) lies in the image
    of `shape` (height, width); u, v are 0 where not inside.
    """
    uv, z = project(points_world, intrinsics, T_wc)
    in_front = z > MIN_PROJECTION_DEPTH
    with np.errstate(invalid="ignore"):
        u = np.floor(uv[:, 0] + 0.5)
        v = np.floor(uv[:, 1] + 0.5)
        height, width = shape
        inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u = np.where(inside, u, 0).astype(np.int64)
    v = np.where(inside, v, 0).astype(np.int64)
    return z, u, v, inside


def pixel_rays(intrinsics: Intrinsics, T_wc: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame rays through pixels (u, v): (origins [N, 3], directions [N, 3]), float64.

    Directions are R_wc @ ((u - cx)/fx, (v - cy)/fy, 1), deliberately not unit length: the ray
    parameter t then equals planar depth z, so origin + depth * direction is the surface point.
    """
    T_wc = check_rigid(T_wc, "T_wc")
    directions = camera_rays(intrinsics, u, v) @ T_wc[:3, :3].T
    origins = np.broadcast_to(T_wc[:3, 3], directions.shape).copy()
    return origins, directions


def resample_to_intrinsics(image: np.ndarray, source: Intrinsics, target: Intrinsics, *,
                           nearest: bool = False) -> np.ndarray:
    """Resample an image taken with `source` intrinsics to what `target` intrinsics would see.

    Both cameras must share optical centre and orientation (a registered colour/depth pair), so
    target pixel u sees source pixel cx_s + (fx_s / fx_t) (u - cx_t), and likewise in v. Bilinear
    (float32 out) or nearest (dtype kept, for label images); coordinates past the source image
    clamp to its border pixels.
    """
    image = np.asarray(image)
    if image.shape[:2] != source.shape:
        raise ValueError(f"image has shape {image.shape[:2]}, source intrinsics expect {source.shape}")

    def source_coordinates(size: int, f_s: float, c_s: float, f_t: float, c_t: float, count: int) -> np.ndarray:
        return np.clip(c_s + (f_s / f_t) * (np.arange(count, dtype=np.float64) - c_t), 0.0, size - 1.0)

    columns = source_coordinates(source.width, source.fx, source.cx, target.fx, target.cx, target.width)
    rows = source_coordinates(source.height, source.fy, source.cy, target.fy, target.cy, target.height)
    if nearest:
        return image[np.floor(rows + 0.5).astype(np.int64)][:, np.floor(columns + 0.5).astype(np.int64)]
    row0 = np.floor(rows).astype(np.int64)
    col0 = np.floor(columns).astype(np.int64)
    row1 = np.minimum(row0 + 1, source.height - 1)
    col1 = np.minimum(col0 + 1, source.width - 1)
    row_weight = (rows - row0).astype(np.float32).reshape((-1, 1) + (1,) * (image.ndim - 2))
    col_weight = (columns - col0).astype(np.float32).reshape((1, -1) + (1,) * (image.ndim - 2))
    values = image.astype(np.float32)
    by_rows = values[row0] * (1 - row_weight) + values[row1] * row_weight
    return by_rows[:, col0] * (1 - col_weight) + by_rows[:, col1] * col_weight
