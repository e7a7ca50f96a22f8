"""Scene composition: instantiate assets and place them without interpenetration.

Every object occupies a box: an oriented rectangle in the xy plane (its object-frame xy bounds turned
by its yaw) times a z interval. Two objects conflict when their z intervals overlap and their
rectangles intersect (separating-axis test), so an object standing on a table (z intervals touching)
is fine and nothing is ever pushed into another object's box. The box contains the mesh's convex
hull, which is also what MuJoCo collides, so settled scenes stay consistent with this rule.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from scenes import assets
from scenes.assets.asset import make_trimesh
from scenes.assets.geometry import place_on_ground
from scenes.spec import ObjectSpec, SceneSpec

PLACEMENT_TRIES = 400
WALL_MARGIN = 0.02
"""Gap kept between objects and walls, metres."""
SUPPORT_MARGIN = 0.01
"""Gap kept between an object's footprint and the edge of its support's top, metres."""
UNEVEN_SUPPORT = 0.03
"""An object only stands where its support's surface under its footprint varies by less than this, metres."""
OVERLAP_TOLERANCE = 1e-4
"""z intervals overlapping by less than this (metres) count as touching, not overlapping."""


class PlacementError(RuntimeError):
    """The objects of a spec cannot be placed as asked (named in the message)."""


@dataclasses.dataclass
class SceneObject:
    instance_id: int
    """Instance id in the segmentation images (1, 2, ...; 0 is the background)."""
    spec: ObjectSpec
    asset: object
    """The `scenes.assets.Asset` (mesh in the object frame, bottom centre at the origin, z up)."""
    T_world_object: np.ndarray
    """4x4 object-to-world pose."""

    @property
    def name(self) -> str:
        return self.spec.name


def rotation_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(position: np.ndarray, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_z(yaw)
    T[:3, 3] = position
    return T


def yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


@dataclasses.dataclass(frozen=True)
class Box:
    """Oriented xy rectangle (centre, half extents, yaw) times a z interval, world frame."""

    centre: np.ndarray
    half: np.ndarray
    yaw: float
    z_range: tuple[float, float]

    def corners(self) -> np.ndarray:
        signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
        return self.centre + (signs * self.half) @ rotation_z(self.yaw)[:2, :2].T

    def axes(self) -> np.ndarray:
        return rotation_z(self.yaw)[:2, :2].T


def boxes_overlap(a: Box, b: Box) -> bool:
    if min(a.z_range[1], b.z_range[1]) - max(a.z_range[0], b.z_range[0]) <= OVERLAP_TOLERANCE:
        return False
    ca, cb = a.corners(), b.corners()
    for axis in np.concatenate([a.axes(), b.axes()]):
        pa, pb = ca @ axis, cb @ axis
        if pa.max() <= pb.min() or pb.max() <= pa.min():
            return False
    return True


def object_box(mesh_bounds: np.ndarray, T_world_object: np.ndarray) -> Box:
    """Box of an object; tilted objects (after settling) get their world axis-aligned bounds."""
    if abs(T_world_object[2, 2] - 1.0) < 1e-9:
        lo, hi = mesh_bounds
        centre_local = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        centre = T_world_object[:3, :3] @ centre_local + T_world_object[:3, 3]
        z0 = T_world_object[2, 3]
        return Box(centre[:2], (hi[:2] - lo[:2]) / 2, yaw_of(T_world_object), (z0 + lo[2], z0 + hi[2]))
    lo, hi = mesh_bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ T_world_object[:3, :3].T + T_world_object[:3, 3]
    wlo, whi = world.min(0), world.max(0)
    return Box((wlo[:2] + whi[:2]) / 2, (whi[:2] - wlo[:2]) / 2, 0.0, (wlo[2], whi[2]))


@dataclasses.dataclass(frozen=True)
class Support:
    """What objects stand on: the floor or an object's top; a rectangle in the support's frame."""

    name: str
    """'floor' or the supporting object's name (excluded from overlap tests: it is touched on purpose)."""
    T_world_support: np.ndarray
    """Support frame: z up, origin at the supporting object's base (the world for the floor)."""
    lo: np.ndarray
    hi: np.ndarray
    mesh: object = None
    """Supporting object's mesh in the support frame (None for the floor: height 0)."""

    def contains(self, corners_local: np.ndarray) -> bool:
        return bool(np.all(corners_local >= self.lo + SUPPORT_MARGIN) and np.all(corners_local <= self.hi - SUPPORT_MARGIN))

    def heights_under(self, points_xy: np.ndarray) -> np.ndarray:
        """Top support surface height above each of `points_xy` (support frame), metres."""
        if self.mesh is None:
            return np.zeros(len(points_xy))
        return surface_heights(self.mesh, points_xy)


def surface_heights(mesh, points_xy: np.ndarray) -> np.ndarray:
    """Per point of `points_xy` [N, 2], the height of the top surface of `mesh` there: a vertical ray
    cast down onto its triangles (the max z of those vertically above/below the point); -inf where
    the ray misses the mesh (off the edge of a round table top), which no object may stand on."""
    triangles = np.asarray(mesh.triangles)  # [F, 3, 3]
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    v0, v1 = (b - a)[:, :2], (c - a)[:, :2]
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    usable = np.abs(det) > 1e-12  # vertical triangles cover no area seen from above
    a, v0, v1, det = a[usable], v0[usable], v1[usable], det[usable]
    dz1, dz2 = (b - triangles[:, 0])[usable, 2], (c - triangles[:, 0])[usable, 2]
    p = points_xy[:, None, :] - a[None, :, :2]
    beta = (p[..., 0] * v1[:, 1] - p[..., 1] * v1[:, 0]) / det
    gamma = (v0[:, 0] * p[..., 1] - v0[:, 1] * p[..., 0]) / det
    inside = (beta >= -1e-9) & (gamma >= -1e-9) & (beta + gamma <= 1 + 1e-9)
    z = a[None, :, 2] + beta * dz1 + gamma * dz2
    return np.max(np.where(inside, z, -np.inf), axis=1)


def floor_support(spec: SceneSpec) -> Support:
    half = np.array(spec.room.size) / 2 - WALL_MARGIN
    return Support("floor", np.eye(4), -half, half)


def object_support(obj: SceneObject) -> Support:
    mesh = obj.asset.mesh
    lo, hi = mesh.bounds
    T = pose(obj.T_world_object[:3, 3], yaw_of(obj.T_world_object))
    if abs(obj.T_world_object[2, 2] - 1.0) > 1e-9:  # settled with a tilt: use the mesh as it now stands
        R_rel = T[:3, :3].T @ obj.T_world_object[:3, :3]
        mesh = mesh.copy()
        mesh.vertices = mesh.vertices @ R_rel.T
        lo, hi = mesh.bounds
    return Support(obj.name, T, lo[:2].copy(), hi[:2].copy(), mesh)


def build_objects(spec: SceneSpec, seed: int) -> list[SceneObject]:
    """Instantiate every object's asset (seeded per object) and place all of them."""
    objects = []
    for index, obj_spec in enumerate(spec.objects):
        rng = np.random.default_rng([seed, 10, index])
        if obj_spec.mesh is not None:
            asset = assets.load_user_mesh(obj_spec.mesh, obj_spec.texture, scale=obj_spec.scale,
                                          category=obj_spec.category)
        else:
            asset = assets.make_asset(obj_spec.category, rng)
        if obj_spec.tilt is not None:
            asset = tilted(asset, np.array(obj_spec.tilt))
        objects.append(SceneObject(index + 1, obj_spec, asset, np.eye(4)))
    rng = np.random.default_rng([seed, 11])
    placed: list[SceneObject] = []
    for obj in objects:
        obj.T_world_object = place(obj, spec, placed, rng)
        placed.append(obj)
    return objects


def tilted(asset, rotation: np.ndarray):
    """`asset` with its mesh rotated by `rotation` (roll/pitch of a spec's full rotation) and resting on
    its lowest point again; vertex order, UVs and texture are kept."""
    vertices = place_on_ground(np.asarray(asset.mesh.vertices) @ np.asarray(rotation).T)
    return dataclasses.replace(asset, mesh=make_trimesh(vertices, asset.mesh.faces))


def _support_of(obj: SceneObject, spec: SceneSpec, placed: list[SceneObject]) -> Support:
    if obj.spec.on == "floor":
        return floor_support(spec)
    return object_support(next(p for p in placed if p.name == obj.spec.on))


def place(obj: SceneObject, spec: SceneSpec, others: list[SceneObject], rng: np.random.Generator,
          avoid: np.ndarray | None = None, min_shift: float = 0.0) -> np.ndarray:
    """Pose for `obj` on its support not overlapping `others`; random where the spec leaves it open.

    `avoid`/`min_shift`: for rearrangement, the new position must be at least `min_shift` metres from
    `avoid` (the old position).
    """
    bounds = obj.asset.mesh.bounds
    support = None if obj.spec.position is not None and len(obj.spec.position) == 3 and avoid is None \
        else _support_of(obj, spec, others)
    other_boxes = [(o.name, object_box(o.asset.mesh.bounds, o.T_world_object)) for o in others
                   if support is None or o.name != support.name]

    def conflict(T: np.ndarray) -> str | None:
        box = object_box(bounds, T)
        for name, other in other_boxes:
            if boxes_overlap(box, other):
                return name
        return None

    if obj.spec.position is not None and len(obj.spec.position) == 3 and avoid is None:
        T = pose(np.array(obj.spec.position), math.radians(obj.spec.yaw_deg or 0.0))
        hit = conflict(T)
        if hit:
            raise PlacementError(f"{spec.source}: object {obj.name!r} at its explicit pose overlaps {hit!r}")
        return T

    footprint = np.array([[x, y] for x, y in ((bounds[0, 0], bounds[0, 1]), (bounds[1, 0], bounds[0, 1]),
                                              (bounds[1, 0], bounds[1, 1]), (bounds[0, 0], bounds[1, 1]))])
    fixed_xy = obj.spec.position is not None and avoid is None
    region_lo, region_hi = support.lo, support.hi
    if obj.spec.region is not None:
        region_lo = np.maximum(region_lo, obj.spec.region[0])
        region_hi = np.minimum(region_hi, obj.spec.region[1])
        if np.any(region_lo >= region_hi):
            raise PlacementError(f"{spec.source}: object {obj.name!r}: region {obj.spec.region} lies outside "
                                 f"its support {obj.spec.on!r}")
    last_problem = "no free spot"
    for _ in range(1 if fixed_xy else PLACEMENT_TRIES):
        if obj.spec.yaw_deg is not None and avoid is None:
            yaw = math.radians(obj.spec.yaw_deg)
        elif support.mesh is not None and rng.random() < 0.5:  # roughly square to the support: fits more often
            yaw = rng.integers(0, 4) * math.pi / 2 + rng.normal(0.0, math.radians(8.0))
        else:
            yaw = rng.uniform(-math.pi, math.pi)
        xy = np.array(obj.spec.position[:2]) if fixed_xy else rng.uniform(region_lo, region_hi)
        corners = footprint @ rotation_z(yaw)[:2, :2].T + xy
        if not support.contains(corners):
            last_problem = f"its footprint does not fit on {obj.spec.on!r}"
            continue
        samples = np.stack(np.meshgrid(np.linspace(0, 1, 7), np.linspace(0, 1, 7)), -1).reshape(-1, 2)
        local_points = (bounds[0, :2] + samples * (bounds[1, :2] - bounds[0, :2])) @ rotation_z(yaw)[:2, :2].T + xy
        heights = support.heights_under(np.concatenate([local_points, corners]))
        if not np.all(np.isfinite(heights)):
            last_problem = f"part of its footprint overhangs the edge of {obj.spec.on!r} (no surface under it)"
            continue
        if np.ptp(heights) > UNEVEN_SUPPORT:
            last_problem = f"the surface of {obj.spec.on!r} under it is not flat (a backrest, an armrest?)"
            continue
        height = float(heights.max())
        T = support.T_world_support @ pose(np.array([xy[0], xy[1], height]), yaw)
        if avoid is not None and np.linalg.norm(T[:2, 3] - avoid[:2]) < min_shift:
            last_problem = "no spot far enough from its old position"
            continue
        hit = conflict(T)
        if hit:
            last_problem = f"it overlaps {hit!r}"
            continue
        return T
    where = "at its explicit position" if fixed_xy else f"after {PLACEMENT_TRIES} random tries"
    raise PlacementError(f"{spec.source}: cannot place object {obj.name!r} on {obj.spec.on!r} {where}: {last_problem}")


def choose_moved(spec: SceneSpec, objects: list[SceneObject], seed: int) -> list[str]:
    """Names of the objects that move in the rearranged variant: the spec's list plus random tabletop ones."""
    supports = {o.spec.on for o in objects}
    named = list(spec.rearrange.move)
    candidates = [o.name for o in objects if o.name not in supports and o.name not in named
                  and (o.spec.category in assets.TABLETOP or o.spec.mesh is not None)]
    if not candidates and not named:
        candidates = [o.name for o in objects if o.name not in supports]
    wanted = spec.rearrange.count or (len(named) if named else max(1, round(0.3 * len(candidates))))
    rng = np.random.default_rng([seed, 12])
    extra = max(0, min(wanted - len(named), len(candidates)))
    picked = list(rng.choice(candidates, size=extra, replace=False)) if extra else []
    chosen = set(named) | {str(p) for p in picked}
    return [o.name for o in objects if o.name in chosen]


def rearrange(spec: SceneSpec, objects: list[SceneObject], moved: list[str], seed: int) -> list[SceneObject]:
    """Copy of `objects` where each object in `moved` stands somewhere else on the same support."""
    rng = np.random.default_rng([seed, 13])
    result = [dataclasses.replace(o, T_world_object=o.T_world_object.copy()) for o in objects]
    moved_set = set(moved)
    for obj in result:
        if obj.name not in moved_set:
            continue
        others = [o for o in result if o is not obj]
        support = _support_of(obj, spec, others)
        size = float(np.min(support.hi - support.lo))
        extent = float(np.linalg.norm(obj.asset.mesh.extents[:2]))
        min_shift = min(max(0.1, extent), 0.3 * size)
        obj.T_world_object = place(obj, spec, others, rng, avoid=obj.T_world_object[:3, 3], min_shift=min_shift)
    return result
