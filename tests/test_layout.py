"""The code's layout stays as issue 19 left it: one home per idea, no cycles, private names private."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Source folders and the package each one is installed as.
PACKAGES = {"controlagent": "controlagent", "controleval": "controleval", "finetune": "controlagent.finetune"}
MAX_LINES = 600


def modules() -> dict[str, Path]:
    """Every module of the three packages by its import name."""
    out = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package, *parts])] = path
    return out


MODULES = modules()


def imports(tree: ast.Module) -> list[tuple[ast.ImportFrom | ast.Import, str, str | None]]:
    """(node, module, name) of every import, at any depth, except those under ``if TYPE_CHECKING``."""
    out: list[tuple[ast.ImportFrom | ast.Import, str, str | None]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.extend((node, node.module, a.name) for a in node.names)
        elif isinstance(node, ast.Import):
            out.extend((node, a.name, None) for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def target(module: str, name: str | None) -> str | None:
    """The project module an import reaches (a submodule named in ``from`` first), if any."""
    if name is not None and f"{module}.{name}" in MODULES:
        return f"{module}.{name}"
    return module if module in MODULES else None


def graph() -> dict[str, set[str]]:
    """Which project modules each module imports (function-level imports included)."""
    return {m: {t for _, mod, name in imports(ast.parse(p.read_text("utf-8")))
                if (t := target(mod, name)) is not None and t != m}
            for m, p in MODULES.items()}


def test_no_module_imports_another_modules_private_name() -> None:
    found = [f"{p.relative_to(ROOT)}:{node.lineno} {mod}.{name}"
             for m, p in MODULES.items() for node, mod, name in imports(ast.parse(p.read_text("utf-8")))
             if name and name.startswith("_") and not name.startswith("__") and target(mod, None) not in (None, m)]
    assert found == []


def test_the_import_graph_has_no_cycle() -> None:
    edges = graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles: list[list[str]] = []

    def walk(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                walk(nxt, [*path, nxt])
        state[node] = 2

    for m in sorted(edges):
        if m not in state:
            walk(m, [m])
    assert cycles == []


def test_protocol_names_are_written_only_in_protocols_py() -> None:
    """``"paper"`` and ``"assisted"`` as values live in controlagent/protocols.py (prose may name them)."""
    home = ROOT / "controlagent" / "protocols.py"
    found = [f"{p.relative_to(ROOT)}:{node.lineno}" for p in MODULES.values() if p != home
             for node in ast.walk(ast.parse(p.read_text("utf-8")))
             if isinstance(node, ast.Constant) and node.value in ("paper", "assisted")]
    assert found == []


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_is_over_the_line_limit(name: str) -> None:
    lines = len(MODULES[name].read_text("utf-8").splitlines())
    assert lines <= MAX_LINES, f"{MODULES[name].relative_to(ROOT)} has {lines} lines; split it by job"


def test_the_top_of_controlagent_holds_at_most_15_modules() -> None:
    """Every module past the library API lives in the folder of its layer (docs/layout.md)."""
    top = sorted(p.name for p in (ROOT / "controlagent").glob("*.py"))
    assert len(top) <= 15, top
