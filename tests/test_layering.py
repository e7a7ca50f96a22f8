"""The packages' import graph keeps the layering of docs/architecture.md.

    tools -> engine.cli -> engine.benchmarks -> engine core -> kernels
    (scenes: below tools, engine.cli and benchmarks only; kernels.common: numpy only, importable by all)

Read from the source with `ast` (every import statement, function-local ones included), so the
test needs no import of the packages. Rules:

* each layer imports only the layers `ALLOWED` lists;
* `kernels.reference` (the float64 twins) is imported by tests only;
* engine.evaluation reads run folders and ground truth: it imports nothing of the methods side;
* no import cycle between modules, nor between engine subpackages;
* engine and kernels do not shell out to tools/ (a path component "tools").

`KNOWN_VIOLATIONS` lists what breaks these rules today in files other helpers of issue 11 are
rewriting; the test fails on any violation not listed, and on a listed one that is gone (so the
list only shrinks).
"""
import ast
import collections
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("engine", "kernels", "scenes", "tools")

ALLOWED = {
    "tools": {"tools", "cli", "benchmarks", "engine", "kernels", "scenes"},
    "cli": {"cli", "benchmarks", "engine", "kernels", "scenes"},
    "benchmarks": {"benchmarks", "engine", "kernels", "scenes"},
    "engine": {"engine", "kernels"},
    "kernels": {"kernels"},
    "reference": {"reference", "kernels"},
    # scenes may use the dependency-free conventions module at the bottom of the stack.
    "scenes": {"scenes", "kernels"},
}
"""Layer -> layers its modules may import."""

EVALUATION_MUST_NOT_IMPORT = ("engine.mapper", "engine.run", "engine.training", "engine.methods",
                              "engine.baselines", "engine.priors", "engine.benchmarks", "engine.cli")

KNOWN_VIOLATIONS: set[tuple[str, str]] = set()


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _resolve(name: str, modules) -> str | None:
    """The module of ours that `name` (a module or a name inside one) denotes, or None (third party)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> tuple[dict[str, set[str]], set[tuple[str, str]]]:
    """(module -> modules of ours it imports, (module, "tools") for every path component "tools")."""
    modules = _modules()
    graph, tool_paths = collections.defaultdict(set), set()
    for module, path in modules.items():
        graph[module]
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{anchor}.{base}" if base else anchor
                for alias in node.names:
                    # `from package import submodule` imports the submodule; anything else the module.
                    targets.append(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
            elif isinstance(node, ast.Constant) and node.value == "tools" and not module.startswith("tools"):
                tool_paths.add((module, "tools"))
            for target in targets:
                resolved = _resolve(target, modules)
                if resolved is not None and resolved != module:
                    graph[module].add(resolved)
    return graph, tool_paths


def layer(module: str) -> str:
    if module.startswith("kernels.reference"):
        return "reference"
    if module.startswith("engine.benchmarks"):
        return "benchmarks"
    if module.startswith("engine.cli"):
        return "cli"
    return module.split(".")[0]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index, low, on_stack, stack, components, counter = {}, {}, set(), [], [], [0]
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter[0]
                    counter[0] += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(sorted(component))
    return components


def _subpackage(module: str) -> str | None:
    """engine.<subpackage> of an engine module (None for the engine core's top-level modules)."""
    parts = module.split(".")
    if parts[0] != "engine" or len(parts) < 2:
        return None
    return f"engine.{parts[1]}" if (ROOT / "engine" / parts[1]).is_dir() else None


def violations() -> set:
    graph, tool_paths = import_graph()
    found = set(tool_paths)
    for module, imported in graph.items():
        for target in imported:
            if layer(target) not in ALLOWED[layer(module)]:
                found.add((module, target))
            if module.startswith("engine.evaluation") and target.startswith(EVALUATION_MUST_NOT_IMPORT):
                found.add((module, target))
    found |= {"cycle: " + " ".join(component) for component in _cycles(graph)}
    packages = collections.defaultdict(set)
    for module, imported in graph.items():
        source = _subpackage(module)
        for target in imported:
            destination = _subpackage(target)
            if source and destination and source != destination:
                packages[source].add(destination)
    found |= {"subpackage cycle: " + " ".join(component) for component in _cycles(packages)}
    return found


def test_imports_follow_the_layering():
    new = violations() - KNOWN_VIOLATIONS
    assert not new, "imports against docs/architecture.md's layering:\n" + "\n".join(map(str, sorted(new, key=str)))


def test_known_violations_are_still_real():
    gone = KNOWN_VIOLATIONS - violations()
    assert not gone, "fixed, so remove from KNOWN_VIOLATIONS:\n" + "\n".join(map(str, sorted(gone, key=str)))


def test_the_checker_sees_function_local_and_relative_imports(tmp_path, monkeypatch):
    """A forbidden import inside a function, and a relative import, are edges of the graph."""
    for folder in ("engine/evaluation", "engine/sub", "kernels", "scenes", "tools"):
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "__init__.py").write_text("")
    (tmp_path / "engine" / "run.py").write_text("")
    (tmp_path / "engine" / "evaluation" / "score.py").write_text("def f():\n    from engine.run import x\n")
    (tmp_path / "engine" / "sub" / "a.py").write_text("from . import b\n")
    (tmp_path / "engine" / "sub" / "b.py").write_text("from engine.sub.a import y\n")
    (tmp_path / "kernels" / "k.py").write_text("import engine.run\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    found = violations()
    assert ("engine.evaluation.score", "engine.run") in found
    assert ("kernels.k", "engine.run") in found
    assert "cycle: engine.sub.a engine.sub.b" in found


def test_kernels_common_needs_only_numpy():
    """The conventions module sits below every layer: numpy and the standard library only."""
    graph, _ = import_graph()
    for path in sorted((ROOT / "kernels" / "common").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            for name in names:
                top = name.split(".")[0]
                assert top in {"numpy", "__future__"} | set(sys.stdlib_module_names) or \
                    name.startswith("kernels.common"), f"{path.name} imports {name}"
    assert all(target.startswith("kernels.common") for module, targets in graph.items()
               if module.startswith("kernels.common") for target in targets)


def test_engine_core_imports_neither_benchmarks_nor_command_lines_nor_mujoco():
    graph, _ = import_graph()
    offenders = sorted((module, target) for module, targets in graph.items()
                       if layer(module) == "engine" for target in targets if layer(target) in ("benchmarks", "cli"))
    assert offenders == []
    for module, path in _modules().items():
        if layer(module) != "engine":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(name.split(".")[0] == "mujoco" for name in names), f"{module} imports mujoco"
