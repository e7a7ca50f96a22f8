"""`Sequence`: the interface every dataset layout implements, and the instance/class bookkeeping."""
from __future__ import annotations

import abc
import dataclasses
from pathlib import Path
from typing import Iterator

import numpy as np

from engine.datasets.errors import DatasetError
from engine.datasets.frame import Frame
from kernels.common.camera import Intrinsics


@dataclasses.dataclass(frozen=True)
class ObjectInfo:
    """One object of a scene.json `objects` list (ground truth written by the generator)."""

    instance_id: int
    """Instance id of the object in the instance images (> 0)."""
    class_id: int
    """Class id (a key of `Sequence.class_names`)."""
    category: str
    """Category name, e.g. 'mug'."""
    name: str
    """Asset name, unique in the scene, e.g. 'mug_0413'."""
    mesh: Path
    """Absolute path of the GT mesh in world coordinates (not checked to exist until `validate()`)."""
    canonical_mesh: Path | None
    """Absolute path of the GT mesh in the object's own frame, or None. The scene generator writes it
    textured (`obj_<id>.obj` + `.mtl` + `.png`: one UV per vertex), as library building needs."""
    T_world_object: np.ndarray
    """float64 [4, 4] rigid object-to-world pose (canonical mesh -> world mesh)."""
    moved: bool
    """True when the object was moved relative to an earlier sequence of the scene."""


@dataclasses.dataclass
class _ClassRecord:
    class_id: int
    source: str  # where the pairing was first seen, for error messages


class Sequence(abc.ABC):
    """A video of `Frame`s read lazily from disk: `len(s)`, `s[i]`, `for frame in s`.

    Poses, numbering and metadata are read and checked when the sequence is opened; images are
    read when a frame is asked for. Every frame read is checked for instance/class consistency
    (an instance id with two classes in one frame, or a different class than before, raises);
    `validate()` reads every frame to run all checks up front.
    """

    layout: str = ""
    """Layout name: 'priormap', 'replica' or 'scannet'."""

    def __init__(self, *, path: Path, intrinsics: Intrinsics, poses: np.ndarray, frame_ids: list[int],
                 depth_scale: float, class_names: dict[int, str] | None = None,
                 background_classes: set[int] | None = None, objects: list[ObjectInfo] | None = None,
                 fps: float | None = None):
        self.path = Path(path).resolve()
        """The sequence folder."""
        if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float)) \
                or not np.isfinite(depth_scale) or depth_scale <= 0:
            raise DatasetError(self.path, None, f"depth_scale must be a positive number, got {depth_scale!r}")
        self.intrinsics = intrinsics
        """Intrinsics of every frame's images."""
        self.depth_scale = float(depth_scale)
        """Depth PNG value per metre (1000 = millimetres)."""
        self.class_names: dict[int, str] = dict(class_names or {})
        """Class id -> name where the dataset says (empty if it does not)."""
        self.background_classes: set[int] = set(background_classes or ())
        """Class ids that belong to the background model (floor, walls, ...)."""
        self.objects: list[ObjectInfo] = list(objects or [])
        """Ground-truth object metadata from scene.json (empty for other layouts)."""
        self.fps = fps
        """Frames per second where known, else None."""
        self.frame_ids: list[int] = list(frame_ids)
        """Frame number on disk of each position (Frame.index of sequence[i] is frame_ids[i])."""
        self._poses = np.asarray(poses, dtype=np.float64)
        if self._poses.shape != (len(self.frame_ids), 4, 4):
            raise ValueError(f"{len(self.frame_ids)} frames but poses of shape {self._poses.shape}")
        self._classes: dict[int, _ClassRecord] = {}
        for info in self.objects:
            self._classes[info.instance_id] = _ClassRecord(info.class_id, "scene.json objects")

    # --- the Sequence interface -------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        """Number of frames (after any skipped ones)."""
        return len(self.frame_ids)

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, position: int) -> Frame:
        if isinstance(position, bool) or not isinstance(position, (int, np.integer)):
            raise TypeError(f"sequence index must be an integer, got {type(position).__name__}")
        position = int(position)
        if position < 0:
            position += len(self)
        if not 0 <= position < len(self):
            raise IndexError(f"frame position {position} out of range for {self.path} with {len(self)} frames")
        frame_id = self.frame_ids[position]
        rgb, depth, instance, semantic = self._read_images(position, frame_id)
        frame = Frame(index=frame_id, rgb=rgb, depth=depth, instance=instance, semantic=semantic,
                      T_wc=self._poses[position].copy(), intrinsics=self.intrinsics)
        if semantic is not None:
            self._record_classes(frame_id, instance, semantic)
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for position in range(len(self)):
            yield self[position]

    @property
    def poses(self) -> np.ndarray:
        """float64 [N, 4, 4] T_wc of every frame (read at open, so no image is touched)."""
        return self._poses.copy()

    @property
    def instance_classes(self) -> dict[int, int]:
        """Instance id -> class id, from scene.json and every frame read so far."""
        return {instance: record.class_id for instance, record in self._classes.items()}

    def validate(self) -> None:
        """Read every frame and run every check; raises DatasetError on the first problem. GT meshes
        must exist; canonical meshes are optional (only library building from the scene needs them)."""
        for info in self.objects:
            if not info.mesh.is_file():
                raise DatasetError(info.mesh, None, f"GT mesh of object {info.instance_id} ({info.name}) not found")
        for position in range(len(self)):
            self[position]

    def __repr__(self) -> str:
        i = self.intrinsics
        return (f"{type(self).__name__}({str(self.path)!r}, {len(self)} frames, {i.width}x{i.height}, "
                f"fx={i.fx:g} fy={i.fy:g} cx={i.cx:g} cy={i.cy:g})")

    def image_files(self, position: int) -> list[tuple[str, Path, tuple[int, int] | None]]:
        """(kind, file, expected (height, width) or None) of every image of a frame, for the
        up-front header check (engine.datasets.checks); kind is 'colour', 'depth', 'instance' or
        'class'. Layouts that do not say are checked only frame by frame as they are read."""
        return []

    # --- for layouts ------------------------------------------------------------------------
    @abc.abstractmethod
    def _read_images(self, position: int,
                     frame_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(rgb, depth, instance, semantic or None) of one frame, already in engine units."""

    def _label_files(self, frame_id: int) -> tuple[Path, Path]:
        """(instance image, class image) of a frame, named in consistency errors."""
        return self.path, self.path

    def _record_classes(self, frame_id: int, instance: np.ndarray, semantic: np.ndarray) -> None:
        labelled = instance != 0
        keys = np.unique((instance[labelled].astype(np.int64) << 32) | semantic[labelled].astype(np.int64))
        instances, classes = keys >> 32, keys & 0xFFFFFFFF
        where, class_file = self._label_files(frame_id)
        files = f" (ids from {where.name}, classes from {class_file.name})"
        repeated = instances[1:] == instances[:-1]
        if repeated.any():
            instance_id = int(instances[1:][repeated][0])
            found = sorted(int(c) for c in classes[instances == instance_id])
            raise DatasetError(where, frame_id, f"instance {instance_id} has pixels of several classes {found} "
                                                "in this frame; each instance must have exactly one class" + files)
        for instance_id, class_id in zip(instances.tolist(), classes.tolist()):
            record = self._classes.get(instance_id)
            if record is None:
                self._classes[instance_id] = _ClassRecord(class_id, f"frame {frame_id}")
            elif record.class_id != class_id:
                raise DatasetError(where, frame_id, f"instance {instance_id} has class {class_id} here but class "
                                                    f"{record.class_id} in {record.source}" + files)
