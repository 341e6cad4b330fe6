"""The estimator is a pure library: no app, viser, fastapi, mcap, sockets, threads or file I/O."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ESTIMATOR = Path(__file__).resolve().parent.parent / "estimator"
FORBIDDEN_MODULES = {
    "gvio.app",
    "viser",
    "fastapi",
    "mcap",
    "mcap_ros2",
    "uvicorn",
    "socket",
    "threading",
    "rosbags",
    "starlette",
}
FORBIDDEN_CALLS = {"open", "print", "exit", "quit"}


def _modules() -> list[Path]:
    return sorted(ESTIMATOR.rglob("*.py"))


def test_estimator_has_modules():
    assert len(_modules()) >= 3


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ESTIMATOR)))
def test_no_forbidden_imports_or_calls(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    bad: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] if node.level == 0 else []
        else:
            names = []
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
                bad.append(f"line {node.lineno}: call to {node.func.id}()")
        for n in names:
            if n.split(".")[0] in FORBIDDEN_MODULES or ".".join(n.split(".")[:2]) in FORBIDDEN_MODULES:
                bad.append(f"line {node.lineno}: imports {n}")
    assert not bad, f"{path}: " + "; ".join(bad)


def test_checker_catches_a_forbidden_import(tmp_path):
    """The check itself can fail: a module importing viser is reported."""
    src = "import numpy\nfrom viser import ViserServer\n"
    tree = ast.parse(src)
    hits = [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.ImportFrom) and (n.module or "").split(".")[0] in FORBIDDEN_MODULES
    ]
    assert len(hits) == 1
