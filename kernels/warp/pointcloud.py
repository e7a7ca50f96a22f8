"""Per-object voxel clouds and box growth from masked depth, in Warp (once per frame).

Semantics (pixel counts, voxel clouds, the max_voxels bound by coarsening, the stray-pixel rules,
the label vote and box growth) are specified in `kernels.reference.pointcloud` and `kernels.host.boxes`;
`ObjectClouds` here gives the same results as `ReferenceObjectClouds`, with all objects of a frame
handled in a fixed number of launches.

Storage: each object slot owns a fixed open-addressing hash table of `table_size` voxel entries
(the next power of two >= 2 * max_voxels, so the load stays <= 1/2 and probes are short), keyed
by the voxel index packed into an int64. A frame is first accumulated into per-entry `pending`
counters; if an object's distinct voxels would exceed max_voxels, its table is rebuilt at twice
the voxel size (pending entries dropped) and its pixels inserted again, so the committed cloud
equals the reference's. Slots grow geometrically with the number of objects; kernel shapes are
runtime values, so nothing recompiles.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from kernels.common.inputs import as_depth, as_intrinsics, as_label_image, as_pose
from kernels.common.instances import MAX_INSTANCE_ID
from kernels.host.boxes import grow_boxes
from kernels.host.pointcloud import (
    NEIGHBOUR_OFFSETS,
    GrowthReport,
    ObjectBoxes,
    ObjectCloudConfig,
    SightingTally,
    VoxelCloud,
    accepted_voxels,
    admit_disputed,
    candidate_voxels,
    label_consistent,
    min_component_voxels,
    check_object_frame,
    sort_cloud,
    sorted_neighbour_pairs,
    union_roots,
)
from kernels.warp.camera import backproject_pixel, intrinsics_argument, pose_arguments

wp.set_module_options({"enable_backward": False})

__all__ = ["ObjectClouds", "ObjectCloudConfig", "GrowthReport", "ObjectBoxes", "VoxelCloud"]

EMPTY = wp.constant(wp.int64(-1))
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
KEY_OFFSET_W = wp.constant(KEY_OFFSET)
KEY_MASK = wp.constant(wp.int64((1 << KEY_BITS) - 1))
# Largest |voxel index| accepted; leaves room for the neighbour offsets.
KEY_LIMIT = wp.constant(wp.float64(KEY_OFFSET - 2))
# Probe limit of an insertion; with load <= 1/2 a chain this long does not occur for real data,
# and if it does the object is treated as over capacity (coarsened), never silently truncated.
MAX_PROBES = 512


@wp.func
def pack_key(i: int, j: int, k: int) -> wp.int64:
    return (
        wp.int64(i + KEY_OFFSET_W)
        | (wp.int64(j + KEY_OFFSET_W) << wp.int64(21))
        | (wp.int64(k + KEY_OFFSET_W) << wp.int64(42))
    )


@wp.func
def unpack_key(key: wp.int64) -> wp.vec3i:
    return wp.vec3i(
        int(key & KEY_MASK) - KEY_OFFSET_W,
        int((key >> wp.int64(21)) & KEY_MASK) - KEY_OFFSET_W,
        int((key >> wp.int64(42)) & KEY_MASK) - KEY_OFFSET_W,
    )


@wp.func
def hash_key(i: int, j: int, k: int, table_size: int) -> int:
    h = (
        wp.uint32(i + KEY_OFFSET_W) * wp.uint32(73856093)
        ^ wp.uint32(j + KEY_OFFSET_W) * wp.uint32(19349663)
        ^ wp.uint32(k + KEY_OFFSET_W) * wp.uint32(83492791)
    )
    return int(h & wp.uint32(table_size - 1))


@wp.func
def find_entry(keys: wp.array(dtype=wp.int64), base: int, table_size: int, i: int, j: int, k: int) -> int:
    key = pack_key(i, j, k)
    h = hash_key(i, j, k, table_size)
    for probe in range(table_size):
        index = base + ((h + probe) & (table_size - 1))
        current = keys[index]
        if current == key:
            return index
        if current == EMPTY:
            return -1
    return -1


@wp.func
def claim_entry(
    keys: wp.array(dtype=wp.int64),
    occupied: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    slot: int,
    table_size: int,
    max_voxels: int,
    max_probes: int,
    i: int,
    j: int,
    k: int,
) -> int:
    """Index of the entry of voxel (i, j, k) in the slot's table, inserting it if new; -1 if full."""
    key = pack_key(i, j, k)
    h = hash_key(i, j, k, table_size)
    base = slot * table_size
    for probe in range(max_probes):
        index = base + ((h + probe) & (table_size - 1))
        current = keys[index]
        if current == key:
            return index
        if current == EMPTY:
            previous = wp.atomic_cas(keys, index, EMPTY, key)
            if previous == EMPTY:
                count = wp.atomic_add(occupied, slot, 1)
                if count + 1 > max_voxels:
                    overflow[slot] = 1
                return index
            if previous == key:
                return index
    overflow[slot] = 1
    return -1


@wp.kernel
def own_edge_band(
    depth: wp.array2d(dtype=wp.float32),
    instance: wp.array2d(dtype=wp.int32),
    jump: wp.float64,
    gap: int,
    seeds: int,
    band_in: wp.array2d(dtype=wp.int32),
    band_out: wp.array2d(dtype=wp.int32),
):
    """The band behind an object's own depth edge (kernels.reference.pointcloud.behind_own_edge).
    seeds != 0: band_out = pixels of valid depth that reach, across at most `gap` same-id pixels
    without depth, a same-id pixel of valid depth s steps away nearer by more than s * `jump`
    (band_in unread); else one growth step: band_in plus the adjacent same-id pixels within `jump`
    in depth of a band_in pixel."""
    v, u = wp.tid()
    z = wp.float64(depth[v, u])
    marked = int(0)
    if seeds == 0:
        marked = band_in[v, u]
    for dv in range(-1, 2):
        for du in range(-1, 2):
            if dv != 0 or du != 0:
                if seeds != 0:
                    walking = int(1)
                    if z <= wp.float64(0.0):
                        walking = 0
                    for step in range(1, gap + 2):
                        vv = v + step * dv
                        uu = u + step * du
                        if walking != 0:
                            if vv < 0 or vv >= depth.shape[0] or uu < 0 or uu >= depth.shape[1]:
                                walking = 0
                            elif instance[vv, uu] != instance[v, u]:
                                walking = 0
                            else:
                                other = wp.float64(depth[vv, uu])
                                if other > wp.float64(0.0):
                                    if other < z - wp.float64(step) * jump:
                                        marked = 1
                                    walking = 0
                else:
                    vv = v + dv
                    uu = u + du
                    if vv >= 0 and vv < depth.shape[0] and uu >= 0 and uu < depth.shape[1]:
                        if instance[vv, uu] == instance[v, u]:
                            other = wp.float64(depth[vv, uu])
                            if band_in[vv, uu] != 0 and wp.abs(other - z) <= jump:
                                marked = 1
    band_out[v, u] = marked


@wp.kernel
def insert_pixels(
    depth: wp.array2d(dtype=wp.float32),
    instance: wp.array2d(dtype=wp.int32),
    slot_of_id: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    voxel_size: wp.array(dtype=wp.float64),
    intrinsics: wp.vec4d,
    rotation: wp.mat33d,
    translation: wp.vec3d,
    table_size: int,
    max_voxels: int,
    max_probes: int,
    behind_edge: wp.array2d(dtype=wp.int32),
    keys: wp.array(dtype=wp.int64),
    occupied: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    pending: wp.array(dtype=wp.int32),
    pending_sums: wp.array(dtype=wp.vec3d),
    out_of_range: wp.array(dtype=wp.int32),
):
    v, u = wp.tid()
    instance_id = instance[v, u]
    if instance_id <= 0:
        return
    slot = slot_of_id[instance_id]
    if slot < 0:
        return
    if active[slot] == 0 or overflow[slot] != 0:
        return
    z = wp.float64(depth[v, u])
    if z <= wp.float64(0.0):
        return
    if behind_edge[v, u] != 0:
        return
    point = backproject_pixel(u, v, z, intrinsics, rotation, translation)
    size = voxel_size[slot]
    fi = wp.floor(point[0] / size)
    fj = wp.floor(point[1] / size)
    fk = wp.floor(point[2] / size)
    if wp.abs(fi) > KEY_LIMIT or wp.abs(fj) > KEY_LIMIT or wp.abs(fk) > KEY_LIMIT:
        wp.atomic_add(out_of_range, 0, 1)
        return
    index = claim_entry(keys, occupied, overflow, slot, table_size, max_voxels, max_probes, int(fi), int(fj), int(fk))
    if index < 0:
        return
    wp.atomic_add(pending, index, 1)
    wp.atomic_add(pending_sums, index, point)


@wp.kernel
def commit_pending(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    epoch: int,
    pending: wp.array(dtype=wp.int32),
    pending_sums: wp.array(dtype=wp.vec3d),
    observations: wp.array(dtype=wp.int32),
    frames: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3d),
    created: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    index = slots[tid // table_size] * table_size + tid % table_size
    count = pending[index]
    if count == 0:
        return
    if observations[index] == 0:
        created[index] = epoch
    observations[index] = observations[index] + count
    sums[index] = sums[index] + pending_sums[index]
    frames[index] = frames[index] + 1
    pending[index] = 0
    pending_sums[index] = wp.vec3d()


@wp.kernel
def stored_key_bounds(
    table_size: int,
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    key_lower: wp.array(dtype=wp.vec3i),
    key_upper: wp.array(dtype=wp.vec3i),
):
    """Per slot, the bounds of its committed voxel keys (slots without voxels keep lower > upper)."""
    tid = wp.tid()
    if keys[tid] == EMPTY or observations[tid] == 0:
        return
    ijk = unpack_key(keys[tid])
    wp.atomic_min(key_lower, tid // table_size, ijk)
    wp.atomic_max(key_upper, tid // table_size, ijk)


@wp.func
def committed_entry(
    point: wp.vec3d,
    slot: int,
    voxel_size: wp.array(dtype=wp.float64),
    key_lower: wp.array(dtype=wp.vec3i),
    key_upper: wp.array(dtype=wp.vec3i),
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    table_size: int,
) -> int:
    """Index of the committed voxel of `slot`'s cloud holding `point`, or -1 (the key bounds test
    first: most points lie far from most clouds)."""
    size = voxel_size[slot]
    fi = wp.floor(point[0] / size)
    fj = wp.floor(point[1] / size)
    fk = wp.floor(point[2] / size)
    lower = key_lower[slot]
    upper = key_upper[slot]
    if fi < wp.float64(lower[0]) or fi > wp.float64(upper[0]) or fj < wp.float64(lower[1]):
        return -1
    if fj > wp.float64(upper[1]) or fk < wp.float64(lower[2]) or fk > wp.float64(upper[2]):
        return -1
    index = find_entry(keys, slot * table_size, table_size, int(fi), int(fj), int(fk))
    if index >= 0:
        if observations[index] > 0:
            return index
    return -1


@wp.kernel
def seed_foreign(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    epoch: int,
    slot_count: int,
    voxel_size: wp.array(dtype=wp.float64),
    key_lower: wp.array(dtype=wp.vec3i),
    key_upper: wp.array(dtype=wp.vec3i),
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    frames: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3d),
    created: wp.array(dtype=wp.int32),
    foreign: wp.array(dtype=wp.int32),
):
    """Rule (d): a voxel created in `epoch` starts with the largest frame count of the other
    clouds' voxels that hold its point."""
    tid = wp.tid()
    own = slots[tid // table_size]
    index = own * table_size + tid % table_size
    if keys[index] == EMPTY or created[index] != epoch or observations[index] == 0:
        return
    point = sums[index] / wp.float64(observations[index])
    most = int(0)
    for slot in range(slot_count):
        if slot != own:
            other = committed_entry(point, slot, voxel_size, key_lower, key_upper, keys, observations, table_size)
            if other >= 0:
                most = wp.max(most, frames[other])
    foreign[index] = wp.max(foreign[index], most)


@wp.kernel
def mark_foreign(
    depth: wp.array2d(dtype=wp.float32),
    instance: wp.array2d(dtype=wp.int32),
    slot_of_id: wp.array(dtype=wp.int32),
    slot_count: int,
    voxel_size: wp.array(dtype=wp.float64),
    key_lower: wp.array(dtype=wp.vec3i),
    key_upper: wp.array(dtype=wp.vec3i),
    intrinsics: wp.vec4d,
    rotation: wp.mat33d,
    translation: wp.vec3d,
    table_size: int,
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    foreign_pending: wp.array(dtype=wp.int32),
):
    """Rule (d) of the reference: flag every committed voxel of another object's cloud that this
    pixel (valid depth, any label) falls into; the flags become one foreign frame at commit."""
    v, u = wp.tid()
    z = wp.float64(depth[v, u])
    if z <= wp.float64(0.0):
        return
    label = instance[v, u]
    own = int(-1)
    if label > 0:
        own = slot_of_id[label]
    point = backproject_pixel(u, v, z, intrinsics, rotation, translation)
    for slot in range(slot_count):
        if slot != own:
            index = committed_entry(point, slot, voxel_size, key_lower, key_upper, keys, observations, table_size)
            if index >= 0:
                foreign_pending[index] = 1


@wp.kernel
def commit_foreign(foreign_pending: wp.array(dtype=wp.int32), foreign: wp.array(dtype=wp.int32)):
    tid = wp.tid()
    if foreign_pending[tid] != 0:
        foreign[tid] = foreign[tid] + 1
        foreign_pending[tid] = 0


@wp.kernel
def count_new_neighbours(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    epoch: int,
    keys: wp.array(dtype=wp.int64),
    created: wp.array(dtype=wp.int32),
    neighbours: wp.array(dtype=wp.int32),
):
    """Voxels created in `epoch` count their neighbours and add themselves to older neighbours."""
    tid = wp.tid()
    base = slots[tid // table_size] * table_size
    index = base + tid % table_size
    key = keys[index]
    if key == EMPTY or created[index] != epoch:
        return
    ijk = unpack_key(key)
    own = int(0)
    for offset in range(27):
        if offset != 13:
            other = find_entry(
                keys, base, table_size,
                ijk[0] + offset // 9 - 1, ijk[1] + (offset // 3) % 3 - 1, ijk[2] + offset % 3 - 1,
            )
            if other >= 0:
                own += 1
                if created[other] != epoch:
                    wp.atomic_add(neighbours, other, 1)
    neighbours[index] = own


@wp.kernel
def clear_slots(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    frames: wp.array(dtype=wp.int32),
    foreign: wp.array(dtype=wp.int32),
    foreign_pending: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3d),
    pending: wp.array(dtype=wp.int32),
    pending_sums: wp.array(dtype=wp.vec3d),
    neighbours: wp.array(dtype=wp.int32),
    created: wp.array(dtype=wp.int32),
    occupied: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    voxel_size: wp.array(dtype=wp.float64),
    size_factor: wp.float64,
):
    """Empty the tables of `slots` and scale their voxel size (the first half of a rebuild)."""
    tid = wp.tid()
    slot = slots[tid // table_size]
    index = slot * table_size + tid % table_size
    keys[index] = EMPTY
    observations[index] = 0
    frames[index] = 0
    foreign[index] = 0
    foreign_pending[index] = 0
    sums[index] = wp.vec3d()
    pending[index] = 0
    pending_sums[index] = wp.vec3d()
    neighbours[index] = 0
    created[index] = 0
    if tid % table_size == 0:
        occupied[slot] = 0
        overflow[slot] = 0
        voxel_size[slot] = voxel_size[slot] * size_factor


@wp.kernel
def reinsert_coarser(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    max_voxels: int,
    epoch: int,
    halve: int,
    min_keep_frames: int,
    old_keys: wp.array(dtype=wp.int64),
    old_observations: wp.array(dtype=wp.int32),
    old_frames: wp.array(dtype=wp.int32),
    old_foreign: wp.array(dtype=wp.int32),
    old_sums: wp.array(dtype=wp.vec3d),
    keys: wp.array(dtype=wp.int64),
    occupied: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    observations: wp.array(dtype=wp.int32),
    frames: wp.array(dtype=wp.int32),
    foreign: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3d),
    created: wp.array(dtype=wp.int32),
):
    """Re-insert committed voxels seen in >= min_keep_frames frames; with halve, into their parent
    voxel of twice the size (floor(index / 2)), merging."""
    tid = wp.tid()
    slot = slots[tid // table_size]
    index = slot * table_size + tid % table_size
    key = old_keys[index]
    count = old_observations[index]
    if key == EMPTY or count == 0 or old_frames[index] < min_keep_frames:
        return
    ijk = unpack_key(key)
    if halve != 0:
        # (n - (n & 1)) // 2 is floor(n / 2) for negative n too.
        ijk = wp.vec3i((ijk[0] - (ijk[0] & 1)) // 2, (ijk[1] - (ijk[1] & 1)) // 2, (ijk[2] - (ijk[2] & 1)) // 2)
    target = claim_entry(keys, occupied, overflow, slot, table_size, max_voxels, table_size, ijk[0], ijk[1], ijk[2])
    if target < 0:
        return
    wp.atomic_add(observations, target, count)
    wp.atomic_add(sums, target, old_sums[index])
    wp.atomic_max(frames, target, old_frames[index])
    wp.atomic_max(foreign, target, old_foreign[index])
    created[target] = epoch


@wp.kernel
def accepted_bounds(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    min_frames: int,
    min_neighbours: int,
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    frames: wp.array(dtype=wp.int32),
    neighbours: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3d),
    object_rotation: wp.array(dtype=wp.mat33d),
    object_translation: wp.array(dtype=wp.vec3d),
    lower: wp.array(dtype=wp.vec3d),
    upper: wp.array(dtype=wp.vec3d),
    accepted_count: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    slot = slots[tid // table_size]
    index = slot * table_size + tid % table_size
    count = observations[index]
    if keys[index] == EMPTY or count == 0:
        return
    if frames[index] < min_frames or neighbours[index] < min_neighbours:
        return
    point = sums[index] / wp.float64(count)
    local = object_rotation[slot] * point + object_translation[slot]
    wp.atomic_min(lower, slot, local)
    wp.atomic_max(upper, slot, local)
    wp.atomic_add(accepted_count, slot, 1)


@wp.kernel
def gather_tables(
    slots: wp.array(dtype=wp.int32),
    table_size: int,
    keys: wp.array(dtype=wp.int64),
    observations: wp.array(dtype=wp.int32),
    frames: wp.array(dtype=wp.int32),
    foreign: wp.array(dtype=wp.int32),
    neighbours: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3d),
    out_keys: wp.array(dtype=wp.int64),
    out_observations: wp.array(dtype=wp.int32),
    out_frames: wp.array(dtype=wp.int32),
    out_foreign: wp.array(dtype=wp.int32),
    out_neighbours: wp.array(dtype=wp.int32),
    out_sums: wp.array(dtype=wp.vec3d),
):
    """Copy the tables of `slots` one after another, so several clouds come back in one readback."""
    tid = wp.tid()
    index = slots[tid // table_size] * table_size + tid % table_size
    out_keys[tid] = keys[index]
    out_observations[tid] = observations[index]
    out_frames[tid] = frames[index]
    out_foreign[tid] = foreign[index]
    out_neighbours[tid] = neighbours[index]
    out_sums[tid] = sums[index]


_TABLE_FIELDS = {
    "keys": wp.int64,
    "observations": wp.int32,
    "frames": wp.int32,
    "foreign": wp.int32,
    "foreign_pending": wp.int32,
    "sums": wp.vec3d,
    "pending": wp.int32,
    "pending_sums": wp.vec3d,
    "neighbours": wp.int32,
    "created": wp.int32,
}
_SLOT_FIELDS = {
    "voxel_size": wp.float64,
    "occupied": wp.int32,
    "overflow": wp.int32,
    "active": wp.int32,
    "object_rotation": wp.mat33d,
    "object_translation": wp.vec3d,
    "lower": wp.vec3d,
    "upper": wp.vec3d,
    "accepted_count": wp.int32,
    "key_lower": wp.vec3i,
    "key_upper": wp.vec3i,
}
_ADDED_FIELDS = ("foreign", "foreign_pending", "key_lower", "key_upper")
"""Fields newer than the first checkpoints: absent in an older checkpoint, they start at zero."""


DENSE_LOOKUP_CELLS = 1 << 23
"""Largest key bounding box (cells) labelled through a dense index volume instead of a sorted search."""


def accepted_voxels_batched(parts, config: ObjectCloudConfig) -> list[np.ndarray]:
    """`kernels.host.pointcloud.accepted_voxels` of several clouds at once.

    parts: [(keys [N, 3] int64, frames [N], foreign frames [N], neighbours [N], voxel size m), ...].
    The undisputed candidates of every cloud are shifted apart (relative keys, then consecutive x ranges with a gap of 2 voxels) so no
    26-neighbourhood joins two clouds, labelled in one union-find, and compared with the largest
    component of their own cloud: the same flags as one reference call per cloud, with the numpy
    overhead paid once; then each cloud's disputed candidates join by rule (d). Falls back to
    per-cloud calls if the shifted keys would not fit the key range.
    """
    per_voxel = [candidate_voxels(frames, neighbours, config) for _, frames, _, neighbours, _ in parts]
    consistent = [label_consistent(frames, foreign, config) for _, frames, foreign, _, _ in parts]
    candidates = [base & agreed for base, agreed in zip(per_voxel, consistent)]
    shifted, owner, start = [], [], 0
    for index, ((keys, _, _, _, _), candidate) in enumerate(zip(parts, candidates)):
        keys = keys[candidate]
        if len(keys) == 0:
            continue
        relative = keys - keys.min(axis=0)
        extent = int(relative[:, 0].max())
        relative[:, 0] += start
        start += extent + 3
        if start >= KEY_OFFSET - 2:  # does not fit: stop shifting, fall back below
            break
        shifted.append(relative)
        owner.append(np.full(len(keys), index))
    results = [np.zeros(len(keys), bool) for keys, _, _, _, _ in parts]
    if not shifted:  # no undisputed candidate anywhere, so nothing for a disputed one to join
        return results
    shifted, owner = np.concatenate(shifted), np.concatenate(owner)
    if start >= KEY_OFFSET - 2 or shifted[:, 1:].max() >= KEY_OFFSET - 2 or config.min_component_fraction <= 0:
        return [accepted_voxels(keys, frames, neighbours, config, voxel_size, foreign_frames=foreign)
                for keys, frames, foreign, neighbours, voxel_size in parts]
    root = component_roots(shifted)
    sizes = np.bincount(root, minlength=len(root))[root]
    largest = np.zeros(len(parts), np.int64)
    np.maximum.at(largest, owner, sizes)
    min_voxels = np.array([min_component_voxels(config, voxel_size) for _, _, _, _, voxel_size in parts])
    flags = (sizes >= config.min_component_fraction * largest[owner]) | (sizes >= min_voxels[owner])
    for index, candidate in enumerate(candidates):
        results[index][candidate] = flags[owner == index]
    return [admit_disputed(keys, base, agreed, accepted)
            for (keys, _, _, _, _), base, agreed, accepted in zip(parts, per_voxel, consistent, results)]


def component_roots(keys: np.ndarray) -> np.ndarray:
    """[N] smallest index of each voxel's 26-connected component (the union-find of
    `kernels.host.pointcloud.large_components`)."""
    count = len(keys)
    first, second = [], []
    lower = keys.min(axis=0) - 1
    side = keys.max(axis=0) - lower + 2
    if int(np.prod(side)) <= DENSE_LOOKUP_CELLS:
        # Neighbour look-up through a dense index volume (one border cell on each side).
        volume = np.full(int(np.prod(side)), -1, np.int64)
        local = keys - lower
        flat = (local[:, 2] * side[1] + local[:, 1]) * side[0] + local[:, 0]
        volume[flat] = np.arange(count)
        for di, dj, dk in NEIGHBOUR_OFFSETS[:13]:  # one of each +/- pair
            other = volume[flat + (dk * side[1] + dj) * side[0] + di]
            found = other >= 0
            first.append(np.flatnonzero(found))
            second.append(other[found])
        return union_roots(np.concatenate(first), np.concatenate(second), count)
    return union_roots(*sorted_neighbour_pairs(keys), count)


class ObjectClouds:
    """Voxel clouds and boxes of all objects of a sequence; `integrate` once per frame."""

    def __init__(self, config: ObjectCloudConfig = ObjectCloudConfig(), device: str = "cpu",
                 initial_objects: int = 8):
        self.config = config
        self._tally = SightingTally(config)
        self.device = wp.get_device(device)
        self.table_size = 1 << int(np.ceil(np.log2(2 * config.max_voxels)))
        self._max_probes = min(self.table_size, MAX_PROBES)
        wp.load_module(module=__name__, device=self.device)
        self._slot_capacity = 0
        self._instance_ids: list[int] = []
        self._slot_of_id_host = np.full(MAX_INSTANCE_ID + 1, -1, np.int32)
        self.slot_of_id = wp.array(self._slot_of_id_host, dtype=wp.int32, device=self.device)
        self._lower = np.zeros((0, 3))
        self._upper = np.zeros((0, 3))
        self._tight_lower = np.zeros((0, 3))
        self._tight_upper = np.zeros((0, 3))
        self._has_box = np.zeros(0, bool)
        self._voxel_size = np.zeros(0)
        self._rotation = np.zeros((0, 3, 3))
        self._translation = np.zeros((0, 3))
        self._scratch = None
        self._depth = None
        self._instance = None
        self._band = None
        self._out_of_range = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._frame = 0
        self._epoch = 0
        self._grow_slots(max(1, initial_objects))

    # ---------------------------------------------------------------- storage
    def _grow_slots(self, needed: int) -> None:
        capacity = max(needed, 2 * self._slot_capacity)
        old = self._slot_capacity
        for name, dtype in _TABLE_FIELDS.items():
            size = capacity * self.table_size
            if name == "keys":
                array = wp.full(size, -1, dtype=wp.int64, device=self.device)
            else:
                array = wp.zeros(size, dtype=dtype, device=self.device)
            if old:
                wp.copy(array, getattr(self, name), count=old * self.table_size)
            setattr(self, name, array)
        for name, dtype in _SLOT_FIELDS.items():
            array = wp.zeros(capacity, dtype=dtype, device=self.device)
            if old:
                wp.copy(array, getattr(self, name), count=old)
            setattr(self, name, array)
        self._scratch = None
        self._slot_capacity = capacity

    def _add_object(self, instance_id: int) -> None:
        slot = len(self._instance_ids)
        if slot >= self._slot_capacity:
            self._grow_slots(slot + 1)
        self._instance_ids.append(instance_id)
        self._slot_of_id_host[instance_id] = slot
        self._lower = np.vstack([self._lower, np.full((1, 3), np.nan)])
        self._upper = np.vstack([self._upper, np.full((1, 3), np.nan)])
        self._tight_lower = np.vstack([self._tight_lower, np.full((1, 3), np.nan)])
        self._tight_upper = np.vstack([self._tight_upper, np.full((1, 3), np.nan)])
        self._has_box = np.append(self._has_box, False)
        self._voxel_size = np.append(self._voxel_size, self.config.voxel_size)
        self._rotation = np.concatenate([self._rotation, np.eye(3)[None]])
        self._translation = np.vstack([self._translation, np.zeros((1, 3))])
        self._upload_slot(slot)

    def _upload_slot(self, slot: int) -> None:
        self.voxel_size[slot: slot + 1].assign(self._voxel_size[slot: slot + 1])
        self.object_rotation[slot: slot + 1].assign(self._rotation[slot: slot + 1])
        self.object_translation[slot: slot + 1].assign(self._translation[slot: slot + 1])

    def _frame_arrays(self, depth: np.ndarray, instance: np.ndarray):
        if self._depth is None or self._depth.shape != depth.shape:
            self._depth = wp.array(depth, dtype=wp.float32, device=self.device)
            self._instance = wp.array(instance, dtype=wp.int32, device=self.device)
        else:
            self._depth.assign(depth)
            self._instance.assign(instance)
        return self._depth, self._instance

    def _behind_own_edge(self, depth: wp.array, instance: wp.array) -> wp.array:
        """[H, W] int32, 1 on the band behind an object's own depth edge (rule 2 of the reference)."""
        if self._band is None or self._band[0].shape != depth.shape:
            self._band = [wp.zeros(depth.shape, dtype=wp.int32, device=self.device) for _ in range(2)]
        band, spare = self._band
        if self.config.edge_window <= 0:
            band.zero_()
            return band
        jump, gap = float(self.config.edge_jump), int(self.config.edge_gap)
        wp.launch(own_edge_band, dim=depth.shape, device=self.device,
                  inputs=[depth, instance, jump, gap, 1, spare, band])
        for _ in range(self.config.edge_window - 1):
            wp.launch(own_edge_band, dim=depth.shape, device=self.device,
                      inputs=[depth, instance, jump, gap, 0, band, spare])
            band, spare = spare, band
        return band

    def _slot_list(self, slots) -> wp.array:
        return wp.array(np.asarray(slots, dtype=np.int32), dtype=wp.int32, device=self.device)

    # ---------------------------------------------------------------- per frame
    def integrate(self, depth, instance, intrinsics, T_wc) -> GrowthReport:
        """Add one frame (depth metres [H, W], instance ids [H, W], intrinsics, camera-to-world T_wc)."""
        depth = as_depth(depth)
        instance = as_label_image(instance, depth.shape, "instance")
        camera = as_intrinsics(intrinsics)
        pose = as_pose(T_wc)
        # The host needs the ids present to assign slots before the insertion launch, and the image
        # is on the host already: counting here costs ~1 ms and saves a device round trip.
        pixel_counts, counted = self._tally.count(instance, lambda i: self._slot_of_id_host[i] >= 0)
        new_ids = [int(i) for i in counted if self._slot_of_id_host[i] < 0]
        for instance_id in new_ids:
            self._add_object(instance_id)
        if new_ids:
            self.slot_of_id.assign(self._slot_of_id_host)
        report = GrowthReport(self._frame, pixel_counts, counted, np.zeros(0, np.int64),
                              np.zeros(0, np.int64), np.zeros(0, np.int64))
        self._frame += 1
        depth_array, instance_array = self._frame_arrays(depth, instance)
        rotation, translation = pose_arguments(pose)
        if len(counted) == 0:
            self._count_foreign(depth_array, instance_array, camera, rotation, translation)
            return report

        slots = self._slot_of_id_host[counted]
        active = np.zeros(self._slot_capacity, np.int32)
        active[slots] = 1
        behind_edge = self._behind_own_edge(depth_array, instance_array)
        coarsened = np.zeros(self._slot_capacity, bool)
        pruned = np.zeros(self._slot_capacity, bool)
        self._out_of_range.zero_()
        for attempt in range(self.config.max_coarsenings + 3):
            self.active.assign(active)
            wp.launch(
                insert_pixels, dim=depth.shape, device=self.device,
                inputs=[depth_array, instance_array, self.slot_of_id, self.active, self.voxel_size,
                        intrinsics_argument(camera), rotation, translation, self.table_size,
                        self.config.max_voxels, self._max_probes, behind_edge, self.keys, self.occupied, self.overflow,
                        self.pending, self.pending_sums, self._out_of_range],
            )
            if self._out_of_range.numpy()[0]:
                self._rebuild(slots, halve=False, keep_unconfirmed=True)  # roll the frame back
                raise ValueError(
                    f"frame {self._frame - 1}: points lie beyond {KEY_OFFSET - 2} voxels from the origin "
                    "(check depth units and T_wc translation)"
                )
            overflowed = np.flatnonzero((self.overflow.numpy() != 0) & (active != 0))
            if len(overflowed) == 0:
                break
            if attempt > self.config.max_coarsenings + 1:
                ids = [self._instance_ids[s] for s in overflowed]
                raise RuntimeError(f"objects {ids}: cloud exceeds max_voxels after "
                                   f"{self.config.max_coarsenings} coarsenings")
            can_prune = overflowed[~pruned[overflowed]] if self.config.min_frames > 1 else overflowed[:0]
            grow = np.setdiff1d(overflowed, can_prune)
            if len(can_prune):
                self._rebuild(can_prune, halve=False)
                pruned[can_prune] = True
            if len(grow):
                self._rebuild(grow, halve=True)
                coarsened[grow] = True
            active = np.zeros(self._slot_capacity, np.int32)
            active[overflowed] = 1

        slot_list = self._slot_list(slots)
        self._epoch += 1
        dim = len(slots) * self.table_size
        wp.launch(commit_pending, dim=dim, device=self.device,
                  inputs=[slot_list, self.table_size, self._epoch, self.pending, self.pending_sums,
                          self.observations, self.frames, self.sums, self.created])
        wp.launch(count_new_neighbours, dim=dim, device=self.device,
                  inputs=[slot_list, self.table_size, self._epoch, self.keys, self.created, self.neighbours])
        self._count_foreign(depth_array, instance_array, camera, rotation, translation, slot_list)
        grew = self._update_boxes(slots)
        ids = self.instance_ids
        report.grew = np.sort(ids[slots[grew[0]]])
        report.new_boxes = np.sort(ids[slots[grew[1]]])
        report.coarsened = np.sort(ids[np.flatnonzero(coarsened)])
        return report

    def _count_foreign(self, depth: wp.array, instance: wp.array, camera, rotation, translation,
                       committed: wp.array | None = None) -> None:
        """Rule (d): the voxels the `committed` slots created in this frame start with the other
        clouds' frames at their point; then one foreign frame for every committed voxel that a
        pixel of another label falls into, over every cloud (counted in this frame or not)."""
        slot_count = len(self._instance_ids)
        if self.config.max_foreign_ratio <= 0 or slot_count == 0:
            return
        self.key_lower.fill_(wp.vec3i(KEY_OFFSET, KEY_OFFSET, KEY_OFFSET))
        self.key_upper.fill_(wp.vec3i(-KEY_OFFSET, -KEY_OFFSET, -KEY_OFFSET))
        size = slot_count * self.table_size
        wp.launch(stored_key_bounds, dim=size, device=self.device,
                  inputs=[self.table_size, self.keys, self.observations, self.key_lower, self.key_upper])
        if committed is not None:
            wp.launch(seed_foreign, dim=committed.shape[0] * self.table_size, device=self.device,
                      inputs=[committed, self.table_size, self._epoch, slot_count, self.voxel_size, self.key_lower,
                              self.key_upper, self.keys, self.observations, self.frames, self.sums, self.created,
                              self.foreign])
        wp.launch(mark_foreign, dim=depth.shape, device=self.device,
                  inputs=[depth, instance, self.slot_of_id, slot_count, self.voxel_size, self.key_lower,
                          self.key_upper, intrinsics_argument(camera), rotation, translation, self.table_size,
                          self.keys, self.observations, self.foreign_pending])
        wp.launch(commit_foreign, dim=size, device=self.device, inputs=[self.foreign_pending, self.foreign])

    def _rebuild(self, slots: np.ndarray, halve: bool, keep_unconfirmed: bool = False) -> None:
        """Drop this frame's pending points and, unless halve or keep_unconfirmed, the voxels seen in
        fewer than min_frames frames; with halve, merge into voxels twice as large."""
        if self._scratch is None:
            self._scratch = {name: wp.empty_like(getattr(self, name))
                             for name in ("keys", "observations", "frames", "foreign", "sums")}
        for name, array in self._scratch.items():
            wp.copy(array, getattr(self, name))
        slot_list = self._slot_list(slots)
        dim = len(slots) * self.table_size
        wp.launch(clear_slots, dim=dim, device=self.device,
                  inputs=[slot_list, self.table_size, self.keys, self.observations, self.frames, self.foreign,
                          self.foreign_pending, self.sums, self.pending, self.pending_sums, self.neighbours,
                          self.created, self.occupied, self.overflow, self.voxel_size, 2.0 if halve else 1.0])
        self._epoch += 1
        wp.launch(reinsert_coarser, dim=dim, device=self.device,
                  inputs=[slot_list, self.table_size, self.config.max_voxels, self._epoch, int(halve),
                          0 if halve or keep_unconfirmed else self.config.min_frames, self._scratch["keys"], self._scratch["observations"], self._scratch["frames"],
                          self._scratch["foreign"], self._scratch["sums"], self.keys, self.occupied, self.overflow,
                          self.observations, self.frames, self.foreign, self.sums, self.created])
        wp.launch(count_new_neighbours, dim=dim, device=self.device,
                  inputs=[slot_list, self.table_size, self._epoch, self.keys, self.created, self.neighbours])
        if halve:
            self._voxel_size[slots] *= 2.0

    def _accepted_bounds(self, slots: np.ndarray):
        self.lower.fill_(wp.vec3d(np.inf, np.inf, np.inf))
        self.upper.fill_(wp.vec3d(-np.inf, -np.inf, -np.inf))
        self.accepted_count.zero_()
        wp.launch(accepted_bounds, dim=len(slots) * self.table_size, device=self.device,
                  inputs=[self._slot_list(slots), self.table_size, self.config.min_frames,
                          self.config.min_neighbours, self.keys, self.observations, self.frames,
                          self.neighbours, self.sums, self.object_rotation, self.object_translation,
                          self.lower, self.upper, self.accepted_count])
        return self.lower.numpy()[slots], self.upper.numpy()[slots], self.accepted_count.numpy()[slots] > 0

    def _update_boxes(self, slots: np.ndarray):
        # The device bounds cover every voxel passing rules (a) and (b); when they fit the box, so
        # does the subset passing (c) and (d), so the host-side component rule and label vote run
        # only for objects whose box is about to grow (rare, thanks to the margin).
        points_lower, points_upper, has_points = self._accepted_bounds(slots)
        had_box = self._has_box[slots].copy()
        arguments = (self._lower[slots], self._upper[slots], self._tight_lower[slots], self._tight_upper[slots],
                     had_box)
        half_voxel = 0.5 * self._voxel_size[slots]
        may_grow = grow_boxes(*arguments, points_lower, points_upper, has_points, half_voxel,
                              self.config.box_margin).grew
        positions = np.flatnonzero(may_grow)
        for position, cloud in zip(positions, self._read_clouds(slots[positions])):
            local = cloud.points[cloud.accepted] @ self._rotation[slots[position]].T \
                + self._translation[slots[position]]
            points_lower[position], points_upper[position] = local.min(axis=0), local.max(axis=0)
        update = grow_boxes(*arguments, points_lower, points_upper, has_points, half_voxel, self.config.box_margin)
        lower, upper, grew = update.lower, update.upper, update.grew
        self._tight_lower[slots], self._tight_upper[slots] = update.tight_lower, update.tight_upper
        self._lower[slots], self._upper[slots] = lower, upper
        self._has_box[slots] |= grew
        return grew, grew & ~had_box

    # ---------------------------------------------------------------- checkpoints
    _HOST_STATE = ("_slot_of_id_host", "_lower", "_upper", "_tight_lower", "_tight_upper", "_has_box",
                   "_voxel_size", "_rotation", "_translation")

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every device and host array plus counters, so a resumed run integrates identically."""
        state = {f"device_{name}": getattr(self, name).numpy() for name in (*_TABLE_FIELDS, *_SLOT_FIELDS)}
        state.update({f"host_{name}": np.array(getattr(self, name)) for name in self._HOST_STATE})
        state["host__instance_ids"] = np.array(self._instance_ids, np.int64)
        state["host_counters"] = np.array([self._slot_capacity, self._frame, self._epoch, self.table_size], np.int64)
        state.update({f"host_{name}": value for name, value in self._tally.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        capacity, frame, epoch, table_size = (int(v) for v in state["host_counters"])
        if table_size != self.table_size:
            raise ValueError(f"checkpoint cloud table size {table_size} != {self.table_size}: "
                             f"the run's max_voxels setting changed")
        for name, dtype in {**_TABLE_FIELDS, **_SLOT_FIELDS}.items():
            key = f"device_{name}"
            if key not in state and name in _ADDED_FIELDS:
                length = capacity * (self.table_size if name in _TABLE_FIELDS else 1)
                setattr(self, name, wp.zeros(length, dtype=dtype, device=self.device))
                continue
            setattr(self, name, wp.array(state[key], dtype=dtype, device=self.device))
        for name in self._HOST_STATE:
            setattr(self, name, np.array(state[f"host_{name}"]))
        self._instance_ids = [int(i) for i in state["host__instance_ids"]]
        self._tally.load_state_dict({key[len("host_"):]: value for key, value in state.items()
                                     if key.startswith("host_tally_")})
        self.slot_of_id = wp.array(self._slot_of_id_host, dtype=wp.int32, device=self.device)
        self._slot_capacity, self._frame, self._epoch = capacity, frame, epoch
        self._scratch = None

    # ---------------------------------------------------------------- queries
    @property
    def instance_ids(self) -> np.ndarray:
        """[K] int64 instance ids in slot order."""
        return np.array(self._instance_ids, dtype=np.int64)

    def _slot(self, instance_id: int) -> int:
        slot = self._slot_of_id_host[int(instance_id)] if 0 < int(instance_id) <= MAX_INSTANCE_ID else -1
        if slot < 0:
            raise KeyError(f"instance id {instance_id} has no cloud (no frame counted for it: "
                           f"never {self.config.min_mask_pixels} mask pixels in a frame, nor enough in sum)")
        return int(slot)

    def set_object_frame(self, instance_id: int, rotation, translation) -> None:
        """Use x_obj = rotation @ x_world + translation for this object's box (library objects).

        The box is rebuilt from the accepted voxels in the new frame (with the growth margin).
        """
        slot = self._slot(instance_id)
        self._rotation[slot], self._translation[slot] = check_object_frame(rotation, translation)
        self._upload_slot(slot)
        self._has_box[slot] = False
        self._lower[slot] = self._upper[slot] = np.nan
        self._tight_lower[slot] = self._tight_upper[slot] = np.nan
        self._update_boxes(np.array([slot]))

    def voxel_size_of(self, instance_id: int) -> float:
        return float(self._voxel_size[self._slot(instance_id)])

    def cloud(self, instance_id: int) -> VoxelCloud:
        """The object's voxel cloud (voxel means in world coordinates), copied to the host."""
        return sort_cloud(self._read_cloud(self._slot(instance_id)))

    def _read_clouds(self, slots) -> list[VoxelCloud]:
        """The clouds of `slots` (unsorted), gathered on the device and copied back together (one
        readback per field instead of one per field and object), with rule (c) evaluated for all
        of them in one batched component labelling."""
        slots = np.asarray(slots, np.int32)
        if len(slots) == 0:
            return []
        size = len(slots) * self.table_size
        gathered = self._gather_scratch(size)
        wp.launch(gather_tables, dim=size, device=self.device,
                  inputs=[self._slot_list(slots), self.table_size, self.keys, self.observations, self.frames,
                          self.foreign, self.neighbours, self.sums, *gathered])
        keys_all, observations_all, frames_all, foreign_all, neighbours_all, sums_all = (
            array[:size].numpy() for array in gathered)
        parts = []
        for position, slot in enumerate(slots):
            part = slice(position * self.table_size, (position + 1) * self.table_size)
            keys, observations = keys_all[part], observations_all[part].astype(np.int64)
            used = (keys != -1) & (observations > 0)
            keys, observations = keys[used], observations[used]
            points = sums_all[part][used] / observations[:, None]
            mask = (1 << KEY_BITS) - 1
            ijk = (np.stack([(keys >> (KEY_BITS * axis)) & mask for axis in range(3)], axis=1) - KEY_OFFSET)
            parts.append((int(slot), ijk.astype(np.int64), points, observations,
                          frames_all[part][used].astype(np.int64), foreign_all[part][used].astype(np.int64),
                          neighbours_all[part][used].astype(np.int64)))
        accepted = accepted_voxels_batched([(ijk, frames, foreign, neighbours, float(self._voxel_size[slot]))
                                            for slot, ijk, _, _, frames, foreign, neighbours in parts], self.config)
        return [VoxelCloud(float(self._voxel_size[slot]), ijk, points, observations, frames, foreign, neighbours, flags)
                for (slot, ijk, points, observations, frames, foreign, neighbours), flags in zip(parts, accepted)]

    def _gather_scratch(self, size: int):
        current = getattr(self, "_gathered", None)
        if current is None or current[0].shape[0] < size:
            capacity = max(size, 2 * (0 if current is None else current[0].shape[0]))
            current = tuple(wp.empty(capacity, dtype=dtype, device=self.device)
                            for dtype in (wp.int64, wp.int32, wp.int32, wp.int32, wp.int32, wp.vec3d))
            self._gathered = current
        return current

    def _read_cloud(self, slot: int) -> VoxelCloud:
        part = slice(slot * self.table_size, (slot + 1) * self.table_size)
        keys = self.keys[part].numpy()
        observations = self.observations[part].numpy().astype(np.int64)
        used = (keys != -1) & (observations > 0)
        keys, observations = keys[used], observations[used]
        frames = self.frames[part].numpy()[used].astype(np.int64)
        foreign = self.foreign[part].numpy()[used].astype(np.int64)
        neighbours = self.neighbours[part].numpy()[used].astype(np.int64)
        points = self.sums[part].numpy()[used] / observations[:, None]
        mask = (1 << KEY_BITS) - 1
        ijk = np.stack([(keys >> (KEY_BITS * axis)) & mask for axis in range(3)], axis=1) - KEY_OFFSET
        ijk = ijk.astype(np.int64)
        accepted = accepted_voxels(ijk, frames, neighbours, self.config, float(self._voxel_size[slot]),
                                   foreign_frames=foreign)
        return VoxelCloud(float(self._voxel_size[slot]), ijk, points, observations, frames, foreign, neighbours,
                          accepted)

    def boxes(self) -> ObjectBoxes:
        """All boxes in slot order (object frame; NaN where an object has no box yet)."""
        return ObjectBoxes(self.instance_ids, self._lower.copy(), self._upper.copy(), self._has_box.copy(),
                           self._rotation.copy(), self._translation.copy())
