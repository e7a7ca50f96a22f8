"""Object priors end to end: a library built from the smoke scene's GT meshes, reused on a second trajectory.

One small mesh library (24 views of 128 px, 150 fitting steps of 512 rays at the fast preset's
learning rates: ~25 s on the 2-core CPU; 1024 rays took twice as long and completed the second
trajectory's objects about as well, CR@1cm 93.4 vs 92.3 % over 30 frames) serves every test; two
30-frame mapper runs of the second trajectory (from scratch, and with the library) are shared by
the completion tests.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from engine.config import load_config
from engine.datasets import open_sequence
from engine.library.matching import AutoMatcher, GroundTruthMatcher, ObjectObservation
from engine.library.store import Library

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes

ROOT = Path(__file__).resolve().parents[2]
FAST_LR = {"optim": {"grid_lr": 0.02, "mlp_lr": 0.002}}
RUN_FRAMES = 30


def _build_library_tool():
    spec = importlib.util.spec_from_file_location("build_library_tool", ROOT / "tools" / "build_library.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def mesh_library(smoke_scene, tmp_path_factory) -> Path:
    import json

    folder = tmp_path_factory.mktemp("priors")
    config = folder / "fast_lr.json"
    config.write_text(json.dumps(FAST_LR))
    library = folder / "library_mesh"
    code = _build_library_tool().main(["meshes", str(smoke_scene / "seq0"), "--out", str(library), "--views", "24",
                                       "--size", "128", "--steps", "150", "--rays", "512", "--seed", "0",
                                       "--config", str(config), "--no-progress"])
    assert code == 0
    return library


def _observation(sequence, instance_id: int, category: str | None, position: int = 0):
    frame = sequence[position]
    return ObjectObservation(instance_id, frame.index, frame.rgb, frame.depth, frame.instance == instance_id,
                             frame.T_wc, frame.intrinsics, category)


@pytest.fixture(scope="module")
def first_frame_study(smoke_scene, mesh_library, tmp_path_factory):
    """(exit code, printed summary, written JSON) of the registration study of the second trajectory's
    first frame, run once through its command line: every object is matched as the mapper matches it on
    first sight (AutoMatcher: retrieval, registration, validation) and judged against the ground truth."""
    import contextlib
    import io
    import json

    from engine.library import registration_study as study

    out = tmp_path_factory.mktemp("study") / "study.json"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = study.main([str(mesh_library), str(smoke_scene / "seq1"),
                           "--every", str(len(open_sequence(smoke_scene / "seq1"))), "--json", str(out)])
    return code, printed.getvalue(), json.loads(out.read_text()) if out.exists() else None


def _study_attempts(written: dict) -> list:
    from engine.library.registration_study import StudyAttempt

    return [StudyAttempt(**row) for row in written["attempts"]]  # a field missing or extra raises


def test_library_retrieves_and_registers_every_object_of_a_second_trajectory(smoke_scene, first_frame_study):
    code, _, written = first_frame_study
    assert code == 0
    attempts = {attempt.instance_id: attempt for attempt in _study_attempts(written)}
    for info in open_sequence(smoke_scene / "seq1").objects:
        attempt = attempts[info.instance_id]
        assert attempt.validated, (info.name, attempt.reason)
        assert attempt.right_entry, (info.name, attempt.entry_name)
        # Symmetry-aware pose error (ADD-S, as BOP does for symmetric objects): the bowl spins
        # freely, the table has a half-turn symmetry, and the mug's yaw is fixed only by a handle
        # half hidden in this view (measured: ADD-S 2.4 mm with the yaw 5-107 degrees off, seed
        # dependent). The centre error is the 1 cm bound; ADD-S < 5 mm rejects flips and
        # wrong objects (an upside-down mug is centimetres off), not millimetre shifts.
        assert attempt.centre_m < 0.01 and attempt.add_s_m < 0.005, (info.name, attempt)


def test_registration_study_judges_single_attempts_against_the_ground_truth(smoke_scene, first_frame_study,
                                                                            tmp_path):
    from engine.library import registration_study as study

    code, printed, written = first_frame_study
    assert code == 0 and "| all | 3 | 100.0 | 100.0 | 100.0 |" in printed
    attempts = _study_attempts(written)
    sequence = open_sequence(smoke_scene / "seq1")
    assert sorted(a.instance_id for a in attempts) == sorted(info.instance_id for info in sequence.objects)
    for attempt in attempts:
        assert attempt.validated and attempt.right_entry, attempt
        assert attempt.add_s_m < 0.005 and attempt.centre_m < 0.01, attempt
    summary = study.summarise(attempts, add_s_m=0.01)
    assert written["summary"] == summary
    assert summary["all"]["attempts"] == len(attempts) and summary["all"]["right_pose_pct"] == 100.0
    # a pose bound below every ADD-S turns each right entry into a wrong pose, and nothing else
    strict = study.summarise(attempts, add_s_m=min(a.add_s_m for a in attempts) / 2)
    assert strict["all"]["right_entry_pct"] == 100.0 and strict["all"]["right_pose_pct"] == 0.0
    assert study.main([str(tmp_path / "no_library"), str(smoke_scene / "seq1")]) == 1


def test_wrong_category_and_dissimilar_entries_are_rejected(smoke_scene, mesh_library):
    import dataclasses

    sequence = open_sequence(smoke_scene / "seq1")
    entries = Library(mesh_library, create=False).load_all()
    matcher = AutoMatcher(entries, load_config().priors)
    mug = next(info for info in sequence.objects if info.category == "mug")
    observation = _observation(sequence, mug.instance_id, "chair")
    match = matcher.match(observation)
    assert not match.success and match.candidates == [] and "chair" in match.reason
    # The bowl's entry relabelled 'mug': same category, wrong object -> not similar enough, or
    # its registration fails validation.
    bowl = next(entry for entry in entries if entry.category == "bowl")
    impostor = dataclasses.replace(bowl, name="impostor", category="mug")
    match = AutoMatcher([impostor], load_config().priors).match(dataclasses.replace(observation, category="mug"))
    assert not match.success, match


def test_ground_truth_pose_places_the_entry_cloud_on_the_world_mesh(smoke_scene, mesh_library):
    import trimesh

    from engine.evaluation.metrics import point_to_surface_distance

    sequence = open_sequence(smoke_scene / "seq1")
    entries = Library(mesh_library, create=False).load_all()
    truth = GroundTruthMatcher(entries, sequence.objects)
    for info in sequence.objects:
        entry, T_world_entry = truth.expected(info.instance_id)
        points = entry.points @ T_world_entry[:3, :3].T + T_world_entry[:3, 3]
        distance = point_to_surface_distance(trimesh.load(info.mesh, force="mesh"), points)
        assert np.median(distance) < 0.002, (info.name, np.median(distance))


@pytest.fixture(scope="module")
def second_trajectory_runs(smoke_scene, mesh_library, tmp_path_factory):
    """(scratch run, prior run) folders of the second trajectory, fast preset, with evaluations."""
    from engine.evaluation.config import EvaluationConfig
    from engine.evaluation.run import evaluate_run
    from engine.run import reconstruct

    folder = tmp_path_factory.mktemp("prior_runs")
    evaluation = EvaluationConfig(object_density_per_m2=2e4, evaluate_scene=False)
    results = {}
    for name, library in (("scratch", None), ("priors", mesh_library)):
        # Both arms learn from the same 30 frames only: end-of-stream steps (optim.finish_min_steps,
        # 40 more per object here) are not what this comparison is about, and its bounds predate them.
        config = load_config(preset="fast", background={"enabled": False}, optim={"finish_min_steps": 0})
        if library is not None:
            # 6 synthetic views an object, not 12: rendering them was a third of the run
            config.priors.library, config.priors.synthesis_views = str(library), 6
        run_dir = folder / name
        reconstruct(smoke_scene / "seq1", run_dir, config=config, frames=RUN_FRAMES, progress=False, log=lambda m: None)
        results[name] = (run_dir, evaluate_run(run_dir, smoke_scene, evaluation))
    return results


def test_mesh_library_completes_objects_better_than_from_scratch(second_trajectory_runs):
    import json

    (_, scratch), (prior_run, priors) = second_trajectory_runs["scratch"], second_trajectory_runs["priors"]
    report = json.loads((prior_run / "priors.json").read_text())
    assert all(item["registered"] for item in report.values()), report
    # Measured over 30 frames: CR@1cm 91.7 % with priors, 57.4 % from scratch (the table, half unseen, is
    # 15.4 % from scratch), completion 0.43 vs 7.83 cm. A library of untrained models (1 fitting step) still
    # gives the objects its boxes: 65.0 %, so the bound is +20 points (40 frames had 70.2 % from scratch and
    # 69.8 % untrained, bound +5). The completion check alone would pass that library too (2.13 cm).
    whole = {name: m["object_mean"]["surface"]["whole"] for name, m in (("scratch", scratch), ("priors", priors))}
    assert whole["priors"]["cr_1cm_pct"] > whole["scratch"]["cr_1cm_pct"] + 20.0, whole
    assert whole["priors"]["comp_cm"] < whole["scratch"]["comp_cm"], whole


def test_keyframe_synthesis_keeps_parts_the_second_video_never_sees(smoke_scene, mesh_library, second_trajectory_runs):
    """GT points no frame of the run sees (object bottoms, the table's underside) stay completed
    about as well as the library model completes them before the run."""
    import trimesh

    from engine.evaluation.metrics import point_to_surface_distance, sample_surface
    from engine.evaluation.visibility import SeenOracle
    from engine.meshing import extract_mesh
    from engine.training import ModelGroup

    prior_run, _ = second_trajectory_runs["priors"]
    sequence = open_sequence(smoke_scene / "seq1")
    entries = Library(mesh_library, create=False).load_all()
    truth = GroundTruthMatcher(entries, sequence.objects)
    spec = load_config().model.spec(14)
    group = ModelGroup(spec, "f32", rays=16, capacity=1)
    oracle = SeenOracle(sequence, max_frames=RUN_FRAMES)
    checked = 0
    for info in sequence.objects:
        gt_mesh = trimesh.load(info.mesh, force="mesh")
        points, _ = sample_surface(gt_mesh, 2e4, seed=0, max_points=200_000)
        unseen = points[~oracle.seen(points, 0.02)]
        if len(unseen) < 50:
            continue
        entry, T_world_entry = truth.expected(info.instance_id)
        group.models.set_object(0, entry.model.object_values(entry.world_to_cube(T_world_entry)))
        before = extract_mesh(group, 0, 0.01)
        after = trimesh.load(prior_run / "meshes" / f"obj_{info.instance_id}.ply", force="mesh")
        ratio_before = np.mean(point_to_surface_distance(before, unseen) < 0.01)
        ratio_after = np.mean(point_to_surface_distance(after, unseen) < 0.01)
        # measured (before -> after): table 0.705 -> 0.696, mug 1.000 -> 0.988, bowl 1.000 -> 1.000
        assert ratio_after >= ratio_before - 0.10, (info.name, ratio_before, ratio_after)
        checked += 1
    assert checked >= 2


def test_a_run_with_priors_resumes_like_an_uninterrupted_one(smoke_scene, mesh_library, tmp_path, monkeypatch):
    import json

    from engine import checkpoint
    from engine import mapper as mapper_module
    from engine.run import reconstruct

    # Short-run sizes that leave what is compared alone: the fast preset's meshing lattice (meshes are not
    # compared) and 3 synthetic views an object instead of 12 (rendering them was most of the run's time);
    # each step still draws 2 of the 3 at random, a draw the resumed run must repeat.
    config = {"sampling": {"rays_per_object": 512, "keyframes_per_step": 4}, "keyframes": {"object_interval": 3},
              # no end-of-stream steps: the mapper's resume test covers them
              "optim": {"steps_per_frame": 2, "grid_lr": 0.02, "mlp_lr": 0.002, "finish_min_steps": 0},
              "background": {"enabled": False},
              "checkpoint": {"every_n_frames": 4}, "meshing": {"voxel_size_m": 0.01},
              "priors": {"library": str(mesh_library), "mode": "gt", "synthesis_views": 3}}
    frames = 9
    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    reconstruct(smoke_scene / "seq1", straight, config=load_config(config), frames=frames, progress=False,
                log=lambda m: None)
    original_step = mapper_module.Mapper.step

    def dying_step(self, frame):
        if self.frames_seen == 6:
            raise KeyboardInterrupt("simulated kill")
        return original_step(self, frame)

    monkeypatch.setattr(mapper_module.Mapper, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        reconstruct(smoke_scene / "seq1", interrupted, config=load_config(config), frames=frames, progress=False,
                    log=lambda m: None)
    monkeypatch.setattr(mapper_module.Mapper, "step", original_step)
    reconstruct(smoke_scene / "seq1", interrupted, config=load_config(config), frames=frames, resume=True,
                progress=False, log=lambda m: None)
    want, want_header = checkpoint.load(straight / "checkpoint.npz")
    got, got_header = checkpoint.load(interrupted / "checkpoint.npz")
    # Same bound and reason as the mapper's resume test (float atomics reorder sums).
    classes = sorted(key for key in want if key.startswith("objects"))  # every size class's models
    assert classes == sorted(key for key in got if key.startswith("objects"))
    for key in classes:
        for group in ("grid_shape", "grid_color"):
            difference = np.abs(want[key][group].astype(np.float64) - got[key][group])
            assert difference.mean() < 2e-3, (key, group, difference.mean())
        for group in ("mlp_geometry", "mlp_color", "frozen"):  # frozen MLPs stay the entries' bit for bit
            np.testing.assert_array_equal(want[key][group], got[key][group])
    assert want_header["mapper"]["keyframes"]["synthetic"]  # the objects have synthetic keyframes to restore
    assert want_header["mapper"]["keyframes"]["synthetic"] == got_header["mapper"]["keyframes"]["synthetic"]
    assert json.loads((straight / "priors.json").read_text()).keys() == \
        json.loads((interrupted / "priors.json").read_text()).keys()
    assert [r["prior_entry"] for r in want_header["mapper"]["records"]] == \
        [r["prior_entry"] for r in got_header["mapper"]["records"]]
