import os
import sys
from pathlib import Path

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

SMOKE_WIDTH, SMOKE_HEIGHT = 320, 240
SMOKE_FRAMES = 40


@pytest.fixture(scope="session")
def smoke_scene(tmp_path_factory) -> Path:
    """The smoke preset (3 objects) rendered once per test session: 320x240, 40 frames, seed 0.

    Returns the scene folder; its sequences are `<scene>/seq0` and a second trajectory of the
    same arrangement, `<scene>/seq1` (object priors are reused on it).
    """
    from engine.file_lock import exclusive
    from scenes.generator import generate_scene

    root = shared_temp(tmp_path_factory) / "smoke_scene"
    with exclusive(root.parent / "smoke_scene.lock", wait_s=900, what="the tests' shared smoke scene"):
        if not (root / "seq1" / "scene.json").exists():
            generate_scene("smoke", root, frames=SMOKE_FRAMES, seed=0, width=SMOKE_WIDTH, height=SMOKE_HEIGHT,
                           sequences=2, progress=False)
    return root


def shared_temp(tmp_path_factory) -> Path:
    """A temporary folder of this test run that every xdist worker sees (the session's own without
    xdist), for read-only inputs generated once per run."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


_DTYPE_GROUPED_MODULES = {"test_taichi_backward.py": "f64", "test_taichi_forward.py": "f64",
                          "test_taichi_render.py": "f64", "test_taichi_fit.py": "f32",
                          "test_taichi_build.py": "f64"}
"""Modules whose tests build the kernel sets of the paper's spec (neural_field_cases.SPEC), with
the dtype of their tests that do not take one as a parameter."""


GROUP_SECONDS = {
    "tests/engine/test_batch.py": 150, "tests/engine/test_priors.py": 150, "tests/engine/test_mapper.py": 110,
    "paper-spec-f64": 80, "tests/engine/test_parallel_build.py": 60, "tests/engine/test_ablation_growth.py": 60,
    "paper-spec-f32": 57, "mapper-converged-mug": 50, "mapper-mlp-background": 50, "tests/scenes/test_layout.py": 43,
    "mapper-size-class-resume": 43, "tests/engine/test_library_build_tool.py": 40,
    "tests/scenes/test_generator.py": 33, "tests/engine/test_library_registration.py": 31,
    "tests/kernels/test_taichi_frequency.py": 30,
}
"""Cold wall time (s) of the longest test groups, measured on the 2-core CI machine (see
docs/development.md, Test suite timings). Groups start longest first (`make test` passes
--no-loadscope-reorder so the collection order is the start order); unlisted groups follow in
collection order."""


def test_group(item) -> str:
    """The xdist group of a test: its own `xdist_group` marker if it has one, else the paper-spec
    kernel set of its dtype for the modules that build it, else its module."""
    marker = item.get_closest_marker("xdist_group")
    if marker is not None:
        return str(marker.args[0] if marker.args else marker.kwargs.get("name", "default"))
    module = item.path.name
    if module in _DTYPE_GROUPED_MODULES:
        params = getattr(item, "callspec", None)
        dtype = params.params.get("dtype") if params is not None else None
        return f"paper-spec-{dtype if dtype is not None else _DTYPE_GROUPED_MODULES[module]}"
    return str(item.path.relative_to(item.config.rootpath))


def pytest_collection_modifyitems(config, items):
    """Under `pytest -n N --dist loadgroup` (make test), one worker runs every test of a group.

    Compiling kernels is much of the suite's time and each worker compiles for itself, so tests
    that share compiles must share a worker: the paper-spec kernel modules by dtype (the f32 and
    the f64 sets each compile once), every other module as a whole (module fixtures run once)
    unless its tests name their own group (a module's long end-to-end tests, spread over the
    workers). The longest groups are collected first, so that no long group starts last.
    """
    groups = {}
    for item in items:
        groups[item.nodeid] = group = test_group(item)
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(group))
    order = {item.nodeid: index for index, item in enumerate(items)}
    items.sort(key=lambda item: (-GROUP_SECONDS.get(groups[item.nodeid], 0.0), order[item.nodeid]))
    _GROUP_OF.update(groups)


_GROUP_OF: dict[str, str] = {}
_GROUP_TIMES: dict[str, float] = {}


def pytest_runtest_logreport(report):
    if os.environ.get("PRIORMAP_TEST_GROUP_TIMES") and report.nodeid in _GROUP_OF:
        group = _GROUP_OF[report.nodeid]
        _GROUP_TIMES[group] = _GROUP_TIMES.get(group, 0.0) + report.duration


def pytest_sessionfinish(session):
    """With $PRIORMAP_TEST_GROUP_TIMES = a folder, each test process writes the seconds its groups
    took there (<worker>.json): the figures GROUP_SECONDS is set from."""
    folder = os.environ.get("PRIORMAP_TEST_GROUP_TIMES")
    if folder and _GROUP_TIMES:
        import json

        Path(folder).mkdir(parents=True, exist_ok=True)
        name = os.environ.get("PYTEST_XDIST_WORKER", "main")
        (Path(folder) / f"{name}.json").write_text(json.dumps(_GROUP_TIMES, indent=1, sort_keys=True))
