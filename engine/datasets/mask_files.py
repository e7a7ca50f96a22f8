"""Sequences whose frames are (colour, depth, instance mask) file triples, with class names from an
optional instances.json: the reading shared by the TUM and "folder" layouts."""
from __future__ import annotations

from pathlib import Path

from engine.datasets.images import read_depth, read_label, read_rgb
from engine.datasets.instance_names import InstanceNames
from engine.datasets.sequence import Sequence


class MaskFileSequence(Sequence):
    """Subclasses set `_files` (per frame position: {'rgb', 'depth', 'mask'} paths) and
    `_instance_names` (InstanceNames or None) before calling `Sequence.__init__`."""

    _files: list[dict[str, Path]]
    _instance_names: InstanceNames | None

    def _label_files(self, frame_id: int) -> tuple[Path, Path]:
        mask = self._files[frame_id]["mask"]
        return mask, self._instance_names.path if self._instance_names else mask

    def image_files(self, position: int):
        files, shape = self._files[self.frame_ids[position]], self.intrinsics.shape
        return [("colour", files["rgb"], shape), ("depth", files["depth"], shape), ("instance", files["mask"], shape)]

    def _read_images(self, position: int, frame_id: int):
        files, shape = self._files[frame_id], self.intrinsics.shape
        rgb = read_rgb(files["rgb"], frame_id, shape)
        depth = read_depth(files["depth"], frame_id, self.depth_scale, shape)
        instance = read_label(files["mask"], frame_id, "instance", shape)
        semantic = None
        if self._instance_names is not None:
            semantic = self._instance_names.semantic(instance, files["mask"], frame_id)
        return rgb, depth, instance, semantic
