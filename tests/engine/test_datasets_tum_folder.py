"""engine.datasets: the TUM RGB-D and "folder" layouts on small sequences written here, and a round
trip of the smoke scene through both layouts against the priormap reader."""
import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kernels.common.camera import Intrinsics
from engine.datasets import DatasetError, detect_layout, open_sequence
from engine.datasets.tum import FREIBURG_INTRINSICS, associate, freiburg_intrinsics, interpolate_poses
from test_datasets import expect_error, random_pose

W, H = 16, 12
CAMERA = {"fx": 20.0, "fy": 21.0, "cx": 7.5, "cy": 5.5, "width": W, "height": H}


def tum_pose_line(timestamp: float, T: np.ndarray) -> str:
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
    return " ".join(repr(float(v)) for v in (timestamp, *T[:3, 3], qx, qy, qz, qw)) + "\n"


def matrix_line(T: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in T.reshape(-1)) + "\n"


def random_frames(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        instance = np.zeros((H, W), np.uint16)
        instance[2:6, 1 + i:6 + i] = 3
        instance[7:11, 8:14] = 9
        frames.append({"rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                       "depth": rng.integers(300, 9000, (H, W)).astype(np.uint16), "instance": instance,
                       "T_wc": random_pose(rng)})
    return frames


# --- folder layout ------------------------------------------------------------------------------

def write_folder(root: Path, frames: list[dict], names: list[str], *, tum_poses: bool = False,
                 depth_scale: float | None = 1000.0, instances: dict | None = None) -> Path:
    for folder in ("rgb", "depth", "masks"):
        (root / folder).mkdir(parents=True)
    for name, frame in zip(names, frames):
        iio.imwrite(root / "rgb" / f"{name}.png", frame["rgb"])
        iio.imwrite(root / "depth" / f"{name}.png", frame["depth"])
        iio.imwrite(root / "masks" / f"{name}.png", frame["instance"])
    lines = [tum_pose_line(0.1 * i, f["T_wc"]) if tum_poses else matrix_line(f["T_wc"]) for i, f in enumerate(frames)]
    (root / "poses.txt").write_text("# T_wc per frame\n" + "".join(lines))
    camera = dict(CAMERA) if depth_scale is None else {**CAMERA, "depth_scale": depth_scale}
    (root / "intrinsics.json").write_text(json.dumps(camera))
    if instances is not None:
        (root / "instances.json").write_text(json.dumps(instances))
    return root


@pytest.fixture
def folder_sequence(tmp_path):
    frames = random_frames(3)
    names = ["frame_2", "frame_10", "frame_1"]  # natural order: frame_1, frame_2, frame_10
    root = write_folder(tmp_path / "mine", frames, names, instances={"3": "mug", "9": "book"})
    order = [2, 0, 1]
    # poses.txt lists the frames in frame order, whatever order the files were written in
    (root / "poses.txt").write_text("# T_wc per frame\n" + "".join(matrix_line(frames[i]["T_wc"]) for i in order))
    return root, [frames[i] for i in order], [names[i] for i in order]


def test_folder_layout_reads_frames_in_natural_order(folder_sequence):
    root, frames, names = folder_sequence
    assert detect_layout(root) == "folder"
    sequence = open_sequence(root)
    assert sequence.layout == "folder" and len(sequence) == 3 and sequence.names == names
    assert sequence.intrinsics == Intrinsics(**CAMERA) and sequence.depth_scale == 1000.0
    assert sequence.class_names == {1: "book", 2: "mug"}  # sorted names from 1
    for i, (frame, written) in enumerate(zip(sequence, frames)):
        assert frame.index == i
        assert np.array_equal(frame.rgb, written["rgb"].astype(np.float32) / 255)
        assert np.abs(frame.depth - written["depth"] / 1000.0).max() < 1e-6
        assert frame.instance.dtype == np.int32 and np.array_equal(frame.instance, written["instance"])
        expected_classes = np.select([written["instance"] == 3, written["instance"] == 9], [2, 1], 0)
        assert np.array_equal(frame.semantic, expected_classes)
        assert np.array_equal(frame.T_wc, written["T_wc"])
    assert sequence.instance_classes == {3: 2, 9: 1}


def test_folder_layout_takes_tum_style_poses(tmp_path):
    frames = random_frames(2)
    root = write_folder(tmp_path / "mine", frames, ["0", "1"], tum_poses=True)
    sequence = open_sequence(root, layout="folder")
    assert sequence.class_names == {} and sequence[0].semantic is None
    for frame, written in zip(sequence, frames):
        assert np.abs(frame.T_wc - written["T_wc"]).max() < 1e-12


def _rewrite_poses(root: Path, line: str, position: int = 1) -> None:
    lines = (root / "poses.txt").read_text().splitlines(keepends=True)
    lines[position + 1] = line  # +1: the comment line
    (root / "poses.txt").write_text("".join(lines))


def test_folder_layout_errors_name_file_and_frame(folder_sequence, tmp_path):
    root, frames, names = folder_sequence
    (root / "masks" / "frame_10.png").unlink()
    expect_error(lambda: open_sequence(root), "frame_10.png", 2, "not found", "masks/frame_10.png")
    iio.imwrite(root / "masks" / "frame_10.png", frames[2]["instance"])
    iio.imwrite(root / "depth" / "frame_99.png", frames[0]["depth"])
    expect_error(lambda: open_sequence(root), "frame_99.png", None, "without a colour image")
    (root / "depth" / "frame_99.png").unlink()

    good = (root / "poses.txt").read_text()
    _rewrite_poses(root, "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n")
    expect_error(lambda: open_sequence(root), "poses.txt", 1, "15 numbers", "16")
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    _rewrite_poses(root, matrix_line(scaled))
    expect_error(lambda: open_sequence(root), "poses.txt", 1, "not orthonormal")
    _rewrite_poses(root, "1 0 0 x 0 1 0 0 0 0 1 0 0 0 0 1\n")
    expect_error(lambda: open_sequence(root), "poses.txt", 1, "not a number")
    (root / "poses.txt").write_text(good + matrix_line(np.eye(4)))
    expect_error(lambda: open_sequence(root), "poses.txt", 3, "4 pose lines for 3 frames")
    (root / "poses.txt").write_text(good)

    camera = json.loads((root / "intrinsics.json").read_text())
    (root / "intrinsics.json").write_text(json.dumps({k: v for k, v in camera.items() if k != "depth_scale"}))
    expect_error(lambda: open_sequence(root), "intrinsics.json", None, "depth_scale")
    (root / "intrinsics.json").write_text(json.dumps(camera))

    iio.imwrite(root / "masks" / "frame_2.png", np.zeros((H, W, 3), np.uint8))
    expect_error(lambda: open_sequence(root)[1], "frame_2.png", 1, "single-channel")
    iio.imwrite(root / "masks" / "frame_2.png", np.zeros((H + 1, W), np.uint16))
    expect_error(lambda: open_sequence(root)[1], "frame_2.png", 1, "expected 16x12")
    unlisted = frames[1]["instance"].copy()
    unlisted[0, 0] = 5
    iio.imwrite(root / "masks" / "frame_2.png", unlisted)
    expect_error(lambda: open_sequence(root)[1], "frame_2.png", 1, "[5]", "instances.json")
    iio.imwrite(root / "depth" / "frame_1.png", frames[0]["depth"].astype(np.uint8))
    expect_error(lambda: open_sequence(root)[0], "frame_1.png", 0, "8-bit")

    (root / "instances.json").write_text(json.dumps({"0": "floor"}))
    expect_error(lambda: open_sequence(root), "instances.json", None, "not an instance id")


def test_folder_layout_tum_poses_with_a_bad_quaternion(tmp_path):
    frames = random_frames(2)
    root = write_folder(tmp_path / "mine", frames, ["0", "1"], tum_poses=True)
    _rewrite_poses(root, "0.1 0 0 0 0 0 0 2\n")
    expect_error(lambda: open_sequence(root), "poses.txt", 1, "norm 2.0", "not a rotation")
    _rewrite_poses(root, "0.0 0 0 0 0 0 0 1\n")
    expect_error(lambda: open_sequence(root), "poses.txt", 1, "does not increase")


# --- TUM RGB-D layout -----------------------------------------------------------------------------

def write_tum(root: Path, frames: list[dict], rgb_times: list[float], depth_times: list[float],
              pose_times: list[float], poses: list[np.ndarray], intrinsics: dict | None = CAMERA,
              depth_scale: float = 5000.0, masks: bool = True) -> Path:
    for folder in ("rgb", "depth", "masks"):
        (root / folder).mkdir(parents=True)
    rgb_lines, depth_lines = ["# color images\n", "# file: 'test.bag'\n", "# timestamp filename\n"], ["# depth\n"]
    for i, frame in enumerate(frames):
        name = f"{rgb_times[i]:.6f}"
        iio.imwrite(root / "rgb" / f"{name}.png", frame["rgb"])
        rgb_lines.append(f"{name} rgb/{name}.png\n")
        if masks:
            iio.imwrite(root / "masks" / f"{name}.png", frame["instance"])
    for i, timestamp in enumerate(depth_times):
        name = f"{timestamp:.6f}"
        scaled = np.round(frames[min(i, len(frames) - 1)]["depth"].astype(np.float64) * depth_scale / 1000.0)
        iio.imwrite(root / "depth" / f"{name}.png", scaled.astype(np.uint16))
        depth_lines.append(f"{name} depth/{name}.png\n")
    (root / "rgb.txt").write_text("".join(rgb_lines))
    (root / "depth.txt").write_text("".join(depth_lines))
    (root / "groundtruth.txt").write_text("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n" +
                                          "".join(tum_pose_line(t, T) for t, T in zip(pose_times, poses)))
    if intrinsics is not None:
        (root / "intrinsics.json").write_text(json.dumps(intrinsics))
    return root


def test_tum_layout_associates_interpolates_and_leaves_out_unmatched_frames(tmp_path):
    frames = random_frames(5)
    rgb_times = [10.0, 10.1, 10.2, 10.3, 10.4]
    # depth 8 ms after each colour image, none near 10.3 s; ground truth from 10.05 s to 10.45 s
    depth_times = [10.008, 10.108, 10.208, 10.405]
    z90 = np.eye(4)
    z90[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    z90[:3, 3] = (1.0, 2.0, 0.0)
    pose_times, poses = [10.05, 10.15, 10.25, 10.45], [np.eye(4), z90, np.eye(4), np.eye(4)]
    root = write_tum(tmp_path / "rgbd_dataset_freiburg1_test", frames, rgb_times, depth_times, pose_times, poses)
    assert detect_layout(root) == "tum"
    sequence = open_sequence(root)
    assert sequence.layout == "tum" and len(sequence) == 2
    assert sequence.intrinsics == Intrinsics(**CAMERA)  # intrinsics.json wins over the fr1 name
    assert np.allclose(sequence.timestamps, [10.1, 10.2])
    assert [name for name, _ in sequence.unmatched] == ["rgb/10.000000.png", "rgb/10.300000.png",
                                                        "rgb/10.400000.png"]
    reasons = dict(sequence.unmatched)
    assert "groundtruth" in reasons["rgb/10.000000.png"] and "depth" in reasons["rgb/10.300000.png"]
    assert "groundtruth" in reasons["rgb/10.400000.png"]  # the rows around it are 0.2 s apart
    first, second = sequence[0], sequence[1]
    # 10.1 s lies halfway between identity (10.05 s) and the 90 degree pose (10.15 s)
    halfway = Rotation.from_matrix(first.T_wc[:3, :3]).as_euler("xyz", degrees=True)
    assert np.allclose(halfway, [0, 0, 45], atol=1e-9) and np.allclose(first.T_wc[:3, 3], [0.5, 1.0, 0.0])
    assert np.array_equal(first.rgb, frames[1]["rgb"].astype(np.float32) / 255)
    assert np.abs(first.depth - frames[1]["depth"] / 1000.0).max() < 1e-6  # factor 5000 undone
    assert np.array_equal(second.instance, frames[2]["instance"]) and second.semantic is None
    assert sequence.depth_scale == 5000.0


def test_tum_association_matches_associate_py():
    def associate_py(first, second, max_difference):  # TUM's associate.py, verbatim logic
        first_keys, second_keys = list(first), list(second)
        potential = sorted((abs(a - b), a, b) for a in first_keys for b in second_keys if abs(a - b) < max_difference)
        matches = []
        for _, a, b in potential:
            if a in first_keys and b in second_keys:
                first_keys.remove(a)
                second_keys.remove(b)
                matches.append((a, b))
        return sorted(matches)

    rng = np.random.default_rng(3)
    first = np.sort(rng.uniform(0, 10, 300))
    second = np.sort(rng.uniform(0, 10, 280))
    expected = associate_py(first.tolist(), second.tolist(), 0.02)
    assert [(first[i], second[j]) for i, j in associate(first, second, 0.02)] == expected
    assert len(expected) > 100


def test_interpolated_pose_needs_close_rows():
    times = np.array([0.0, 1.0, 1.05])
    poses = np.stack([np.eye(4)] * 3)
    _, found = interpolate_poses(times, poses, np.array([-0.1, 0.0, 0.5, 1.02, 1.05, 1.2]), max_gap=0.1)
    assert found.tolist() == [False, True, False, True, True, False]


def test_freiburg_intrinsics_by_sequence_name(tmp_path):
    assert freiburg_intrinsics(tmp_path / "rgbd_dataset_freiburg2_desk") == FREIBURG_INTRINSICS[2]
    assert freiburg_intrinsics(tmp_path / "fr3_office") == FREIBURG_INTRINSICS[3]
    assert FREIBURG_INTRINSICS[1] == Intrinsics(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480)
    expect_error(lambda: freiburg_intrinsics(tmp_path / "my_kinect"), "my_kinect", None, "freiburg1/2/3")
    frames = random_frames(1)
    root = write_tum(tmp_path / "rgbd_dataset_freiburg3_x", frames, [1.0], [1.0], [0.95, 1.05],
                     [np.eye(4), np.eye(4)], intrinsics=None)
    sequence = open_sequence(root)
    assert sequence.intrinsics == FREIBURG_INTRINSICS[3]
    expect_error(lambda: sequence[0], "1.000000.png", 0, "expected 640x480")  # our images are 16x12


def test_tum_layout_errors_name_file_and_line(tmp_path):
    frames = random_frames(2)
    args = ([1.0, 1.1], [1.0, 1.1], [1.0, 1.1], [np.eye(4), np.eye(4)])
    root = write_tum(tmp_path / "fr1_a", frames, *args, masks=False)
    expect_error(lambda: open_sequence(root), "1.000000.png", 0, "file not found", "mask of rgb/1.000000.png")
    root = write_tum(tmp_path / "fr1_b", frames, *args)
    text = (root / "rgb.txt").read_text()
    (root / "rgb.txt").write_text(text + "1.05 rgb/1.050000.png\n")
    expect_error(lambda: open_sequence(root), "rgb.txt", None, "line 6", "does not increase")
    (root / "rgb.txt").write_text(text + "1.2\n")
    expect_error(lambda: open_sequence(root), "rgb.txt", None, "line 6", "timestamp filename")
    (root / "rgb.txt").write_text(text + "1.2 rgb/1.200000.png\n")
    (root / "depth.txt").write_text((root / "depth.txt").read_text() + "1.2 depth/1.200000.png\n")
    (root / "groundtruth.txt").write_text((root / "groundtruth.txt").read_text() + "1.2 0 0 0 0 0 0 1\n")
    expect_error(lambda: open_sequence(root), "1.200000.png", 2, "file not found", "rgb.txt line 6")
    (root / "rgb.txt").write_text(text)
    (root / "groundtruth.txt").write_text("1.0 0 0 0 0.5 0 0 0.5\n")
    expect_error(lambda: open_sequence(root), "groundtruth.txt", 0, "norm 0.707", "not a rotation")
    (root / "groundtruth.txt").write_text("5.0 0 0 0 0 0 0 1\n6.0 0 0 0 0 0 0 1\n")
    expect_error(lambda: open_sequence(root), "rgb.txt", None, "no frame", "ground-truth pose")


# --- round trip: the smoke scene through both layouts ---------------------------------------------

ROUND_TRIP_FRAMES = 5


def test_smoke_scene_round_trip_through_folder_and_tum_layouts(smoke_scene, tmp_path):
    reference = open_sequence(smoke_scene / "seq0")
    frames = [reference[i] for i in range(ROUND_TRIP_FRAMES)]
    camera = reference.intrinsics
    camera_json = {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
                   "width": camera.width, "height": camera.height}
    category = {info.instance_id: info.category for info in reference.objects}
    written = [{"rgb": np.rint(f.rgb * 255).astype(np.uint8), "depth": np.rint(f.depth * 1000).astype(np.uint16),
                "instance": f.instance.astype(np.uint16), "T_wc": f.T_wc} for f in frames]
    instances = {str(k): v for k, v in category.items()}

    folder_root = write_folder(tmp_path / "folder", written, [f"{i:06d}" for i in range(len(frames))],
                               instances=instances)
    (folder_root / "intrinsics.json").write_text(json.dumps({**camera_json, "depth_scale": 1000.0}))
    # microsecond timestamps, as TUM writes them in rgb.txt: the ground-truth rows fall exactly on them
    times = [round(1305031102.175304 + i / 30.0, 6) for i in range(len(frames))]
    tum_root = write_tum(tmp_path / "rgbd_dataset_freiburg1_smoke", written, times, [t + 0.004 for t in times],
                         times, [f.T_wc for f in frames], intrinsics=camera_json)
    (tum_root / "instances.json").write_text(json.dumps(instances))

    for root, layout, pose_tolerance in ((folder_root, "folder", 0.0), (tum_root, "tum", 1e-9)):
        sequence = open_sequence(root)
        assert sequence.layout == layout and len(sequence) == len(frames) and sequence.intrinsics == camera
        for frame, original in zip(sequence, frames):
            assert np.array_equal(frame.rgb, original.rgb)
            assert np.abs(frame.depth - original.depth).max() < 1e-6
            assert np.array_equal(frame.instance, original.instance)
            assert np.abs(frame.T_wc - original.T_wc).max() <= pose_tolerance
            labelled = original.instance > 0
            names = np.array([sequence.class_names.get(c, "") for c in frame.semantic[labelled]])
            assert np.array_equal(names, np.array([category[i] for i in original.instance[labelled]]))
