"""The package's import graph: no cycle between modules of lerobot_oci, nor between its sub-packages, lazy
(in-function) imports included; the env's LeRobot registration imports the simulator, never the other way round;
and loading the `tiny` backend, as a rollout does, imports neither its trainer nor the simulator."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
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


def _unit(module: str) -> str:
    """The sub-package (or top-level module) a module belongs to: lerobot_oci.mllm.tiny.model -> lerobot_oci.mllm."""
    return ".".join(module.split(".")[:2])


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The module graph folded onto sub-packages; the root package is left out (it registers everything)."""
    folded: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if module == "lerobot_oci":
            continue
        folded.setdefault(_unit(module), set()).update(
            _unit(t) for t in targets if _unit(t) not in (_unit(module), "lerobot_oci")
        )
    return folded


def test_no_sub_package_of_lerobot_oci_imports_itself_through_others():
    graph = package_graph(_parents_excluded(import_graph()))
    assert "lerobot_oci.data" in graph["lerobot_oci.benchmark"], "the graph was folded"
    assert find_cycle(package_graph({"lerobot_oci.a.x": {"lerobot_oci.b.y"}, "lerobot_oci.b.y": {"lerobot_oci.a.z"}}))
    assert find_cycle(graph) is None


ROLLOUT_MUST_NOT_IMPORT = (
    "lerobot_oci.mllm.tiny.training",
    "lerobot_oci.mllm.tuning_data",
    "lerobot_oci.data",
    "lerobot_oci.envs.kitchen.env",
    "mujoco",
)


def test_loading_the_tiny_backend_imports_neither_its_trainer_nor_the_simulator():
    """What a rollout imports, measured in a fresh interpreter (the package's own registrations included)."""
    probe = (
        "import json, sys; from lerobot_oci.mllm.tiny.backend import TinyBackend; "
        f"print(json.dumps([m for m in {ROLLOUT_MUST_NOT_IMPORT!r} if m in sys.modules])); "
        "print('lerobot_oci.envs.kitchen.config' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    imported, registered = result.stdout.strip().splitlines()[-2:]
    assert json.loads(imported) == []
    assert registered == "True", "the package still registers the kitchen env"
