"""Assemble library entries: the cloud, features, keyframes and descriptor around a fitted model.

Fitting the model itself (the paper's 500 steps on ~40 renders, or a finished mapping run) is the
mapper's job; these helpers build everything else an entry stores.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import trimesh

from kernels.common.camera import Intrinsics, backproject
from engine.library.descriptor import HandcraftedDescriptor
from engine.library.registration import (DEFAULT_VOXEL_FRACTION, RegistrationConfig, SurfaceCloud, library_cloud,
                                         voxel_size_for)
from engine.library.store import LibraryEntry, ModelParameters, Provenance
from engine.library.views import (MeshRendererFactory, RenderedView, is_open_surface, orbit_poses,
                                  raycast_mesh_renderer)


@dataclasses.dataclass(frozen=True)
class MeshEntryConfig:
    """How an entry is built from a textured mesh."""

    views: int = 12
    """Rendered views (keyframe poses and descriptor views) around the object."""
    distance_factor: float = 2.5
    """Camera distance from the box centre, x the largest box side."""
    elevation_deg: tuple[float, float] = (10.0, 60.0)
    """Camera elevation range above the object's horizontal plane, degrees."""
    image_width: int = 320
    """Width of the rendered views, pixels."""
    image_height: int = 240
    """Height of the rendered views, pixels."""
    fov_y_deg: float = 45.0
    """Vertical field of view of the rendered views, degrees."""
    surface_samples: int = 40_000
    """Points sampled on the mesh surface before voxel downsampling."""
    voxel_fraction: float = DEFAULT_VOXEL_FRACTION
    """Cloud voxel = this x the largest box side."""
    seed: int = 0
    """Seed of view placement and surface sampling."""

    @property
    def intrinsics(self) -> Intrinsics:
        focal = (self.image_height / 2) / np.tan(np.radians(self.fov_y_deg) / 2)
        return Intrinsics(focal, focal, self.image_width / 2 - 0.5, self.image_height / 2 - 0.5,
                          self.image_width, self.image_height)


def render_mesh_views(mesh, uv, texture, config: MeshEntryConfig = MeshEntryConfig(),
                      colour=(0.7, 0.7, 0.7), renderer_factory: MeshRendererFactory | None = None) -> list[RenderedView]:
    """Views of a textured mesh (its own frame, z up) from `config.views` orbit poses; instance 1 = the mesh.

    uv/texture None: the mesh is the flat `colour` (RGB in [0, 1]). renderer_factory: who draws the
    views (`engine.library.views.MeshRendererFactory`; default the open3d ray caster, the tools pass
    MuJoCo's). An open surface (`is_open_surface`) is rendered one-sided, seen only from the side its
    normals face, as the paper keeps one side of the open Replica object meshes."""
    lower, upper = mesh.bounds
    renderer = (renderer_factory or raycast_mesh_renderer)(mesh, uv, texture, colour, is_open_surface(mesh))
    poses = orbit_poses(0.5 * (lower + upper), config.distance_factor * float(np.max(upper - lower)), config.views,
                        np.random.default_rng(config.seed), config.elevation_deg)
    try:
        return [renderer.render(pose, config.intrinsics) for pose in poses]
    finally:
        close = getattr(renderer, "close", None)
        if close is not None:
            close()


def cloud_from_views(views: Sequence[RenderedView], voxel_size: float,
                     config: RegistrationConfig = RegistrationConfig()) -> SurfaceCloud:
    """An entry cloud from depth views of the object (instance 1), poses in the object frame: what the
    paper does with depth rendered from a fitted model at its keyframe poses.

    Each view's points get normals estimated within that view and turned towards its camera, which
    is outward for any surface a camera saw (unlike orienting away from a centroid, wrong inside a
    mug); the union then goes through `library_cloud`.
    """
    import open3d as o3d

    points, normals = [], []
    for view in views:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            backproject(view.depth, view.intrinsics, view.T_wc, view.instance == 1)))
        if len(cloud.points) < 3:
            continue
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
            radius=config.normal_radius_voxels * voxel_size, max_nn=config.normal_max_neighbours))
        cloud.orient_normals_towards_camera_location(view.T_wc[:3, 3])
        points.append(np.asarray(cloud.points))
        normals.append(np.asarray(cloud.normals))
    if not points:
        raise ValueError("cloud_from_views: no view has object depth (instance 1)")
    return library_cloud(np.concatenate(points), voxel_size, np.concatenate(normals), config)


def assemble_entry(name: str, category: str, model: ModelParameters, box_lower, box_upper, cloud: SurfaceCloud,
                   views: Sequence[RenderedView], provenance: Provenance, descriptor=None) -> LibraryEntry:
    """An entry from its parts, everything in the object frame.

    views: rendered RGB + instance (1 = the object) views whose poses become the stored keyframes
    and whose descriptors are averaged into the retrieval vector (the paper renders the fitted
    model from stored keyframe poses; renders of the source mesh serve as well for mesh entries).
    """
    if not views:
        raise ValueError(f"library entry {name!r}: at least one view is needed for the descriptor")
    descriptor = descriptor or HandcraftedDescriptor()
    return LibraryEntry(
        name=name, category=category, model=model, box_lower=np.asarray(box_lower, np.float64),
        box_upper=np.asarray(box_upper, np.float64), points=cloud.points, normals=cloud.normals,
        voxel_size=cloud.voxel_size, fpfh=cloud.fpfh, fpfh_radius=cloud.fpfh_radius,
        keyframe_poses=np.stack([view.T_wc for view in views]),
        keyframe_intrinsics=tuple(view.intrinsics for view in views),
        descriptor=descriptor.describe_views([v.rgb for v in views], [v.instance == 1 for v in views]),
        descriptor_kind=descriptor.kind, provenance=provenance)


def mesh_entry(name: str, category: str, mesh, uv, texture, model: ModelParameters, mesh_path: str,
               config: MeshEntryConfig = MeshEntryConfig(), descriptor=None,
               registration: RegistrationConfig = RegistrationConfig(),
               renderer_factory: MeshRendererFactory | None = None) -> LibraryEntry:
    """A library entry for a textured trimesh (object frame = mesh frame) and a model fitted to it.

    The cloud is sampled on the surface (seam duplicates merged) with the faces' normals; the views
    (descriptor, keyframes) come from `render_mesh_views` with `renderer_factory`.
    """
    solid = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    solid.merge_vertices()
    samples, faces = trimesh.sample.sample_surface(solid, config.surface_samples, seed=config.seed)
    lower, upper = solid.bounds
    cloud = library_cloud(samples, voxel_size_for(upper - lower, config.voxel_fraction), solid.face_normals[faces],
                          registration)
    views = render_mesh_views(mesh, uv, texture, config, renderer_factory=renderer_factory)
    return assemble_entry(name, category, model, lower, upper, cloud, views, Provenance.from_mesh(mesh_path), descriptor)
