"""Object-level TSDF fusion baseline (paper §4.1 "Baselines", supplementary ScanNet comparison).

One TSDF volume per object at 5 mm voxels, fused from that object's masked depth only, plus one
coarser volume for the background (every pixel that is no object); meshes by marching cubes.
As in the paper's baseline, each object's extent is known before the video starts (here from
the GT meshes' bounding boxes plus a margin): depth points outside an object's box are dropped
before fusion and the mesh is cropped to the box.

Volume type: Open3D's tensor `VoxelBlockGrid` (voxel hashing, 8^3-voxel blocks). It allocates
only the blocks the masked depth touches, so a fusion costs in proportion to the object's pixels,
and it runs on CPU and CUDA. A legacy `UniformTSDFVolume` sweeps every voxel of its cube each
frame (a 40 cm object is 80^3 = 512 k voxels per object per frame); the legacy
`ScalableTSDFVolume` returned empty meshes with open3d 0.20 on our CPU machine (measured: a single
synthetic frame with 14 k valid points gave 0 triangles where `UniformTSDFVolume` and
`VoxelBlockGrid` gave ~3.8 k).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterable, Mapping

import numpy as np
import trimesh

from engine.config import MapperConfig, TSDFConfig
from engine.methods.base import Capabilities, MethodError, StepReport, register_method
from engine.objects import ObjectRecord
from engine.preprocess import background_by_class
from kernels.common.errors import BackendUnavailable
from kernels.common.camera import backproject

Box = tuple[np.ndarray, np.ndarray]


def open3d_integration_matrix(camera_matrix: np.ndarray) -> np.ndarray:
    """The 3x3 camera matrix to hand `VoxelBlockGrid.integrate`, from one in the project's convention
    (pixel centres at integers, docs/conventions.md).

    Open3D's integration projects a voxel to (u, v) and reads pixel (int(u), int(v)), truncating:
    pixel k covers [k, k + 1), its centre at k + 0.5. With the principal point moved by half a pixel
    it reads the pixel nearest to the projection, as the generator rendered it; unmoved, every
    depth lands half a pixel off, 1 mm on surfaces seen at an angle from a metre (measured on the
    tabletop: the TSDF meshes' signed offset from GT followed a half-pixel shift object by object).
    `compute_unique_block_coordinates` unprojects pixel k at k and keeps the plain matrix."""
    shifted = np.array(camera_matrix, dtype=np.float64)
    shifted[:2, 2] += 0.5
    return shifted


def gt_object_boxes(objects: Iterable, margin_m: float = 0.0) -> dict[int, Box]:
    """{instance_id: (min [3], max [3])} world-frame boxes of GT object meshes (+ margin), from
    `engine.datasets.ObjectInfo`-like entries (`.instance_id`, `.mesh` path)."""
    boxes = {}
    for info in objects:
        mesh = trimesh.load(info.mesh, process=False, force="mesh")
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
            raise ValueError(f"GT mesh of object {info.instance_id} has no vertices: {info.mesh}")
        low, high = np.asarray(mesh.bounds, dtype=np.float64)
        boxes[int(info.instance_id)] = (low - margin_m, high + margin_m)
    return boxes


class TSDFObjectMapper:
    """Fuses frames into per-object TSDF volumes: `step(frame)` per frame, then `meshes()`.
    Implements the method protocol of `engine.methods.base` (method 'tsdf'; no resume).

    `object_boxes`: known world boxes per instance id (without the margin, which `config` adds).
    An instance without a box is fused without cropping. `background_classes`: class ids whose
    pixels go to the background even when they carry an instance id (vMAP's Replica labels walls).
    """

    capabilities = Capabilities(resume=False, mesh_snapshots=False,
                                no_resume_reason="TSDF runs take seconds; rerun them")

    def __init__(self, config: TSDFConfig = TSDFConfig(), object_boxes: Mapping[int, Box] | None = None,
                 background_classes: Iterable[int] = ()):
        self.config = config
        self.object_boxes: dict[int, Box] = {}
        for k, (low, high) in (object_boxes or {}).items():
            low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
            if low.shape != (3,) or high.shape != (3,) or not np.all(high >= low):
                raise ValueError(f"object box of instance {k} must be (min[3], max[3]) with max >= min, "
                                 f"got {low}, {high}")
            self.object_boxes[int(k)] = (low - config.box_margin_m, high + config.box_margin_m)
        self.background_classes = set(int(c) for c in background_classes)
        self.volumes: dict[int, object] = {}
        self.background = None
        self.frame_times_s: list[float] = []
        """Wall time of each `step`, seconds (what timings.json records per frame)."""
        self.frames_integrated = 0

    def _new_volume(self, voxel_m: float, box: Box | None = None):
        import open3d as o3d
        import open3d.core as o3c

        block_m = voxel_m * self.config.block_resolution
        # Known extent: size the hash map for the whole box up front; otherwise start small (it grows).
        block_count = 1000 if box is None else int(np.prod(np.ceil((box[1] - box[0]) / block_m) + 2))
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=voxel_m, block_resolution=self.config.block_resolution,
            block_count=max(block_count, 64), device=o3c.Device(self.config.device))

    def _box_mask(self, frame, instance_mask: np.ndarray, box: Box) -> np.ndarray:
        """`instance_mask` minus the pixels whose depth point lies outside `box`."""
        valid = instance_mask & (frame.depth > 0)
        points = backproject(frame.depth, frame.intrinsics, frame.T_wc, valid)
        low, high = box
        inside = np.all((points >= low) & (points <= high), axis=1)
        cropped = np.zeros_like(valid)
        rows, cols = np.nonzero(valid)
        cropped[rows[inside], cols[inside]] = True
        return cropped

    def step(self, frame) -> StepReport:
        """Fuse one `engine.datasets.Frame`; the report's "fusion" phase is its wall time (seconds in
        `frame_times_s`)."""
        import open3d as o3d
        import open3d.core as o3c

        started = time.perf_counter()
        device = o3c.Device(self.config.device)
        # (block allocation, integration): the plain matrix and the one Open3D's integration reads right
        intrinsic = (o3c.Tensor(frame.intrinsics.matrix, o3c.float64),
                     o3c.Tensor(open3d_integration_matrix(frame.intrinsics.matrix), o3c.float64))
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(frame.T_wc, dtype=np.float64)), o3c.float64)
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb, dtype=np.float32))).to(device)
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0.0).astype(np.float32)

        background = np.ones(depth.shape, dtype=bool)
        instances = background_by_class(frame.instance, getattr(frame, "semantic", None), self.background_classes)
        for instance_id in np.unique(instances):
            instance_id = int(instance_id)
            if instance_id == 0:
                continue
            mask = instances == instance_id
            background &= ~mask
            box = self.object_boxes.get(instance_id)
            if box is not None:
                mask = self._box_mask(frame, mask, box)
            if not mask.any():
                continue
            volume = self.volumes.get(instance_id)
            if volume is None:
                volume = self.volumes[instance_id] = self._new_volume(self.config.object_voxel_m, box)
            self._integrate(volume, self.config.object_voxel_m, self.config.object_sdf_trunc_m, color,
                            np.where(mask, depth, 0.0), intrinsic, extrinsic)
        if self.config.integrate_background and background.any():
            if self.background is None:
                self.background = self._new_volume(self.config.background_voxel_m)
            self._integrate(self.background, self.config.background_voxel_m, self.config.background_sdf_trunc_m,
                            color, np.where(background, depth, 0.0), intrinsic, extrinsic)
        elapsed = time.perf_counter() - started
        self.frame_times_s.append(elapsed)
        self.frames_integrated += 1
        return StepReport(self.frames_integrated - 1, {"fusion": elapsed * 1e3})

    def _integrate(self, volume, voxel_m: float, trunc_m: float, color, depth: np.ndarray, intrinsic: tuple,
                   extrinsic) -> None:
        import open3d as o3d
        import open3d.core as o3c

        if not np.any((depth > 0) & (depth < self.config.depth_max_m)):
            return  # nothing of this volume in range this frame
        depth_image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32))).to(
            o3c.Device(self.config.device))
        multiplier = trunc_m / voxel_m
        try:
            blocks = volume.compute_unique_block_coordinates(depth_image, intrinsic[0], extrinsic, 1.0,
                                                             self.config.depth_max_m, multiplier)
        except RuntimeError as error:
            # Open3D aborts when no valid pixel reaches a voxel block (a sliver of mask at the
            # image border): the frame adds nothing to this volume.
            if "No block is touched" in str(error):
                return
            raise
        volume.integrate(blocks, depth_image, color, intrinsic[1], extrinsic, 1.0, self.config.depth_max_m,
                         multiplier)

    def _extract(self, volume) -> trimesh.Trimesh | None:
        mesh = volume.extract_triangle_mesh(weight_threshold=self.config.min_weight).to_legacy()
        vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        if not len(faces):
            return None
        colors = np.clip(np.asarray(mesh.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors, process=False)

    def meshes(self, warp_device: str = "cpu") -> dict[int, trimesh.Trimesh]:
        """World-frame object meshes with vertex colours, cropped to the known boxes; objects whose
        volume holds no surface are left out. (Open3D meshes them on `config.device`; warp_device is
        the protocol's and unused.)"""
        result = {}
        for instance_id, volume in sorted(self.volumes.items()):
            mesh = self._extract(volume)
            if mesh is not None and instance_id in self.object_boxes:
                low, high = self.object_boxes[instance_id]
                inside = np.all((mesh.vertices >= low) & (mesh.vertices <= high), axis=1)
                keep = inside[mesh.faces].all(axis=1)
                mesh = mesh.submesh([np.flatnonzero(keep)], append=True) if keep.any() else None
            if mesh is not None:
                result[instance_id] = mesh
        return result

    def background_mesh(self, warp_device: str = "cpu") -> trimesh.Trimesh | None:
        """The background mesh (world frame, vertex colours), or None when nothing was fused."""
        return None if self.background is None else self._extract(self.background)

    def object_records(self) -> list[ObjectRecord]:
        """The known boxes (world axis-aligned) of the objects fused so far."""
        return [ObjectRecord(instance_id=instance_id, slot=row, created_frame=0, lower=np.asarray(low, np.float64),
                             upper=np.asarray(high, np.float64))
                for row, (instance_id, (low, high)) in enumerate(sorted(self.object_boxes.items()))
                if instance_id in self.volumes]

    def finish(self) -> dict:
        return {}  # fused frame by frame: nothing is left to do at the end

    def report(self) -> dict:
        return {}

    def state_dict(self) -> tuple[dict, dict]:
        raise MethodError(f"the TSDF baseline does not checkpoint ({self.capabilities.no_resume_reason})")

    def load_state_dict(self, arrays: dict, header: dict) -> None:
        raise MethodError(f"the TSDF baseline does not resume ({self.capabilities.no_resume_reason})")


def reconstruct_sequence(sequence, config: TSDFConfig = TSDFConfig(), *, known_extent: bool = True,
                         progress=None) -> TSDFObjectMapper:
    """Fuse every frame of an `engine.datasets` Sequence; object boxes from its GT meshes when
    `known_extent` (the paper's baseline) and the sequence lists objects. `progress(frame)` per frame."""
    boxes = gt_object_boxes(sequence.objects) if known_extent and sequence.objects else None
    mapper = TSDFObjectMapper(config, boxes, background_classes=getattr(sequence, "background_classes", ()))
    for frame in sequence:
        mapper.step(frame)
        if progress is not None:
            progress(frame)
    return mapper


def create(config: MapperConfig, sequence, warp_device: str = "cpu") -> TSDFObjectMapper:
    """The TSDF baseline of a run (settings: `config.tsdf`); object extents from the GT meshes."""
    if not sequence.objects:
        raise MethodError(f"{sequence.path}: the TSDF baseline needs object extents known in advance "
                          f"(scene.json objects with GT meshes), as in the paper's baseline")
    tsdf = config.tsdf
    if config.backend == "gpu":  # never a silent CPU run: fuse on Open3D's CUDA device or refuse
        tsdf = dataclasses.replace(tsdf, device=open3d_cuda_device())
    return TSDFObjectMapper(tsdf, gt_object_boxes(sequence.objects), background_classes=sequence.background_classes)


def open3d_cuda_device() -> str:
    """'CUDA:0' when this Open3D build can use a CUDA device, else BackendUnavailable."""
    import open3d.core as o3c

    if not o3c.cuda.is_available():
        raise BackendUnavailable("--backend gpu: this Open3D build has no usable CUDA device (the TSDF baseline "
                                 "fuses with Open3D); install a CUDA build of open3d or use --backend cpu")
    return "CUDA:0"


register_method("tsdf", create, capabilities=TSDFObjectMapper.capabilities,
                description="one Open3D TSDF volume per object (5 mm voxels), extents known in advance")
