"""The vMAP Replica layout, with (layout 'priormap') or without (layout 'replica') our scene.json.

    <sequence>/rgb/rgb_<i>.png                               8-bit RGB (RGBA: alpha dropped)
    <sequence>/depth/depth_<i>.png                           uint16, metres x depth_scale (vMAP: 1000)
    <sequence>/semantic_instance/semantic_instance_<i>.png   8/16-bit instance ids, 0 = background
    <sequence>/semantic_class/semantic_class_<i>.png         8/16-bit class ids (optional)
    <sequence>/traj_w_c.txt                                  line i: row-major 4x4 T_wc of frame i
    <sequence>/scene.json                                    'priormap' layout only (scene_json.py)

i runs 0..N-1 without zero padding, the same N everywhere, and depth/ holds nothing else
(vMAP counts its files). This is what vMAP's `Replica` dataset class reads.
"""
from __future__ import annotations

import os
from pathlib import Path

from engine.datasets.errors import DatasetError
from engine.datasets.images import read_depth, read_label, read_rgb
from engine.datasets.intrinsics_spec import IntrinsicsSpec, find_intrinsics, parse_intrinsics
from engine.datasets.numbering import check_contiguous, check_same_frames, numbered_files
from engine.datasets.poses import read_trajectory
from engine.datasets.scene_json import read_scene_json
from engine.datasets.sequence import Sequence

SCENE_JSON = "scene.json"
TRAJECTORY = "traj_w_c.txt"
RGB = ("rgb", "rgb_", ".png")
DEPTH = ("depth", "depth_", ".png")
INSTANCE = ("semantic_instance", "semantic_instance_", ".png")
SEMANTIC = ("semantic_class", "semantic_class_", ".png")

VMAP_DEPTH_SCALE = 1000.0
"""vMAP's Replica config (trainer.scale, its png_depth_scale): depth PNGs in millimetres."""
REPLICA_BACKGROUND_CLASSES = frozenset({5, 12, 30, 31, 40, 60, 79, 92, 93, 95, 97, 98})
"""Replica class ids vMAP's dataset.py treats as background (beam, blinds, curtain, ceiling,
floor, pillar, switch, vent, wall, wall-plug, window, rug)."""


class ReplicaSequence(Sequence):
    """A vMAP Replica-layout sequence; reads scene.json when present unless `scene_json=False`."""

    def __init__(self, path: str | os.PathLike, *, intrinsics: IntrinsicsSpec | None = None,
                 depth_scale: float | None = None, background_classes: set[int] | None = None,
                 scene_json: bool = True):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(path, None, "sequence folder not found")
        scene_file = path / SCENE_JSON
        metadata = read_scene_json(scene_file) if scene_json and scene_file.is_file() else None
        if metadata is not None:
            for name, value in (("intrinsics", intrinsics), ("depth_scale", depth_scale)):
                if value is not None:
                    raise DatasetError(scene_file, None, f"{name}= was given but scene.json defines it; "
                                                         "open with layout='replica' to ignore scene.json")
            self.layout = "priormap"
            camera, depth_scale = metadata.intrinsics, metadata.depth_scale
        else:
            self.layout = "replica"
            camera, file_depth_scale = parse_intrinsics(intrinsics, path) if intrinsics is not None \
                else find_intrinsics(path)
            depth_scale = next(scale for scale in (depth_scale, file_depth_scale, VMAP_DEPTH_SCALE)
                               if scale is not None)

        self._files = {
            "rgb": numbered_files(path / RGB[0], *RGB[1:]),
            "depth": numbered_files(path / DEPTH[0], *DEPTH[1:], only_frames=True),
            "instance": numbered_files(path / INSTANCE[0], *INSTANCE[1:]),
        }
        folders = {"rgb": RGB, "depth": DEPTH, "instance": INSTANCE}
        if (path / SEMANTIC[0]).is_dir():
            self._files["semantic"] = numbered_files(path / SEMANTIC[0], *SEMANTIC[1:])
            folders["semantic"] = SEMANTIC
        sources = {f"{folders[key][0]}/": check_contiguous(files, path / folders[key][0], *folders[key][1:])
                   for key, files in self._files.items()}
        poses = read_trajectory(path / TRAJECTORY)
        sources[TRAJECTORY] = list(range(len(poses)))
        frames = check_same_frames(sources, path)
        if metadata is not None and metadata.num_frames != len(frames):
            raise DatasetError(scene_file, None, f"field 'num_frames' says {metadata.num_frames} but the "
                                                 f"folders hold {len(frames)} frames")
        if background_classes is None:
            background_classes = metadata.background_classes if metadata else set(REPLICA_BACKGROUND_CLASSES)
        super().__init__(path=path, intrinsics=camera, poses=poses, frame_ids=frames, depth_scale=depth_scale,
                         class_names=metadata.class_names if metadata else None,
                         background_classes=background_classes,
                         objects=metadata.objects if metadata else None,
                         fps=metadata.fps if metadata else None)
        self.scene_mesh = metadata.scene_mesh if metadata else None
        """Absolute path of the GT scene mesh from scene.json, or None."""
        self.generator = metadata.generator if metadata else {}
        """scene.json's free-form generator settings ({} without scene.json)."""

    def _label_files(self, frame_id: int) -> tuple[Path, Path]:
        return self._files["instance"][frame_id], self._files["semantic"][frame_id]

    def image_files(self, position: int):
        frame_id, shape = self.frame_ids[position], self.intrinsics.shape
        kinds = (("rgb", "colour"), ("depth", "depth"), ("instance", "instance"), ("semantic", "class"))
        return [(kind, self._files[key][frame_id], shape) for key, kind in kinds if key in self._files]

    def _read_images(self, position: int, frame_id: int):
        shape = self.intrinsics.shape
        rgb = read_rgb(self._files["rgb"][frame_id], frame_id, shape)
        depth = read_depth(self._files["depth"][frame_id], frame_id, self.depth_scale, shape)
        instance = read_label(self._files["instance"][frame_id], frame_id, "instance", shape)
        semantic = None
        if "semantic" in self._files:
            semantic = read_label(self._files["semantic"][frame_id], frame_id, "class", shape)
        return rgb, depth, instance, semantic
