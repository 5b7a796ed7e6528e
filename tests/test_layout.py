"""The import structure of docs/layout.md, read from the source: layers, no cycles, no imports
of project modules inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hdtsil", "tasks", "maze_generator", "evaluation")

LAYERS: tuple[tuple[str, ...], ...] = (
    ("hdtsil.embedding", "hdtsil.runtime", "hdtsil.state"),
    ("maze_generator", "hdtsil.buffer", "hdtsil.nets", "hdtsil.learn"),
    ("hdtsil.config",),
    ("hdtsil.collect",),
    ("tasks",),
    ("hdtsil.datasets",),
    ("hdtsil.agents",),
    ("hdtsil", "evaluation", "hdtsil.cli", "hdtsil.train"),
)
"""Bottom to top (docs/layout.md); a module belongs to the longest prefix listed. ``hdtsil``
itself is the public surface: it re-exports the agents."""


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def layer(module: str) -> int:
    best, level = "", -1
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > len(best):
                best, level = name, i
    assert level >= 0, f"{module} is in no layer of docs/layout.md"
    return level


def _target(node: ast.ImportFrom | ast.Import, module: str, alias: ast.alias) -> str | None:
    """The project module an import names (a submodule for ``from pkg import sub``)."""
    if isinstance(node, ast.Import):
        name = alias.name
    else:
        base = node.module or ""
        if node.level:
            pkg = module.split(".")
            is_pkg = MODULES[module].name == "__init__.py"
            pkg = pkg[: len(pkg) - node.level + (1 if is_pkg else 0)]
            base = ".".join([*pkg, base] if base else pkg)
        sub = f"{base}.{alias.name}"
        name = sub if sub in MODULES else base
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> tuple[set[str], list[tuple[int, str]]]:
    """(project modules imported at module level, (line, module) imported inside functions)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    top: set[str] = set()
    inner: list[tuple[int, str]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                for alias in child.names:
                    target = _target(child, module, alias)
                    if target is None or target == module:
                        continue
                    if in_function:
                        inner.append((child.lineno, target))
                    else:
                        top.add(target)
            else:
                fn = isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
                visit(child, in_function or fn)

    visit(tree, False)
    return top, inner


GRAPH = {m: _imports(m) for m in MODULES}


def test_every_module_has_a_layer():
    for module in MODULES:
        layer(module)


def test_no_import_runs_from_a_lower_layer_up():
    upward = [
        f"{m} (layer {layer(m)}) imports {t} (layer {layer(t)})"
        for m, (top, inner) in GRAPH.items()
        for t in top | {t for _, t in inner}
        if layer(t) > layer(m)
    ]
    assert not upward, "\n".join(upward)


def test_no_project_module_is_imported_inside_a_function():
    inner = [f"{MODULES[m].relative_to(ROOT)}:{line} imports {t}" for m, (_, imps) in
             GRAPH.items() for line, t in imps]  # fmt: skip
    assert not inner, "\n".join(inner)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` (module -> modules it imports) as a closed path, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def walk(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                return [*stack[stack.index(t) :], t]
            if t not in state and (cycle := walk(t)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := walk(m)):
            return cycle
    return None


def test_no_import_cycle():
    cycle = find_cycle({m: top for m, (top, _) in GRAPH.items()})
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_checker_finds_a_hand_made_cycle_and_reads_imports():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    # a relative import and a submodule named by ``from pkg import sub`` resolve to modules
    assert _target(ast.parse("from . import driver").body[0], "hdtsil.agents",
                   ast.alias("driver")) == "hdtsil.agents.driver"  # fmt: skip
    assert "hdtsil.embedding" in GRAPH["hdtsil.buffer.core"][0]
    assert layer("hdtsil.config.algos") < layer("tasks.registry") < layer("hdtsil.agents.flat")
