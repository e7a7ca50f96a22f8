"""Per-object voxel clouds and boxes from masked depth, float64 reference (the specification).

Per frame (`integrate`):

1. Pixel counts: an object (instance id != 0) counts in a frame only if at least
   `min_mask_pixels` (100) pixels carry its id, or by the running sum of its smaller sightings
   (`min_accumulated_pixels`; `kernels.host.pointcloud.SightingTally` states the rule). Objects
   that never count get no slot.
2. Back-projection: every pixel of a counted object with depth > 0 becomes a world point, unless
   it lies in a band behind the object's own depth edge (`behind_own_edge`): the pixel is farther
   by more than `edge_jump` (5 cm) than an adjacent (8-neighbour) pixel of the same id, or it
   reaches such a pixel through at most `edge_window` (2) adjacent same-id pixels, each step
   within `edge_jump` in depth. A dilated or misaligned mask spills onto the background behind
   the silhouette as such a band (it would persist over frames and pass rule 5). Where the sensor
   lost depth along the edge, the comparison looks across up to `edge_gap` (4) same-id pixels
   without depth, the step growing with the distance (s pixels away: nearer by more than
   s * `edge_jump`). A surface seen
   at a grazing angle changes depth steadily from pixel to pixel and is kept: a rule that only
   compared pixels up to `edge_window` apart dropped every pixel of a far cushion seen edge-on
   (adjacent pixels 3 cm apart in depth, 6 cm at 2 px), so its box kept a third of the cushion.
3. Voxel cloud: points are grouped into cubic voxels of the object's current voxel size
   (key = floor(p / voxel_size)). A voxel keeps its observation count, the sum of its points (its
   point is their mean) and the number of distinct frames that saw it.
4. Bound: an object's cloud never holds more than `max_voxels` voxels. If this frame's voxels
   together with the stored ones would exceed it, the stored voxels seen in fewer than
   `min_frames` frames (unconfirmed, mostly stray pixels) are dropped first, once per frame; if
   that is not enough, the stored cloud is coarsened (voxel size doubled; 2x2x2 voxels merge:
   counts and sums add, the frame count is the maximum of the merged ones, a lower bound on
   distinct frames), and the frame is voxelised again at the new size, repeatedly until it fits.
   So the cloud stays bounded by forgetting unconfirmed strays and then by lowering its
   resolution, never by forgetting confirmed parts of the object.
5. Robustness to stray mask pixels (the paper's first limitation): a voxel is *accepted* only if
   (a) it was seen in at least `min_frames` (2) distinct frames, (b) at least `min_neighbours` (1)
   of its 26 neighbour voxels are in the cloud, and (c) among the voxels passing (a) and (b), its
   26-connected component has at least `min_component_fraction` (0.5) of the voxels of the
   largest component or at least `min_component_area` (0.02 m^2) of surface (voxels x voxel
   size^2: a chair's seat seen apart from its back and legs, 0.077 m^2, is no stray). Spurious mask pixels and blobs land on surfaces away from the object, at
   new places in every frame: (a) rejects them, and (c) rejects the rare places where strays of
   two frames coincide, which are detached from the object and smaller than it (with 4 blobs of
   3-12 px per frame on the smoke scene a fraction of 0.2 let one seed in 15 through, 0.5 none).
   Consequence: an object gets its first box on the second frame in which it counts.
   (d) Label vote: every frame, after the points are added, each voxel of every cloud counts the
   frame as *foreign* if a pixel of valid depth labelled otherwise (another object, the background
   0) back-projects into it. A voxel whose foreign frames exceed `max_foreign_ratio` (2) times
   its own frames is *disputed*. Rule (c) labels the undisputed candidates of (a) and (b); a
   disputed candidate is accepted only if it lies within one voxel of the accepted voxels' key
   bounds. Noisy masks spill onto a neighbour in some frames (a toy's mask taking a ring of the
   table around it: its box grew to 2.2x the toy's length); the frames that label that place as
   the neighbour outvote them, so a spill reaches at most one voxel past the object, while the
   object's own surface where it touches another (a toy's low end on the table, in voxels that
   hold the table's surface too, outvoted 60 frames to 8, below a side no frame shows) keeps its
   layer of voxels. The history before a voxel existed counts too: a voxel created in this frame
   starts with the largest frame count of the other objects' voxels that hold its point (each at
   its own voxel size, read after this frame's points are added), so a spill onto a neighbour seen
   many times before is outvoted at once, before it can grow a box (boxes never shrink).
   Coarsening keeps the maximum of the merged voxels' foreign frames.
6. Boxes: the accepted voxel points, mapped to the object frame (x_obj = R x_world + t, identity
   unless set with `set_object_frame`), drive `kernels.host.boxes.grow_boxes`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kernels.common.camera import backproject_with_pixels
from kernels.common.inputs import as_depth, as_intrinsics, as_label_image, as_pose
from kernels.host.boxes import grow_boxes
from kernels.host.pointcloud import (NEIGHBOUR_OFFSETS, GrowthReport, ObjectBoxes, ObjectCloudConfig, SightingTally,
                                     VoxelCloud, accepted_voxels, check_object_frame, pack_keys, sort_cloud)


EIGHT_NEIGHBOURS = tuple((dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1) if (dv, du) != (0, 0))


def behind_own_edge(depth: np.ndarray, instance: np.ndarray, window: int, jump: float, gap: int) -> np.ndarray:
    """[H, W] bool: the band behind an object's own depth edge (rule 2 of the module docstring).

    Seeds: pixels of valid depth that, walking in one of the 8 directions over at most `gap`
    same-id pixels without depth, reach a same-id pixel of valid depth at step s that is nearer by
    more than s * `jump` (s = 1: the adjacent pixel). The band then grows `window - 1` times by
    adjacent same-id pixels whose depth is within `jump` of a band pixel's."""
    height, width = depth.shape
    if window <= 0:
        return np.zeros(depth.shape, bool)
    values = depth.astype(np.float64)
    pad = 1 + gap
    padded_depth = np.pad(values, pad)
    padded_ids = np.pad(instance, pad, constant_values=-1)

    def neighbour(padded: np.ndarray, dv: int, du: int) -> np.ndarray:
        return padded[pad + dv: pad + dv + height, pad + du: pad + du + width]

    band = np.zeros(depth.shape, bool)
    for dv, du in EIGHT_NEIGHBOURS:
        walking = values > 0  # still crossing same-id pixels without depth in this direction
        for step in range(1, gap + 2):
            other = neighbour(padded_depth, step * dv, step * du)
            same = neighbour(padded_ids, step * dv, step * du) == instance
            band |= walking & same & (other > 0) & (other < values - step * jump)
            walking &= same & (other <= 0)
    for _ in range(window - 1):
        padded_band = np.pad(band, pad)
        grown = band.copy()
        for dv, du in EIGHT_NEIGHBOURS:
            other = neighbour(padded_depth, dv, du)
            grown |= (neighbour(padded_band, dv, du) & (neighbour(padded_ids, dv, du) == instance)
                      & (np.abs(other - values) <= jump))
        band = grown
    return band


@dataclass
class _Object:
    instance_id: int
    voxel_size: float
    keys: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    observations: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sums: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    foreign: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    neighbours: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lower: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    upper: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    tight_lower: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    tight_upper: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    has_box: bool = False


def _group(keys: np.ndarray, *values: np.ndarray):
    """Unique key rows and, per unique row, the sum of each value array."""
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = []
    for value in values:
        total = np.zeros((len(unique),) + value.shape[1:], dtype=value.dtype)
        np.add.at(total, inverse, value)
        sums.append(total)
    return unique, inverse, sums


def _merge_keys(old_keys: np.ndarray, new_keys: np.ndarray) -> int:
    """Number of distinct voxels in the union of two key sets."""
    if len(old_keys) == 0:
        return len(new_keys)
    return len(np.unique(np.concatenate([old_keys, new_keys]), axis=0))


def _count_neighbours(keys: np.ndarray) -> np.ndarray:
    occupied = {tuple(key) for key in keys.tolist()}
    counts = np.zeros(len(keys), np.int64)
    for offset in NEIGHBOUR_OFFSETS.tolist():
        shifted = keys + np.asarray(offset)
        counts += np.fromiter((tuple(key) in occupied for key in shifted.tolist()), bool, len(keys))
    return counts


class ReferenceObjectClouds:
    """Numpy twin of `kernels.warp.pointcloud.ObjectClouds` (same API, same results)."""

    def __init__(self, config: ObjectCloudConfig = ObjectCloudConfig()):
        self.config = config
        self._tally = SightingTally(config)
        self._objects: list[_Object] = []
        self._slot_of_id: dict[int, int] = {}
        self._frame = 0

    @property
    def instance_ids(self) -> np.ndarray:
        return np.array([obj.instance_id for obj in self._objects], dtype=np.int64)

    def integrate(self, depth, instance, intrinsics, T_wc) -> GrowthReport:
        depth = as_depth(depth)
        instance = as_label_image(instance, depth.shape, "instance")
        camera = as_intrinsics(intrinsics)
        pose = as_pose(T_wc)
        pixel_counts, counted = self._tally.count(instance, lambda i: int(i) in self._slot_of_id)
        for instance_id in counted:
            if int(instance_id) not in self._slot_of_id:
                self._slot_of_id[int(instance_id)] = len(self._objects)
                self._objects.append(_Object(int(instance_id), self.config.voxel_size))

        usable = depth
        if self.config.edge_window > 0:
            usable = np.where(behind_own_edge(depth, instance, self.config.edge_window, self.config.edge_jump,
                                              self.config.edge_gap),
                              0.0, depth).astype(np.float32)
        points, flat = backproject_with_pixels(usable, camera, pose)
        ids_of_points = instance.reshape(-1)[flat]
        coarsened, grew, new_boxes, added = [], [], [], []
        for instance_id in counted:
            obj = self._objects[self._slot_of_id[int(instance_id)]]
            object_points = points[ids_of_points == instance_id]
            if len(object_points) == 0:
                continue
            grew_coarser, created = self._add_points(obj, object_points)
            added.append((obj, created))
            if grew_coarser:
                coarsened.append(int(instance_id))
        if self.config.max_foreign_ratio > 0:
            for obj, created in added:
                self._seed_foreign(obj, created)
        self._count_foreign(depth, instance, camera, pose)
        for obj, _ in added:
            instance_id = obj.instance_id
            had_box = obj.has_box
            if self._update_box(obj):
                grew.append(int(instance_id))
                if not had_box:
                    new_boxes.append(int(instance_id))
        report = GrowthReport(
            self._frame, pixel_counts, counted,
            np.sort(np.array(grew, np.int64)), np.sort(np.array(new_boxes, np.int64)),
            np.sort(np.array(coarsened, np.int64)),
        )
        self._frame += 1
        return report

    def _seed_foreign(self, obj: _Object, created: np.ndarray) -> None:
        """Rule (d): the voxels created in this frame (`created` [N] bool) start with the other clouds'
        frames at their point."""
        new = np.flatnonzero(created)
        points = obj.sums[new] / obj.observations[new, None]
        for other in self._objects:
            if other is obj or len(other.keys) == 0:
                continue
            packed = pack_keys(other.keys)
            order = np.argsort(packed)
            packed = packed[order]
            target = pack_keys(np.floor(points / other.voxel_size).astype(np.int64))
            position = np.minimum(np.searchsorted(packed, target), len(packed) - 1)
            found = packed[position] == target
            obj.foreign[new[found]] = np.maximum(obj.foreign[new[found]], other.frames[order[position[found]]])

    def _count_foreign(self, depth, instance, camera, pose) -> None:
        """Rule (d): one foreign frame for every voxel that a pixel of another label falls into."""
        if self.config.max_foreign_ratio <= 0:
            return
        points, flat = backproject_with_pixels(depth, camera, pose)
        labels = instance.reshape(-1)[flat]
        for obj in self._objects:
            if len(obj.keys) == 0:
                continue
            others = np.floor(points[labels != obj.instance_id] / obj.voxel_size).astype(np.int64)
            obj.foreign += np.isin(pack_keys(obj.keys), pack_keys(others))

    def _add_points(self, obj: _Object, points: np.ndarray) -> tuple[bool, np.ndarray]:
        """Adds one frame's points; (whether the cloud coarsened, [N] bool: the voxels this frame created)."""
        coarsened = pruned = False
        for _ in range(self.config.max_coarsenings + 2):
            frame_keys = np.floor(points / obj.voxel_size).astype(np.int64)
            unique, _, (count, sums) = _group(frame_keys, np.ones(len(points), np.int64), points)
            if _merge_keys(obj.keys, unique) <= self.config.max_voxels:
                break
            if not pruned and self.config.min_frames > 1:
                keep = obj.frames >= self.config.min_frames
                obj.keys, obj.observations, obj.sums, obj.frames, obj.foreign = (
                    obj.keys[keep], obj.observations[keep], obj.sums[keep], obj.frames[keep], obj.foreign[keep])
                obj.neighbours = _count_neighbours(obj.keys)
                pruned = True
                continue
            self._coarsen(obj)
            coarsened = True
        else:
            raise RuntimeError(
                f"object {obj.instance_id}: cloud still exceeds max_voxels after "
                f"{self.config.max_coarsenings} coarsenings"
            )
        old_keys = obj.keys
        all_keys = np.concatenate([obj.keys, unique])
        merged, inverse, (observations, total, frames, foreign) = _group(
            all_keys,
            np.concatenate([obj.observations, count]),
            np.concatenate([obj.sums, sums]),
            np.concatenate([obj.frames, np.ones(len(unique), np.int64)]),
            np.concatenate([obj.foreign, np.zeros(len(unique), np.int64)]),
        )
        obj.keys, obj.observations, obj.sums, obj.frames, obj.foreign = merged, observations, total, frames, foreign
        obj.neighbours = _count_neighbours(merged)
        return coarsened, ~np.isin(pack_keys(merged), pack_keys(old_keys))

    @staticmethod
    def _coarsen(obj: _Object) -> None:
        obj.voxel_size *= 2.0
        if len(obj.keys) == 0:
            return
        keys, inverse, (observations, sums) = _group(obj.keys // 2, obj.observations, obj.sums)
        frames = np.zeros(len(keys), np.int64)
        np.maximum.at(frames, inverse, obj.frames)
        foreign = np.zeros(len(keys), np.int64)
        np.maximum.at(foreign, inverse, obj.foreign)
        obj.keys, obj.observations, obj.sums, obj.frames, obj.foreign = keys, observations, sums, frames, foreign
        obj.neighbours = _count_neighbours(keys)

    def _accepted(self, obj: _Object) -> np.ndarray:
        return accepted_voxels(obj.keys, obj.frames, obj.neighbours, self.config, obj.voxel_size,
                               foreign_frames=obj.foreign)

    def _update_box(self, obj: _Object) -> bool:
        accepted = self._accepted(obj)
        if not accepted.any():
            return False
        points = obj.sums[accepted] / obj.observations[accepted, None]
        in_object = points @ obj.rotation.T + obj.translation
        update = grow_boxes(
            obj.lower[None], obj.upper[None], obj.tight_lower[None], obj.tight_upper[None],
            np.array([obj.has_box]), in_object.min(axis=0)[None], in_object.max(axis=0)[None], np.array([True]),
            np.array([0.5 * obj.voxel_size]), self.config.box_margin,
        )
        obj.lower, obj.upper = update.lower[0], update.upper[0]
        obj.tight_lower, obj.tight_upper = update.tight_lower[0], update.tight_upper[0]
        obj.has_box = obj.has_box or bool(update.grew[0])
        return bool(update.grew[0])

    def set_object_frame(self, instance_id: int, rotation, translation) -> None:
        """Use x_obj = rotation @ x_world + translation for this object's box; rebuilds its box."""
        obj = self._objects[self._slot(instance_id)]
        obj.rotation, obj.translation = check_object_frame(rotation, translation)
        obj.has_box = False
        obj.lower, obj.upper = np.full(3, np.nan), np.full(3, np.nan)
        obj.tight_lower, obj.tight_upper = np.full(3, np.nan), np.full(3, np.nan)
        self._update_box(obj)

    def _slot(self, instance_id: int) -> int:
        try:
            return self._slot_of_id[int(instance_id)]
        except KeyError:
            raise KeyError(f"instance id {instance_id} has no cloud (no frame counted for it: "
                           f"never {self.config.min_mask_pixels} mask pixels in a frame, nor enough in sum)") from None

    def voxel_size_of(self, instance_id: int) -> float:
        return self._objects[self._slot(instance_id)].voxel_size

    def cloud(self, instance_id: int) -> VoxelCloud:
        obj = self._objects[self._slot(instance_id)]
        return sort_cloud(VoxelCloud(
            obj.voxel_size, obj.keys.copy(), obj.sums / np.maximum(obj.observations, 1)[:, None],
            obj.observations.copy(), obj.frames.copy(), obj.foreign.copy(), obj.neighbours.copy(), self._accepted(obj),
        ))

    def boxes(self) -> ObjectBoxes:
        objs = self._objects
        return ObjectBoxes(
            self.instance_ids,
            np.array([o.lower for o in objs]).reshape(-1, 3),
            np.array([o.upper for o in objs]).reshape(-1, 3),
            np.array([o.has_box for o in objs], bool),
            np.array([o.rotation for o in objs]).reshape(-1, 3, 3),
            np.array([o.translation for o in objs]).reshape(-1, 3),
        )
