"""Register a library entry to the current view of an object, and validate the pose against the frame.

Pipeline (paper §3.2, supplementary "Retrieval and registration"), all open3d:

1. the current view: masked depth back-projected to world points, downsampled with the entry's
   voxel size, normals estimated and oriented towards the camera, FPFH with the entry's radius;
2. RANSAC on FPFH matches (point-to-point, edge-length and distance checkers), seeded,
   `ransac_restarts` times;
3. point-to-plane ICP (coarse to fine correspondence distances) against the entry's stored normals,
   started from each RANSAC pose spun about the object's up axis and turned upside down
   (near-symmetric household objects leave RANSAC with the wrong yaw or upside down);
4. every refined candidate is validated (below); the best validated one is returned.

The view is the *source* and the entry's cloud the *target*, so open3d's fitness is the fraction of
current-view points that the library object explains (a partial view of the right object scores
~1; the paper's 0.8 threshold only makes sense this way round).

Validation of a pose T_world_object (the visibility rule):

* fitness >= min_fitness at that pose (correspondence distance icp_distance_voxels);
* the entry's points the camera should see are those facing it (normal towards the camera) and
  kept by open3d's hidden point removal from the camera centre: the back of the object and its
  self-occluded parts carry no evidence. Of those, points projecting outside the image, or onto a
  pixel outside the mask whose measured depth is nearer than the point by more than the
  tolerance (another object occludes it there), are dropped as unobservable;
* the remaining points go to the Warp reprojection check (kernels/warp/reprojection.py): at least
  min_in_mask of them must land in the mask (1-pixel window), at least min_not_in_front must not
  lie in front of the measured depth by more than the tolerance (2 cm), and there must be at
  least min_checked_points of them.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from kernels.common.camera import Intrinsics, backproject, check_rigid, project
from engine.config import RegistrationConfig

DEFAULT_VOXEL_FRACTION = 1.0 / 40.0
"""Library clouds are downsampled with voxel = this x the object's largest box side."""


@dataclasses.dataclass
class ObjectView:
    """The current view of one object: depth, its mask, the camera."""

    depth: np.ndarray
    """float32 [H, W] planar depth, metres, 0 = invalid."""
    mask: np.ndarray
    """bool [H, W] the object's mask."""
    T_wc: np.ndarray
    """[4, 4] camera -> world pose."""
    intrinsics: Intrinsics

    @classmethod
    def from_frame(cls, frame, instance_id: int) -> "ObjectView":
        """The view of `instance_id` in an engine.datasets Frame."""
        return cls(depth=frame.depth, mask=frame.instance == int(instance_id), T_wc=frame.T_wc,
                   intrinsics=frame.intrinsics)

    def __post_init__(self) -> None:
        self.T_wc = check_rigid(self.T_wc, "ObjectView T_wc")
        self.mask = np.asarray(self.mask, bool)
        shape = self.intrinsics.shape
        if np.shape(self.depth) != shape or self.mask.shape != shape:
            raise ValueError(f"ObjectView: depth {np.shape(self.depth)} and mask {self.mask.shape} must match "
                             f"the intrinsics' {shape}")

    def points(self) -> np.ndarray:
        """[N, 3] world points of the valid masked depth."""
        return backproject(self.depth, self.intrinsics, self.T_wc, self.mask)


@dataclasses.dataclass
class RegistrationResult:
    """Outcome of one registration (or one validation of a given pose)."""

    success: bool
    """Every check passed: the entry is taken to be this object at T_world_object."""
    reasons: tuple[str, ...]
    """Why it failed (empty on success)."""
    T_world_object: np.ndarray
    """[4, 4] object -> world pose of the entry (identity if no registration was attempted)."""
    fitness: float
    """Fraction of current-view points within the ICP distance of the placed entry cloud."""
    inlier_rmse: float
    """RMS distance of those inliers, metres."""
    in_mask: float
    """Fraction of checked entry points reprojecting into the mask (NaN if none checked)."""
    not_in_front: float
    """Fraction of checked entry points not in front of the measured depth (NaN if none checked)."""
    checked_points: int
    """Entry points that were visible and observable, i.e. went to the reprojection check."""
    view_points: int
    """Downsampled current-view points registered."""
    ransac_fitness: float = float("nan")
    """Fitness of the RANSAC pose before ICP."""


def voxel_size_for(extent, fraction: float = DEFAULT_VOXEL_FRACTION) -> float:
    """Cloud voxel size (metres) of an object whose box has size `extent` [3]."""
    size = float(np.max(np.asarray(extent, np.float64)))
    if not np.isfinite(size) or size <= 0:
        raise ValueError(f"object extent must be positive, got {extent}")
    return fraction * size


# ------------------------------------------------------------------------------ open3d helpers


def _cloud(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return cloud


def _estimate_normals(cloud, voxel: float, config: RegistrationConfig) -> None:
    import open3d as o3d

    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_voxels * voxel,
                                                                max_nn=config.normal_max_neighbours))


def _fpfh(cloud, radius: float, config: RegistrationConfig):
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=config.max_neighbours))


def _nearest(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index into `points` of the nearest point to each query (open3d's KD-tree search)."""
    import open3d as o3d

    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(points, np.float64)))
    search.knn_index()
    indices, _ = search.knn_search(o3d.core.Tensor(np.ascontiguousarray(queries, np.float64)), 1)
    return indices.numpy()[:, 0].astype(np.int64)


def _feature(fpfh: np.ndarray):
    import open3d as o3d

    feature = o3d.pipelines.registration.Feature()
    feature.data = np.asarray(fpfh, np.float64)
    return feature


@dataclasses.dataclass
class SurfaceCloud:
    """A library entry's cloud: one point per voxel, unit outward normals, FPFH features."""

    points: np.ndarray
    """[N, 3] object frame, metres."""
    normals: np.ndarray
    """[N, 3] unit outward normals."""
    fpfh: np.ndarray
    """[33, N] FPFH features."""
    voxel_size: float
    """Downsampling voxel, metres."""
    fpfh_radius: float
    """FPFH neighbourhood radius, metres."""


def library_cloud(points: np.ndarray, voxel_size: float, normals: np.ndarray | None = None,
                  config: RegistrationConfig = RegistrationConfig()) -> SurfaceCloud:
    """The cloud a library entry stores: `points` (object frame) downsampled to one point per voxel
    of `voxel_size` metres, with normals and FPFH features (radius config.feature_radius_voxels voxels).

    normals: outward normals of the input points (e.g. from a mesh), averaged per voxel; without
    them normals are estimated and oriented away from the cloud's centroid (right for convex-ish
    objects; give mesh normals when you have them).
    """
    import open3d as o3d

    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ValueError(f"library_cloud: points must be [N >= 3, 3], got {points.shape}")
    if normals is not None and np.shape(normals) != points.shape:
        raise ValueError(f"library_cloud: normals must match points {points.shape}, got {np.shape(normals)}")
    if normals is None:
        cloud = _cloud(points).voxel_down_sample(voxel_size)
        _estimate_normals(cloud, voxel_size, config)
        outward = np.asarray(cloud.points) - np.asarray(cloud.points).mean(axis=0)
        estimated = np.asarray(cloud.normals).copy()
        estimated[np.sum(estimated * outward, axis=1) < 0] *= -1
        cloud.normals = o3d.utility.Vector3dVector(estimated)
    else:
        # Keep the input sample nearest to each voxel centroid, point and normal: averaging would
        # cancel the normals of the two sides of a wall thinner than a voxel (a mug's).
        centroids = np.asarray(_cloud(points).voxel_down_sample(voxel_size).points)
        nearest = _nearest(points, centroids)
        cloud = _cloud(points[nearest], np.asarray(normals, np.float64)[nearest])
    unit = np.asarray(cloud.normals)
    unit = unit / np.maximum(np.linalg.norm(unit, axis=1, keepdims=True), 1e-12)
    cloud.normals = o3d.utility.Vector3dVector(unit)
    radius = config.feature_radius_voxels * voxel_size
    return SurfaceCloud(points=np.asarray(cloud.points).copy(), normals=unit.copy(),
                        fpfh=np.asarray(_fpfh(cloud, radius, config).data).copy(), voxel_size=float(voxel_size),
                        fpfh_radius=float(radius))


def view_cloud(view: ObjectView, voxel_size: float, config: RegistrationConfig):
    """Downsampled current-view cloud (world frame) with camera-facing normals."""
    cloud = _cloud(view.points()).voxel_down_sample(voxel_size)
    if len(cloud.points) >= 3:
        _estimate_normals(cloud, voxel_size, config)
        cloud.orient_normals_towards_camera_location(view.T_wc[:3, 3])
    return cloud


# ------------------------------------------------------------------------------ registration


def register(entry, view: ObjectView, config: RegistrationConfig = RegistrationConfig(),
             device: str = "cpu") -> RegistrationResult:
    """Align `entry` (engine.library.store.LibraryEntry) to `view` and validate the pose (the
    reprojection check on Warp device `device`).

    RANSAC runs up to `ransac_restarts` times (seeds seed, seed + 1, ...), stopping after the first
    run that yields a validated pose scoring `settled_score`; each pose seeds ICP from `spin_starts` spins (x2 with flips),
    and every refined candidate is validated. The result is the best-scoring (`score`) validated
    candidate, or the best-scoring failure. An upside-down mug fits the visible surface as well as the right pose
    and only the reprojection check rejects it; a mug turned about its axis passes validation
    (fitness ~0.9, the handle unexplained), and only the score comparison prefers the right yaw.
    """
    voxel = entry.voxel_size
    source = view_cloud(view, voxel, config)
    if len(source.points) < config.min_view_points:
        return _not_attempted(len(source.points), f"current view has {len(source.points)} points after "
                              f"downsampling, fewer than {config.min_view_points}")
    target = _cloud(entry.points, entry.normals)
    source_features = _fpfh(source, entry.fpfh_radius, config)
    target_features = _feature(entry.fpfh)
    centre = np.asarray(entry.points).mean(axis=0)
    best = None
    for restart in range(config.ransac_restarts):
        coarse = _ransac(source, target, source_features, target_features, voxel, config.seed + restart, config)
        flips = (np.eye(4), _flip(centre)) if config.flip_starts else (np.eye(4),)
        starts = [_spin(centre, 2 * np.pi * k / config.spin_starts) @ flip @ coarse.transformation
                  for flip in flips for k in range(max(config.spin_starts, 1))]
        for start in starts:
            result = validate(entry, view, _refine(source, target, start, voxel, config), config, source=source,
                              device=device)
            result.ransac_fitness = float(coarse.fitness)
            if best is None or score(result) > score(best):
                best = result
        if best.success and score(best)[1] >= config.settled_score:
            break
    return best


def _ransac(source, target, source_features, target_features, voxel: float, seed: int, config: RegistrationConfig):
    import open3d as o3d

    registration = o3d.pipelines.registration
    o3d.utility.random.seed(int(seed))
    distance = config.ransac_distance_voxels * voxel
    return registration.registration_ransac_based_on_feature_matching(
        source, target, source_features, target_features, False, distance,
        registration.TransformationEstimationPointToPoint(False), 3,
        [registration.CorrespondenceCheckerBasedOnEdgeLength(config.ransac_edge_length_ratio),
         registration.CorrespondenceCheckerBasedOnDistance(distance)],
        registration.RANSACConvergenceCriteria(config.ransac_iterations, config.ransac_confidence))


def _spin(centre: np.ndarray, angle: float) -> np.ndarray:
    """4x4 rotation by `angle` about the object-frame z axis through `centre`."""
    c, s = np.cos(angle), np.sin(angle)
    spin = np.eye(4)
    spin[:2, :2] = [[c, -s], [s, c]]
    spin[:3, 3] = centre - spin[:3, :3] @ centre
    return spin


def _flip(centre: np.ndarray) -> np.ndarray:
    """4x4 half turn about the object-frame x axis through `centre` (turns the object upside down)."""
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[:3, 3] = centre - flip[:3, :3] @ centre
    return flip


def _refine(source, target, start: np.ndarray, voxel: float, config: RegistrationConfig) -> np.ndarray:
    """Point-to-plane ICP from `start` (T_object_world), coarse then fine correspondence distances;
    returns T_world_object. (Starts rarely converge to the same pose, so they are not merged.)"""
    import open3d as o3d

    registration = o3d.pipelines.registration
    transform = np.asarray(start)
    for distance in config.icp_distances_voxels:
        transform = np.asarray(registration.registration_icp(
            source, target, distance * voxel, transform, registration.TransformationEstimationPointToPlane(),
            registration.ICPConvergenceCriteria(max_iteration=config.icp_iterations)).transformation)
    T_world_object = np.linalg.inv(transform)
    T_world_object[3] = (0.0, 0.0, 0.0, 1.0)
    return T_world_object


def score(result: RegistrationResult) -> tuple:
    """Validated poses first, then by fitness + in-mask + not-in-front fractions (each in [0, 1]),
    then by inlier RMSE. The sum is rounded to 0.01: on a clean view several starts saturate it
    (a mug turned 4 degrees about its axis still explains every point), and only the RMSE then
    prefers the right yaw (1.4 vs 2.4 mm measured on the smoke scene's mug)."""
    fractions = sum(0.0 if np.isnan(x) else x for x in (result.fitness, result.in_mask, result.not_in_front))
    rmse = result.inlier_rmse if np.isfinite(result.inlier_rmse) else np.inf
    return (result.success, round(fractions, 2), -rmse)


def _not_attempted(view_points: int, reason: str) -> RegistrationResult:
    return RegistrationResult(False, (reason,), np.eye(4), 0.0, float("nan"), float("nan"), float("nan"), 0,
                              view_points)


def fitness_at(entry, source, T_world_object: np.ndarray, config: RegistrationConfig) -> tuple[float, float]:
    """(fitness, inlier RMSE) of the current-view cloud `source` against the entry placed at T_world_object."""
    import open3d as o3d

    evaluation = o3d.pipelines.registration.evaluate_registration(
        source, _cloud(entry.points), config.icp_distance_voxels * entry.voxel_size, np.linalg.inv(T_world_object))
    return float(evaluation.fitness), float(evaluation.inlier_rmse)


def visible_points(entry, view: ObjectView, T_world_object: np.ndarray,
                   config: RegistrationConfig = RegistrationConfig()) -> np.ndarray:
    """[P, 3] world points of the entry that the camera should see and can observe (module rule)."""
    R, t = T_world_object[:3, :3], T_world_object[:3, 3]
    points = entry.points @ R.T + t
    normals = entry.normals @ R.T
    camera = view.T_wc[:3, 3]
    facing = np.sum(normals * (camera - points), axis=1) > 0
    radius = config.hidden_point_radius_factor * float(np.max(np.linalg.norm(points - camera, axis=1)))
    _, kept = _cloud(points).hidden_point_removal(camera, radius)
    unoccluded = np.zeros(len(points), bool)
    unoccluded[np.asarray(kept, np.int64)] = True
    candidates = points[facing & unoccluded]
    return candidates[_observable(candidates, view, config)]


def _observable(points: np.ndarray, view: ObjectView, config: RegistrationConfig) -> np.ndarray:
    """Points inside the image and not hidden behind a nearer surface outside the mask."""
    uv, z = project(points, view.intrinsics, view.T_wc)
    with np.errstate(invalid="ignore"):
        u = np.floor(uv[:, 0] + 0.5)
        v = np.floor(uv[:, 1] + 0.5)
        inside = (z > 0) & (u >= 0) & (u < view.intrinsics.width) & (v >= 0) & (v < view.intrinsics.height)
    u = np.where(inside, u, 0).astype(np.int64)
    v = np.where(inside, v, 0).astype(np.int64)
    measured = np.asarray(view.depth, np.float64)[v, u]
    occluded = ~view.mask[v, u] & (measured > 0) & (z > measured + config.depth_tolerance)
    return inside & ~occluded


def validate(entry, view: ObjectView, T_world_object: np.ndarray, config: RegistrationConfig = RegistrationConfig(),
             source=None, device: str = "cpu") -> RegistrationResult:
    """Check a pose of `entry` against `view`: fitness and the reprojection rule of the module docstring
    (the reprojection check on Warp device `device`)."""
    from kernels.warp.reprojection import reprojection_check

    T_world_object = check_rigid(T_world_object, "T_world_object")
    if source is None:
        source = view_cloud(view, entry.voxel_size, config)
    view_points = len(source.points)
    if view_points < config.min_view_points:
        return _not_attempted(view_points, f"current view has {view_points} points after downsampling, "
                              f"fewer than {config.min_view_points}")
    fitness, rmse = fitness_at(entry, source, T_world_object, config)
    checked = visible_points(entry, view, T_world_object, config)
    reasons = []
    if fitness < config.min_fitness:
        reasons.append(f"fitness {fitness:.3f} < {config.min_fitness}")
    in_mask = not_in_front = float("nan")
    if len(checked) < config.min_checked_points:
        reasons.append(f"only {len(checked)} entry points visible and observable (< {config.min_checked_points})")
    else:
        agreement = reprojection_check(checked, view.mask, np.asarray(view.depth, np.float32), view.T_wc,
                                       view.intrinsics, tolerance=config.depth_tolerance,
                                       window=config.mask_window, device=device)
        in_mask, not_in_front = float(agreement.in_mask), float(agreement.not_in_front)
        if in_mask < config.min_in_mask:
            reasons.append(f"{in_mask:.1%} of visible entry points reproject into the mask "
                           f"(< {config.min_in_mask:.0%})")
        if not_in_front < config.min_not_in_front:
            reasons.append(f"{1 - not_in_front:.1%} of visible entry points lie in front of the measured depth "
                           f"(more than {1 - config.min_not_in_front:.0%} allowed)")
    return RegistrationResult(not reasons, tuple(reasons), T_world_object, fitness, rmse, in_mask, not_in_front,
                              len(checked), view_points)
