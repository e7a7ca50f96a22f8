"""What a recorder shows of each object: its box in the world, with id, class and library entry."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class ObjectBox:
    """One object's box, world frame."""

    instance_id: int
    class_name: str
    """'' when the dataset names no class."""
    center: np.ndarray
    """[3] box centre, world frame, metres."""
    half_sizes: np.ndarray
    """[3] half extents along the box axes, metres."""
    rotation: np.ndarray
    """[3, 3] world-from-box rotation (identity for objects started from scratch)."""
    prior_entry: str | None = None
    """Library entry the object was initialised from, if any."""

    @property
    def label(self) -> str:
        text = f"{self.instance_id} {self.class_name}".strip()
        return text + (f" <- {self.prior_entry}" if self.prior_entry else "")


def object_boxes(records, class_names: dict[int, str]) -> list[ObjectBox]:
    """Boxes of the mapper's object records (engine.objects.ObjectRecord: instance_id, lower/upper in
    the object frame, world -> object rotation/translation, prior_entry), sorted by id.

    `class_names`: instance id -> class name (engine.datasets.instance_names.instance_class_names).
    """
    boxes = []
    for record in sorted(records, key=lambda r: r.instance_id):
        rotation = np.asarray(record.rotation, np.float64)  # x_object = R x_world + t
        lower, upper = np.asarray(record.lower, np.float64), np.asarray(record.upper, np.float64)
        center_object = 0.5 * (lower + upper)
        center = rotation.T @ (center_object - np.asarray(record.translation, np.float64))
        boxes.append(ObjectBox(int(record.instance_id), class_names.get(int(record.instance_id), ""), center,
                               0.5 * (upper - lower), rotation.T.copy(), getattr(record, "prior_entry", None)))
    return boxes
