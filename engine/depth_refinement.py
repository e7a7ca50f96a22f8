"""Mesh vertices moved onto the measured depth where keyframes see them (beyond the paper).

Marching cubes puts an object's surface where its model's occupancy crosses 0.5; on the parts
that frames show, the measured depth says where it is to the sensor's precision. Each vertex that
a keyframe shows head-on enough, at a pixel of the object's own mask with valid depth, gets that
pixel's point-to-plane residual along the vertex normal; the vertex moves along its normal by the
mean of its residuals. The residual along the normal does not depend on where in the pixel's
footprint the measured point lies on a locally flat surface, so the nearest pixel is enough.

What keeps it from pulling surfaces onto the wrong ones:
- only vertices whose outward normal faces the camera (a thin wall's inner side faces away from a
  camera that sees its outer side, and the back of an object faces away from the frames that show
  its front);
- only pixels of the object's own label (another object in front of it is not its surface);
- only residuals of at most `max_shift_m` (a vertex farther than that from the measured surface
  is either hidden in that view behind another part of the object or already wrong by more than
  a depth measurement should correct).
Vertices that no keyframe shows keep their place (the model's completion).
"""
import dataclasses

import numpy as np
import trimesh

from kernels.common.camera import Intrinsics, pixel_rays, project_to_pixels


@dataclasses.dataclass
class DepthEvidence:
    """Keyframes of one object whose depth may move its mesh's vertices."""

    views: list
    """(depth [H, W] metres, instance ids [H, W], T_wc 4x4) of the object's keyframes."""
    intrinsics: Intrinsics
    """Camera intrinsics of the views."""
    instance_id: int
    """The object's label in the instance images."""
    max_shift_m: float
    """Largest residual a view may contribute, metres."""
    min_cos: float
    """Smallest cosine between a vertex's normal and the direction to the camera for the view to count."""


@dataclasses.dataclass
class Refinement:
    """What the refinement did to one mesh."""

    vertices_moved: int
    """Vertices that at least one view showed (and so moved, by their mean residual)."""
    mean_shift_m: float
    """Mean absolute shift of those vertices, metres (0 when none moved)."""


def depth_residuals(vertices: np.ndarray, normals: np.ndarray, evidence: DepthEvidence) -> tuple[np.ndarray, np.ndarray]:
    """(sum of accepted point-to-plane residuals [V] metres, number of views accepted [V]) of
    `vertices` with outward unit `normals` against every view of `evidence`."""
    total = np.zeros(len(vertices))
    count = np.zeros(len(vertices), dtype=np.int64)
    for depth, instance, T_wc in evidence.views:
        _, u, v, inside = project_to_pixels(vertices, evidence.intrinsics, T_wc, depth.shape)
        measured = np.where(inside, depth[v, u], 0.0).astype(np.float64)
        own = inside & (measured > 0) & (instance[v, u] == evidence.instance_id)
        origins, directions = pixel_rays(evidence.intrinsics, T_wc, u, v)
        points = origins + directions * measured[:, None]  # the measured surface point of each pixel
        to_camera = origins - vertices
        facing = np.einsum("ij,ij->i", normals, to_camera) / np.maximum(np.linalg.norm(to_camera, axis=1), 1e-12)
        residual = np.einsum("ij,ij->i", normals, points - vertices)
        accepted = own & (facing >= evidence.min_cos) & (np.abs(residual) <= evidence.max_shift_m)
        total[accepted] += residual[accepted]
        count[accepted] += 1
    return total, count


def refine_to_depth(mesh: trimesh.Trimesh, evidence: DepthEvidence) -> tuple[trimesh.Trimesh, Refinement]:
    """A copy of `mesh` (outward-facing winding, as `kernels.warp.marching_cubes` writes it) with
    every vertex that a view shows moved along its normal by its mean residual."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if not evidence.views or len(vertices) == 0:
        return mesh, Refinement(0, 0.0)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    total, count = depth_residuals(vertices, normals, evidence)
    seen = count > 0
    shift = np.zeros(len(vertices))
    shift[seen] = total[seen] / count[seen]
    refined = mesh.copy()
    refined.vertices = vertices + normals * shift[:, None]
    return refined, Refinement(int(seen.sum()), float(np.abs(shift[seen]).mean()) if seen.any() else 0.0)
