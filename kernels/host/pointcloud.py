"""Host-side pieces of the per-object voxel clouds and boxes: their config, result types and the
acceptance rule (rules (a)-(d) of `kernels.reference.pointcloud`, whose docstring specifies the
clouds). Shared by `kernels.warp.pointcloud` and its float64 twin."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kernels.common.instances import MAX_INSTANCE_ID, mask_pixel_counts
from kernels.host.boxes import BOX_MARGIN
from kernels.common.inputs import as_pose

NEIGHBOUR_OFFSETS = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)],
    dtype=np.int64,
)


@dataclass(frozen=True)
class ObjectCloudConfig:
    """Settings of the per-object voxel clouds and boxes."""

    voxel_size: float = 0.01
    """Initial edge of a cloud voxel, metres; doubles for an object whose cloud would exceed max_voxels."""
    max_voxels: int = 4096
    """Most voxels one object's cloud holds (memory per object is fixed by it)."""
    min_mask_pixels: int = 100
    """A frame counts for an object only if its mask has at least this many pixels (paper: 100)."""
    min_growth_pixels: int = 0
    """Once an object exists, a frame counts for it with this many mask pixels (0: min_mask_pixels,
    the paper): partial, occluded views still grow its cloud and box."""
    min_accumulated_pixels: int = 0
    """An id whose mask never reached min_mask_pixels in a frame starts its cloud anyway once its
    mask pixels, summed over the frames that hold at least `min_sighting_pixels` of them, reach
    this many (0 = off, the paper: one frame must reach min_mask_pixels). `SightingTally`."""
    min_sighting_pixels: int = 20
    """Fewest mask pixels of a frame that add to an id's sum, and that count for an object started
    by that sum (it never has min_mask_pixels in a frame): smaller specks are label noise."""
    edge_window: int = 2
    """Widest band behind an object's own depth edge that is dropped, pixels (0 = keep every pixel;
    `kernels.reference.pointcloud.behind_own_edge`)."""
    edge_jump: float = 0.05
    """Depth step between adjacent same-id pixels that makes an edge, metres: the farther pixel
    starts a dropped band; a steady slope (grazing views) is kept."""
    edge_gap: int = 4
    """Same-id pixels without depth that the edge test looks across, pixels (0 = adjacent pixels
    only): a sensor drops depth along the edge itself, and the spilled pixels behind it then have
    no valid same-id neighbour to be compared with."""
    min_frames: int = 2
    """A voxel reaches the box only if seen in at least this many distinct frames."""
    min_neighbours: int = 1
    """A voxel reaches the box only if at least this many of its 26 neighbour voxels are occupied."""
    box_margin: float = BOX_MARGIN
    """Fraction of the box extent added when a box grows (half on each side; paper: 10 %)."""
    min_component_fraction: float = 0.5
    """A voxel reaches the box only if its connected component has this fraction of the largest one's voxels."""
    min_component_area: float = 0.02
    """...or at least this much surface, m^2 (its voxels times the voxel's face area; 0 = the
    fraction alone): a large part seen apart from the rest (a chair's seat) is no stray."""
    max_foreign_ratio: float = 2.0
    """A voxel is disputed when the frames in which a pixel of another label (another object, the
    background) fell into it exceed this multiple of the frames that saw it under the object's own
    id (0 = off); disputed voxels shape the box only within one voxel of the others' bounds (rule
    (d)): a mask that spills onto a neighbour in a few frames is outvoted by the frames that label
    the same place correctly."""
    max_coarsenings: int = 16
    """Most voxel-size doublings of one object before an error (a guard against absurd input)."""

    def __post_init__(self):
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be positive metres, got {self.voxel_size}")
        if self.max_voxels < 8:
            raise ValueError(f"max_voxels must be >= 8, got {self.max_voxels}")
        if self.min_growth_pixels < 0:
            raise ValueError(f"min_growth_pixels must be >= 0, got {self.min_growth_pixels}")
        if self.min_accumulated_pixels < 0 or self.min_sighting_pixels < 1:
            raise ValueError(f"min_accumulated_pixels must be >= 0 (0 = off) and min_sighting_pixels >= 1, got "
                             f"{self.min_accumulated_pixels} and {self.min_sighting_pixels}")
        if self.min_mask_pixels < 1 or self.min_frames < 1 or not 0 <= self.min_neighbours <= 26:
            raise ValueError("min_mask_pixels, min_frames must be >= 1 and min_neighbours in [0, 26]")
        if not 0 <= self.min_component_fraction <= 1:
            raise ValueError(f"min_component_fraction must lie in [0, 1], got {self.min_component_fraction}")
        if not self.min_component_area >= 0:
            raise ValueError(f"min_component_area must be >= 0 m^2, got {self.min_component_area}")
        if self.edge_window < 0 or not self.edge_jump > 0 or self.edge_gap < 0:
            raise ValueError("edge_window and edge_gap must be >= 0 pixels and edge_jump > 0 metres")
        if self.box_margin < 0:
            raise ValueError(f"box_margin must be >= 0, got {self.box_margin}")
        if not self.max_foreign_ratio >= 0:
            raise ValueError(f"max_foreign_ratio must be >= 0 (0 = off), got {self.max_foreign_ratio}")


class SightingTally:
    """Which ids a frame counts for (their pixels are integrated into their clouds), and the running
    sums behind `ObjectCloudConfig.min_accumulated_pixels`. Shared by both cloud twins, so they
    count alike; its arrays are part of a cloud set's state (a resumed run counts identically).

    An id with a cloud counts at `min_growth_pixels` (0: min_mask_pixels), or at
    `min_sighting_pixels` if its cloud was started by its sum. An id without one counts at
    min_mask_pixels in the frame, or on the frame where its sum reaches min_accumulated_pixels.
    """

    def __init__(self, config: ObjectCloudConfig):
        self.config = config
        self.accumulated = np.zeros(MAX_INSTANCE_ID + 1, np.int64)
        """Per id: mask pixels summed over its frames with >= min_sighting_pixels while it had no cloud."""
        self.started_by_sum = np.zeros(MAX_INSTANCE_ID + 1, bool)
        """Per id: its cloud was started by the sum (no frame had reached min_mask_pixels)."""

    def count(self, instance: np.ndarray, has_cloud) -> tuple[dict[int, int], np.ndarray]:
        """(mask pixels per id present, background excluded; sorted ids the frame counts for).
        has_cloud: callable id -> whether the id has a cloud already. Adds to the sums."""
        config = self.config
        pixel_counts = mask_pixel_counts(instance)
        growth = config.min_growth_pixels or config.min_mask_pixels
        counted = []
        for instance_id, pixels in pixel_counts.items():
            if has_cloud(instance_id):
                threshold = min(growth, config.min_sighting_pixels) if self.started_by_sum[instance_id] else growth
                if pixels >= threshold:
                    counted.append(instance_id)
            elif pixels >= config.min_mask_pixels:
                counted.append(instance_id)
            elif config.min_accumulated_pixels > 0 and pixels >= config.min_sighting_pixels:
                self.accumulated[instance_id] += pixels
                if self.accumulated[instance_id] >= config.min_accumulated_pixels:
                    self.started_by_sum[instance_id] = True
                    counted.append(instance_id)
        return pixel_counts, np.array(sorted(counted), dtype=np.int64)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The ids with a sum or a cloud started by one, and those (few ids of the 65536 used)."""
        ids = np.flatnonzero((self.accumulated > 0) | self.started_by_sum)
        return {"tally_ids": ids.astype(np.int64), "tally_accumulated": self.accumulated[ids],
                "tally_started_by_sum": self.started_by_sum[ids]}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Checkpoints written before the tally existed hold none of it: every sum starts at 0."""
        self.accumulated[:] = 0
        self.started_by_sum[:] = False
        if "tally_ids" in state:
            ids = np.asarray(state["tally_ids"], np.int64)
            self.accumulated[ids] = state["tally_accumulated"]
            self.started_by_sum[ids] = state["tally_started_by_sum"]


@dataclass
class GrowthReport:
    """What one `integrate` call did."""

    frame: int
    """0-based index of the integrated frame (number of earlier `integrate` calls)."""
    pixel_counts: dict[int, int]
    """Mask pixels per instance id present in the frame (background excluded)."""
    counted: np.ndarray
    """Instance ids the frame counts for (`SightingTally`): their points were integrated (ascending)."""
    grew: np.ndarray
    """Instance ids whose box changed this frame, new boxes included: resample their grids."""
    new_boxes: np.ndarray
    """Instance ids that got their first box this frame (a subset of grew)."""
    coarsened: np.ndarray
    """Instance ids whose voxel size doubled this frame to stay within max_voxels."""


@dataclass
class VoxelCloud:
    """One object's voxel cloud, voxels sorted by integer key (i, j, k)."""

    voxel_size: float
    keys: np.ndarray
    """[N, 3] int64 voxel indices, key = floor(point / voxel_size)."""
    points: np.ndarray
    """[N, 3] float64 world points: mean of the observations in each voxel."""
    observations: np.ndarray
    """[N] int64 number of pixels that fell in the voxel over all frames."""
    frames: np.ndarray
    """[N] int64 distinct frames that saw the voxel (a lower bound after coarsening)."""
    foreign_frames: np.ndarray
    """[N] int64 distinct frames in which a pixel of another label fell into the voxel, counted from
    the frame that created it (a lower bound after coarsening)."""
    neighbours: np.ndarray
    """[N] int64 occupied voxels among the 26 neighbours."""
    accepted: np.ndarray
    """[N] bool: passes rules (a)-(d), so it shapes the box."""


@dataclass
class ObjectBoxes:
    """All objects' boxes, in slot order."""

    instance_ids: np.ndarray
    """[K] int64."""
    lower: np.ndarray
    """[K, 3] float64 box minimum in the object frame (NaN where has_box is False)."""
    upper: np.ndarray
    """[K, 3] float64 box maximum in the object frame."""
    has_box: np.ndarray
    """[K] bool: False until the object has accepted voxels."""
    rotation: np.ndarray
    """[K, 3, 3] world -> object rotation R (x_obj = R x_world + t)."""
    translation: np.ndarray
    """[K, 3] world -> object translation t."""


def pack_keys(keys: np.ndarray) -> np.ndarray:
    offset = 1 << 20
    return (keys[:, 0] + offset) | ((keys[:, 1] + offset) << 21) | ((keys[:, 2] + offset) << 42)


def sorted_neighbour_pairs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b) of 26-neighbouring voxels among `keys` (each pair once), found by
    binary search in the sorted packed keys."""
    count = len(keys)
    packed = pack_keys(keys)
    order = np.argsort(packed)
    sorted_keys = packed[order]
    first, second = [], []
    for offset in NEIGHBOUR_OFFSETS[:13]:  # one of each +/- pair
        target = pack_keys(keys + offset)
        position = np.minimum(np.searchsorted(sorted_keys, target), count - 1)
        found = sorted_keys[position] == target
        first.append(np.flatnonzero(found))
        second.append(order[position[found]])
    return np.concatenate(first), np.concatenate(second)


def union_roots(a: np.ndarray, b: np.ndarray, count: int) -> np.ndarray:
    """[count] smallest index of each node's connected component, for the edges (a[i], b[i]):
    a vectorised union-find (hook both roots onto the smaller, then compress every path)."""
    parent = np.arange(count)
    while True:
        root_a, root_b = parent[a], parent[b]
        differ = root_a != root_b
        if not differ.any():
            return parent
        smaller = np.minimum(root_a, root_b)[differ]
        np.minimum.at(parent, root_a[differ], smaller)
        np.minimum.at(parent, root_b[differ], smaller)
        while True:  # path compression until every node points at its root
            compressed = parent[parent]
            if np.array_equal(compressed, parent):
                break
            parent = compressed


def min_component_voxels(config: ObjectCloudConfig, voxel_size: float) -> float:
    """Voxels of a component with `config.min_component_area` of surface at `voxel_size` (inf: off)."""
    if config.min_component_area <= 0:
        return np.inf
    return float(np.ceil(config.min_component_area / voxel_size ** 2 - 1e-9))


def large_components(keys: np.ndarray, min_fraction: float, min_voxels: float = np.inf) -> np.ndarray:
    """[N] bool: voxel belongs to a 26-connected component with >= min_fraction of the largest's
    size or >= min_voxels voxels."""
    count = len(keys)
    if count == 0 or min_fraction <= 0:
        return np.ones(count, bool)
    parent = union_roots(*sorted_neighbour_pairs(keys), count)
    sizes = np.bincount(parent, minlength=count)
    return (sizes[parent] >= min_fraction * sizes.max()) | (sizes[parent] >= min_voxels)


def label_consistent(frames, foreign_frames, config: ObjectCloudConfig) -> np.ndarray:
    """[N] bool: rule (d), the frames that saw a voxel under another label do not outvote its own."""
    if config.max_foreign_ratio <= 0:
        return np.ones(len(frames), bool)
    return foreign_frames <= config.max_foreign_ratio * frames


def candidate_voxels(frames, neighbours, config: ObjectCloudConfig) -> np.ndarray:
    """[N] bool: rules (a) and (b), the per-voxel part of the acceptance."""
    return (frames >= config.min_frames) & (neighbours >= config.min_neighbours)


def within_one_voxel_of_bounds(keys: np.ndarray, others: np.ndarray) -> np.ndarray:
    """[N] bool: the voxel lies in the key bounds of `others` grown by one voxel on every side."""
    if len(others) == 0:
        return np.zeros(len(keys), bool)
    return np.all((keys >= others.min(axis=0) - 1) & (keys <= others.max(axis=0) + 1), axis=1)


def admit_disputed(keys, candidate, consistent, accepted) -> np.ndarray:
    """Rule (d)'s second half: `accepted` (over the undisputed candidates) plus the disputed
    candidates within one voxel of the accepted voxels' bounds."""
    disputed = candidate & ~consistent
    if disputed.any() and accepted.any():
        accepted = accepted.copy()
        accepted[disputed] = within_one_voxel_of_bounds(keys[disputed], keys[accepted])
    return accepted


def accepted_voxels(keys, frames, neighbours, config: ObjectCloudConfig, voxel_size: float, *,
                    foreign_frames) -> np.ndarray:
    """[N] bool: the voxels that shape the box (rules (a)-(d) of `kernels.reference.pointcloud`) of a
    cloud whose voxels are `voxel_size` metres."""
    candidate = candidate_voxels(frames, neighbours, config)
    consistent = label_consistent(frames, foreign_frames, config)
    core = candidate & consistent
    accepted = np.zeros(len(keys), bool)
    accepted[core] = large_components(keys[core], config.min_component_fraction,
                                      min_component_voxels(config, voxel_size))
    return admit_disputed(keys, candidate, consistent, accepted)


def sort_cloud(cloud: VoxelCloud) -> VoxelCloud:
    """The same cloud with voxels in lexicographic key order (for comparisons and determinism)."""
    order = np.lexsort((cloud.keys[:, 2], cloud.keys[:, 1], cloud.keys[:, 0]))
    return VoxelCloud(
        cloud.voxel_size, cloud.keys[order], cloud.points[order], cloud.observations[order],
        cloud.frames[order], cloud.foreign_frames[order], cloud.neighbours[order], cloud.accepted[order],
    )


def check_object_frame(rotation, translation) -> tuple[np.ndarray, np.ndarray]:
    """Validated world -> object rotation [3, 3] and translation [3], float64."""
    pose = np.eye(4)
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    if rotation.shape != (3, 3) or translation.shape != (3,):
        raise ValueError(f"object frame: expected rotation [3, 3] and translation [3], got "
                         f"{rotation.shape} and {translation.shape}")
    pose[:3, :3], pose[:3, 3] = rotation, translation
    as_pose(pose, "object frame (world -> object)")
    return rotation.copy(), translation.copy()
