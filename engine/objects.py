"""Object records and the object frame: box -> similarity transform world -> unit grid cube."""
import dataclasses

import numpy as np


@dataclasses.dataclass
class ObjectRecord:
    """What the mapper knows of one object besides its model parameters."""

    instance_id: int
    slot: int
    """Row of the object's parameters in the batched model arrays of its size class."""
    created_frame: int
    lower: np.ndarray
    """Box minimum in the object frame, metres."""
    upper: np.ndarray
    """Box maximum in the object frame, metres."""
    rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    """World -> object rotation (identity for objects started from scratch)."""
    translation: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    """World -> object translation."""
    last_seen_frame: int = -1
    growths: int = 0
    trained_steps: int = 0
    """Optimisation steps the model took part in (not paused)."""
    paused: bool = False
    loss_history: list = dataclasses.field(default_factory=list)
    """Total loss of the last few frames (for pausing converged objects)."""
    prior_entry: str | None = None
    """Library entry the object was initialised from (None: from scratch)."""
    prior_lower: np.ndarray | None = None
    """Box minimum of that entry, object frame: the box never shrinks inside the prior's extent."""
    prior_upper: np.ndarray | None = None
    """Box maximum of that entry, object frame."""
    size_class: int = 0
    """Size class of the object's grids (engine.size_classes; 0 = the smallest grids)."""

    def world_to_cube(self) -> np.ndarray:
        return cube_transform(self.lower, self.upper, self.rotation, self.translation)

    def box_with_prior(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """The box covering (lower, upper) and, for an initialised object, its library entry's box."""
        lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        if self.prior_lower is None:
            return lower, upper
        return np.minimum(lower, self.prior_lower), np.maximum(upper, self.prior_upper)

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        for key in _ARRAY_FIELDS:
            if out[key] is not None:
                out[key] = np.asarray(out[key]).tolist()
        return out

    @classmethod
    def from_json(cls, data: dict) -> "ObjectRecord":
        data = dict(data)
        for key in _ARRAY_FIELDS:
            if data.get(key) is not None:
                data[key] = np.asarray(data[key], np.float64)
        return cls(**data)


_ARRAY_FIELDS = ("lower", "upper", "rotation", "translation", "prior_lower", "prior_upper")


def cube_transform(lower, upper, rotation=None, translation=None) -> np.ndarray:
    """3x4 similarity [A | b] mapping the box's bounding cube to [0, 1]^3.

    The cube has the box's longest side and the box's centre, so grid cells stay cubic (a
    similarity; docs/conventions.md) and rotated library objects compose with it cleanly.
    x_cube = (R x_world + t - corner) / side.
    """
    lower = np.asarray(lower, np.float64)
    upper = np.asarray(upper, np.float64)
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    translation = np.zeros(3) if translation is None else np.asarray(translation, np.float64)
    side = float(np.max(upper - lower))
    if not np.isfinite(side) or side <= 0:
        raise ValueError(f"degenerate box lower={lower} upper={upper}")
    corner = 0.5 * (lower + upper) - 0.5 * side
    transform = np.zeros((3, 4))
    transform[:, :3] = rotation / side
    transform[:, 3] = (translation - corner) / side
    return transform


def box_corners(lower, upper) -> np.ndarray:
    """The 8 corners [8, 3] (float64) of the axis-aligned box [lower, upper]."""
    return np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1])
                     for z in (lower[2], upper[2])], np.float64)


def box_in_cube(object_to_cube: np.ndarray, lower, upper) -> np.ndarray:
    """(lower xyz, upper xyz) [6] of the object-frame box [lower, upper] in the cube coordinates of
    the 3x4 object -> cube map (the bounds of its 8 mapped corners, clipped to the unit cube): the
    part of the cube that render_image should sample."""
    object_to_cube = np.asarray(object_to_cube, np.float64)
    mapped = box_corners(lower, upper) @ object_to_cube[:, :3].T + object_to_cube[:, 3]
    return np.concatenate([np.clip(mapped.min(axis=0), 0.0, 1.0), np.clip(mapped.max(axis=0), 0.0, 1.0)])


def cube_to_world(world_to_cube: np.ndarray) -> np.ndarray:
    """4x4 inverse of a 3x4 world -> cube map."""
    full = np.eye(4)
    full[:3] = world_to_cube
    return np.linalg.inv(full)
