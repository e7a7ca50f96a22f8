"""`instances.json`: the class name of each instance id, for layouts whose masks carry ids only.

    {"1": "mug", "2": "chair", "7": "mug"}

Segmenters that label instances (Mask R-CNN, SAM + a classifier, Grounded-SAM, ...) know each
instance's class; this file hands it to the engine. Class ids are given to the distinct names in
sorted order from 1 (so `Sequence.class_names` is {1: "chair", 2: "mug"} above) and every frame's
class image is derived from its instance image. Every id > 0 in the masks must be listed.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from engine.datasets.errors import DatasetError

INSTANCES_JSON = "instances.json"


class InstanceNames:
    """instance id -> class, read from an instances.json file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            data = json.loads(self.path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise DatasetError(self.path, None, f"cannot parse JSON ({type(error).__name__}: {error})") from error
        if not isinstance(data, dict) or not data:
            raise DatasetError(self.path, None, 'must be a non-empty object {"<instance id>": "<class name>", ...}')
        names: dict[int, str] = {}
        for key, name in data.items():
            if not key.isdigit() or int(key) <= 0 or int(key) > np.iinfo(np.uint16).max:
                raise DatasetError(self.path, None, f"key {key!r} is not an instance id (an integer 1..65535; "
                                                    "0 is the background)")
            if not isinstance(name, str) or not name.strip():
                raise DatasetError(self.path, None, f"instance {key}: class name must be a non-empty string, "
                                                    f"got {name!r}")
            names[int(key)] = name.strip()
        self.class_names: dict[int, str] = {class_id: name for class_id, name in
                                            enumerate(sorted(set(names.values())), start=1)}
        """Class id -> name (ids 1.. in sorted name order)."""
        class_of_name = {name: class_id for class_id, name in self.class_names.items()}
        self.instance_classes: dict[int, int] = {instance: class_of_name[name] for instance, name in names.items()}
        """Instance id -> class id."""
        self._table = np.zeros(max(names) + 1, np.int32)
        self._table[list(self.instance_classes)] = list(self.instance_classes.values())
        self._listed = np.zeros(len(self._table), bool)
        self._listed[0] = True
        self._listed[list(names)] = True

    @classmethod
    def find(cls, folder: Path) -> "InstanceNames | None":
        """The instances.json of a sequence folder, or None without one."""
        path = Path(folder) / INSTANCES_JSON
        return cls(path) if path.is_file() else None

    def semantic(self, instance: np.ndarray, mask_file: Path, frame: int) -> np.ndarray:
        """int32 class image of an instance image (0 where the instance is 0)."""
        ids = np.unique(instance)
        unlisted = [int(i) for i in ids if i >= len(self._listed) or not self._listed[i]]
        if unlisted:
            raise DatasetError(mask_file, frame, f"instance id(s) {unlisted} are not listed in {self.path}; "
                                                 "every id > 0 in the masks needs a class name there")
        return self._table[instance]


def instance_class_names(sequence) -> dict[int, str]:
    """Instance id -> class name of every instance the sequence knows so far (scene.json objects,
    instances.json, and the class images of the frames read); ids without a named class are left out."""
    return {instance: sequence.class_names[class_id] for instance, class_id in sequence.instance_classes.items()
            if class_id in sequence.class_names}
