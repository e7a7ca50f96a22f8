"""Package layering, read from the import statements of every module (function-local ones included).

tools -> engine.cli -> engine.benchmarks (the one engine package that imports scenes) -> engine core
-> kernels; kernels.common (the conventions) imports nothing but numpy and the standard library, so
kernels, engine and scenes all may import it; scenes never imports engine; evaluation never runs the
mapper.
"""
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports_of(package: str) -> dict[str, set[str]]:
    """module name -> every module it imports (absolute names; relative imports resolved)."""
    result = {}
    for path in sorted((ROOT / package.replace(".", "/")).rglob("*.py")):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = module.split(".")[:len(module.split(".")) - node.level + (path.name == "__init__.py")]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module
                # `from package import module` imports package.module; other names only add harmless entries
                names |= {source} | {f"{source}.{alias.name}" for alias in node.names}
        result[module] = names
    return result


def offenders(package: str, forbidden, allowed_modules=()) -> list[str]:
    return sorted(f"{module} imports {name}" for module, names in imports_of(package).items()
                  if not module.startswith(tuple(allowed_modules))
                  for name in names if any(name == f or name.startswith(f + ".") for f in forbidden))


def test_kernels_common_needs_only_numpy():
    allowed = {"numpy", "__future__"} | set(sys.stdlib_module_names)
    imported = {name for names in imports_of("kernels.common").values() for name in names}
    assert {name for name in imported if name.split(".")[0] not in allowed and not name.startswith("kernels.common")} \
        == set()


def test_scenes_and_kernels_never_import_engine():
    assert offenders("scenes", ["engine"]) == []
    assert offenders("kernels", ["engine", "scenes"]) == []


def test_only_engine_benchmarks_imports_scenes():
    assert offenders("engine", ["scenes", "mujoco"], allowed_modules=["engine.benchmarks"]) == []


def test_engine_core_imports_neither_benchmarks_nor_command_lines():
    assert offenders("engine", ["engine.benchmarks", "engine.cli"],
                     allowed_modules=["engine.benchmarks", "engine.cli"]) == []


def test_benchmarks_do_not_import_command_lines_or_each_other_in_a_cycle():
    assert offenders("engine.benchmarks", ["engine.cli"]) == []
    graph = {module: {name for name in names if name.startswith("engine.benchmarks.")}
             for module, names in imports_of("engine.benchmarks").items()}
    for module, targets in graph.items():
        for target in targets:
            assert module not in graph.get(target, set()), f"{module} <-> {target}"


def test_evaluation_is_pure():
    assert offenders("engine.evaluation", ["engine.run", "engine.mapper", "engine.baselines", "engine.benchmarks",
                                           "engine.cli"]) == []
