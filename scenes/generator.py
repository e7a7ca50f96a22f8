"""Generate a synthetic RGB-D scene: compose, (settle,) render sequences, write the dataset.

Output layout (vMAP "Replica" layout plus one self-describing scene.json per sequence):

    <out>/seq<k>/rgb/rgb_<i>.png                      8-bit RGB
    <out>/seq<k>/depth/depth_<i>.png                  uint16 planar depth, millimetres (0 = invalid)
    <out>/seq<k>/semantic_instance/semantic_instance_<i>.png   uint16 instance ids (0 = background)
    <out>/seq<k>/semantic_class/semantic_class_<i>.png         uint16 class ids
    <out>/seq<k>/traj_w_c.txt                         one row-major 4x4 OpenCV T_wc per line
    <out>/seq<k>/scene.json                           intrinsics, classes, objects, generator settings
    <out>/meshes/obj_<id>.ply, scene.ply              GT meshes, world frame (original arrangement)
    <out>/meshes/canonical/obj_<id>.obj (+ .mtl, .png) each object's mesh in its own frame, with its texture
    <out>/meshes_rearranged/obj_<id>.ply, scene.ply   GT meshes of the rearranged variant

Sequences seq0 .. seq<N-1> view the original arrangement along different trajectories; with
`rearranged`, one more sequence `seq<N>_rearranged` views the scene after some objects moved.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from kernels.common.atomic_io import write_json, write_text
from kernels.common.camera import DEPTH_PNG_SCALE, mujoco_intrinsics
from kernels.common.progress_log import PeriodicLog, on_terminal
from scenes import assets, files
from scenes.layout import SceneObject, build_objects, choose_moved, object_box, rearrange
from scenes.model import (ModelConfig, background_geom_classes, build_model, gt_object_meshes, gt_room_meshes,
                          object_geom_ids, settle)
from scenes.noise import NoiseConfig, apply_depth_noise, apply_mask_noise
from scenes.render import SceneRenderer
from scenes.spec import SceneSpec, load_spec
from scenes.trajectory import KINDS, SceneExtent, TrajectoryConfig, make_trajectory

GENERATOR_VERSION = "priormap-scenes 1.0"
FORMAT = "priormap-sequence"
FORMAT_VERSION = 1
REARRANGED_VARIANT = "rearranged"


@dataclasses.dataclass(frozen=True)
class GenerationConfig:
    frames: int
    """Frames per sequence."""
    seed: int = 0
    """Seed of everything random (assets, layout, trajectories, noise); same seed -> same bytes."""
    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    fps: float = 30.0
    """Frame rate, Hz (sets the camera speed per frame)."""
    sequences: int = 1
    """Sequences of the original arrangement, each with its own trajectory."""
    rearranged: bool = False
    """Also render one sequence after some objects moved (GT meshes in meshes_rearranged/)."""
    settle: bool = False
    """Let MuJoCo physics settle the objects before rendering."""
    trajectory: TrajectoryConfig = TrajectoryConfig()
    """Camera path settings."""
    noise: NoiseConfig = NoiseConfig()
    """Sensor realism (off by default)."""
    model: ModelConfig = ModelConfig()
    """Camera optics, lights and physics settings."""

    def validate(self) -> None:
        if not isinstance(self.frames, int) or self.frames < 1:
            raise ValueError(f"frames must be a positive integer, got {self.frames!r}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError(f"width/height must lie in [16, 4096] pixels, got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0 Hz, got {self.fps}")
        if not isinstance(self.sequences, int) or self.sequences < 1:
            raise ValueError(f"sequences must be a positive integer, got {self.sequences!r}")
        if self.trajectory.kind not in KINDS:
            raise ValueError(f"trajectory must be one of {', '.join(KINDS)}, got {self.trajectory.kind!r}")
        self.noise.validate()


@dataclasses.dataclass
class GeneratedScene:
    scene_dir: Path
    """The output folder."""
    sequence_dirs: list[Path]
    """One folder per sequence, in order (seq0, seq1, ..., then seq<N>_rearranged)."""
    moved: list[str] = dataclasses.field(default_factory=list)
    """Names of the objects moved in the rearranged variant (empty without one)."""


def generate_scene(preset: str | os.PathLike | dict, out_dir: str | os.PathLike, *, frames: int, seed: int = 0,
                   width: int = 640, height: int = 480, sequences: int = 1, rearranged: bool = False,
                   trajectory: str = "walk", noise: NoiseConfig | None = None, settle: bool = False,
                   fps: float = 30.0, progress: bool = True) -> GeneratedScene:
    """Generate a scene from a preset name, spec file or spec dict into `out_dir` (layout: module doc)."""
    config = GenerationConfig(frames=frames, seed=seed, width=width, height=height, fps=fps, sequences=sequences,
                              rearranged=rearranged, settle=settle, trajectory=TrajectoryConfig(kind=trajectory),
                              noise=noise or NoiseConfig())
    return generate(preset, out_dir, config, progress=progress)


def generate(preset: str | os.PathLike | dict, out_dir: str | os.PathLike, config: GenerationConfig,
             progress: bool = True) -> GeneratedScene:
    config.validate()
    spec = load_spec(preset)
    out = Path(out_dir)
    remove_previous_scene(out)
    objects = build_objects(spec, config.seed)
    room_textures = assets.room_textures(np.random.default_rng([config.seed, 20]))
    if config.settle:
        objects = settle(spec, objects, room_textures, config.model, movable={o.name for o in objects})
    variants: list[tuple[str, list[SceneObject], set[str]]] = [("", objects, set())]
    moved: list[str] = []
    if config.rearranged:
        moved = choose_moved(spec, objects, config.seed)
        variant_objects = rearrange(spec, objects, moved, config.seed)
        if config.settle:
            variant_objects = settle(spec, variant_objects, room_textures, config.model, movable=set(moved))
        variants.append((REARRANGED_VARIANT, variant_objects, set(moved)))

    classes = dict(assets.CATEGORY_CLASS_IDS)  # every category's stable id (scene.json lists them all)
    preset_label = preset if isinstance(preset, str) and not preset.endswith(".json") else spec.name
    total = config.frames * (config.sequences + (1 if config.rearranged else 0))
    bar = _progress(total, f"rendering {spec.name}", progress)
    sequence_dirs: list[Path] = []
    try:
        for variant, variant_objects, moved_set in variants:
            mesh_dir = out / ("meshes" if not variant else f"meshes_{variant}")
            model = build_model(spec, variant_objects, room_textures, config.model, config.width, config.height)
            renderer = SceneRenderer(model, config.width, config.height)
            try:
                world_meshes = gt_object_meshes(model, renderer.data, variant_objects)
                room = gt_room_meshes(model, renderer.data)
                _write_meshes(mesh_dir, world_meshes, room)
                if not variant:
                    _write_canonical(out / "meshes" / "canonical", world_meshes, variant_objects)
                names = [f"seq{k}" for k in range(config.sequences)] if not variant else \
                    [f"seq{config.sequences}_{variant}"]
                for name in names:
                    index = len(sequence_dirs)
                    sequence_dir = out / name
                    _render_sequence(sequence_dir, index, spec, variant_objects, model, renderer, config, classes,
                                     mesh_dir, moved_set, preset_label, variant, bar)
                    sequence_dirs.append(sequence_dir)
            finally:
                renderer.close()
    finally:
        if bar is not None:
            bar.close()
    return GeneratedScene(scene_dir=out, sequence_dirs=sequence_dirs, moved=moved)


def generated_sequences(scene_dir: Path) -> list[Path]:
    """The sequence folders of `scene_dir` that this generator wrote (scene.json with its format tag)."""
    if not scene_dir.is_dir():
        return []
    found = []
    for child in sorted(scene_dir.iterdir()):
        try:
            manifest = json.loads((child / "scene.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(manifest, dict) and manifest.get("format") == FORMAT:
            found.append(child)
    return found


def remove_previous_scene(scene_dir: Path) -> None:
    """Regenerating into a generated scene replaces it whole: an earlier generation's sequences and
    GT meshes (seq1/, seq*_rearranged/, meshes_rearranged/ of other settings) would otherwise stay
    beside the new ones, their scene.json pointing at the new meshes. Only what the generator wrote
    is removed: sequence folders with its scene.json, and the meshes folders of a generated scene."""
    sequences = generated_sequences(scene_dir)
    if not sequences:
        return
    for folder in sequences:
        shutil.rmtree(folder)
    for folder in scene_dir.glob("meshes*"):
        if folder.is_dir() and (folder.name == "meshes" or folder.name.startswith("meshes_")):
            shutil.rmtree(folder)


def _progress(total: int, description: str, enabled: bool):
    """A bar on a terminal (unless disabled); elsewhere (a log file) a line every 30 s, whatever `enabled`."""
    if not on_terminal():
        return PeriodicLog(description, total)
    if not enabled:
        return None
    return tqdm(total=total, desc=description, unit="frame")


def _write_meshes(mesh_dir: Path, world_meshes: dict[int, trimesh.Trimesh], room: dict[str, trimesh.Trimesh]) -> None:
    for instance_id, mesh in world_meshes.items():
        files.write_ply(mesh_dir / f"obj_{instance_id}.ply", mesh)
    scene = trimesh.util.concatenate([*world_meshes.values(), room["floor"], room["wall"]])
    files.write_ply(mesh_dir / "scene.ply", scene)


def canonical_mesh_name(instance_id: int) -> str:
    """File name of an object's textured canonical mesh (with `.mtl` and `.png` of the same stem beside it)."""
    return f"obj_{instance_id}.obj"


def _write_canonical(canonical_dir: Path, world_meshes: dict[int, trimesh.Trimesh], objects: list[SceneObject]) -> None:
    """Each object's GT mesh in its own frame with the asset's UVs and texture (OBJ + MTL + PNG), so a
    library built from these meshes sees the colours the video shows."""
    for obj in objects:
        T_object_world = np.linalg.inv(obj.T_world_object)
        mesh = world_meshes[obj.instance_id]
        # the geometry is the compiled model's (what was rendered); the UVs index the asset's vertices,
        # which MuJoCo keeps in order and count when texcoords are given (checked, not assumed)
        if len(mesh.vertices) != len(obj.asset.uv) or not np.array_equal(mesh.faces, obj.asset.mesh.faces):
            raise RuntimeError(f"object {obj.name}: MuJoCo changed the mesh's vertices or faces "
                               f"({len(mesh.vertices)} vs {len(obj.asset.uv)} vertices); its UVs no longer apply")
        local = mesh.vertices @ T_object_world[:3, :3].T + T_object_world[:3, 3]
        # OBJ readers (trimesh) keep only vertices that faces use; drop the unused ones (poles of
        # lathed parts leave some) so that the file and what is read back agree index for index
        used, faces = np.unique(mesh.faces, return_inverse=True)
        files.write_textured_obj(canonical_dir / canonical_mesh_name(obj.instance_id), local[used],
                                 faces.reshape(-1, 3), obj.asset.uv[used], obj.asset.texture)


def scene_extent(spec: SceneSpec, objects: list[SceneObject]) -> SceneExtent:
    boxes = tuple(object_box(o.asset.mesh.bounds, o.T_world_object) for o in objects)
    centres = np.array([[*b.centre, (b.z_range[0] + b.z_range[1]) / 2] for b in boxes])
    # circle around what stands on something (tabletop objects); a scene of floor objects only: everything
    on_something = np.array([o.spec.on != "floor" for o in objects])
    focus = centres[on_something] if on_something.any() else centres
    return SceneExtent(room_size=spec.room.size, boxes=boxes, targets=centres, focus=focus)


def format_pose_line(T: np.ndarray) -> str:
    return " ".join(f"{value:.12g}" for value in np.asarray(T, dtype=np.float64).reshape(16))


def _render_sequence(sequence_dir: Path, index: int, spec: SceneSpec, objects: list[SceneObject], model, renderer,
                     config: GenerationConfig, classes: dict[str, int], mesh_dir: Path, moved: set[str],
                     preset_label: str, variant: str, bar) -> None:
    K = mujoco_intrinsics(config.width, config.height, config.model.fovy_deg)
    poses = make_trajectory(scene_extent(spec, objects), config.frames, config.fps, config.trajectory,
                            np.random.default_rng([config.seed, 1, index]))
    geom_to_instance = np.zeros(model.ngeom + 1, np.uint16)  # index geom + 1, so -1 (nothing) -> 0
    geom_to_class = np.zeros(model.ngeom + 1, np.uint16)
    instance_class = np.zeros(max(o.instance_id for o in objects) + 1, np.uint16)
    for obj in objects:
        instance_class[obj.instance_id] = classes[obj.spec.category]
    for instance_id, geom in object_geom_ids(model, objects).items():
        geom_to_instance[geom + 1] = instance_id
        geom_to_class[geom + 1] = instance_class[instance_id]
    for geom, name in background_geom_classes(model).items():
        geom_to_class[geom + 1] = classes[name]
    instance_ids = np.array([o.instance_id for o in objects], np.uint16)

    # PNG encoding (zlib releases the GIL) overlaps with rendering the next frame
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as writer:
        pending: list[concurrent.futures.Future] = []
        for i, T_wc in enumerate(poses):
            rgb, depth, instance, semantic = _frame_images(renderer, T_wc, config, K, index, i, geom_to_instance,
                                                           geom_to_class, instance_class, instance_ids)
            pending.append(writer.submit(_write_frame, sequence_dir, i, rgb, depth, instance, semantic))
            while len(pending) > 4:
                pending.pop(0).result()
            if bar is not None:
                bar.update(1)
        for future in pending:
            future.result()
    _remove_stale_frames(sequence_dir, config.frames)
    write_text(sequence_dir / "traj_w_c.txt", "".join(format_pose_line(T) + "\n" for T in poses))
    _write_manifest(sequence_dir, spec, objects, config, classes, instance_class, K, mesh_dir, moved, preset_label,
                    variant)


def _frame_images(renderer, T_wc, config, K, index, i, geom_to_instance, geom_to_class, instance_class, instance_ids):
    """(rgb, depth uint16 mm, instance, class) of one frame, with the configured sensor noise."""
    rgb, depth, geom_ids = renderer.render(T_wc)
    instance = geom_to_instance[geom_ids + 1]
    semantic = geom_to_class[geom_ids + 1]
    if config.noise.enabled:
        rng = np.random.default_rng([config.seed, 2, index, i])
        if config.noise.depth_enabled:
            depth = apply_depth_noise(depth, K, config.noise, rng)
        if config.noise.mask_enabled:
            background_class = np.where(instance == 0, semantic, 0)
            instance = apply_mask_noise(instance, config.noise, rng, instance_ids)
            semantic = np.where(instance > 0, instance_class[instance], background_class).astype(np.uint16)
    depth_mm = depth_to_png(depth)
    return rgb, depth_mm, instance, semantic


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """Metres (0 = invalid) -> uint16 millimetres, rounded; beyond 65.535 m saturates."""
    return np.clip(np.round(depth.astype(np.float64) * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)


FRAME_KINDS = ("rgb", "depth", "semantic_instance", "semantic_class")


def _remove_stale_frames(sequence_dir: Path, frames: int) -> None:
    """Delete `<kind>_<i>.png` with i >= frames left by an earlier, longer run into the same folder."""
    for kind in FRAME_KINDS:
        for path in (sequence_dir / kind).glob(f"{kind}_*.png"):
            index = path.stem[len(kind) + 1:]
            if index.isdigit() and int(index) >= frames:
                path.unlink()


def _write_frame(sequence_dir: Path, i: int, rgb, depth_mm, instance, semantic) -> None:
    files.write_png(sequence_dir / "rgb" / f"rgb_{i}.png", rgb)
    files.write_png(sequence_dir / "depth" / f"depth_{i}.png", depth_mm)
    files.write_png(sequence_dir / "semantic_instance" / f"semantic_instance_{i}.png", instance)
    files.write_png(sequence_dir / "semantic_class" / f"semantic_class_{i}.png", semantic)


def _write_manifest(sequence_dir, spec, objects, config, classes, instance_class, K, mesh_dir, moved, preset_label,
                    variant) -> None:
    rel = os.path.relpath(mesh_dir, sequence_dir)
    canonical_rel = os.path.relpath(sequence_dir.parent / "meshes" / "canonical", sequence_dir)
    background_classes = sorted({0, classes["floor"], classes["wall"]})
    manifest = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "width": config.width, "height": config.height, "fps": float(config.fps), "num_frames": config.frames,
        "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
        "depth_scale": DEPTH_PNG_SCALE,
        "classes": [{"id": class_id, "name": name} for name, class_id in sorted(classes.items(), key=lambda kv: kv[1])],
        "background_classes": background_classes,
        "objects": [{
            "instance_id": obj.instance_id, "class_id": int(instance_class[obj.instance_id]),
            "category": obj.spec.category, "name": obj.name, "asset": obj.asset.name,
            "support": obj.spec.on,
            "mesh": f"{rel}/obj_{obj.instance_id}.ply", "canonical_mesh": f"{canonical_rel}/{canonical_mesh_name(obj.instance_id)}",
            "T_world_object": np.round(obj.T_world_object, 12).tolist(), "moved": obj.name in moved,
        } for obj in objects],
        "scene_mesh": f"{rel}/scene.ply",
        "room": {"size": list(spec.room.size), "wall_height": spec.room.wall_height},
        "generator": {
            "preset": preset_label, "spec_name": spec.name,
            "seed": config.seed, "trajectory": config.trajectory.kind, "variant": variant or "original",
            "noise": dataclasses.asdict(config.noise), "noise_enabled": config.noise.enabled,
            "settled": config.settle, "version": GENERATOR_VERSION, "fovy_deg": config.model.fovy_deg,
        },
    }
    write_json(sequence_dir / "scene.json", manifest, sort_keys=False)
