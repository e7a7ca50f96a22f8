"""engine.datasets on tiny synthetic sequences in the vMAP Replica layout, with and without scene.json."""
import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from engine.datasets import DatasetError, Frame, detect_layout, open_sequence
from kernels.common.camera import Intrinsics

W, H, N = 16, 12, 3
FX, FY, CX, CY = 20.0, 21.0, 7.5, 5.5
OBJECT_CLASSES = {1: 7, 2: 3}  # instance id -> class id; instance 0 pixels are floor (class 1)


def random_pose(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.uniform(-3, 3, 3)
    return T


def write_trajectory(path, poses):
    path.write_text("".join(" ".join(repr(float(x)) for x in T.reshape(-1)) + "\n" for T in poses))


def write_replica(root: Path, scene_json: bool = True, n: int = N) -> dict:
    """A sequence of n frames; returns what was written, for comparison."""
    rng = np.random.default_rng(0)
    for folder in ("rgb", "depth", "semantic_instance", "semantic_class"):
        (root / folder).mkdir(parents=True)
    written = {"rgb": [], "depth_mm": [], "instance": [], "semantic": [], "poses": []}
    for i in range(n):
        rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        depth = rng.integers(300, 9000, size=(H, W)).astype(np.uint16)
        depth[rng.random((H, W)) < 0.1] = 0
        instance = np.zeros((H, W), np.uint16)
        instance[2:6, 1 + i:6 + i] = 1
        instance[7:11, 8:14] = 2
        semantic = np.ones((H, W), np.uint8)
        for instance_id, class_id in OBJECT_CLASSES.items():
            semantic[instance == instance_id] = class_id
        iio.imwrite(root / "rgb" / f"rgb_{i}.png", rgb)
        iio.imwrite(root / "depth" / f"depth_{i}.png", depth)
        iio.imwrite(root / "semantic_instance" / f"semantic_instance_{i}.png", instance)
        iio.imwrite(root / "semantic_class" / f"semantic_class_{i}.png", semantic)
        for key, value in zip(("rgb", "depth_mm", "instance", "semantic", "poses"),
                              (rgb, depth, instance, semantic, random_pose(rng))):
            written[key].append(value)
    write_trajectory(root / "traj_w_c.txt", written["poses"])
    if scene_json:
        (root / "scene.json").write_text(json.dumps(scene_document(n)))
    return written


def scene_document(n: int = N) -> dict:
    return {
        "format": "priormap-sequence", "version": 1, "width": W, "height": H, "fps": 30.0, "num_frames": n,
        "intrinsics": {"fx": FX, "fy": FY, "cx": CX, "cy": CY}, "depth_scale": 1000.0,
        "classes": [{"id": 0, "name": "background"}, {"id": 1, "name": "floor"}, {"id": 3, "name": "box"},
                    {"id": 7, "name": "mug"}],
        "background_classes": [0, 1],
        "objects": [{"instance_id": 1, "class_id": 7, "category": "mug", "name": "mug_0413",
                     "mesh": "../meshes/obj_1.ply", "canonical_mesh": "../meshes/canonical/obj_1.ply",
                     "T_world_object": np.eye(4).tolist(), "moved": False},
                    {"instance_id": 2, "class_id": 3, "category": "box", "name": "box_0001",
                     "mesh": "../meshes/obj_2.ply", "T_world_object": np.eye(4).tolist(), "moved": True}],
        "scene_mesh": "../meshes/scene.ply", "generator": {"seed": 3},
    }


@pytest.fixture
def sequence_dir(tmp_path):
    root = tmp_path / "scene" / "seq0"
    return root, write_replica(root)


def edit_scene_json(root: Path, edit) -> None:
    document = json.loads((root / "scene.json").read_text())
    edit(document)
    (root / "scene.json").write_text(json.dumps(document))


def expect_error(action, path_name: str, frame, *words: str) -> DatasetError:
    """action() must raise DatasetError naming `path_name` and `frame` (or no frame), with `words`."""
    with pytest.raises(DatasetError) as info:
        action()
    error = info.value
    message = str(error)
    assert isinstance(error, ValueError)
    assert error.path.name == path_name and path_name in message, message
    assert error.frame == frame, message
    if frame is None:
        assert "(frame" not in message, message
    else:
        assert f"(frame {frame})" in message, message
    for word in words:
        assert word in message, message
    return error


# --- reading ----------------------------------------------------------------------------------

def test_priormap_layout_reads_values_dtypes_and_units(sequence_dir):
    root, written = sequence_dir
    sequence = open_sequence(root)
    assert sequence.layout == "priormap" and len(sequence) == sequence.num_frames == N
    assert sequence.path == root.resolve()
    assert sequence.intrinsics == Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
    assert sequence.depth_scale == 1000.0 and sequence.fps == 30.0
    assert sequence.class_names == {0: "background", 1: "floor", 3: "box", 7: "mug"}
    assert sequence.background_classes == {0, 1}
    frames = list(sequence)
    for i, frame in enumerate(frames):
        assert isinstance(frame, Frame) and frame.index == i
        assert frame.rgb.dtype == np.float32 and frame.rgb.shape == (H, W, 3)
        assert np.array_equal(frame.rgb, written["rgb"][i].astype(np.float32) / 255)
        assert frame.depth.dtype == np.float32
        # mm -> metres is exact to the millimetre quantisation, 0 stays invalid.
        assert np.array_equal(np.round(frame.depth.astype(np.float64) * 1000).astype(np.uint16), written["depth_mm"][i])
        assert np.abs(frame.depth - written["depth_mm"][i] / 1000.0).max() < 1e-6
        assert frame.instance.dtype == np.int32 and np.array_equal(frame.instance, written["instance"][i])
        assert frame.semantic.dtype == np.int32 and np.array_equal(frame.semantic, written["semantic"][i])
        assert frame.T_wc.dtype == np.float64 and np.array_equal(frame.T_wc, written["poses"][i])
        assert frame.intrinsics == sequence.intrinsics
    assert sequence[-1].index == N - 1
    with pytest.raises(IndexError, match="out of range"):
        sequence[N]
    assert sequence.instance_classes == OBJECT_CLASSES


def test_priormap_objects_resolve_mesh_paths(sequence_dir):
    root, _ = sequence_dir
    sequence = open_sequence(root)
    mug, box = sequence.objects
    assert mug.instance_id == 1 and mug.class_id == 7 and mug.category == "mug" and mug.name == "mug_0413"
    assert mug.mesh == (root.parent / "meshes" / "obj_1.ply").resolve() and mug.mesh.is_absolute()
    assert mug.canonical_mesh == (root.parent / "meshes" / "canonical" / "obj_1.ply").resolve()
    assert box.canonical_mesh is None and box.moved is True and mug.moved is False
    assert np.array_equal(mug.T_world_object, np.eye(4))
    assert sequence.scene_mesh == (root.parent / "meshes" / "scene.ply").resolve()
    assert sequence.generator == {"seed": 3}
    # validate() reads every frame and requires the GT meshes.
    expect_error(sequence.validate, "obj_1.ply", None, "not found", "mug_0413")
    for name in ("obj_1.ply", "obj_2.ply", "canonical/obj_1.ply"):
        (root.parent / "meshes" / name).parent.mkdir(parents=True, exist_ok=True)
        (root.parent / "meshes" / name).write_text("ply")
    sequence.validate()


def test_replica_layout_takes_intrinsics_from_vmap_style_json(tmp_path):
    root = tmp_path / "room_0" / "imap" / "00"
    written = write_replica(root, scene_json=False)
    camera = {"w": W, "h": H, "fx": FX, "fy": FY, "cx": CX, "cy": CY}
    (root.parent / "cam_params.json").write_text(json.dumps({"camera": camera}))
    sequence = open_sequence(root)
    assert detect_layout(root) == "replica" and sequence.layout == "replica"
    assert sequence.intrinsics == Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
    assert sequence.depth_scale == 1000.0  # vMAP's Replica png depth scale
    assert sequence.objects == [] and sequence.class_names == {}
    assert 93 in sequence.background_classes and 40 in sequence.background_classes  # vMAP: wall, floor
    frame = sequence[1]
    assert np.array_equal(frame.T_wc, written["poses"][1])
    assert np.array_equal(frame.instance, written["instance"][1])
    # A vMAP config passed as intrinsics= also sets the depth scale (trainer.scale).
    config = tmp_path / "config_replica_room0_vMAP.json"
    config.write_text(json.dumps({"camera": camera, "trainer": {"scale": 500.0}}))
    sequence = open_sequence(root, intrinsics=config)
    assert sequence.depth_scale == 500.0
    assert np.allclose(sequence[0].depth, written["depth_mm"][0] / 500.0)


def test_replica_layout_intrinsics_from_argument_forms(tmp_path):
    root = tmp_path / "seq"
    write_replica(root, scene_json=False)
    expected = Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
    assert open_sequence(root, intrinsics=expected).intrinsics == expected
    assert open_sequence(root, intrinsics=f"{FX},{FY},{CX},{CY},{W},{H}").intrinsics == expected
    assert open_sequence(root, layout="replica", intrinsics=dict(fx=FX, fy=FY, cx=CX, cy=CY, width=W,
                                                                   height=H)).intrinsics == expected
    expect_error(lambda: open_sequence(root), "seq", None, "no intrinsics", "cam_params.json")
    expect_error(lambda: open_sequence(root, intrinsics=expected, depth_scale=0.0), "seq", None, "depth_scale")
    expect_error(lambda: open_sequence(root, intrinsics=f"{FX},{FY},{CX},{CY},{W + 1},{H}")[0],
                 "rgb_0.png", 0, "17x12", "16x12")


def test_scene_json_wins_unless_replica_layout_is_forced(sequence_dir):
    root, _ = sequence_dir
    other = Intrinsics(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=W, height=H)
    expect_error(lambda: open_sequence(root, intrinsics=other), "scene.json", None, "layout='replica'")
    sequence = open_sequence(root, layout="replica", intrinsics=other)
    assert sequence.layout == "replica" and sequence.intrinsics == other and sequence.objects == []


def test_rgba_colour_drops_alpha(sequence_dir):
    root, written = sequence_dir
    rgba = np.concatenate([written["rgb"][1], np.full((H, W, 1), 7, np.uint8)], axis=-1)
    iio.imwrite(root / "rgb" / "rgb_1.png", rgba)
    assert np.array_equal(open_sequence(root)[1].rgb, written["rgb"][1] / np.float32(255))


def test_layout_auto_detection(tmp_path, sequence_dir):
    root, _ = sequence_dir
    assert detect_layout(root) == "priormap"
    (root / "scene.json").unlink()
    assert detect_layout(root) == "replica"
    scannet = tmp_path / "scannet"
    (scannet / "color").mkdir(parents=True)
    (scannet / "pose").mkdir()
    assert detect_layout(scannet) == "scannet"
    expect_error(lambda: detect_layout(tmp_path), tmp_path.name, None, "unknown dataset layout")
    expect_error(lambda: open_sequence(tmp_path / "nope"), "nope", None, "not found")
    expect_error(lambda: open_sequence(root, layout="priormap"), "scene.json", None, "not found")
    with pytest.raises(ValueError, match="layout must be"):
        open_sequence(root, layout="kitti")  # (was "tum", now a layout: engine/datasets/tum.py)
    with pytest.raises(TypeError, match="skip_invalid_poses"):
        open_sequence(root, layout="replica", intrinsics=f"{FX},{FY},{CX},{CY},{W},{H}", skip_invalid_poses=True)


# --- malformed input: one DatasetError per kind, naming file and frame --------------------------

def test_missing_file_at_read_time(sequence_dir):
    root, _ = sequence_dir
    sequence = open_sequence(root)
    (root / "depth" / "depth_2.png").unlink()
    expect_error(lambda: sequence[2], "depth_2.png", 2, "file not found")


def test_missing_trajectory_file(sequence_dir):
    root, _ = sequence_dir
    (root / "traj_w_c.txt").unlink()
    expect_error(lambda: open_sequence(root), "traj_w_c.txt", None, "file not found")


def test_unreadable_image(sequence_dir):
    root, _ = sequence_dir
    (root / "semantic_instance" / "semantic_instance_1.png").write_bytes(b"\x89PNG not really")
    expect_error(lambda: open_sequence(root)[1], "semantic_instance_1.png", 1, "cannot read image")


def test_wrong_image_size(sequence_dir):
    root, _ = sequence_dir
    iio.imwrite(root / "depth" / "depth_1.png", np.ones((H, W - 2), np.uint16))
    expect_error(lambda: open_sequence(root)[1], "depth_1.png", 1, "14x12", "expected 16x12")


def test_eight_bit_depth(sequence_dir):
    root, _ = sequence_dir
    iio.imwrite(root / "depth" / "depth_0.png", np.ones((H, W), np.uint8))
    expect_error(lambda: open_sequence(root)[0], "depth_0.png", 0, "8-bit", "16-bit")


def test_float_depth_file(sequence_dir):
    root, _ = sequence_dir
    # PNG cannot hold floats; a float image saved under the .png name (here TIFF content) is the real case.
    Image.fromarray(np.ones((H, W), np.float32), mode="F").save(root / "depth" / "depth_2.png", format="TIFF")
    expect_error(lambda: open_sequence(root)[2], "depth_2.png", 2, "float32", "16-bit")


def test_grey_colour_and_colour_coded_labels(sequence_dir):
    root, _ = sequence_dir
    iio.imwrite(root / "rgb" / "rgb_0.png", np.zeros((H, W), np.uint8))
    iio.imwrite(root / "semantic_class" / "semantic_class_1.png", np.zeros((H, W, 3), np.uint8))
    sequence = open_sequence(root)
    expect_error(lambda: sequence[0], "rgb_0.png", 0, "RGB")
    expect_error(lambda: sequence[1], "semantic_class_1.png", 1, "single-channel")


def test_nan_pose(sequence_dir):
    root, written = sequence_dir
    poses = list(written["poses"])
    poses[1] = poses[1].copy()
    poses[1][0, 0] = np.nan
    write_trajectory(root / "traj_w_c.txt", poses)
    expect_error(lambda: open_sequence(root), "traj_w_c.txt", 1, "non-finite")


def test_non_rigid_pose(sequence_dir):
    root, written = sequence_dir
    poses = list(written["poses"])
    poses[2] = poses[2].copy()
    poses[2][:3, :3] *= 1.1
    write_trajectory(root / "traj_w_c.txt", poses)
    expect_error(lambda: open_sequence(root), "traj_w_c.txt", 2, "orthonormal")


def test_malformed_trajectory_line(sequence_dir):
    root, _ = sequence_dir
    lines = (root / "traj_w_c.txt").read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:12])
    (root / "traj_w_c.txt").write_text("\n".join(lines) + "\n")
    expect_error(lambda: open_sequence(root), "traj_w_c.txt", 1, "12 numbers", "expected 16")


def test_instance_with_two_classes_in_one_frame(sequence_dir):
    root, written = sequence_dir
    semantic = written["semantic"][1].copy()
    semantic[7, 8] = 9  # one pixel of instance 2 labelled with another class
    iio.imwrite(root / "semantic_class" / "semantic_class_1.png", semantic)
    expect_error(lambda: open_sequence(root)[1], "semantic_instance_1.png", 1, "instance 2", "[3, 9]",
                 "semantic_class_1.png")


def test_instance_class_changes_across_frames(sequence_dir):
    root, written = sequence_dir
    (root / "scene.json").unlink()  # no GT object list: consistency is learnt from the frames
    semantic = written["semantic"][2].copy()
    semantic[written["instance"][2] == 2] = 5
    iio.imwrite(root / "semantic_class" / "semantic_class_2.png", semantic)
    sequence = open_sequence(root, intrinsics=f"{FX},{FY},{CX},{CY},{W},{H}")
    sequence[0]
    expect_error(lambda: sequence[2], "semantic_instance_2.png", 2, "instance 2 has class 5", "class 3 in frame 0")
    # validate() finds it without the caller reading frames in any particular order.
    expect_error(open_sequence(root, intrinsics=f"{FX},{FY},{CX},{CY},{W},{H}").validate,
                 "semantic_instance_2.png", 2, "instance 2")


def test_instance_class_disagrees_with_scene_json(sequence_dir):
    root, _ = sequence_dir
    edit_scene_json(root, lambda d: d["objects"][0].update(class_id=3))
    expect_error(lambda: open_sequence(root)[0], "semantic_instance_0.png", 0, "instance 1 has class 7",
                 "class 3 in scene.json")


def test_mismatched_frame_counts(sequence_dir):
    root, written = sequence_dir
    write_trajectory(root / "traj_w_c.txt", written["poses"][:2])
    expect_error(lambda: open_sequence(root), "seq0", 2, "traj_w_c.txt: 2", "rgb/: 3",
                 "frame 2 is missing from traj_w_c.txt")
    write_replica_frame_removed = root / "semantic_instance" / "semantic_instance_2.png"
    write_trajectory(root / "traj_w_c.txt", written["poses"])
    write_replica_frame_removed.unlink()
    expect_error(lambda: open_sequence(root), "seq0", 2, "missing from semantic_instance/")


def test_num_frames_disagrees_with_scene_json(sequence_dir):
    root, _ = sequence_dir
    edit_scene_json(root, lambda d: d.update(num_frames=4))
    expect_error(lambda: open_sequence(root), "scene.json", None, "'num_frames' says 4", "3 frames")


def test_gap_in_frame_numbering(sequence_dir):
    root, _ = sequence_dir
    for folder in ("rgb", "depth", "semantic_instance", "semantic_class"):
        (root / folder / f"{folder}_1.png").unlink()
    expect_error(lambda: open_sequence(root), "rgb_1.png", 1, "missing frame 1", "0..N-1")


def test_zero_padded_names_and_stray_depth_files(sequence_dir):
    root, _ = sequence_dir
    shutil.copy(root / "depth" / "depth_0.png", root / "depth" / "notes.txt")
    expect_error(lambda: open_sequence(root), "notes.txt", None, "unexpected file in depth/")
    (root / "depth" / "notes.txt").unlink()
    (root / "rgb" / "rgb_2.png").rename(root / "rgb" / "rgb_02.png")
    expect_error(lambda: open_sequence(root), "rgb_02.png", 2, "zero-padded", "rgb_2.png")


@pytest.mark.parametrize("edit, field, words", [
    (lambda d: d.pop("intrinsics"), "intrinsics", ["missing"]),
    (lambda d: d["intrinsics"].update(fx="554"), "intrinsics.fx", ["finite number"]),
    (lambda d: d.update(format="other"), "format", ["priormap-sequence"]),
    (lambda d: d.update(version=2), "version", ["not supported"]),
    (lambda d: d.update(width=0), "width", [">= 1"]),
    (lambda d: d["classes"].append({"id": 7, "name": "cup"}), "classes[4].id", ["listed twice"]),
    (lambda d: d.update(background_classes=[0, 42]), "background_classes[1]", ["class 42"]),
    (lambda d: d["objects"][1].update(class_id=99), "objects[1].class_id", ["class 99"]),
    (lambda d: d["objects"][1].pop("mesh"), "objects[1].mesh", ["missing"]),
    (lambda d: d["objects"][0].update(T_world_object=(2 * np.eye(4)).tolist()), "objects[0].T_world_object",
     ["rigid"]),
    (lambda d: d["objects"][0].update(moved="no"), "objects[0].moved", ["true or false"]),
])
def test_scene_json_field_errors(sequence_dir, edit, field, words):
    root, _ = sequence_dir
    edit_scene_json(root, edit)
    expect_error(lambda: open_sequence(root), "scene.json", None, f"field '{field}'", *words)


def test_scene_json_not_json(sequence_dir):
    root, _ = sequence_dir
    (root / "scene.json").write_text("{not json")
    expect_error(lambda: open_sequence(root), "scene.json", None, "cannot parse JSON")
