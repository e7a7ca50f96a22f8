"""Accuracy, completion and completion ratio of a reconstructed mesh against a ground-truth mesh.

Definitions (paper §4.1 "Metrics", following vMAP's `metric/metrics.py`, kxhit/vMAP):

- accuracy: mean distance from the reconstruction R to the ground truth G,
- completion: mean distance from G to R,
- completion ratio at t: share of G closer than t to R.

Two protocols are computed side by side:

- ``surface`` (the project's main numbers): both meshes are sampled densely and
  deterministically (points per m^2 of area, trimesh area-weighted sampling with a fixed seed)
  and every sample is measured with an *exact* point-to-triangle distance to the other mesh
  (Open3D `RaycastingScene.compute_distance`). Sparse or unevenly tessellated meshes then give
  the same numbers as fine ones. vMAP samples 10 k surface points per object and measures
  point-to-point (KD-tree), which adds the sample spacing to every distance.
- ``vertex`` (the paper's own protocol, for comparison with its tables): all vertices of R
  against all vertices of G, nearest-neighbour point-to-point distances ("we consider all the
  vertices to remove any impact from this sampling").

Seen parts (supplementary "Evaluation metrics", ESLAM `src/tools/cull_mesh.py`, idiap/ESLAM):
GT vertices never seen in any input frame are culled; a face is kept when any of its vertices is
seen (ESLAM keeps faces not *all* of whose vertices are culled) and the kept vertices are those of
kept faces. Accuracy on seen parts measures R against the culled G, as ESLAM and the paper do.
In the surface protocol the GT mesh is first subdivided (edges <= a few mm/cm) so the kept faces
follow the seen region, the samples are culled individually (completion uses seen samples only)
and a face is also kept when one of its seen samples lies on it.

An object with no reconstruction (no file, or a mesh without area) has accuracy and completion
``None`` (JSON null: undefined, the distance to an empty set is infinite) and completion ratios
0 %. `mean_metrics` never drops it: completion ratios are averaged over all evaluated objects
(missing ones count 0 %), accuracy and completion over the reconstructed ones, and the counts
(`n_objects`, `n_reconstructed`, `missing_ids`) are reported beside them.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping, Sequence

import numpy as np
import trimesh

from engine.evaluation.config import completion_ratio_key

PROTOCOLS = {
    "surface": "dense deterministic surface samples, exact point-to-triangle distances (Open3D RaycastingScene)",
    "vertex": "all mesh vertices, nearest-vertex distances (the paper's protocol)",
}


class EvaluationError(ValueError):
    """Inputs that cannot be evaluated (missing or mismatched ground truth, bad meshes, settings)."""


def has_surface(mesh: trimesh.Trimesh | None) -> bool:
    """True when `mesh` exists and has triangles of non-zero total area."""
    return mesh is not None and len(mesh.faces) > 0 and float(mesh.area) > 0.0


def sample_surface(mesh: trimesh.Trimesh, density_per_m2: float, seed: int,
                   max_points: int, what: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples on `mesh`: (points [N, 3] float64, index of the face of each point [N]).

    N = ceil(area * density_per_m2), at least 1; the same seed gives the same points.
    """
    count = max(1, math.ceil(float(mesh.area) * density_per_m2))
    if count > max_points:
        raise EvaluationError(
            f"{what}: {count} samples needed at {density_per_m2:g} points/m^2 over {mesh.area:.3f} m^2, "
            f"more than max_points={max_points}; lower the density")
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float64), np.asarray(face_index, dtype=np.int64)


def point_to_surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact unsigned distance [N] (metres, float64) from each point to the nearest triangle of `mesh`."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0)
    # Open3D works in float32: recentre so coordinates (and their rounding) stay small.
    origin = np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices - origin, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    query = o3d.core.Tensor(np.ascontiguousarray(points - origin, dtype=np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)


def nearest_point_distance(targets: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Distance [N] from each query point to its nearest target point (KD-tree, as vMAP)."""
    from scipy.spatial import cKDTree

    if len(queries) == 0:
        return np.zeros(0)
    distances, _ = cKDTree(np.asarray(targets, dtype=np.float64)).query(np.asarray(queries, dtype=np.float64))
    return distances


def distance_metrics(accuracy_distances: np.ndarray | None, completion_distances: np.ndarray | None,
                     thresholds_m: Sequence[float], n_gt_points: int) -> dict:
    """The metric dict from the two distance sets (metres in, cm and % out).

    `accuracy_distances` / `completion_distances` None: no reconstruction (see module docstring).
    """
    reconstructed = completion_distances is not None
    result: dict = {
        "acc_cm": float(100.0 * np.mean(accuracy_distances)) if reconstructed and n_gt_points else None,
        "comp_cm": float(100.0 * np.mean(completion_distances)) if reconstructed and n_gt_points else None,
    }
    for threshold in thresholds_m:
        if not n_gt_points:
            value = None
        elif not reconstructed:
            value = 0.0
        else:
            value = float(100.0 * np.mean(completion_distances < threshold))
        result[completion_ratio_key(threshold)] = value
    result["reconstructed"] = bool(reconstructed)
    result["n_gt_points"] = int(n_gt_points)
    result["n_rec_points"] = int(len(accuracy_distances)) if reconstructed else 0
    return result


@dataclasses.dataclass(frozen=True)
class GTVisibility:
    """Which parts of a `PreparedGT` were seen in the input video (True = seen)."""

    vertices: np.ndarray
    """[V] bool over the original GT mesh's vertices (vertex protocol)."""
    dense_vertices: np.ndarray
    """[V'] bool over the subdivided mesh's vertices (surface protocol)."""
    points: np.ndarray
    """[N] bool over the surface samples (surface protocol)."""


@dataclasses.dataclass(frozen=True)
class PreparedGT:
    """A GT mesh made ready for evaluation: the original (vertex protocol), a subdivided copy and
    dense deterministic samples on it (surface protocol)."""

    mesh: trimesh.Trimesh
    dense: trimesh.Trimesh
    points: np.ndarray
    face_index: np.ndarray

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, *, density_per_m2: float, max_edge_m: float, seed: int,
                  max_points: int, what: str = "GT mesh") -> "PreparedGT":
        if not has_surface(mesh):
            raise EvaluationError(f"{what}: ground-truth mesh has no triangles with area")
        vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge_m,
                                                           max_iter=32)
        dense = trimesh.Trimesh(vertices, faces, process=False)
        points, face_index = sample_surface(dense, density_per_m2, seed, max_points, what)
        return cls(mesh=mesh, dense=dense, points=points, face_index=face_index)

    def visibility_queries(self) -> np.ndarray:
        """All points whose visibility the seen-part protocol needs, in `split_visibility` order."""
        return np.concatenate([np.asarray(self.mesh.vertices, dtype=np.float64),
                               np.asarray(self.dense.vertices, dtype=np.float64), self.points])

    def split_visibility(self, seen: np.ndarray) -> GTVisibility:
        """Cut a mask over `visibility_queries()` into its three parts."""
        n_vertices, n_dense = len(self.mesh.vertices), len(self.dense.vertices)
        seen = np.asarray(seen, dtype=bool)
        if seen.shape != (n_vertices + n_dense + len(self.points),):
            raise EvaluationError(f"visibility mask has shape {seen.shape}, expected "
                                  f"({n_vertices + n_dense + len(self.points)},)")
        return GTVisibility(vertices=seen[:n_vertices], dense_vertices=seen[n_vertices:n_vertices + n_dense],
                            points=seen[n_vertices + n_dense:])


def seen_faces(faces: np.ndarray, seen_vertices: np.ndarray) -> np.ndarray:
    """[F] bool: faces with at least one seen vertex (ESLAM's culling rule)."""
    return np.asarray(seen_vertices, dtype=bool)[np.asarray(faces)].any(axis=1)


def _seen_surface(gt: PreparedGT, visibility: GTVisibility) -> trimesh.Trimesh | None:
    """The culled GT surface: subdivided faces with a seen vertex or a seen sample on them."""
    keep = seen_faces(gt.dense.faces, visibility.dense_vertices)
    keep[gt.face_index[visibility.points]] = True
    return gt.dense.submesh([np.flatnonzero(keep)], append=True) if keep.any() else None


def surface_metrics(reconstruction: trimesh.Trimesh | None, gt: PreparedGT, *,
                    visibility: GTVisibility | None, thresholds_m: Sequence[float],
                    density_per_m2: float, seed: int, max_points: int, what: str = "reconstruction") -> dict:
    """Surface protocol: {"whole": metrics, "seen": metrics (only when `visibility` is given)}.

    The reconstruction is sampled once; its distances to the GT points serve both parts (the
    seen GT points are a subset of the whole GT points).
    """
    seen_points = None if visibility is None else visibility.points
    seen_surface = None if visibility is None else _seen_surface(gt, visibility)
    parts = {"whole": (gt.dense, np.ones(len(gt.points), dtype=bool))}
    if visibility is not None:
        parts["seen"] = (seen_surface, seen_points if seen_surface is not None else np.zeros(len(gt.points), bool))
    if not has_surface(reconstruction):
        return {part: distance_metrics(None, None, thresholds_m, int(mask.sum())) for part, (_, mask) in parts.items()}
    rec_points, _ = sample_surface(reconstruction, density_per_m2, seed, max_points, what)
    completion = point_to_surface_distance(reconstruction, gt.points)
    result = {}
    for part, (surface, mask) in parts.items():
        if surface is None or not mask.any():
            result[part] = distance_metrics(np.zeros(0), np.zeros(0), thresholds_m, 0)
        else:
            result[part] = distance_metrics(point_to_surface_distance(surface, rec_points), completion[mask],
                                            thresholds_m, int(mask.sum()))
    return result


def vertex_metrics(reconstruction: trimesh.Trimesh | None, gt_mesh: trimesh.Trimesh, *,
                   seen_vertices: np.ndarray | None, thresholds_m: Sequence[float]) -> dict:
    """The paper's vertex protocol: {"whole": metrics, "seen": metrics (when `seen_vertices` is given)}.

    Seen part: GT vertices of faces with at least one seen vertex (ESLAM's culled mesh).
    """
    gt_vertices = np.asarray(gt_mesh.vertices, dtype=np.float64)
    parts = {"whole": gt_vertices}
    if seen_vertices is not None:
        kept_faces = np.asarray(gt_mesh.faces)[seen_faces(gt_mesh.faces, seen_vertices)]
        parts["seen"] = gt_vertices[np.unique(kept_faces.reshape(-1))]
    result = {}
    for part, vertices in parts.items():
        if not len(vertices):
            result[part] = distance_metrics(np.zeros(0), np.zeros(0), thresholds_m, 0)
        elif reconstruction is None or len(reconstruction.vertices) == 0:
            result[part] = distance_metrics(None, None, thresholds_m, len(vertices))
        else:
            rec_vertices = np.asarray(reconstruction.vertices, dtype=np.float64)
            result[part] = distance_metrics(nearest_point_distance(vertices, rec_vertices),
                                            nearest_point_distance(rec_vertices, vertices), thresholds_m,
                                            len(vertices))
    return result


def all_metrics(reconstruction: trimesh.Trimesh | None, gt: PreparedGT, *, visibility: GTVisibility | None,
                thresholds_m: Sequence[float], density_per_m2: float, seed: int, max_points: int,
                what: str = "reconstruction") -> dict:
    """{"surface": {"whole": m, "seen": m}, "vertex": {...}} for one mesh pair ("seen" only with
    `visibility`)."""
    return {"surface": surface_metrics(reconstruction, gt, visibility=visibility, thresholds_m=thresholds_m,
                                       density_per_m2=density_per_m2, seed=seed, max_points=max_points, what=what),
            "vertex": vertex_metrics(reconstruction, gt.mesh,
                                     seen_vertices=None if visibility is None else visibility.vertices,
                                     thresholds_m=thresholds_m)}


def mesh_metrics(reconstruction: trimesh.Trimesh | None, gt: trimesh.Trimesh, *,
                 seen: Callable[[np.ndarray], np.ndarray] | None = None,
                 thresholds_m: Sequence[float] = (0.005, 0.01, 0.05), density_per_m2: float = 1.0e5,
                 max_edge_m: float = 0.01, seed: int = 0, max_points: int = 2_000_000) -> dict:
    """One-call evaluation of `reconstruction` against `gt`, both protocols.

    `seen(points [N, 3]) -> bool [N]` tells which GT points were seen in the input video (e.g.
    `engine.evaluation.visibility.SeenOracle.seen`); when given, the result also has the seen-part
    metrics. Returns {"surface": {"whole": m, "seen": m}, "vertex": {...}} with m as
    `distance_metrics` (acc_cm, comp_cm, cr_<t>_pct, reconstructed, n_gt_points, n_rec_points).
    """
    prepared = PreparedGT.from_mesh(gt, density_per_m2=density_per_m2, max_edge_m=max_edge_m, seed=seed,
                                    max_points=max_points)
    visibility = None if seen is None else prepared.split_visibility(seen(prepared.visibility_queries()))
    return all_metrics(reconstruction, prepared, visibility=visibility, thresholds_m=thresholds_m,
                       density_per_m2=density_per_m2, seed=seed, max_points=max_points)


def mean_metrics(per_object: Mapping[int, dict], thresholds_m: Sequence[float]) -> dict:
    """Object-level mean of `distance_metrics` dicts keyed by instance id.

    Objects with no GT points in this part (never seen, for seen parts) are left out and listed
    in `unseen_ids`; every other object counts, a missing reconstruction with CR 0 % (see module
    docstring); accuracy and completion are means over the reconstructed objects.
    """
    evaluated = {k: m for k, m in per_object.items() if m["n_gt_points"] > 0}
    reconstructed = [m for m in evaluated.values() if m["reconstructed"]]

    def mean(values):
        return float(np.mean(values)) if len(values) else None

    result = {"acc_cm": mean([m["acc_cm"] for m in reconstructed]),
              "comp_cm": mean([m["comp_cm"] for m in reconstructed])}
    for threshold in thresholds_m:
        key = completion_ratio_key(threshold)
        result[key] = mean([m[key] for m in evaluated.values()])
    result["n_objects"] = len(evaluated)
    result["n_reconstructed"] = len(reconstructed)
    result["missing_ids"] = sorted(int(k) for k, m in evaluated.items() if not m["reconstructed"])
    result["unseen_ids"] = sorted(int(k) for k, m in per_object.items() if m["n_gt_points"] == 0)
    return result
