"""`RunRecorder` on rerun (rerun-sdk): a live viewer, a .rrd recording, or both.

Entities (timeline "frame" = `Frame.index`):
  world                                  z-up view coordinates, the instance colours (annotation context)
  world/camera                           T_wc of the frame (Transform3D): the frustum follows the video
  world/camera/image                     pinhole intrinsics of the (decimated) images, OpenCV axes
  world/camera/image/{rgb,depth,instance}  colour, depth (mm), instance ids (segmentation image)
  world/objects                          every object's box, coloured by instance, labelled "id class"
  world/meshes/obj_<id>, .../background  coloured meshes: every --mesh-every frames and at the end
  losses/<term>/obj_<id>|background      per-model loss terms of the frame's last step (depth, colour, mask, total)
  timings/<phase>                        ms per phase of the frame
  events                                 objects created, boxes grown, library attempts (text log)
  run/summary                            at the end: ms per phase, objects and their library entries
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import trimesh
from matplotlib import colormaps
from scipy.spatial.transform import Rotation

from kernels.common.camera import Intrinsics
from engine.evaluation.run import load_mesh, reconstructed_object_paths
from engine.viewer.objects import ObjectBox

LOSS_TERMS = ("depth", "colour", "mask", "total")
"""Order of the loss values in a losses.jsonl row."""
BACKGROUND_ID = 0


def instance_colour(instance_id: int) -> tuple[int, int, int]:
    """A distinct, stable RGB colour per instance id (matplotlib's tab20, then tab20b)."""
    palette = list(colormaps["tab20"].colors) + list(colormaps["tab20b"].colors)
    red, green, blue = palette[(int(instance_id) - 1) % len(palette)][:3]
    return int(round(255 * red)), int(round(255 * green)), int(round(255 * blue))


def decimation_stride(width: int, max_width: int) -> int:
    return max(1, math.ceil(width / max_width))


def decimated_intrinsics(intrinsics: Intrinsics, stride: int) -> Intrinsics:
    """Intrinsics of `image[::stride, ::stride]`: pixel i of the result is pixel stride*i."""
    return Intrinsics(fx=intrinsics.fx / stride, fy=intrinsics.fy / stride, cx=intrinsics.cx / stride,
                      cy=intrinsics.cy / stride, width=len(range(0, intrinsics.width, stride)),
                      height=len(range(0, intrinsics.height, stride)))


def model_entity(instance_id: int) -> str:
    return "background" if int(instance_id) == BACKGROUND_ID else f"obj_{int(instance_id)}"


def mesh_archetype(mesh: trimesh.Trimesh) -> rr.Mesh3D:
    colours = None
    visual = getattr(mesh, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        colours = np.asarray(visual.vertex_colors, np.uint8)
    return rr.Mesh3D(vertex_positions=np.asarray(mesh.vertices, np.float32),
                     triangle_indices=np.asarray(mesh.faces, np.uint32), vertex_colors=colours)


def default_blueprint() -> rrb.Blueprint:
    images = "world/camera/image"
    return rrb.Blueprint(
        rrb.Horizontal(
            # the depth image would also show as a point cloud here: the meshes and boxes read better alone
            rrb.Spatial3DView(origin="world", contents=["+ $origin/**", f"- {images}/depth"], name="scene"),
            rrb.Vertical(
                rrb.Horizontal(rrb.Spatial2DView(origin=images, contents=["$origin/rgb", "$origin/instance"],
                                                 name="colour + instances"),
                               rrb.Spatial2DView(origin=images, contents=["$origin/depth"], name="depth")),
                rrb.TimeSeriesView(origin="losses/total", name="total loss per model"),
                rrb.TimeSeriesView(origin="timings", name="ms per phase"),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[3, 2, 2, 1]),
            column_shares=[3, 2]),
        rrb.TimePanel(state="collapsed", timeline="frame"), collapse_panels=True)


class RerunRecorder:
    """See the module docstring; `engine.viewer.open_run_recorder` builds it from the flags."""

    def __init__(self, *, record: Path | None = None, spawn: bool = False, url: str | None = None,
                 max_image_width: int = 320, application_id: str = "priormap"):
        self._stream = rr.RecordingStream(application_id)
        self.record_path = None if record is None else Path(record)
        self._partial = None
        sinks = []
        if self.record_path is not None:
            self.record_path.parent.mkdir(parents=True, exist_ok=True)
            # Written beside the target and renamed on close: a killed run leaves NAME.partial.rrd
            # (readable up to its last message), never a target that looks complete.
            self._partial = self.record_path.with_name(self.record_path.stem + ".partial.rrd")
            sinks.append(rr.FileSink(os.fspath(self._partial)))
        if spawn:
            self._stream.spawn(connect=False)
        if spawn or url is not None:
            sinks.append(rr.GrpcSink(url))
        self._stream.set_sinks(*sinks, default_blueprint=default_blueprint())
        self.max_image_width = max_image_width
        self._stride = 1
        self._annotated: set[int] = set()
        self._last_frame = 0
        self._finished = False
        self._closed = False

    # ------------------------------------------------------------------ RunRecorder
    def begin(self, name: str, intrinsics: Intrinsics, frames: int) -> None:
        stream = self._stream
        stream.send_recording_name(str(name))
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._stride = decimation_stride(intrinsics.width, self.max_image_width)
        camera = decimated_intrinsics(intrinsics, self._stride)
        stream.log("world/camera/image", rr.Pinhole(image_from_camera=camera.matrix, resolution=[camera.width,
                                                    camera.height], camera_xyz=rr.ViewCoordinates.RDF,
                                                    image_plane_distance=0.3), static=True)
        self._annotate([BACKGROUND_ID])

    def log_frame(self, frame, boxes: list[ObjectBox], step_row: dict | None, timings_ms: dict) -> None:
        stream, stride = self._stream, self._stride
        self._last_frame = int(frame.index)
        stream.set_time("frame", sequence=self._last_frame)
        T_wc = np.asarray(frame.T_wc, np.float64)
        stream.log("world/camera", rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]))
        rgb = np.asarray(frame.rgb[::stride, ::stride], np.float32)
        stream.log("world/camera/image/rgb", rr.Image(np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)))
        depth_mm = np.clip(np.rint(np.asarray(frame.depth[::stride, ::stride]) * 1000.0), 0, 65535).astype(np.uint16)
        stream.log("world/camera/image/depth", rr.DepthImage(depth_mm, meter=1000.0))
        instance = np.asarray(frame.instance[::stride, ::stride])
        # every id in view gets its colour from its first frame on, before its object exists
        self._annotate(np.unique(instance).tolist() + [box.instance_id for box in boxes])
        stream.log("world/camera/image/instance", rr.SegmentationImage(instance.astype(np.uint16), opacity=0.5))
        if boxes:
            quaternions = Rotation.from_matrix(np.stack([box.rotation for box in boxes])).as_quat()  # xyzw
            stream.log("world/objects", rr.Boxes3D(centers=np.stack([box.center for box in boxes]),
                                                   half_sizes=np.stack([box.half_sizes for box in boxes]),
                                                   quaternions=quaternions,
                                                   class_ids=[box.instance_id for box in boxes],
                                                   labels=[box.label for box in boxes]))
        if step_row:
            for key, values in step_row.get("losses", {}).items():
                for term, value in zip(LOSS_TERMS, values):
                    stream.log(f"losses/{term}/{model_entity(int(key))}", rr.Scalars(float(value)))
            events = [f"created {model_entity(i)}" for i in step_row.get("created", [])]
            events += [f"grew {model_entity(i)}" for i in step_row.get("grew", [])]
            for attempt in step_row.get("priors", []):
                outcome = f"initialised from {attempt['entry_name']}" if attempt["success"] else attempt["reason"]
                events.append(f"obj_{attempt['instance_id']}: library: {outcome}")
            if events:
                stream.log("events", rr.TextLog("; ".join(events)))
        for phase, milliseconds in timings_ms.items():
            if phase != "frame":
                stream.log(f"timings/{phase}", rr.Scalars(float(milliseconds)))

    def log_meshes(self, frame_index: int, meshes: dict[int, trimesh.Trimesh | None]) -> None:
        self._stream.set_time("frame", sequence=int(frame_index))
        for instance_id, mesh in sorted(meshes.items()):
            if mesh is not None and len(mesh.faces):
                self._stream.log(f"world/meshes/{model_entity(instance_id)}", mesh_archetype(mesh))

    def finish(self, run_dir: Path) -> None:
        run_dir = Path(run_dir)
        meshes = {instance_id: load_mesh(path, f"object {instance_id}")
                  for instance_id, path in reconstructed_object_paths(run_dir).items()}
        if (run_dir / "background.ply").is_file():
            meshes[BACKGROUND_ID] = load_mesh(run_dir / "background.ply", "background")
        self.log_meshes(self._last_frame, meshes)
        self._stream.log("run/summary", rr.TextDocument(run_summary(run_dir), media_type=rr.MediaType.MARKDOWN),
                         static=True)
        self._finished = True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stream.flush()
        self._stream.disconnect()
        if self._finished and self._partial is not None and self._partial.exists():
            os.replace(self._partial, self.record_path)

    # ------------------------------------------------------------------ helpers
    def _annotate(self, instance_ids) -> None:
        """(Re)log the colour and label of every instance seen so far when a new one appears."""
        new = set(int(i) for i in instance_ids) - self._annotated
        if not new:
            return
        self._annotated |= new
        infos = [rr.AnnotationInfo(BACKGROUND_ID, label="background", color=(0, 0, 0, 0))]
        infos += [rr.AnnotationInfo(i, label=f"obj_{i}", color=instance_colour(i))
                  for i in sorted(self._annotated - {BACKGROUND_ID})]
        self._stream.log("world", rr.AnnotationContext(infos), static=True)


def run_summary(run_dir: Path) -> str:
    """Markdown: mean ms per phase (timings.json) and each object's library outcome (priors.json)."""
    lines = [f"# {run_dir.name}", ""]
    timings_file = run_dir / "timings.json"
    if timings_file.is_file():
        timings = json.loads(timings_file.read_text())
        lines += [f"{timings.get('frames', '?')} frames, method {timings.get('method', '?')}, "
                  f"backend {timings.get('backend', '?')}", "", "| phase | mean ms/frame |", "|---|---|"]
        lines += [f"| {key[:-3]} | {value:.1f} |" for key, value in sorted(timings.get("mean", {}).items())]
    priors_file = run_dir / "priors.json"
    if priors_file.is_file():
        lines += ["", "| object | retrieved | registered | library entry |", "|---|---|---|---|"]
        for key, status in sorted(json.loads(priors_file.read_text()).items(), key=lambda item: int(item[0])):
            lines.append(f"| obj_{key} | {status['retrieved']} | {status['registered']} | {status['entry'] or '—'} |")
    return "\n".join(lines) + "\n"
