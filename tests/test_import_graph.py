"""The package's import graph: no cycle between modules of lerobot_oci, lazy (in-function) imports included,
and the env's LeRobot registration imports the simulator, never the other way round."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_oci"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the lerobot_oci modules it imports anywhere in its body (a package's own `__init__` counts
    as the package; `from package import name` counts as the submodule when one of that name exists)."""
    modules = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names if alias.name in modules}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    base = ".".join([*package.split(".")[: len(package.split(".")) - node.level + 1], base]).strip(".")
                for alias in node.names:
                    submodule = f"{base}.{alias.name}"
                    targets.add(submodule if submodule in modules else base)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as a path that starts and ends at the same module, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return [*path[path.index(target) :], target]
            if target not in state and (cycle := visit(target, [*path, target])):
                return cycle
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start, [start])):
            return cycle
    return None


def _parents_excluded(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Importing a.b.c runs a/__init__ and a/b/__init__ first; a package __init__ that re-exports its own
    submodules is not a cycle of theirs, so edges from a module to the packages above it are dropped."""
    return {m: {t for t in targets if not m.startswith(f"{t}.")} for m, targets in graph.items()}


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_of_lerobot_oci_imports_itself_through_others():
    graph = _parents_excluded(import_graph())
    assert "lerobot_oci.envs.kitchen.config" in graph and graph["lerobot_oci.modeling_oci"], "the graph was read"
    assert find_cycle(graph) is None


def test_the_simulator_does_not_import_its_lerobot_registration():
    graph = import_graph()
    assert "lerobot_oci.envs.kitchen.env" in graph["lerobot_oci.envs.kitchen.config"]
    assert "lerobot_oci.envs.kitchen.config" not in graph["lerobot_oci.envs.kitchen.env"]
