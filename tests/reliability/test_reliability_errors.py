"""Issue 14, late or raw errors (cases 9-11): a bad frame is reported before the run starts, every
failure is one `error:` line with exit code 2, and --backend gpu never runs on the CPU."""
from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from engine.config import load_config
from engine.run import reconstruct
from tests.reliability.helpers import TOY, ResumableBoxes, cli, copy_scene, reconstruct_cli

ROOT = Path(__file__).resolve().parents[2]


def _damage(sequence: Path, kind: str) -> str:
    """Damage frame 2 of `sequence`; returns the file the error must name."""
    depth = sequence / "depth" / "depth_2.png"
    if kind == "truncated":
        data = depth.read_bytes()
        depth.write_bytes(data[: len(data) // 2])
    elif kind == "size":
        iio.imwrite(depth, np.zeros((10, 12), np.uint16) + 1000)
    elif kind == "8-bit":
        iio.imwrite(depth, (iio.imread(depth) // 256).astype(np.uint8))
    elif kind == "two classes":
        instance = iio.imread(sequence / "semantic_instance" / "semantic_instance_2.png")
        classes_path = sequence / "semantic_class" / "semantic_class_2.png"
        classes = iio.imread(classes_path)
        rows, cols = np.nonzero(instance == 1)
        classes[rows[: len(rows) // 2], cols[: len(rows) // 2]] = 99
        iio.imwrite(classes_path, classes)
        return "semantic_instance_2.png"
    return "depth_2.png"


@pytest.mark.parametrize("kind, message, flags", [
    ("truncated", "is truncated", []),
    ("size", "depth image is 12x10 \\(WxH\\), expected 320x240", []),
    ("8-bit", "depth image is 8-bit; expected a 16-bit", []),
    ("two classes", "instance 1 has pixels of several classes", ["--check-frames", "full"]),
])
def test_case09_a_bad_frame_is_reported_before_the_run_starts(smoke_scene, tmp_path, capsys, monkeypatch, kind,
                                                              message, flags):
    from engine.baselines import tsdf

    scene = copy_scene(smoke_scene, tmp_path)
    name = _damage(scene / "seq0", kind)
    steps = []
    monkeypatch.setattr(tsdf.TSDFObjectMapper, "step", lambda self, frame: steps.append(frame.index))
    code, _, err = reconstruct_cli([scene / "seq0", "--out", tmp_path / "run", "--method", "tsdf", "--frames", 4,
                                    *flags], capsys)
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert name in err and "(frame 2)" in err and __import__("re").search(message, err), err
    assert steps == [], "no frame was processed before the check"
    assert not (tmp_path / "run").exists()


def test_case09_the_header_check_is_cheap_and_passes_good_data(smoke_scene):
    import time

    from engine.datasets import open_sequence
    from engine.datasets.checks import check_headers

    sequence = open_sequence(smoke_scene / "seq0")
    started = time.perf_counter()
    assert check_headers(sequence, len(sequence)) == 4 * len(sequence)
    assert time.perf_counter() - started < 0.05 * len(sequence), "well under the cost of decoding every frame"


@pytest.mark.parametrize("content, message", [
    ([1, 2], "expected an object, got list"),
    ({"sampling": {"rays_per_object": "many"}}, "sampling.rays_per_object: expected a number, got 'many'"),
    ({"optim": [1]}, "optim: expected an object, got list"),
])
def test_case10_a_bad_config_file_is_one_error_line(smoke_scene, tmp_path, capsys, content, message):
    config = tmp_path / "config.json"
    config.write_text(json.dumps(content))
    code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", tmp_path / "run", "--config", config], capsys)
    assert code == 2 and err.startswith("error: ") and message in err and "Traceback" not in err


def test_case10_an_out_that_is_a_file_or_cannot_be_made_is_one_error_line(smoke_scene, tmp_path, capsys):
    a_file = tmp_path / "results.txt"
    a_file.write_text("mine")
    for out, message in ((a_file, "exists and is not a folder"), (a_file / "run", "cannot create the run folder")):
        code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--method", "tsdf", "--frames", 2], capsys)
        assert code == 2 and err.startswith("error: ") and message in err, err
    assert a_file.read_text() == "mine"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_case10_a_read_only_out_is_one_error_line(smoke_scene, tmp_path, capsys):
    out = tmp_path / "read_only"
    out.mkdir()
    out.chmod(0o555)
    try:
        code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--method", "tsdf", "--frames", 2], capsys)
    finally:
        out.chmod(0o755)
    assert code == 2 and err.startswith("error: ") and "lock file" in err


def test_case10_gpu_without_cuda_is_one_error_line_and_leaves_no_library(smoke_scene, tmp_path, capsys):
    from engine.cli.benchmark import main as benchmark
    from engine.cli.build_library import main as build_library
    from kernels.taichi import runtime

    if runtime.current_backend() == "gpu":
        pytest.skip("CUDA present")
    code, _, err = cli(build_library, ["meshes", smoke_scene, "--out", tmp_path / "lib", "--backend", "gpu"], capsys)
    assert code == 2 and err.startswith("error: ") and "gpu" in err and "Traceback" not in err, err
    assert not (tmp_path / "lib").exists(), "no empty library folder"
    code, _, err = cli(benchmark, ["kernels", "--backend", "gpu"], capsys)
    assert code == 2 and err.startswith("error: ") and "gpu" in err, err


@pytest.mark.parametrize("damage", ["truncated", "not a zip", "no header"])
def test_case10_a_corrupt_checkpoint_on_resume_is_one_error_line(smoke_scene, tmp_path, capsys, damage):
    out = tmp_path / "run"
    config = load_config(preset="fast", checkpoint={"every_n_frames": 2})
    step = ResumableBoxes.step

    def dying(self, frame):
        if self.frames == 3:
            raise KeyboardInterrupt("simulated kill")
        return step(self, frame)

    ResumableBoxes.step = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=6, progress=False)
    finally:
        ResumableBoxes.step = step
    saved = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**saved, "method": "ours"}))  # as `--method ours` would have saved
    checkpoint = out / "checkpoint.npz"
    data = checkpoint.read_bytes()
    if damage == "truncated":
        checkpoint.write_bytes(data[: len(data) // 3])
    elif damage == "not a zip":
        checkpoint.write_bytes(b"\x00" * 100)
    else:
        np.savez(checkpoint, weights=np.zeros(3))
    code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--preset", "fast", "--frames", 6,
                                    "--checkpoint-every", 2, "--resume"], capsys)
    assert code == 2 and err.startswith("error: ") and "checkpoint.npz" in err and "--overwrite" in err, err
    assert "unreadable checkpoint" in err or "not a priormap checkpoint" in err, err


def test_case10_a_full_disk_is_one_error_line_naming_the_file(smoke_scene, tmp_path, capsys, monkeypatch):
    import kernels.common.atomic_io as atomic_io

    real_fsync = os.fsync
    writes = []

    def full_after_a_few(fd):  # the disk fills up during the run
        writes.append(fd)
        if len(writes) > 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(atomic_io.os, "fsync", full_after_a_few)
    out = tmp_path / "run"
    code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--method", "tsdf", "--frames", 2], capsys)
    assert code == 2 and err.startswith(f"error: {out}") and "No space left on device" in err, err
    assert not list(out.rglob(".partial-*")), "the half-written temporary is removed"


def test_case10_there_is_one_backend_unavailable_class():
    from kernels.common.errors import BackendUnavailable

    sources = [p for folder in ("engine", "kernels", "scenes", "tools") for p in (ROOT / folder).rglob("*.py")]
    defining = [p for p in sources if "class BackendUnavailable" in p.read_text()]
    assert defining == [ROOT / "kernels" / "common" / "errors.py"]
    assert not [p for p in sources if "__name__ == \"BackendUnavailable\"" in p.read_text()
                or "'BackendUnavailable'" in p.read_text()]
    assert issubclass(BackendUnavailable, RuntimeError)


def test_case11_tsdf_with_backend_gpu_fuses_on_cuda_or_refuses(smoke_scene, monkeypatch):
    import open3d.core as o3c

    from engine.baselines.tsdf import create
    from engine.datasets import open_sequence
    from kernels.common.errors import BackendUnavailable

    sequence = open_sequence(smoke_scene / "seq0")
    config = load_config(preset="fast", backend="gpu")
    if o3c.cuda.is_available():
        assert create(config, sequence).config.device == "CUDA:0"
    else:
        with pytest.raises(BackendUnavailable, match="Open3D build has no usable CUDA device"):
            create(config, sequence)
    monkeypatch.setattr(o3c.cuda, "is_available", lambda: False)  # a GPU machine with a CPU-only Open3D
    with pytest.raises(BackendUnavailable, match="--backend gpu"):
        create(config, sequence)
    assert create(load_config(preset="fast"), sequence).config.device == "CPU:0"


def test_case09_the_header_check_refuses_only_what_the_reader_would(tmp_path):
    from PIL import Image

    from engine.datasets import DatasetError
    from engine.datasets.checks import _check_header

    palette = tmp_path / "palette.png"
    Image.fromarray(np.arange(48, dtype=np.uint8).reshape(6, 8)).convert("P").save(palette)
    _check_header("colour", palette, 0, (6, 8))  # a palette image decodes to RGB: fine
    photo = tmp_path / "photo.jpg"
    iio.imwrite(photo, np.full((6, 8, 3), 128, np.uint8))
    photo.write_bytes(photo.read_bytes() + b"\0" * 16)  # some cameras pad after the end marker
    _check_header("colour", photo, 0, (6, 8))
    photo.write_bytes(photo.read_bytes()[:-40])
    with pytest.raises(DatasetError, match="(?i)truncated"):
        _check_header("colour", photo, 0, (6, 8))
    gray = tmp_path / "gray.png"
    Image.fromarray(np.zeros((6, 8), np.uint8)).save(gray)
    with pytest.raises(DatasetError, match="colour image is single-channel"):
        _check_header("colour", gray, 0, None)
