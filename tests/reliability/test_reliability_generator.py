"""Issue 14, the generator and tools (cases 14-18): their output is everyone's ground truth."""
from __future__ import annotations

import io
import math

import imageio.v3 as iio
import numpy as np
import pytest
import trimesh

from tests.reliability.helpers import copy_scene

ROUND_TABLE_SEED = 2
"""Seed whose table_1 (the first object of a spec) is a round pedestal table."""


def _table_spec(*tabletop: dict) -> dict:
    return {"name": "round", "room": {"size": [4.0, 4.0]},
            "objects": [{"name": "table_1", "category": "table", "position": [0, 0], "yaw_deg": 0}, *tabletop]}


def _footprint_world(obj) -> np.ndarray:
    (x0, y0, _), (x1, y1, _) = obj.asset.mesh.bounds
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
    return corners @ obj.T_world_object[:3, :3].T + obj.T_world_object[:3, 3]


def test_case14_objects_on_a_round_table_stand_on_its_disc(tmp_path):
    from scenes.layout import PlacementError, build_objects, surface_heights
    from scenes.spec import load_spec

    spec = load_spec(_table_spec({"category": "mug", "count": 3, "on": "table_1"},
                                 {"category": "bowl", "on": "table_1"}))
    objects = build_objects(spec, ROUND_TABLE_SEED)
    table = objects[0].asset.mesh
    (_, _, _), (x1, y1, top) = table.bounds
    radius = 0.5 * max(x1 - table.bounds[0, 0], y1 - table.bounds[0, 1])
    assert not np.isfinite(surface_heights(table, np.array([[0.98 * x1, 0.98 * y1]])))[0], "the table is round"
    for obj in objects[1:]:
        corners = _footprint_world(obj)
        assert np.all(np.linalg.norm(corners[:, :2], axis=1) <= radius), (obj.name, corners)
        assert obj.T_world_object[2, 3] == pytest.approx(top, abs=0.03), obj.name
    with pytest.raises(PlacementError, match="overhangs the edge of 'table_1'"):  # the floating mug
        build_objects(load_spec(_table_spec({"name": "mug_1", "category": "mug", "on": "table_1",
                                             "position": [0.45, 0.45], "yaw_deg": 0})), ROUND_TABLE_SEED)


def test_case15_stl_vertices_are_merged(tmp_path):
    from scenes.assets import load_user_mesh

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sphere.export(tmp_path / "ball.stl")
    asset = load_user_mesh(tmp_path / "ball.stl", category="bowl")
    assert len(asset.mesh.vertices) == len(sphere.vertices) == 162  # not 3 per face (960)
    assert len(asset.mesh.faces) == len(sphere.faces) and asset.solid().is_watertight


def test_case15_object_specs_take_a_full_rotation(tmp_path):
    from scenes.layout import build_objects
    from scenes.spec import SpecError, load_spec, rotation_from_rpy

    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    box.export(tmp_path / "box.stl")
    spec = lambda rotation: load_spec({"name": "lying", "room": {"size": [4.0, 4.0]}, "objects": [  # noqa: E731
        {"name": "crate", "mesh": str(tmp_path / "box.stl"), "category": "box", "position": [0.5, -0.3],
         **rotation}]})
    want = np.array(rotation_from_rpy(90.0, 0.0, 30.0))
    world = {}
    for name, rotation in (("rpy", {"rpy_deg": [90, 0, 30]}),
                           ("quaternion", {"quaternion": list(trimesh.transformations.quaternion_from_matrix(
                               np.block([[want, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])))})):
        obj = build_objects(spec(rotation), 0)[0]
        world[name] = obj.asset.mesh.vertices @ obj.T_world_object[:3, :3].T + obj.T_world_object[:3, 3]
    upright = build_objects(spec({"yaw_deg": 0}), 0)[0].asset.mesh.vertices
    offset = world["rpy"] - upright @ want.T  # the same rotation of every vertex: a constant offset
    np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=1e-9)
    np.testing.assert_allclose(world["quaternion"], world["rpy"], atol=1e-9)
    lying = world["rpy"]
    assert np.ptp(lying[:, 2]) == pytest.approx(0.2) and lying[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(SpecError, match="give one of yaw_deg, rpy_deg, quaternion"):
        spec({"yaw_deg": 0, "rpy_deg": [0, 0, 0]})
    with pytest.raises(SpecError, match="unit quaternion"):
        spec({"quaternion": [1, 1, 0, 0]})


def test_case16_pngs_and_objs_are_compact_and_still_reproducible(smoke_scene, tmp_path):
    from scenes import files

    depth = iio.imread(smoke_scene / "seq0" / "depth" / "depth_5.png")
    encoded = files.encode_png(depth)
    assert encoded == files.encode_png(depth), "same image, same bytes"
    assert len(encoded) < 0.8 * len(iio.imwrite("<bytes>", depth, extension=".png", compress_level=1))
    np.testing.assert_array_equal(iio.imread(io.BytesIO(encoded)), depth)
    rng = np.random.default_rng(0)
    vertices, uv = rng.uniform(-3, 3, (50, 3)), rng.uniform(0, 1, (50, 2))
    faces = np.arange(48).reshape(-1, 3)
    files.write_textured_obj(tmp_path / "a.obj", vertices, faces, uv, np.zeros((4, 4, 3), np.uint8))
    text = (tmp_path / "a.obj").read_text()
    files.write_textured_obj(tmp_path / "again" / "a.obj", vertices, faces, uv, np.zeros((4, 4, 3), np.uint8))
    assert (tmp_path / "again" / "a.obj").read_text() == text, "same inputs, same bytes"
    read = np.array([[float(x) for x in line.split()[1:]] for line in text.splitlines() if line.startswith("v ")])
    np.testing.assert_allclose(read, vertices, atol=1e-8, rtol=0)
    longest = max(len(x) for line in text.splitlines() if line.startswith("v ") for x in line.split()[1:])
    assert longest <= 16, "no 17-digit coordinates"


def test_case17_validate_needs_no_canonical_meshes(smoke_scene, tmp_path):
    import shutil

    from engine.datasets import DatasetError, open_sequence

    scene = copy_scene(smoke_scene, tmp_path)
    shutil.rmtree(scene / "meshes" / "canonical")
    open_sequence(scene / "seq0").validate()  # reconstruct and evaluate need no canonical mesh
    (scene / "meshes" / "obj_1.ply").unlink()
    with pytest.raises(DatasetError, match="GT mesh of object 1"):
        open_sequence(scene / "seq0").validate()


def test_case18_long_work_logs_a_line_at_intervals_when_not_on_a_terminal(monkeypatch):
    from kernels.common.progress_log import PeriodicLog
    from scenes import generator

    now = [0.0]
    stream = io.StringIO()
    log = PeriodicLog("rendering smoke", total=100, interval_s=30.0, stream=stream, clock=lambda: now[0])
    for frame in range(100):
        now[0] += 1.0  # one second a frame
        log.update(1)
    log.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 100 // 30 + 1 and lines[0] == "rendering smoke: 30/100 (30 %), 30 s elapsed"
    assert lines[-1] == "rendering smoke: 100/100 (100 %) done, 100 s elapsed"
    quiet = io.StringIO()
    short = PeriodicLog("quick", total=3, stream=quiet, clock=lambda: 0.0)
    short.update(3)
    short.close()
    assert quiet.getvalue() == "", "work shorter than one interval prints nothing"
    # under pytest stderr is no terminal: the generator logs lines, with or without --no-progress
    assert isinstance(generator._progress(10, "rendering", False), PeriodicLog)
    assert isinstance(generator._progress(10, "rendering", True), PeriodicLog)
    monkeypatch.setattr(generator, "on_terminal", lambda: True)
    assert generator._progress(10, "rendering", False) is None
