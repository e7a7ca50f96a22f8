"""Hand-held-like camera paths: an orbit, or a random smooth walk that looks at objects.

Both are C2-smooth (uniform cubic B-splines through random control points), then shaken by a little
low-pass "hand" jitter in position and rotation. Poses are OpenCV camera-to-world (x right, y down,
z forward).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from kernels.common.camera import look_at
from scenes.layout import Box

KINDS = ("orbit", "walk")


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    kind: str = "walk"
    """'orbit' (circle around the objects) or 'walk' (random smooth walk through the room)."""
    speed: float = 0.3
    """Mean camera speed of the walk, metres per second."""
    height_range: tuple[float, float] = (1.05, 1.6)
    """Camera heights above the floor, metres."""
    orbit_revolutions: float = 1.0
    """Turns around the objects over the whole orbit sequence."""
    orbit_radius: float | None = None
    """Orbit radius, metres; None picks one from the object spread and the room size."""
    look_interval: float = 2.0
    """Seconds between the walk's successive look-at targets (objects)."""
    jitter_rotation_deg: float = 0.25
    """Standard deviation of the hand jitter rotation about each camera axis, degrees."""
    jitter_position: float = 0.003
    """Standard deviation of the hand jitter translation per axis, metres."""
    jitter_hz: float = 2.0
    """Typical frequency of the hand jitter, Hz."""
    clearance: float = 0.3
    """Minimum distance kept from walls and from objects taller than the camera path, metres."""
    max_turn_rate: float = 90.0
    """Fastest turn of the viewing direction, degrees per second (a target passing close by is followed
    no faster than a person would turn)."""


def bspline_at(control: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Uniform cubic B-spline of `control` [K, D] at parameters `s` in [0, K - 3]."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, len(control) - 3 - 1e-9)
    i = np.floor(s).astype(int)
    t = (s - i)[:, None]
    b0 = (1 - t) ** 3 / 6
    b1 = (3 * t ** 3 - 6 * t ** 2 + 4) / 6
    b2 = (-3 * t ** 3 + 3 * t ** 2 + 3 * t + 1) / 6
    b3 = t ** 3 / 6
    return b0 * control[i] + b1 * control[i + 1] + b2 * control[i + 2] + b3 * control[i + 3]


def smooth_noise(rng: np.random.Generator, count: int, dims: int, fps: float, hz: float) -> np.ndarray:
    """Unit-variance noise [count, dims] low-passed to about `hz` (Gaussian kernel)."""
    sigma = max(fps / (2 * math.pi * hz), 0.5)
    half = int(math.ceil(4 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    kernel /= np.sqrt((kernel ** 2).sum())
    white = rng.standard_normal((count + 2 * half, dims))
    return np.stack([np.convolve(white[:, d], kernel, mode="valid") for d in range(dims)], axis=1)


def rotation_vector_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(rotvec)
    if angle < 1e-15:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@dataclasses.dataclass(frozen=True)
class SceneExtent:
    """What a camera path needs to know about a scene."""

    room_size: tuple[float, float]
    """Room interior x, y extent, metres (centred at the origin)."""
    boxes: tuple[Box, ...]
    """Object boxes (world), for keeping the camera out of objects."""
    targets: np.ndarray
    """[M, 3] points the walk looks at in turn (every object's centre), world."""
    focus: np.ndarray
    """[F, 3] the objects the paths circle around (tabletop objects, or all when there are none), world."""


def make_trajectory(extent: SceneExtent, frames: int, fps: float, config: TrajectoryConfig,
                    rng: np.random.Generator) -> np.ndarray:
    """[frames, 4, 4] OpenCV camera-to-world poses."""
    if config.kind not in KINDS:
        raise ValueError(f"unknown trajectory kind {config.kind!r} (use one of {', '.join(KINDS)})")
    if frames < 1 or fps <= 0:
        raise ValueError(f"need frames >= 1 and fps > 0, got frames={frames}, fps={fps}")
    last_problem = ""
    for _ in range(50):
        if config.kind == "orbit":
            positions, targets = _orbit(extent, frames, fps, config, rng)
        else:
            positions, targets = _walk(extent, frames, fps, config, rng)
        positions = positions + config.jitter_position * smooth_noise(rng, frames, 3, fps, config.jitter_hz)
        problem = _collision(extent, positions, config.clearance / 2)
        if problem is None:
            break
        last_problem = problem
    else:
        raise RuntimeError(f"no collision-free {config.kind} camera path found: {last_problem}")
    jitter = np.radians(config.jitter_rotation_deg) * smooth_noise(rng, frames, 3, fps, config.jitter_hz)
    forward = rate_limited_directions(targets - positions, math.radians(config.max_turn_rate) / fps)
    poses = np.empty((frames, 4, 4))
    for i in range(frames):
        T = look_at(positions[i], positions[i] + forward[i])
        T[:3, :3] = T[:3, :3] @ rotation_vector_to_matrix(jitter[i])
        poses[i] = T
    return poses


MAX_PITCH_DOWN_DEG = 65.0
"""Steepest downward view; a hand-held camera rarely looks straight down (and a look-at frame spins there)."""
MAX_PITCH_UP_DEG = 30.0


def rate_limited_directions(directions: np.ndarray, max_step: float) -> np.ndarray:
    """Unit viewing directions following `directions` in yaw and pitch, each turning at most `max_step`
    radians per frame, pitch clamped to [-MAX_PITCH_DOWN_DEG, MAX_PITCH_UP_DEG]."""
    yaw = np.arctan2(directions[:, 1], directions[:, 0])
    pitch = np.clip(np.arctan2(directions[:, 2], np.linalg.norm(directions[:, :2], axis=1)),
                    -math.radians(MAX_PITCH_DOWN_DEG), math.radians(MAX_PITCH_UP_DEG))
    out_yaw, out_pitch = np.empty_like(yaw), np.empty_like(pitch)
    out_yaw[0], out_pitch[0] = yaw[0], pitch[0]
    for i in range(1, len(yaw)):
        turn = (yaw[i] - out_yaw[i - 1] + math.pi) % (2 * math.pi) - math.pi
        out_yaw[i] = out_yaw[i - 1] + np.clip(turn, -max_step, max_step)
        out_pitch[i] = out_pitch[i - 1] + np.clip(pitch[i] - out_pitch[i - 1], -max_step, max_step)
    return np.stack([np.cos(out_pitch) * np.cos(out_yaw), np.cos(out_pitch) * np.sin(out_yaw), np.sin(out_pitch)], axis=1)


def _focus(extent: SceneExtent) -> tuple[np.ndarray, float]:
    centre = extent.focus.mean(axis=0)
    spread = float(np.max(np.linalg.norm(extent.focus[:, :2] - centre[:2], axis=1)))
    return centre, spread


def _orbit(extent, frames, fps, config, rng):
    centre, spread = _focus(extent)
    half = np.array(extent.room_size) / 2
    limit = float(np.min(half - np.abs(centre[:2]))) - config.clearance  # circle must stay inside the walls
    if limit < 0.6:  # objects crowd a wall: circle the room centre instead
        centre = np.array([0.0, 0.0, centre[2]])
        limit = float(np.min(half)) - config.clearance
    radius = min(config.orbit_radius or max(spread + 1.0, 1.2), limit)
    start = rng.uniform(0, 2 * math.pi)
    angles = start + np.linspace(0.0, 2 * math.pi * config.orbit_revolutions, frames, endpoint=False)
    h0, h1 = config.height_range
    height = (h0 + h1) / 2 + (h1 - h0) / 2 * np.sin(2 * angles + rng.uniform(0, 2 * math.pi))
    positions = np.stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles), height], axis=1)
    positions[:, 2] = _lift_over_objects(extent, positions, config.clearance, window=max(2, int(fps)))
    wander = 0.05 * smooth_noise(rng, frames, 3, fps, 0.3)
    targets = np.broadcast_to(centre, (frames, 3)) + wander
    return positions, targets


def _walk(extent, frames, fps, config, rng):
    control_dt = 1.0
    times = np.arange(frames) / fps
    count = int(math.floor(times[-1] / control_dt)) + 4
    half = np.array(extent.room_size) / 2 - config.clearance
    centre, spread = _focus(extent)
    # stay in a ring around the objects: close enough that single objects fill the view and others
    # leave it, far enough to see several at once
    ring = (0.35 + 0.3 * spread, 0.9 + spread)
    h0, h1 = config.height_range

    def allowed(point: np.ndarray) -> bool:
        distance = np.linalg.norm(point[:2] - centre[:2])
        return bool(np.all(np.abs(point[:2]) <= half) and ring[0] <= distance <= ring[1]
                    and _point_free(extent, point, config.clearance))

    position = None
    for _ in range(500):
        angle, distance = rng.uniform(0, 2 * math.pi), rng.uniform(*ring)
        candidate = np.array([centre[0] + distance * math.cos(angle), centre[1] + distance * math.sin(angle),
                              rng.uniform(h0, h1)])
        if allowed(candidate):
            position = candidate
            break
    if position is None:  # ring entirely blocked (tiny room): anywhere free
        position = np.array([0.0, 0.0, h1])
        allowed = lambda point: bool(np.all(np.abs(point[:2]) <= half) and _point_free(extent, point, config.clearance))  # noqa: E731
    heading = math.atan2(centre[1] - position[1], centre[0] - position[0]) + math.pi / 2 * rng.choice([-1, 1])
    control = [position]
    for _ in range(count - 1):
        for attempt in range(60):
            turn = rng.normal(0.0, math.radians(35.0 + 5.0 * attempt))
            step = config.speed * control_dt * rng.uniform(0.6, 1.4)
            candidate_heading = heading + turn
            candidate = control[-1] + [step * math.cos(candidate_heading), step * math.sin(candidate_heading), 0.0]
            candidate[2] = np.clip(control[-1][2] + rng.normal(0.0, 0.1), h0, h1)
            if allowed(candidate):
                heading = candidate_heading
                control.append(candidate)
                break
        else:
            control.append(control[-1].copy())
    positions = bspline_at(np.array(control), times / control_dt)

    look_count = int(math.floor(times[-1] / config.look_interval)) + 4
    look_times = np.arange(look_count) * config.look_interval
    look_points = []
    for here in bspline_at(np.array(control), look_times / control_dt):
        distance = np.linalg.norm(extent.targets - here, axis=1)
        horizontal = np.linalg.norm(extent.targets[:, :2] - here[:2], axis=1)
        weights = np.exp(-0.5 * ((distance - 0.9) / 0.6) ** 2) * (horizontal > 0.5) + 1e-9
        pick = rng.choice(len(extent.targets), p=weights / weights.sum())
        look_points.append(extent.targets[pick])
    targets = bspline_at(np.array(look_points), times / config.look_interval)
    return positions, targets


def _lift_over_objects(extent: SceneExtent, positions: np.ndarray, clearance: float, window: int) -> np.ndarray:
    """Camera heights raised smoothly (over +-window frames) to pass `clearance` above objects in the way."""
    needed = positions[:, 2].copy()
    for i, point in enumerate(positions):
        for box in extent.boxes:
            local = (point[:2] - box.centre) @ np.array([[math.cos(box.yaw), -math.sin(box.yaw)],
                                                         [math.sin(box.yaw), math.cos(box.yaw)]])
            if np.all(np.abs(local) <= box.half + clearance):
                needed[i] = max(needed[i], box.z_range[1] + clearance + 0.05)
    if np.all(needed == positions[:, 2]):
        return needed
    padded = np.pad(needed, window, mode="edge")
    running_max = np.array([padded[i:i + 2 * window + 1].max() for i in range(len(needed))])
    kernel = np.exp(-0.5 * (np.arange(-window, window + 1) / (window / 3)) ** 2)
    kernel /= kernel.sum()
    # every average over +-window of the running max still covers each frame's own need
    return np.convolve(np.pad(running_max, window, mode="edge"), kernel, mode="valid")


def _point_free(extent: SceneExtent, point: np.ndarray, clearance: float) -> bool:
    for box in extent.boxes:
        if point[2] > box.z_range[1] + clearance:
            continue
        local = (point[:2] - box.centre) @ np.array([[math.cos(box.yaw), -math.sin(box.yaw)],
                                                     [math.sin(box.yaw), math.cos(box.yaw)]])
        if np.all(np.abs(local) <= box.half + clearance):
            return False
    return True


def _collision(extent: SceneExtent, positions: np.ndarray, clearance: float) -> str | None:
    half = np.array(extent.room_size) / 2 - clearance
    outside = np.any(np.abs(positions[:, :2]) > half, axis=1)
    if outside.any():
        return f"frame {int(np.argmax(outside))} leaves the room"
    for i in range(0, len(positions), max(1, len(positions) // 200)):
        if not _point_free(extent, positions[i], clearance):
            return f"frame {i} is inside an object"
    return None
