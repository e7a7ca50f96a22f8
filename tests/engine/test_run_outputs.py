"""Results out of a run folder: scene.glb (engine.scene_export) and plots/ (engine.run_plots)."""
import json

import imageio.v3 as iio
import numpy as np
import trimesh

from kernels.common.atomic_io import write_json, write_text
from engine.run_plots import objects_over_time, plot_run
from engine.scene_export import Z_UP_TO_Y_UP, node_name, write_scene_glb


def coloured_box(extents, colour, subdivisions=0):
    mesh = trimesh.creation.box(extents=extents)
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    rng = np.random.default_rng(len(mesh.vertices))
    colours = np.concatenate([rng.integers(0, 256, (len(mesh.vertices), 3)), np.full((len(mesh.vertices), 1), 255)],
                             axis=1).astype(np.uint8)
    colours[0, :3] = colour
    return trimesh.Trimesh(mesh.vertices + 1.0, mesh.faces, vertex_colors=colours, process=False)


def test_scene_glb_has_a_named_node_per_object_and_keeps_vertex_colours(tmp_path):
    run = tmp_path / "run"
    (run / "meshes").mkdir(parents=True)
    meshes = {3: coloured_box((0.1, 0.2, 0.3), (255, 0, 0)), 12: coloured_box((0.5, 0.5, 0.5), (0, 255, 0), 2)}
    for instance_id, mesh in meshes.items():
        mesh.export(run / "meshes" / f"obj_{instance_id}.ply")
    background = coloured_box((4, 4, 0.1), (0, 0, 255), 1)
    background.export(run / "background.ply")
    path = write_scene_glb(run, {3: "mug", 12: "coffee table"})
    assert path == run / "scene.glb"

    loaded = trimesh.load(path, process=False)
    expected = {"obj_3_mug": meshes[3], "obj_12_coffee_table": meshes[12], "background": background}
    assert set(loaded.graph.nodes_geometry) == set(expected)
    for name, original in expected.items():
        transform, geometry_name = loaded.graph[name]
        geometry = loaded.geometry[geometry_name]
        assert len(geometry.vertices) == len(original.vertices) and len(geometry.faces) == len(original.faces)
        assert np.array_equal(geometry.visual.vertex_colors, original.visual.vertex_colors)
        # vertices stay in world coordinates under one z-up -> y-up node
        assert np.allclose(geometry.vertices, original.vertices, atol=1e-6)
        assert np.allclose(transform, Z_UP_TO_Y_UP)
    assert np.allclose(Z_UP_TO_Y_UP[:3, :3] @ [0, 0, 1], [0, 1, 0])  # world up is glTF up


def test_glb_node_names_and_empty_runs(tmp_path):
    assert node_name(5, None) == "obj_5_unknown" and node_name(5, "wine glass/2") == "obj_5_wine_glass_2"
    (tmp_path / "meshes").mkdir()
    assert write_scene_glb(tmp_path, {}) is None and not (tmp_path / "scene.glb").exists()


def write_run_files(run, with_priors=True):
    per_frame = [{"frame": i, "data": 5.0, "warp": 10.0 + i, "optimisation": 100.0} for i in range(6)]
    write_json(run / "timings.json", {"per_frame": per_frame, "mean": {"total_ms": 117.5}, "method": "ours",
                                      "backend": "cpu", "frames": 6})
    rows = []
    for i in range(6):
        losses = {"0": [1.0 / (i + 1)] * 4} if i else {}
        if i >= 1:
            losses["4"] = [0.5 / (i + 1)] * 4
        if i >= 3:
            losses["7"] = [0.7 / (i + 1)] * 4
        rows.append({"frame": i, "losses": losses, "created": {1: [4, 0], 3: [7]}.get(i, []),
                     "grew": [4] if i in (2, 4) else [], "skipped": {}, "priors": []})
    write_text(run / "losses.jsonl", "".join(json.dumps(row) + "\n" for row in rows))
    if with_priors:
        write_json(run / "priors.json", {"4": {"retrieved": True, "registered": True, "entry": "mug_1", "attempts": [
            {"frame_index": 1, "success": False}, {"frame_index": 3, "success": True}]},
            "7": {"retrieved": False, "registered": False, "entry": None, "attempts": [
                {"frame_index": 3, "success": False}]}})
    return rows


def test_plots_are_made_from_the_run_files(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = write_run_files(run)
    paths = plot_run(run)
    assert [p.name for p in paths] == ["losses.png", "timings.png", "objects.png"]
    for path in paths:
        image = iio.imread(path)
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 600
        assert image[..., :3].std() > 10  # not a blank canvas
    frames, created, grew, initialised = objects_over_time(rows, json.loads((run / "priors.json").read_text()))
    assert frames == list(range(6))
    assert created.tolist() == [0, 1, 1, 2, 2, 2]  # the background (id 0) is not an object
    assert grew == [0, 0, 1, 0, 1, 0] and initialised == [0, 0, 0, 1, 1, 1]


def test_a_run_without_losses_gets_only_the_timing_plot(tmp_path):
    run = tmp_path / "tsdf"
    run.mkdir()
    write_run_files(run, with_priors=False)
    write_text(run / "losses.jsonl", "")  # what a TSDF run writes
    assert [p.name for p in plot_run(run)] == ["timings.png"]
