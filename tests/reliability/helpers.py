"""Shared by the reliability tests: copies of the smoke scene to damage, the CLIs run in-process,
and a resumable toy method (run-folder logic without compiling a kernel)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import trimesh

from engine.methods.base import Capabilities, MethodError, StepReport, register_method


def copy_scene(smoke_scene: Path, tmp_path: Path, name: str = "scene") -> Path:
    """A private copy of the smoke scene (seq0 and the GT meshes) to damage; returns the scene folder."""
    scene = tmp_path / name
    shutil.copytree(smoke_scene / "seq0", scene / "seq0")
    shutil.copytree(smoke_scene / "meshes", scene / "meshes")
    return scene


def edit_scene_json(sequence_dir: Path, edit) -> None:
    path = sequence_dir / "scene.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def cli(main, argv: list, capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of a CLI `main(argv)`."""
    code = main([str(arg) for arg in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def reconstruct_cli(argv: list, capsys) -> tuple[int, str, str]:
    from engine.cli.reconstruct import main

    return cli(main, [*argv, "--no-progress"], capsys)


def tsdf_run(sequence_dir: Path, out: Path, capsys, frames: int = 2, *extra) -> Path:
    """A finished TSDF run (seconds, no kernel compile) of `frames` frames into `out`."""
    code, _, err = reconstruct_cli([sequence_dir, "--out", out, "--method", "tsdf", "--frames", frames, *extra],
                                   capsys)
    assert code == 0, err
    return out


class ResumableBoxes:
    """A toy method that checkpoints: its state is the number of frames seen and the boxes so far."""

    capabilities = Capabilities(resume=True, mesh_snapshots=False)

    def __init__(self, config, sequence, warp_device):
        self.frames = 0
        self.lower: dict[int, np.ndarray] = {}
        self.upper: dict[int, np.ndarray] = {}

    def step(self, frame) -> StepReport:
        from kernels.common.camera import backproject

        for instance_id in np.unique(frame.instance):
            if instance_id == 0:
                continue
            points = backproject(frame.depth, frame.intrinsics, frame.T_wc,
                                 (frame.instance == instance_id) & (frame.depth > 0))
            if len(points):
                key = int(instance_id)
                self.lower[key] = np.minimum(self.lower.get(key, np.inf), points.min(axis=0))
                self.upper[key] = np.maximum(self.upper.get(key, -np.inf), points.max(axis=0))
        self.frames += 1
        return StepReport(self.frames - 1, {"boxes": 1.0})

    def meshes(self, warp_device="cpu"):
        return {k: trimesh.creation.box(bounds=np.stack([self.lower[k], self.upper[k]])) for k in self.lower}

    def background_mesh(self, warp_device="cpu"):
        return None

    def object_records(self):
        return []

    def report(self):
        return {}

    def state_dict(self):
        ids = sorted(self.lower)
        return ({"ids": np.array(ids, np.int64), "lower": np.array([self.lower[k] for k in ids]).reshape(-1, 3),
                 "upper": np.array([self.upper[k] for k in ids]).reshape(-1, 3)}, {"frames": self.frames})

    def load_state_dict(self, arrays, header):
        if "frames" not in header:
            raise MethodError("no frame count")
        self.frames = header["frames"]
        for row, key in enumerate(arrays["ids"].tolist()):
            self.lower[key], self.upper[key] = arrays["lower"][row], arrays["upper"][row]


TOY = "reliability_boxes"
register_method(TOY, ResumableBoxes, capabilities=ResumableBoxes.capabilities, description="resumable boxes")
