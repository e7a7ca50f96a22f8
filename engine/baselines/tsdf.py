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

Box = tuple[np.ndarray, np.ndarray]


@dataclasses.dataclass(frozen=True)
class TSDFConfig:
    """Settings of the object-level TSDF baseline."""

    object_voxel_m: float = 0.005
    """Object voxel size, metres (paper: 5 mm object grids)."""
    object_sdf_trunc_m: float = 0.02
    """Object truncation distance, metres (4 voxels: thin parts survive, depth noise is averaged)."""
    background_voxel_m: float = 0.02
    """Background voxel size, metres (coarser: the background is not what the metrics target)."""
    background_sdf_trunc_m: float = 0.08
    """Background truncation distance, metres (4 voxels)."""
    depth_max_m: float = 6.0
    """Depth beyond this is ignored, metres (ScanNet depth is unreliable past ~6 m)."""
    box_margin_m: float = 0.02
    """Margin added to each known object box on every side, metres."""
    integrate_background: bool = True
    """Also fuse the background volume (scene.ply)."""
    block_resolution: int = 8
    """Voxels per block side of the voxel-block grids."""
    min_weight: float = 0.5
    """Marching cubes runs on voxels observed with at least this weight (0.5: seen once; Open3D's
    default 3 would drop parts seen in fewer than 3 frames; no other mesh post-processing)."""
    device: str = "CPU:0"
    """Open3D device of the volumes ('CPU:0' or 'CUDA:0')."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type in ("float", float) and not (np.isfinite(value) and value >= 0):
                raise ValueError(f"TSDFConfig.{field.name} must be a finite non-negative number, got {value!r}")
        for name in ("object_voxel_m", "object_sdf_trunc_m", "background_voxel_m", "background_sdf_trunc_m",
                     "depth_max_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TSDFConfig.{name} must be positive, got {getattr(self, name)}")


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

    `object_boxes`: known world boxes per instance id (without the margin, which `config` adds).
    An instance without a box is fused without cropping. `background_classes`: class ids whose
    pixels go to the background even when they carry an instance id (vMAP's Replica labels walls).
    """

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
        from kernels.common.camera import backproject

        valid = instance_mask & (frame.depth > 0)
        points = backproject(frame.depth, frame.intrinsics, frame.T_wc, valid)
        low, high = box
        inside = np.all((points >= low) & (points <= high), axis=1)
        cropped = np.zeros_like(valid)
        rows, cols = np.nonzero(valid)
        cropped[rows[inside], cols[inside]] = True
        return cropped

    def step(self, frame) -> float:
        """Fuse one `engine.datasets.Frame`; returns the seconds it took (also in `frame_times_s`)."""
        import open3d as o3d
        import open3d.core as o3c

        started = time.perf_counter()
        device = o3c.Device(self.config.device)
        intrinsic = o3c.Tensor(frame.intrinsics.matrix, o3c.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(frame.T_wc, dtype=np.float64)), o3c.float64)
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb, dtype=np.float32))).to(device)
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0.0).astype(np.float32)

        background = np.ones(depth.shape, dtype=bool)
        semantic = getattr(frame, "semantic", None)
        for instance_id in np.unique(frame.instance):
            instance_id = int(instance_id)
            if instance_id == 0:
                continue
            mask = frame.instance == instance_id
            if semantic is not None and self.background_classes and \
                    int(np.bincount(semantic[mask]).argmax()) in self.background_classes:
                continue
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
        return elapsed

    def _integrate(self, volume, voxel_m: float, trunc_m: float, color, depth: np.ndarray, intrinsic,
                   extrinsic) -> None:
        import open3d as o3d
        import open3d.core as o3c

        if not np.any((depth > 0) & (depth < self.config.depth_max_m)):
            return  # nothing of this volume in range this frame
        depth_image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32))).to(
            o3c.Device(self.config.device))
        multiplier = trunc_m / voxel_m
        try:
            blocks = volume.compute_unique_block_coordinates(depth_image, intrinsic, extrinsic, 1.0,
                                                             self.config.depth_max_m, multiplier)
        except RuntimeError as error:
            # Open3D aborts when no valid pixel reaches a voxel block (a sliver of mask at the
            # image border): the frame adds nothing to this volume.
            if "No block is touched" in str(error):
                return
            raise
        volume.integrate(blocks, depth_image, color, intrinsic, extrinsic, 1.0, self.config.depth_max_m, multiplier)

    def _extract(self, volume) -> trimesh.Trimesh | None:
        mesh = volume.extract_triangle_mesh(weight_threshold=self.config.min_weight).to_legacy()
        vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        if not len(faces):
            return None
        colors = np.clip(np.asarray(mesh.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors, process=False)

    def meshes(self) -> dict[int, trimesh.Trimesh]:
        """World-frame object meshes with vertex colours, cropped to the known boxes; objects whose
        volume holds no surface are left out."""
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

    def scene_mesh(self) -> trimesh.Trimesh | None:
        """The background mesh (world frame, vertex colours), or None when nothing was fused."""
        return None if self.background is None else self._extract(self.background)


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
