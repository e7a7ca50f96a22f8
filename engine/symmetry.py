"""Mirror symmetry: completing the parts of an object no keyframe shows from the parts it does
(beyond the paper).

Most furniture and household objects are mirror-symmetric about one or two vertical planes (a
table about two, a chair or a sofa about one, a box about two, anything turned on a lathe about
every plane through its axis). A model trained without priors leaves what no frame shows to the
MLP's inference: the table legs behind the others, the back of a box, the far side of a cushion.
When the object's own observed points show a symmetry, those parts are its mirror image.

`find_mirror_planes` searches vertical planes (normal horizontal, every `angle_step_deg`, offsets
across the central half of the points' extent), then refines the best ones locally. A plane's
*support* is the share of the observed points whose mirror image lies within `support_m` of an
observed point; its *contradiction* the share of mirror images that keyframe depth saw through
(the mirror image says "surface here", the camera saw past it). A plane is kept when its support is
at least `min_support` and its contradiction exceeds by at most `max_contradiction` the share of
the observed points themselves that keyframes saw through (depth noise and spilled masks
contradict true images as often; 0 on clean frames); the second plane must
be perpendicular to the first (a rectangle's two axes; a solid of revolution has every plane
through its axis, and two perpendicular ones map a quarter of it onto the rest).

`mirrored_occupancy` then completes the lattice: a node that no keyframe observes (`ObservedSpace`:
not within `tau_m` behind the depth of any keyframe, so neither seen free, on the surface nor just
behind it) takes the largest occupancy of its mirror images that keyframes do observe. Observed
nodes keep the model's occupancy, so what the frames show is never overwritten; images that are
themselves unobserved do not count, so the model's own guesses are not copied around the object
(the union of every image's guess thickened a table's top by its hallucinated underside).
"""
import dataclasses
import itertools

import numpy as np
from scipy.spatial import cKDTree

from kernels.host.marching_cubes import OCCUPANCY_LEVEL
from kernels.warp.reprojection import seen_through_counts

CANDIDATES_REFINED = 8
"""Best coarse candidates refined locally (angle and offset) before the final choice."""
CANDIDATES_CHECKED = 40
"""Best-supported candidates whose contradiction is measured (their images in one reprojection)."""
OFFSETS = 31
"""Coarse offsets tried per angle, across the central half of the points' extent."""
PERPENDICULAR_COS = 0.1
"""|cos| between the two planes' normals at most this (within ~6 degrees of perpendicular)."""


def reflect(points: np.ndarray, normal: np.ndarray, offset_m: float) -> np.ndarray:
    """Points [N, 3] mirrored in the plane normal . x = offset_m (unit normal)."""
    points = np.asarray(points, np.float64)
    return points - 2.0 * (points @ normal - offset_m)[:, None] * normal


@dataclasses.dataclass
class MirrorPlane:
    """A vertical plane normal . x = offset_m (world frame)."""

    normal: np.ndarray
    """Unit normal [3], horizontal."""
    offset_m: float
    """normal . x on the plane, metres."""
    support: float
    """Share of the observed points whose mirror image lies near an observed point."""
    contradiction: float
    """Share of the mirror images that keyframe depth saw through."""
    contradiction_floor: float = 0.0
    """Share of the observed points themselves that keyframe depth saw through (depth noise, mask
    spill): the rate at which even a true mirror image is contradicted."""

    def reflect(self, points: np.ndarray) -> np.ndarray:
        return reflect(points, self.normal, self.offset_m)

    def to_json(self) -> dict:
        return {"normal": [round(float(v), 4) for v in self.normal], "offset_m": round(float(self.offset_m), 4),
                "support": round(float(self.support), 3), "contradiction": round(float(self.contradiction), 3),
                "contradiction_floor": round(float(self.contradiction_floor), 3)}


@dataclasses.dataclass
class SymmetrySearch:
    """Settings of `find_mirror_planes` (meshing.mirror_* in engine.config)."""

    up: np.ndarray
    """World up, unit [3]: planes are vertical (their normal is perpendicular to it)."""
    support_m: float
    """A mirror image within this distance of an observed point supports the plane, metres."""
    min_support: float
    """Smallest support of a plane that is kept."""
    max_contradiction: float
    """Largest contradiction of a plane that is kept."""
    max_planes: int
    """Planes kept at most (0, 1 or 2)."""
    angle_step_deg: float
    """Step of the coarse search over the normal's direction, degrees."""
    min_points: int
    """Fewest observed points for a search (fewer: no plane)."""


def _horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    seed = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    first = seed - (seed @ up) * up
    first /= np.linalg.norm(first)
    return first, np.cross(up, first)


def find_mirror_planes(points: np.ndarray, seen_through, search: SymmetrySearch) -> list[MirrorPlane]:
    """The object's mirror planes from its observed surface points [N, 3] (world); `seen_through`
    maps world points [M, 3] to bool [M] (keyframe depth saw past them). Best plane first; [] when
    none passes (too few points, too little support, or contradicted)."""
    points = np.asarray(points, np.float64)
    if search.max_planes <= 0 or len(points) < max(search.min_points, 1):
        return []
    tree = cKDTree(points)

    def support_of(normal, offset):
        distance, _ = tree.query(reflect(points, normal, offset), distance_upper_bound=search.support_m)
        return float(np.isfinite(distance).mean())

    first_axis, second_axis = _horizontal_basis(search.up)

    def normal_at(degrees):
        angle = np.radians(degrees)
        return np.cos(angle) * first_axis + np.sin(angle) * second_axis

    candidates = []  # (support, angle degrees, offset, offset step)
    for degrees in np.arange(0.0, 180.0, search.angle_step_deg):
        normal = normal_at(degrees)
        projection = points @ normal
        low, high = projection.min(), projection.max()
        offsets = np.linspace(low + 0.25 * (high - low), high - 0.25 * (high - low), OFFSETS)
        step = offsets[1] - offsets[0]
        candidates += [(support_of(normal, offset), degrees, offset, step) for offset in offsets]
    candidates.sort(key=lambda c: -c[0])
    refined = []
    for _, degrees, offset, step in candidates[:CANDIDATES_REFINED]:
        for d_angle, d_offset in itertools.product(np.linspace(-search.angle_step_deg, search.angle_step_deg, 5),
                                                   np.linspace(-step, step, 5)):
            normal = normal_at(degrees + d_angle)
            refined.append((support_of(normal, offset + d_offset), degrees + d_angle, offset + d_offset, step))
    pool = sorted(candidates + refined, key=lambda c: -c[0])

    # Noisy depth and spilled masks put some of the object's own points where keyframes saw
    # through: the mirror images of a true plane are contradicted as often, so a plane may exceed
    # that floor by max_contradiction (0 on clean frames).
    floor = float(np.mean(seen_through(points)))

    def best_of(pool):
        planes = [MirrorPlane(normal_at(degrees), float(offset), support, 0.0, floor)
                  for support, degrees, offset, _ in pool[:CANDIDATES_CHECKED]]
        if not planes:
            return None
        # every candidate's images in one reprojection (a launch per view, not per candidate)
        free = np.asarray(seen_through(np.concatenate([plane.reflect(points) for plane in planes])))
        best = None
        for plane, free_images in zip(planes, free.reshape(len(planes), len(points))):
            plane.contradiction = float(np.mean(free_images))
            # Contradiction weighs double: a plane that puts surface where a camera saw free space
            # is wrong however well the rest matches.
            if best is None or plane.support - 2 * plane.contradiction > best.support - 2 * best.contradiction:
                best = plane
        return best

    def passes(plane):
        return plane is not None and plane.support >= search.min_support and \
            plane.contradiction <= plane.contradiction_floor + search.max_contradiction

    first = best_of(pool)
    if not passes(first):
        return []
    planes = [first]
    if search.max_planes >= 2:
        perpendicular = [c for c in pool if abs(normal_at(c[1]) @ first.normal) <= PERPENDICULAR_COS]
        second = best_of(perpendicular)
        if passes(second):
            planes.append(second)
    return planes


@dataclasses.dataclass
class ObservedSpace:
    """Where an object's keyframes constrain its model: a point is observed when some keyframe
    sees it in front of its measured depth or at most `tau_m` behind it (the evaluation's seen
    rule, engine.evaluation.visibility)."""

    views: list
    """(depth [H, W] metres, T_wc 4x4) of the object's keyframes."""
    intrinsics: object
    """Camera intrinsics of the views."""
    tau_m: float
    """How far behind the measured depth a point still counts as observed, metres."""

    def observed(self, points_world: np.ndarray, warp_device: str) -> np.ndarray:
        if not self.views or len(points_world) == 0:
            return np.zeros(len(points_world), bool)
        # Seen through with a negative tolerance: the point lies before depth + tau.
        return seen_through_counts(points_world, self.views, self.intrinsics, -self.tau_m, 0, warp_device) >= 1


@dataclasses.dataclass
class MirrorEvidence:
    """What `engine.meshing.extract` needs to complete a lattice by symmetry."""

    planes: list
    """The object's `MirrorPlane`s (one or two)."""
    space: ObservedSpace
    """Its keyframes' observed space."""


def mirror_maps(planes: list) -> list:
    """Every non-identity map the planes generate: each reflection, and for two planes their
    composition (a half-turn about the vertical line where they cross)."""
    maps = [plane.reflect for plane in planes]
    if len(planes) == 2:
        maps.append(lambda points: planes[1].reflect(planes[0].reflect(points)))
    return maps


def mirrored_occupancy(occupancy: np.ndarray, nodes_world: np.ndarray, evidence: MirrorEvidence, query,
                       inside, warp_device: str) -> tuple[np.ndarray, int]:
    """Occupancy [N] of lattice nodes [N, 3] completed by symmetry: each node no keyframe observes
    takes the largest occupancy of its mirror images that are observed and `inside` (world points
    [M, 3] -> bool [M]: where the model may be asked, the object's clip region). `query`: world
    points [M, 3] -> occupancy [M]. Returns (occupancy, nodes raised above the surface level)."""
    occupancy = np.asarray(occupancy)
    hidden = ~evidence.space.observed(nodes_world, warp_device)
    completed = occupancy.copy()
    if not hidden.any():
        return completed, 0
    hidden_nodes = nodes_world[hidden]
    best = completed[hidden]
    for mirror in mirror_maps(evidence.planes):
        images = mirror(hidden_nodes)
        usable = inside(images)
        usable[usable] = evidence.space.observed(images[usable], warp_device)
        if usable.any():
            values = np.asarray(query(images[usable]), best.dtype)
            best[usable] = np.maximum(best[usable], values)
    raised = int(np.count_nonzero((best > OCCUPANCY_LEVEL) & (completed[hidden] <= OCCUPANCY_LEVEL)))
    completed[hidden] = best
    return completed, raised
