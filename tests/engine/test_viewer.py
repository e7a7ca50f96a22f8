"""engine.viewer: rerun recordings of a run, read back with rerun's own .rrd reader; object boxes."""
import json

import numpy as np
import pytest
import trimesh
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

from kernels.common.atomic_io import write_json
from engine.datasets import open_sequence
from engine.objects import ObjectRecord
from engine.viewer import ViewerError, object_boxes, open_run_recorder
from engine.viewer.rerun_recorder import RerunRecorder, decimated_intrinsics

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes

FRAMES = 4


def read_recording(path):
    """(entity paths with data, {entity: sorted 'frame' timeline values}, {entity: [record batches]})."""
    reader = RrdReader(path)
    entities = {column.entity_path for column in reader.store().schema().component_columns()}
    frames, batches = {}, {}
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        batches.setdefault(chunk.entity_path, []).append(batch)
        if not chunk.is_static and "frame" in batch.schema.names:
            frames.setdefault(chunk.entity_path, set()).update(batch.column("frame").to_pylist())
    return entities, {key: sorted(values) for key, values in frames.items()}, batches


def column(batches, name):
    return [value for batch in batches for value in batch.column(name).to_pylist()]


def rotated_record(instance_id=1):
    rotation = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    return ObjectRecord(instance_id=instance_id, slot=0, created_frame=0, lower=np.array([-0.1, -0.2, 0.0]),
                        upper=np.array([0.1, 0.2, 0.3]), rotation=rotation, translation=np.array([0.5, -1.0, 0.2]),
                        prior_entry="mug_0413")


def test_object_boxes_are_the_records_boxes_in_the_world():
    record = rotated_record()
    box, = object_boxes([record], {1: "mug"})
    assert box.label == "1 mug <- mug_0413" and box.class_name == "mug"
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    corners_world = box.center + (signs * box.half_sizes) @ box.rotation.T
    corners_object = corners_world @ record.rotation.T + record.translation  # x_object = R x_world + t
    assert np.allclose(corners_object.min(axis=0), record.lower)
    assert np.allclose(corners_object.max(axis=0), record.upper)


def make_run_folder(root, sequence):
    """The files a finished run leaves that RunRecorder.finish reads."""
    (root / "meshes").mkdir(parents=True)
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    box.visual.vertex_colors = np.tile([200, 10, 10, 255], (len(box.vertices), 1)).astype(np.uint8)
    box.export(root / "meshes" / f"obj_{sequence.objects[0].instance_id}.ply")
    trimesh.creation.box(extents=(2, 2, 0.01)).export(root / "background.ply")
    write_json(root / "timings.json", {"frames": FRAMES, "method": "ours", "backend": "cpu",
                                       "mean": {"warp_ms": 3.0, "optimisation_ms": 40.0, "total_ms": 43.0}})
    write_json(root / "priors.json",
               {"1": {"retrieved": True, "registered": True, "entry": "mug_0413", "attempts": []}})


def test_recording_of_smoke_frames_holds_every_entity_and_frame(smoke_scene, tmp_path):
    sequence = open_sequence(smoke_scene / "seq0")
    record = rotated_record(sequence.objects[0].instance_id)
    recorder = RerunRecorder(record=tmp_path / "run.rrd", max_image_width=160)  # 320 px wide: stride 2
    recorder.begin("seq0", sequence.intrinsics, FRAMES)
    for position in range(FRAMES):
        frame = sequence[position]
        row = {"frame": position, "losses": {str(record.instance_id): [0.1, 0.2, 0.3, 0.6], "0": [1, 1, 1, 3]},
               "created": [record.instance_id] if position == 0 else [], "grew": [], "skipped": {}, "priors": []}
        recorder.log_frame(frame, object_boxes([record], {}), row, {"data": 1.0, "warp": 2.0, "frame": position})
        if position == 1:
            recorder.log_meshes(position, {record.instance_id: trimesh.creation.icosphere(), 99: None})
    make_run_folder(tmp_path / "run", sequence)
    recorder.finish(tmp_path / "run")
    assert not (tmp_path / "run.rrd").exists()  # not before close
    recorder.close()
    recorder.close()  # idempotent

    entities, frames, batches = read_recording(tmp_path / "run.rrd")
    obj = f"obj_{record.instance_id}"
    expected = {"/world", "/world/camera", "/world/camera/image", "/world/camera/image/rgb",
                "/world/camera/image/depth", "/world/camera/image/instance", "/world/objects",
                f"/world/meshes/{obj}", "/world/meshes/background", f"/losses/total/{obj}", "/losses/depth/background",
                "/timings/warp", "/events", "/run/summary"}
    assert expected <= entities, expected - entities
    indices = [sequence[p].index for p in range(FRAMES)]
    for entity in ("/world/camera", "/world/camera/image/rgb", "/world/camera/image/instance", "/world/objects",
                   f"/losses/total/{obj}"):
        assert frames[entity] == indices, entity
    assert frames[f"/world/meshes/{obj}"] == [indices[1], indices[-1]]  # --mesh-every snapshot, then final
    assert "/world/meshes/obj_99" not in entities
    assert column(batches["/world/camera/image"], "Pinhole:resolution") == [[[160.0, 120.0]]]
    camera = decimated_intrinsics(sequence.intrinsics, 2)
    assert np.allclose(np.array(column(batches["/world/camera/image"], "Pinhole:image_from_camera")[0]).reshape(3, 3).T,
                       camera.matrix)
    box = object_boxes([record], {})[0]
    assert np.allclose(column(batches["/world/objects"], "Boxes3D:centers")[0], [box.center], atol=1e-6)
    assert column(batches["/world/objects"], "Boxes3D:labels")[0] == [box.label]
    T_wc = sequence[FRAMES - 1].T_wc
    assert np.allclose(column(batches["/world/camera"], "Transform3D:translation")[-1], [T_wc[:3, 3]], atol=1e-6)
    assert column(batches[f"/losses/total/{obj}"], "Scalars:scalars") == [[0.6]] * FRAMES
    summary = column(batches["/run/summary"], "TextDocument:text")[0][0]
    assert "mug_0413" in summary and "optimisation" in summary


def test_interrupted_recording_is_left_as_partial(smoke_scene, tmp_path):
    sequence = open_sequence(smoke_scene / "seq0")
    recorder = RerunRecorder(record=tmp_path / "run.rrd")
    recorder.begin("seq0", sequence.intrinsics, 2)
    recorder.log_frame(sequence[0], [], None, {})
    recorder.close()  # no finish(): the run died
    assert not (tmp_path / "run.rrd").exists()
    _, frames, _ = read_recording(tmp_path / "run.partial.rrd")
    assert frames["/world/camera/image/rgb"] == [sequence[0].index]


def test_open_run_recorder_flags(tmp_path, monkeypatch):
    assert open_run_recorder() is None  # off by default
    with pytest.raises(ViewerError, match="must be one of"):
        open_run_recorder(viewer="open3d")
    with pytest.raises(ViewerError, match="needs --viewer rerun"):
        open_run_recorder(viewer_url="rerun+http://127.0.0.1:9876/proxy")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    lines = []
    recorder = open_run_recorder(viewer="rerun", out_dir=tmp_path / "run", log=lines.append)
    try:
        assert recorder.record_path == tmp_path / "run" / "recording.rrd"
        assert "no display" in lines[0] and "recording.rrd" in lines[0]
    finally:
        recorder.close()
    with pytest.raises(ViewerError, match="--record"):
        open_run_recorder(viewer="rerun")


def test_reconstruct_feeds_the_recorder_every_frame(smoke_scene, tmp_path):
    from engine.config import load_config
    from engine.run import reconstruct
    from test_mapper import SMALL

    config = load_config({**SMALL, "meshing": {"voxel_size_m": 0.01, "every_n_frames": 3}},
                         optim={"finish_min_steps": 0})  # the recorder's frames are under test
    recorder = RerunRecorder(record=tmp_path / "run.rrd")
    try:
        reconstruct(smoke_scene / "seq0", tmp_path / "run", config=config, frames=FRAMES, progress=False,
                    recorder=recorder)
    finally:
        recorder.close()
    entities, frames, batches = read_recording(tmp_path / "run.rrd")
    assert frames["/world/camera/image/rgb"] == list(range(FRAMES))
    rows = [json.loads(line) for line in (tmp_path / "run" / "losses.jsonl").read_text().splitlines()]
    sequence = open_sequence(smoke_scene / "seq0")
    category = {info.instance_id: info.category for info in sequence.objects}
    created = [i for row in rows for i in row["created"] if i != 0]
    assert created, "the smoke objects are created within the first frames"
    labels = column(batches["/world/objects"], "Boxes3D:labels")[-1]
    assert sorted(labels) == sorted(f"{i} {category[i]}" for i in created)
    for key in rows[-1]["losses"]:
        name = "background" if key == "0" else f"obj_{key}"
        assert frames[f"/losses/total/{name}"][-1] == FRAMES - 1
    timings = json.loads((tmp_path / "run" / "timings.json").read_text())
    assert all(row["viewer"] >= 0 for row in timings["per_frame"])
    assert "/run/summary" in entities
    assert {p.name for p in (tmp_path / "run" / "plots").iterdir()} == {"losses.png", "timings.png", "objects.png"}
