"""The method protocol and registry: a baseline is one module, run.py asks capabilities, not names."""
import json

import numpy as np
import pytest
import trimesh

from engine.config import load_config
from engine.datasets import open_sequence
from engine.methods.base import (METHODS, Capabilities, MethodError, StepReport, create_method, method_info,
                                 method_names, register_method)
from engine.run import RunError, reconstruct


class CentroidBoxes:
    """A toy method: each object is the axis-aligned box of its back-projected depth."""

    capabilities = Capabilities()

    def __init__(self, config, sequence, warp_device):
        self.points: dict[int, list] = {}
        self.frames = 0

    def step(self, frame) -> StepReport:
        from kernels.common.camera import backproject

        for instance_id in np.unique(frame.instance):
            if instance_id == 0:
                continue
            mask = (frame.instance == instance_id) & (frame.depth > 0)
            self.points.setdefault(int(instance_id), []).append(
                backproject(frame.depth, frame.intrinsics, frame.T_wc, mask))
        self.frames += 1
        return StepReport(self.frames - 1, {"boxes": 1.0}, messages=[f"{len(self.points)} objects"])

    def meshes(self, warp_device="cpu"):
        meshes = {}
        for instance_id, chunks in self.points.items():
            points = np.concatenate(chunks)
            low, high = points.min(axis=0), points.max(axis=0)
            meshes[instance_id] = trimesh.creation.box(bounds=np.stack([low, high]))
        return meshes

    def background_mesh(self, warp_device="cpu"):
        return None

    def report(self):
        return {"boxes.json": {str(k): len(v) for k, v in self.points.items()}}

    def state_dict(self):
        raise MethodError("no state")

    def load_state_dict(self, arrays, header):
        raise MethodError("no state")


@pytest.fixture(scope="module")
def toy_method():
    register_method("toy_boxes", CentroidBoxes, capabilities=CentroidBoxes.capabilities, description="boxes")
    return "toy_boxes"


def test_built_in_methods_are_listed_without_importing_them():
    assert METHODS == ("ours", "tsdf")
    assert method_names()[:2] == METHODS
    assert method_info("ours").capabilities.resume and method_info("ours").capabilities.mesh_snapshots
    tsdf = method_info("tsdf").capabilities
    assert not tsdf.resume and not tsdf.mesh_snapshots and tsdf.no_resume_reason


def test_unknown_methods_and_clashing_registrations_are_refused(toy_method):
    with pytest.raises(MethodError, match=r"--method must be one of .*'ours', 'tsdf'.*got 'nerf'"):
        method_info("nerf")
    with pytest.raises(ValueError, match="already registered"):
        register_method("ours", CentroidBoxes)
    with pytest.raises(ValueError, match="method name"):
        register_method("bad name", CentroidBoxes)
    assert toy_method in method_names()


def test_a_registered_baseline_runs_through_reconstruct(toy_method, smoke_scene, tmp_path):
    lines = []
    out = tmp_path / "run"
    result = reconstruct(smoke_scene / "seq0", out, config=load_config(preset="fast"), method=toy_method, frames=3,
                         progress=False, log=lines.append)
    assert result.frames == 3 and set(result.meshes) == {1, 2, 3}
    assert {path.name for path in (out / "meshes").iterdir()} == {"obj_1.ply", "obj_2.ply", "obj_3.ply"}
    assert (out / "scene.ply").exists() and not (out / "background.ply").exists()
    assert not (out / "checkpoint.npz").exists(), "a method that does not resume writes no checkpoint"
    assert (out / "losses.jsonl").read_text() == "", "no training loss, no rows"
    assert json.loads((out / "boxes.json").read_text()) == {"1": 3, "2": 3, "3": 3}
    timings = json.loads((out / "timings.json").read_text())
    assert [set(row) for row in timings["per_frame"]] == [{"data", "boxes", "frame"}] * 3
    assert timings["method"] == toy_method and json.loads((out / "config.json").read_text())["method"] == toy_method
    assert lines == ["frame 0: 3 objects", "frame 1: 3 objects", "frame 2: 3 objects"]
    with pytest.raises(RunError, match=f"--resume is not supported by --method {toy_method}"):
        reconstruct(smoke_scene / "seq0", out, config=load_config(preset="fast"), method=toy_method, frames=3,
                    resume=True, progress=False)


def test_tsdf_refuses_resume_by_capability_and_reads_its_config_section(smoke_scene, tmp_path):
    config = load_config(preset="fast", tsdf={"integrate_background": False, "object_voxel_m": 0.01,
                                              "object_sdf_trunc_m": 0.04})
    out = tmp_path / "tsdf"
    reconstruct(smoke_scene / "seq0", out, config=config, method="tsdf", frames=3, progress=False)
    saved = json.loads((out / "config.json").read_text())["mapper"]["tsdf"]
    assert saved["integrate_background"] is False and saved["object_voxel_m"] == 0.01
    assert not (out / "background.ply").exists(), "tsdf.integrate_background false: no background volume"
    assert (out / "meshes" / "obj_1.ply").exists()
    with pytest.raises(RunError, match="--resume is not supported by --method tsdf .*rerun them"):
        reconstruct(smoke_scene / "seq0", out, config=config, method="tsdf", frames=3, resume=True, progress=False)
    mapper = create_method("tsdf", config, open_sequence(smoke_scene / "seq0"))
    with pytest.raises(MethodError, match="does not checkpoint"):
        mapper.state_dict()


def test_tsdf_needs_known_extents(tmp_path, smoke_scene):
    import shutil

    sequence_dir = tmp_path / "seq0"
    shutil.copytree(smoke_scene / "seq0", sequence_dir)
    shutil.copytree(smoke_scene / "meshes", tmp_path / "meshes")
    scene = json.loads((sequence_dir / "scene.json").read_text())
    scene["objects"] = []
    (sequence_dir / "scene.json").write_text(json.dumps(scene))
    with pytest.raises(RunError, match="needs object extents known in advance"):
        reconstruct(sequence_dir, tmp_path / "run", config=load_config(preset="fast"), method="tsdf", frames=2,
                    progress=False)
