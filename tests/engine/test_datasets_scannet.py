"""engine.datasets on tiny synthetic ScanNet SensReader exports."""
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from engine.datasets import DatasetError, detect_layout, open_sequence
from kernels.common.camera import Intrinsics, resample_to_intrinsics
from tests.engine.test_datasets import random_pose

DW, DH = 16, 12        # depth resolution
CW, CH = 32, 24        # colour resolution (2x, like 1296x968 vs 640x480 only smaller)
DEPTH_K = Intrinsics(fx=14.0, fy=14.5, cx=7.5, cy=5.5, width=DW, height=DH)
COLOR_K = Intrinsics(fx=29.0, fy=28.0, cx=15.0, cy=11.5, width=CW, height=CH)




def save_matrix(path: Path, matrix: np.ndarray) -> None:
    # SensReader's save_mat_to_file: one row per line, '%f'.
    path.write_text("".join(" ".join(f"{x:f}" for x in row) + "\n" for row in matrix))


def write_scannet(root: Path, frames=(0, 1, 2), labels_at_colour: bool = True) -> dict:
    rng = np.random.default_rng(1)
    for folder in ("color", "depth", "pose", "intrinsic", "instance-filt", "label-filt"):
        (root / folder).mkdir(parents=True)
    for name, camera in (("intrinsic_depth.txt", DEPTH_K), ("intrinsic_color.txt", COLOR_K)):
        K4 = np.eye(4)
        K4[:3, :3] = camera.matrix
        save_matrix(root / "intrinsic" / name, K4)
    label_w, label_h = (CW, CH) if labels_at_colour else (DW, DH)
    written = {"depth_mm": {}, "poses": {}, "instance": {}, "semantic": {}}
    columns = np.arange(CW)[None, :].repeat(CH, 0)
    for i in frames:
        grey = (columns * 8).astype(np.uint8)  # a horizontal ramp survives JPEG nearly unchanged
        iio.imwrite(root / "color" / f"{i}.jpg", np.stack([grey] * 3, -1), quality=100)
        depth = rng.integers(400, 6000, size=(DH, DW)).astype(np.uint16)
        iio.imwrite(root / "depth" / f"{i}.png", depth)
        instance = np.zeros((label_h, label_w), np.uint8)
        instance[: label_h // 2, : label_w // 2] = 3
        instance[label_h // 2:, label_w // 2:] = 5
        semantic = np.where(instance == 3, 2, np.where(instance == 5, 4, 1)).astype(np.uint16)
        iio.imwrite(root / "instance-filt" / f"{i}.png", instance)
        iio.imwrite(root / "label-filt" / f"{i}.png", semantic)
        pose = random_pose(rng)
        save_matrix(root / "pose" / f"{i}.txt", pose)
        for key, value in zip(("depth_mm", "poses", "instance", "semantic"), (depth, pose, instance, semantic)):
            written[key][i] = value
    return written


def expect_error(action, path_name, frame, *words):
    with pytest.raises(DatasetError) as info:
        action()
    message = str(info.value)
    assert info.value.path.name == path_name and path_name in message, message
    assert info.value.frame == frame, message
    assert (f"(frame {frame})" in message) if frame is not None else "(frame" not in message, message
    for word in words:
        assert word in message, message


def test_scannet_reads_at_depth_resolution(tmp_path):
    root = tmp_path / "scene0000_00"
    written = write_scannet(root)
    assert detect_layout(root) == "scannet"
    sequence = open_sequence(root)
    assert sequence.layout == "scannet" and len(sequence) == 3 and sequence.depth_scale == 1000.0
    assert sequence.intrinsics == DEPTH_K and sequence.color_intrinsics == COLOR_K
    assert 1 in sequence.background_classes and 0 in sequence.background_classes
    frame = sequence[1]
    assert frame.index == 1 and frame.rgb.shape == (DH, DW, 3) and frame.rgb.dtype == np.float32
    assert np.array_equal(np.round(frame.depth.astype(np.float64) * 1000).astype(np.uint16), written["depth_mm"][1])
    assert np.abs(frame.T_wc - written["poses"][1]).max() < 1e-6  # '%f' text keeps 6 decimals
    # Colour goes through the colour->depth pixel map, not a plain resize.
    decoded = iio.imread(root / "color" / "1.jpg").astype(np.float32) / 255
    assert np.allclose(frame.rgb, resample_to_intrinsics(decoded, COLOR_K, DEPTH_K), atol=1e-6)
    u = np.arange(DW)
    source_u = np.clip(COLOR_K.cx + COLOR_K.fx / DEPTH_K.fx * (u - DEPTH_K.cx), 0, CW - 1)
    assert np.abs(frame.rgb[DH // 2, :, 0] - source_u * 8 / 255).max() < 3 / 255
    # Labels at colour resolution are resampled with nearest: ids survive, no blends.
    assert frame.instance.dtype == np.int32 and set(np.unique(frame.instance)) == {0, 3, 5}
    expected = resample_to_intrinsics(written["instance"][1].astype(np.int32), COLOR_K, DEPTH_K, nearest=True)
    assert np.array_equal(frame.instance, expected)
    sequence.validate()
    assert sequence.instance_classes == {3: 2, 5: 4}


def test_scannet_labels_already_at_depth_size(tmp_path):
    root = tmp_path / "scan"
    written = write_scannet(root, labels_at_colour=False)
    frame = open_sequence(root)[0]
    assert np.array_equal(frame.instance, written["instance"][0])
    assert np.array_equal(frame.semantic, written["semantic"][0])


def test_scannet_class_names_from_label_table(tmp_path):
    root = tmp_path / "scans" / "scene0000_00"
    write_scannet(root)
    (tmp_path / "scans" / "scannetv2-labels.combined.tsv").write_text(
        "id\traw_category\tcategory\tcount\n1\twall\twall\t8277\n2\tchair\tchair\t4646\n")
    assert open_sequence(root).class_names == {1: "wall", 2: "chair"}


def test_scannet_invalid_pose_raises_or_is_skipped(tmp_path):
    root = tmp_path / "scan"
    write_scannet(root)
    save_matrix(root / "pose" / "1.txt", np.full((4, 4), -np.inf))
    expect_error(lambda: open_sequence(root), "1.txt", 1, "not finite", "skip_invalid_poses=True")
    sequence = open_sequence(root, skip_invalid_poses=True)
    assert len(sequence) == 2 and sequence.frame_ids == [0, 2]
    assert [frame.index for frame in sequence] == [0, 2]
    # A finite but non-rigid pose is never skipped: it is a broken file, not lost tracking.
    save_matrix(root / "pose" / "2.txt", np.diag([2.0, 2.0, 2.0, 1.0]))
    expect_error(lambda: open_sequence(root, skip_invalid_poses=True), "2.txt", 2, "orthonormal")


def test_scannet_frame_skip_numbering(tmp_path):
    root = tmp_path / "scan"
    write_scannet(root, frames=(0, 10, 20))
    assert open_sequence(root).frame_ids == [0, 10, 20]
    for folder, suffix in (("color", "jpg"), ("depth", "png"), ("pose", "txt"), ("instance-filt", "png"),
                           ("label-filt", "png")):
        (root / folder / f"20.{suffix}").rename(root / folder / f"30.{suffix}")
    expect_error(lambda: open_sequence(root), "20.jpg", 20, "steps of 10", "10 is followed by 30")


def test_scannet_mismatched_folders(tmp_path):
    root = tmp_path / "scan"
    write_scannet(root)
    (root / "label-filt" / "2.png").unlink()
    expect_error(lambda: open_sequence(root), "scan", 2, "missing from label-filt/")


def test_scannet_label_at_unexpected_size(tmp_path):
    root = tmp_path / "scan"
    write_scannet(root)
    iio.imwrite(root / "instance-filt" / "0.png", np.zeros((10, 10), np.uint8))
    expect_error(lambda: open_sequence(root)[0], "0.png", 0, "instance image is 10x10", "16x12", "32x24")


def test_scannet_missing_intrinsics(tmp_path):
    root = tmp_path / "scan"
    write_scannet(root)
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    expect_error(lambda: open_sequence(root), "intrinsic_depth.txt", None, "file not found")
    (root / "intrinsic" / "intrinsic_depth.txt").write_text("1 0 0\n0 1\n")
    expect_error(lambda: open_sequence(root), "intrinsic_depth.txt", None, "4x4 or 3x3")


def test_scannet_requires_instance_masks(tmp_path):
    root = tmp_path / "scan"
    write_scannet(root)
    for f in (root / "instance-filt").iterdir():
        f.unlink()
    (root / "instance-filt").rmdir()
    expect_error(lambda: open_sequence(root), "instance-filt", None, "folder not found")
