"""The import graph of gvio.app and gvio.estimator has no cycles (function-level imports
included), and the estimator never imports the app."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _graph() -> dict[str, set[str]]:
    mods: dict[str, Path] = {}
    for pkg in ("app", "estimator"):
        for p in (ROOT / pkg).rglob("*.py"):
            rel = p.relative_to(ROOT).with_suffix("")
            mods["gvio." + ".".join(rel.parts).removesuffix(".__init__")] = p
    graph: dict[str, set[str]] = {}
    for name, p in mods.items():
        deps: set[str] = set()
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.ImportFrom) and n.level == 0 and (n.module or "").startswith("gvio."):
                for a in n.names:
                    full = f"{n.module}.{a.name}"
                    deps.add(full if full in mods else n.module)
            elif isinstance(n, ast.Import):
                deps |= {a.name for a in n.names if a.name.startswith("gvio.")}
        graph[name] = {d for d in deps if d in mods and d != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(u: str) -> None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                found.append(stack[stack.index(v) :] + [v])
            elif not state.get(v):
                visit(v)
        state[u] = 2
        stack.pop()

    for m in sorted(graph):
        if not state.get(m):
            visit(m)
    return found


def test_no_import_cycles_and_estimator_does_not_import_app():
    g = _graph()
    assert len(g) > 30 and "gvio.app.importer" in g and "gvio.estimator.run" in g
    assert not _cycles(g), _cycles(g)
    assert not [(m, d) for m, ds in g.items() if m.startswith("gvio.estimator") for d in ds if d.startswith("gvio.app")]


def test_cycle_check_can_fail():
    assert _cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"]]
