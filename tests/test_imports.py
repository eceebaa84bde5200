"""The import graph of cosim, cosim.training and cosim.export (read from the sources with ast,
function-level imports included, ``if TYPE_CHECKING:`` blocks excluded) has no cycle, and the
public API of ``cosim`` resolves lazily: ``import cosim`` loads neither numpy nor torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"cosim": ROOT / "cosim", "cosim.training": ROOT / "training",
            "cosim.export": ROOT / "export"}


def _modules() -> dict[str, Path]:
    out = {}
    for package, folder in PACKAGES.items():
        for f in sorted(folder.rglob("*.py")):
            parts = (package, *f.relative_to(folder).with_suffix("").parts)
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, modules: dict[str, Path]) -> set[str]:
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
            # ``from cosim.export import network`` imports the module cosim.export.network
            found.update(f"{node.module}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in found if m in modules}


def import_graph() -> dict[str, list[str]]:
    """module -> the project modules it imports (anywhere in its source), sorted."""
    modules = _modules()
    return {name: sorted(_imports(ast.parse(path.read_text()), modules) - {name})
            for name, path in modules.items()}


def find_cycle(graph: dict[str, list[str]]) -> list[str] | None:
    """A cycle [a, b, ..., a] of ``graph``, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(v: str) -> list[str] | None:
        state[v] = 1
        stack.append(v)
        for w in graph[v]:
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state:
                found = dfs(w)
                if found:
                    return found
        stack.pop()
        state[v] = 2
        return None

    for v in graph:
        if v not in state:
            found = dfs(v)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": ["b"], "b": ["c"], "c": ["a"]}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": ["b", "c"], "b": ["c"], "c": []}) is None


def test_the_walker_sees_function_level_imports_and_skips_type_checking():
    modules = {"cosim.x": Path(), "cosim.y": Path(), "cosim.z": Path()}
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import cosim.z\n"
                     "def f():\n    from cosim.y import thing\n")
    assert _imports(tree, modules) == {"cosim.y"}


def test_the_import_graph_is_acyclic():
    graph = import_graph()
    assert {"cosim.pipeline", "cosim.training.imitator", "cosim.export.network"} <= set(graph)
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


PUBLIC = ["run_pipeline", "load_scenario", "check_scenario", "CoSimSession", "read_model",
          "simulate_me", "read_network_metadata", "run_closed_loop", "validate_closed_loop",
          "compute_metrics", "write_report", "run_sweep", "read_run", "CosimError",
          "ScenarioError", "__version__"]


def test_import_cosim_is_light_and_every_public_name_resolves():
    code = ("import sys\nimport cosim\n"
            "heavy = [m for m in ('numpy', 'torch', 'fmpy', 'onnxruntime', 'onnx') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "names = sorted(set(cosim.__all__))\n"
            "assert names == sorted(cosim.__all__), 'repeated names'\n"
            f"assert set({PUBLIC!r}) <= set(names), set({PUBLIC!r}) - set(names)\n"
            "for n in names:\n"
            "    assert getattr(cosim, n) is not None, n\n"
            "assert 'torch' not in sys.modules\n"
            "print(len(names))\n")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert int(out.stdout) == len(__import__("cosim").__all__)


def test_an_unknown_attribute_is_an_attribute_error():
    import cosim

    with pytest.raises(AttributeError, match="no_such_name"):
        cosim.no_such_name  # noqa: B018
    assert "run_pipeline" in dir(cosim)


if __name__ == "__main__":
    for module, deps in import_graph().items():
        print(f"{module}: {', '.join(d.removeprefix('cosim.') for d in deps) or '-'}")
