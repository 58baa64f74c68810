"""The math core knows nothing of transport: only bridge/ may import zenoh."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", ["plant", "planner", "mpc"])
def test_core_packages_never_import_zenoh_or_bridge(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no sources found in {package}/"
    for path in files:
        bad = _imports(path) & {"zenoh", "bridge"}
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_check_would_catch_an_import(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("def f():\n    import zenoh.ext\n")
    assert "zenoh" in _imports(p)
