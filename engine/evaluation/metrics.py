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
both meshes are culled with the input frames by the same rule and tolerance tau
(`engine.evaluation.visibility`): a point is unseen when no frame sees it within D_input + tau.
ESLAM culls the *reconstruction* this way ("remove points at a depth D_rec > D_input + tau,
where D_rec is the depth of reprojected mesh points") and evaluates it against the culled GT, so a
surface reconstructed where the video never looked (the bottom of a bowl standing on a table, a
hallucinated back side) counts neither for nor against the seen-part numbers; it does count in
the whole-object numbers. The rule, applied to each mesh alike: a face is kept when any of its
vertices is seen (ESLAM keeps the faces not *all* of whose vertices are culled), the kept vertices
are those of kept faces (vertex protocol). In the surface protocol each mesh is first subdivided
(edges <= a few mm/cm) so the kept faces follow the seen region, its samples are culled
individually and a face is also kept when one of its seen samples lies on it. Seen accuracy:
seen reconstruction samples -> culled GT surface; seen completion: seen GT samples -> culled
reconstruction surface.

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
from scipy.spatial import cKDTree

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
    import open3d as o3d  # optional on the GPU machine: imported where the distances are taken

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
class MeshVisibility:
    """Which parts of a `PreparedMesh` were seen in the input video (True = seen)."""

    vertices: np.ndarray
    """[V] bool over the original mesh's vertices (vertex protocol)."""
    dense_vertices: np.ndarray
    """[V'] bool over the subdivided mesh's vertices (surface protocol)."""
    points: np.ndarray
    """[N] bool over the surface samples (surface protocol)."""

    @classmethod
    def everything(cls, mesh: "PreparedMesh") -> "MeshVisibility":
        return mesh.split_visibility(np.ones(mesh.query_count, dtype=bool))


@dataclasses.dataclass(frozen=True)
class PreparedMesh:
    """A mesh made ready for evaluation (GT or reconstruction alike): the original (vertex
    protocol), a subdivided copy and dense deterministic samples on it (surface protocol)."""

    mesh: trimesh.Trimesh
    dense: trimesh.Trimesh
    points: np.ndarray
    face_index: np.ndarray

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, *, density_per_m2: float, max_edge_m: float, seed: int,
                  max_points: int, what: str = "GT mesh") -> "PreparedMesh":
        if not has_surface(mesh):
            raise EvaluationError(f"{what}: mesh has no triangles with area")
        vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge_m,
                                                           max_iter=32)
        dense = trimesh.Trimesh(vertices, faces, process=False)
        points, face_index = sample_surface(dense, density_per_m2, seed, max_points, what)
        return cls(mesh=mesh, dense=dense, points=points, face_index=face_index)

    @classmethod
    def optional(cls, mesh: trimesh.Trimesh | None, **settings) -> "PreparedMesh | None":
        """`from_mesh` for a reconstruction, None when it has no surface (counts as missing)."""
        return cls.from_mesh(mesh, **settings) if has_surface(mesh) else None

    @property
    def query_count(self) -> int:
        return len(self.mesh.vertices) + len(self.dense.vertices) + len(self.points)

    def visibility_queries(self) -> np.ndarray:
        """All points whose visibility the seen-part protocol needs, in `split_visibility` order."""
        return np.concatenate([np.asarray(self.mesh.vertices, dtype=np.float64),
                               np.asarray(self.dense.vertices, dtype=np.float64), self.points])

    def split_visibility(self, seen: np.ndarray) -> MeshVisibility:
        """Cut a mask over `visibility_queries()` into its three parts."""
        n_vertices, n_dense = len(self.mesh.vertices), len(self.dense.vertices)
        seen = np.asarray(seen, dtype=bool)
        if seen.shape != (self.query_count,):
            raise EvaluationError(f"visibility mask has shape {seen.shape}, expected ({self.query_count},)")
        return MeshVisibility(vertices=seen[:n_vertices], dense_vertices=seen[n_vertices:n_vertices + n_dense],
                              points=seen[n_vertices + n_dense:])

    def seen_surface(self, visibility: MeshVisibility) -> trimesh.Trimesh | None:
        """The culled surface: subdivided faces with a seen vertex or a seen sample on them."""
        keep = seen_faces(self.dense.faces, visibility.dense_vertices)
        keep[self.face_index[visibility.points]] = True
        return self.dense.submesh([np.flatnonzero(keep)], append=True) if keep.any() else None

    def seen_vertices(self, visibility: MeshVisibility) -> np.ndarray:
        """[K, 3] the vertices of original faces with a seen vertex (ESLAM's culled mesh)."""
        kept_faces = np.asarray(self.mesh.faces)[seen_faces(self.mesh.faces, visibility.vertices)]
        return np.asarray(self.mesh.vertices, dtype=np.float64)[np.unique(kept_faces.reshape(-1))]


PreparedGT = PreparedMesh
"""The earlier name, kept for callers that prepare ground truth."""


def seen_faces(faces: np.ndarray, seen_vertices: np.ndarray) -> np.ndarray:
    """[F] bool: faces with at least one seen vertex (ESLAM's culling rule)."""
    return np.asarray(seen_vertices, dtype=bool)[np.asarray(faces)].any(axis=1)


def _part_metrics(rec_points: np.ndarray | None, rec_surface: trimesh.Trimesh | None,
                  gt_points: np.ndarray, gt_surface: trimesh.Trimesh | None, thresholds_m: Sequence[float]) -> dict:
    """Surface-protocol metrics of one part: rec samples -> GT surface, GT samples -> rec surface."""
    if gt_surface is None or not len(gt_points):
        return distance_metrics(np.zeros(0), np.zeros(0), thresholds_m, 0)
    if rec_surface is None or rec_points is None or not len(rec_points):
        return distance_metrics(None, None, thresholds_m, len(gt_points))
    return distance_metrics(point_to_surface_distance(gt_surface, rec_points),
                            point_to_surface_distance(rec_surface, gt_points), thresholds_m, len(gt_points))


def surface_metrics(reconstruction: PreparedMesh | None, gt: PreparedMesh, *,
                    gt_visibility: MeshVisibility | None, rec_visibility: MeshVisibility | None = None,
                    thresholds_m: Sequence[float], parts: Sequence[str] = ("whole", "seen")) -> dict:
    """Surface protocol: {"whole": metrics, "seen": metrics (only with `gt_visibility`)}.

    Seen part: the culled reconstruction (its seen samples, its faces with a seen vertex or
    sample; `rec_visibility`, required with `gt_visibility` when there is a reconstruction)
    against the culled GT. `parts` limits the work to the parts named.
    """
    result = {}
    if "whole" in parts:
        result["whole"] = _part_metrics(None if reconstruction is None else reconstruction.points,
                                        None if reconstruction is None else reconstruction.dense,
                                        gt.points, gt.dense, thresholds_m)
    if gt_visibility is not None and "seen" in parts:
        rec_points = rec_surface = None
        if reconstruction is not None:
            if rec_visibility is None:
                raise EvaluationError("seen-part metrics need the reconstruction's visibility too "
                                      "(the reconstruction is culled like the GT)")
            rec_points = reconstruction.points[rec_visibility.points]
            rec_surface = reconstruction.seen_surface(rec_visibility)
        result["seen"] = _part_metrics(rec_points, rec_surface, gt.points[gt_visibility.points],
                                       gt.seen_surface(gt_visibility), thresholds_m)
    return result


def _vertex_part(rec_vertices: np.ndarray | None, gt_vertices: np.ndarray, thresholds_m: Sequence[float]) -> dict:
    if not len(gt_vertices):
        return distance_metrics(np.zeros(0), np.zeros(0), thresholds_m, 0)
    if rec_vertices is None or not len(rec_vertices):
        return distance_metrics(None, None, thresholds_m, len(gt_vertices))
    return distance_metrics(nearest_point_distance(gt_vertices, rec_vertices),
                            nearest_point_distance(rec_vertices, gt_vertices), thresholds_m, len(gt_vertices))


def vertex_metrics(reconstruction: PreparedMesh | None, gt: PreparedMesh, *,
                   gt_visibility: MeshVisibility | None, rec_visibility: MeshVisibility | None = None,
                   thresholds_m: Sequence[float]) -> dict:
    """The paper's vertex protocol: {"whole": metrics, "seen": metrics (with `gt_visibility`)}.

    Seen part: vertices of the faces with at least one seen vertex (ESLAM's culled mesh), of the
    reconstruction and of the GT alike.
    """
    rec_vertices = None if reconstruction is None else np.asarray(reconstruction.mesh.vertices, dtype=np.float64)
    result = {"whole": _vertex_part(rec_vertices, np.asarray(gt.mesh.vertices, dtype=np.float64), thresholds_m)}
    if gt_visibility is not None:
        seen_rec = None
        if reconstruction is not None:
            if rec_visibility is None:
                raise EvaluationError("seen-part metrics need the reconstruction's visibility too")
            seen_rec = reconstruction.seen_vertices(rec_visibility)
        result["seen"] = _vertex_part(seen_rec, gt.seen_vertices(gt_visibility), thresholds_m)
    return result


def all_metrics(reconstruction: PreparedMesh | None, gt: PreparedMesh, *, gt_visibility: MeshVisibility | None,
                rec_visibility: MeshVisibility | None = None, thresholds_m: Sequence[float]) -> dict:
    """{"surface": {"whole": m, "seen": m}, "vertex": {...}} for one mesh pair ("seen" only with
    `gt_visibility`; then `rec_visibility` too, unless `reconstruction` is None)."""
    return {"surface": surface_metrics(reconstruction, gt, gt_visibility=gt_visibility,
                                       rec_visibility=rec_visibility, thresholds_m=thresholds_m),
            "vertex": vertex_metrics(reconstruction, gt, gt_visibility=gt_visibility, rec_visibility=rec_visibility,
                                     thresholds_m=thresholds_m)}


def mesh_metrics(reconstruction: trimesh.Trimesh | None, gt: trimesh.Trimesh, *,
                 seen: Callable[[np.ndarray], np.ndarray] | None = None,
                 thresholds_m: Sequence[float] = (0.005, 0.01, 0.05), density_per_m2: float = 1.0e5,
                 max_edge_m: float = 0.01, seed: int = 0, max_points: int = 2_000_000) -> dict:
    """One-call evaluation of `reconstruction` against `gt`, both protocols.

    `seen(points [N, 3]) -> bool [N]` tells which points were seen in the input video (e.g.
    `engine.evaluation.visibility.SeenOracle.seen`); when given, the result also has the seen-part
    metrics, for which the GT and the reconstruction are both culled with it. Returns
    {"surface": {"whole": m, "seen": m}, "vertex": {...}} with m as `distance_metrics` (acc_cm,
    comp_cm, cr_<t>_pct, reconstructed, n_gt_points, n_rec_points).
    """
    settings = dict(density_per_m2=density_per_m2, max_edge_m=max_edge_m, max_points=max_points)
    prepared_gt = PreparedMesh.from_mesh(gt, seed=seed, what="GT mesh", **settings)
    prepared_rec = PreparedMesh.optional(reconstruction, seed=seed, what="reconstruction", **settings)
    gt_visibility = rec_visibility = None
    if seen is not None:
        gt_visibility = prepared_gt.split_visibility(seen(prepared_gt.visibility_queries()))
        if prepared_rec is not None:
            rec_visibility = prepared_rec.split_visibility(seen(prepared_rec.visibility_queries()))
    return all_metrics(prepared_rec, prepared_gt, gt_visibility=gt_visibility, rec_visibility=rec_visibility,
                       thresholds_m=thresholds_m)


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
