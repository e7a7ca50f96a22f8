"""tools/*.py: thin wrappers over package mains, each also a console script of setup.py, all answering --help."""
import ast
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes

ROOT = Path(__file__).resolve().parents[1]
TOOLS = {"generate_scene": "priormap-generate", "reconstruct": "priormap-reconstruct",
         "evaluate": "priormap-evaluate", "build_library": "priormap-build-library",
         "benchmark": "priormap-benchmark", "run_batch": "priormap-run-batch"}
"""tools/<name>.py -> its console script."""


def console_scripts() -> dict[str, str]:
    """name -> 'module:function' of the console scripts declared in setup.py."""
    for node in ast.walk(ast.parse((ROOT / "setup.py").read_text())):
        if isinstance(node, ast.keyword) and node.arg == "entry_points":
            lines = ast.literal_eval(node.value)["console_scripts"]
            return dict((part.strip() for part in line.split("=")) for line in lines)
    raise AssertionError("setup.py declares no entry_points")


def test_every_tool_has_a_console_script_that_resolves_to_the_main_it_wraps():
    scripts = console_scripts()
    assert sorted(scripts) == sorted(TOOLS.values())
    assert sorted(path.stem for path in (ROOT / "tools").glob("*.py")) == sorted(TOOLS)
    for tool, script in TOOLS.items():
        module_name, function = scripts[script].split(":")
        main = getattr(importlib.import_module(module_name), function)
        assert callable(main)
        source = (ROOT / "tools" / f"{tool}.py").read_text()
        assert f"from {module_name} import {function}\n" in source, tool
        try:
            code = main(["--help"])
        except SystemExit as exit:
            code = exit.code
        assert code in (0, None), f"{script} --help exited with {code}"


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_tool_help_exits_zero_from_any_folder(tool, tmp_path):
    # PYTHONPATH stands in for the editable install of the README's set-up (this checkout, not another)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    completed = subprocess.run([sys.executable, str(ROOT / "tools" / f"{tool}.py"), "--help"], cwd=tmp_path,
                               env=env, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr
    assert ("usage:" in completed.stdout) if tool != "benchmark" else ("subcommands:" in completed.stdout)


def test_no_module_edits_sys_path():
    offenders = [str(path.relative_to(ROOT)) for folder in ("engine", "kernels", "scenes", "tools")
                 for path in (ROOT / folder).rglob("*.py") if "sys.path" in path.read_text()]
    assert offenders == []
