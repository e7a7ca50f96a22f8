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


def pytest_collection_modifyitems(config, items):
    """Under `pytest -n N --dist loadgroup` (make test), one worker runs every test of a group.

    Compiling kernels is most of the suite's time and each worker compiles for itself, so tests
    that share compiles must share a worker: the paper-spec kernel modules by dtype (the f32 and
    the f64 sets each compile once), every other module as a whole (module fixtures run once).
    """
    for item in items:
        module = item.path.name
        group = str(item.path.relative_to(item.config.rootpath))
        if module in _DTYPE_GROUPED_MODULES:
            params = getattr(item, "callspec", None)
            dtype = params.params.get("dtype") if params is not None else None
            group = f"paper-spec-{dtype if dtype is not None else _DTYPE_GROUPED_MODULES[module]}"
        item.add_marker(pytest.mark.xdist_group(group))
