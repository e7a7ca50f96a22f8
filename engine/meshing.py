"""Coloured meshes from object models: occupancy on a lattice -> marching cubes -> colour MLP.

An object's lattice can cover a region of its cube only (`region`: its box, cube coordinates) rather
than the whole bounding cube the grids span. The region's lattice is the whole cube's lattice cut
to the nodes around the region, not padded there, so the surface ends open at the region's faces
(no cap closes it), as a TSDF volume cropped to the box does, and is the whole-cube mesh inside.
Small disconnected pieces are then dropped by `drop_small_components`' rule.

With free-space evidence (`FreeSpaceEvidence`: the object's keyframes), lattice nodes that keyframe
depth saw through are emptied before marching cubes: a surface cannot stand where a camera saw
past it to something farther away (floaters, surfaces that bulge towards the camera). With depth
evidence (`engine.depth_refinement`), the vertices that keyframes show are then moved onto the
measured depth. With mirror evidence (`engine.symmetry`: the object's symmetry planes), the
lattice nodes no keyframe observes first take the occupancy of their observed mirror images. With a
support plane (`engine.support`: the surface the object rests on), the
occupancy below it is emptied first, so the mesh closes on the support instead of reaching under it.
"""
import dataclasses

import numpy as np
import trimesh

from engine.depth_refinement import DepthEvidence, refine_to_depth
from engine.objects import cube_to_world
from engine.support import cut_below
from engine.symmetry import MirrorEvidence, mirrored_occupancy
from kernels.host.marching_cubes import OCCUPANCY_LEVEL
from kernels.warp.marching_cubes import marching_cubes
from kernels.warp.reprojection import seen_through_counts

MIN_LATTICE_SIDE = 8
"""Fewest lattice vertices along an axis (a sliver of a box still gets a few cells)."""


@dataclasses.dataclass
class Extraction:
    """One model's mesh and what became of the lattice on the way."""

    mesh: trimesh.Trimesh | None
    """World-frame, vertex-coloured; None when nothing is left (see the fields below)."""
    occupancy_min: float
    """Smallest occupancy on the lattice."""
    occupancy_max: float
    """Largest occupancy on the lattice (below OCCUPANCY_LEVEL: the model holds no surface there)."""
    components_dropped: int = 0
    """Disconnected pieces removed by the small-component rule."""
    area_dropped_m2: float = 0.0
    """Their total area, m^2."""
    nodes_mirrored: int = 0
    """Lattice nodes no keyframe observes that their mirror images raised above the surface level."""
    mirror_planes: list = dataclasses.field(default_factory=list)
    """The `engine.symmetry.MirrorPlane`s the lattice was completed with (empty: none)."""
    nodes_carved: int = 0
    """Lattice nodes emptied because keyframe depth saw through them (free-space evidence)."""
    vertices_refined: int = 0
    """Mesh vertices moved onto the measured depth (depth evidence)."""
    mean_refinement_m: float = 0.0
    """Their mean absolute shift, metres."""
    support_height_m: float | None = None
    """Height along up of the support plane the mesh was cut at, metres (None: not cut)."""
    outvoted_share: float | None = None
    """Set when the object was not meshed as a spurious mask: the share of its confirmed voxels
    that kept their label under the label vote (objects.min_label_consistent_share)."""

    def why_empty(self) -> str:
        """Why `mesh` is None, in words (empty string when there is a mesh)."""
        if self.mesh is not None:
            return ""
        if self.outvoted_share is not None:
            return (f"spurious mask: {100 * self.outvoted_share:.0f} % of its confirmed voxels keep its label, "
                    f"the frames that see the others label them otherwise")
        if self.occupancy_max <= OCCUPANCY_LEVEL:
            return f"no surface: occupancy below {OCCUPANCY_LEVEL} everywhere in its box (max {self.occupancy_max:.2f})"
        if self.occupancy_min > OCCUPANCY_LEVEL:
            return f"no surface: occupancy above {OCCUPANCY_LEVEL} everywhere in its box (min {self.occupancy_min:.2f})"
        return "no surface in its box"


@dataclasses.dataclass
class FreeSpaceEvidence:
    """Depth views that may empty lattice nodes: a node is free when at least `min_views` of them
    saw through it (`kernels.warp.reprojection.seen_through_counts`)."""

    views: list
    """(depth [H, W] metres, T_wc 4x4) of the object's keyframes."""
    intrinsics: object
    """Camera intrinsics of the views (kernels.common.camera.Intrinsics)."""
    tolerance_m: float
    """A node must lie this far in front of the measured depth to count as seen through, metres."""
    window_px: int
    """The measured depth is the smallest valid one within this many pixels (silhouettes)."""
    min_views: int
    """Views that must have seen through a node before it is emptied."""

    def free(self, points_world: np.ndarray, warp_device: str) -> np.ndarray:
        if not self.views:
            return np.zeros(len(points_world), bool)
        counts = seen_through_counts(points_world, self.views, self.intrinsics, self.tolerance_m, self.window_px,
                                     warp_device)
        return counts >= self.min_views


def lattice_side(world_to_cube: np.ndarray, voxel_size_m: float, max_side: int) -> int:
    """Lattice vertices per side for a cube of the transform's size at `voxel_size_m` spacing."""
    cube_side_m = 1.0 / np.linalg.norm(world_to_cube[:, :3], axis=1).max()
    return int(np.clip(np.ceil(cube_side_m / voxel_size_m) + 1, MIN_LATTICE_SIDE, max_side))


def region_indices(region: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last node index along each axis of the cube lattice of `side` nodes covering
    `region` (lower xyz, upper xyz, cube coordinates): the nodes of the whole-cube lattice, so a
    clipped mesh is the unclipped one inside the region."""
    cells = side - 1
    first = np.clip(np.floor(np.asarray(region[:3]) * cells + 1e-9), 0, cells - 1).astype(int)
    last = np.clip(np.ceil(np.asarray(region[3:]) * cells - 1e-9), first + 1, cells).astype(int)
    return first, last


def drop_small_components(mesh: trimesh.Trimesh, min_area_frac: float) -> tuple[trimesh.Trimesh, int, float]:
    """Remove every connected piece whose area is below `min_area_frac` of the largest piece's
    (floaters: blobs the model left in free space, detached from the object's surface).

    Returns (kept mesh, pieces dropped, area dropped in m^2); `min_area_frac` 0 keeps everything."""
    if min_area_frac <= 0 or len(mesh.faces) == 0:
        return mesh, 0, 0.0
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    areas = np.bincount(labels, weights=mesh.area_faces)
    small = areas < min_area_frac * areas.max()
    if not small.any():
        return mesh, 0, 0.0
    keep = ~small[labels]
    kept = mesh.submesh([np.flatnonzero(keep)], append=True)
    return kept, int(small.sum()), float(areas[small].sum())


def extract(group, slot: int, voxel_size_m: float, max_side: int = 256, warp_device: str = "cpu",
            region: np.ndarray | None = None, min_component_area_frac: float = 0.0,
            close_cuts: bool = False, free_space: FreeSpaceEvidence | None = None,
            depth: DepthEvidence | None = None, support_plane: tuple | None = None,
            mirror: MirrorEvidence | None = None) -> Extraction:
    """The 0.5-level set of one model's occupancy, in world coordinates, vertex-coloured.

    region: the part of the model's unit cube to mesh (lower xyz, upper xyz, cube coordinates;
    `engine.objects.box_in_cube` of the object's box): the mesh is cut open at the first lattice
    planes on or outside its faces (at most one lattice spacing beyond them). None: the whole
    cube, closed at its faces (the paper's extraction).
    min_component_area_frac: see `drop_small_components`.
    close_cuts: close the surface at the region's faces too (caps where the model is occupied).
    free_space: empty the lattice nodes its views saw through (None: the model's occupancy as is).
    depth: move the vertices its views show onto their depth (`engine.depth_refinement`; None: the
    marching-cubes vertices as they are). Colours are read at the moved vertices.
    support_plane: (up [3], height m): empty the lattice below this horizontal plane, so the mesh
    closes on it (`engine.support.cut_below`; None: no cut).
    mirror: complete the nodes no keyframe observes from their observed mirror images, inside
    `region` (`engine.symmetry.mirrored_occupancy`; None or no planes: the model as is).
    """
    world_to_cube = group.models.transforms([slot])[0]
    side = lattice_side(world_to_cube, voxel_size_m, max_side)
    clipped = region is not None
    first, last = region_indices(region, side) if clipped else (np.zeros(3, int), np.full(3, side - 1))
    axes = [np.arange(first[i], last[i] + 1) / (side - 1) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    occupancy, _ = group.kernels.query_points(group.models, grid, slot, points_are_world=False, with_color=False)
    occupancy = np.asarray(occupancy).reshape(tuple(last - first + 1))
    lattice_to_cube = np.diag([1.0 / (side - 1)] * 3 + [1.0])
    lattice_to_cube[:3, 3] = first / (side - 1)
    cube_to_world_map = cube_to_world(world_to_cube)
    lattice_to_world = cube_to_world_map @ lattice_to_cube
    result = Extraction(None, float(occupancy.min()), float(occupancy.max()))
    mirroring = mirror is not None and len(mirror.planes) > 0
    if free_space is not None or support_plane is not None or mirroring:
        nodes_world = grid @ cube_to_world_map[:3, :3].T + cube_to_world_map[:3, 3]
    if mirroring:
        bounds = np.asarray(region, np.float64) if clipped else np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])

        def inside(points_world):
            cube = points_world @ world_to_cube[:3, :3].T + world_to_cube[:3, 3]
            return np.all((cube >= bounds[:3]) & (cube <= bounds[3:]), axis=1)

        def query(points_world):
            return group.kernels.query_points(group.models, points_world, slot, points_are_world=True,
                                              with_color=False)[0]

        flat, result.nodes_mirrored = mirrored_occupancy(occupancy.reshape(-1), nodes_world, mirror, query, inside,
                                                         warp_device)
        occupancy = flat.reshape(occupancy.shape)
        result.mirror_planes = list(mirror.planes)
    if free_space is not None:
        free = free_space.free(nodes_world, warp_device).reshape(occupancy.shape)
        result.nodes_carved = int(np.count_nonzero(free & (occupancy > OCCUPANCY_LEVEL)))
        occupancy = np.where(free, np.zeros((), occupancy.dtype), occupancy)
    if support_plane is not None:
        up, height = support_plane
        spacing_m = np.linalg.norm(lattice_to_world[:3, 0])
        occupancy = cut_below(occupancy, (nodes_world @ np.asarray(up, np.float64)).reshape(occupancy.shape),
                              height, spacing_m)
        result.support_height_m = float(height)
    # Unpadded, the surface stops at the lattice's faces: a cut at the box, not a cap.
    vertices, faces = marching_cubes(occupancy, lattice_to_world, pad=close_cuts or not clipped, device=warp_device)
    if len(faces) == 0:
        return result
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh, result.components_dropped, result.area_dropped_m2 = drop_small_components(mesh, min_component_area_frac)
    if len(mesh.faces) == 0:
        return result
    if depth is not None:
        mesh, refinement = refine_to_depth(mesh, depth)
        result.vertices_refined, result.mean_refinement_m = refinement.vertices_moved, refinement.mean_shift_m
    _, rgb = group.kernels.query_points(group.models, np.asarray(mesh.vertices), slot, points_are_world=True,
                                        with_color=True)
    colors = np.concatenate([np.clip(np.rint(rgb * 255), 0, 255), np.full((len(rgb), 1), 255)], axis=1)
    mesh.visual.vertex_colors = colors.astype(np.uint8)
    result.mesh = mesh
    return result


def extract_mesh(group, slot: int, voxel_size_m: float, max_side: int = 256, warp_device: str = "cpu",
                 region: np.ndarray | None = None, min_component_area_frac: float = 0.0) -> trimesh.Trimesh | None:
    """`extract(...).mesh`: the mesh alone (None when the model holds no surface)."""
    return extract(group, slot, voxel_size_m, max_side, warp_device, region, min_component_area_frac).mesh


def scene_mesh(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    meshes = [mesh for mesh in meshes if mesh is not None and len(mesh.faces)]
    if not meshes:
        return trimesh.Trimesh()
    return trimesh.util.concatenate(meshes)
