"""The math core knows nothing of transport (only bridge/ may import zenoh), and everything
imports through the one root, ``omniwheel``."""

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
            names |= {_root(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(_root(node.module))
    return names


def _root(module: str) -> str:
    """``zenoh.ext`` -> ``zenoh``; ``omniwheel.bridge.transport.net`` -> ``omniwheel.bridge``."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "omniwheel" else parts[0]


FOLDERS = ["plant", "planner", "mpc", "bridge"]
SOURCES = sorted(p for d in [*FOLDERS, "omniwheel", "tests", "benchmarks"]
                 for p in (ROOT / d).rglob("*.py")
                 if not any(part.startswith(".") for part in p.relative_to(ROOT).parts))
# (hidden folders hold other projects' code: the benchmark peers' venvs, benchmarks/.peers)


@pytest.mark.parametrize("package", ["plant", "planner", "mpc"])
def test_core_packages_never_import_zenoh_or_bridge(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no sources found in {package}/"
    for path in files:
        bad = _imports(path) & {"zenoh", "omniwheel.bridge"}
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_nothing_imports_a_folder_as_a_top_level_package():
    # ``plant`` or ``mpc`` imported bare would load a second copy of a module beside
    # ``omniwheel.plant`` (two Robot classes) and clash with the PyPI packages of those names.
    assert SOURCES
    for path in SOURCES:
        bad = _imports(path) & set(FOLDERS)
        assert not bad, f"{path.relative_to(ROOT)} imports {bad} (use omniwheel.{next(iter(bad))})"


def test_the_checks_would_catch_an_import(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("def f():\n    import zenoh.ext\n    from omniwheel.bridge.transport.net import Keys\n"
                 "    from plant.robot import Robot\n")
    assert {"zenoh", "omniwheel.bridge", "plant"} <= _imports(p)


def test_nothing_below_the_cli_sees_the_command_line():
    """Configuration once, at the edge (issue 21): only ``bridge/cli`` imports argparse or
    takes an ``args`` namespace; everything else takes typed configs (``bridge.transport.config``)."""
    offenders = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "cli" in path.relative_to(ROOT).parts:
                continue
            tree = ast.parse(path.read_text(), filename=str(path))
            if "argparse" in _imports(path):
                offenders.append(f"{path.relative_to(ROOT)} imports argparse")
            for node in ast.walk(tree):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    names = [a.arg for a in node.args.args + node.args.kwonlyargs]
                    if "args" in names:
                        offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} "
                                         f"{node.name}(args)")
    assert not offenders, offenders


MAX_FUNCTION_LINES = 80


def _definitions():
    """(path, qualified name, node, public) of every function and class of the package."""
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(), filename=str(path))

            def visit(node, prefix, public):
                for ch in ast.iter_child_nodes(node):
                    if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                        name = prefix + ch.name
                        shown = public and not ch.name.startswith("_")
                        yield path.relative_to(ROOT), name, ch, shown
                        if isinstance(ch, ast.ClassDef):
                            yield from visit(ch, name + ".", shown)

            yield from visit(tree, "", True)


def test_no_function_is_longer_than_80_lines():
    long = [f"{path}:{node.lineno} {name} ({node.end_lineno - node.lineno + 1} lines)"
            for path, name, node, _ in _definitions()
            if not isinstance(node, ast.ClassDef)
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, long


def test_every_public_name_has_a_docstring():
    missing = [f"{path}:{node.lineno} {name}" for path, name, node, public in _definitions()
               if public and ast.get_docstring(node) is None]
    assert not missing, missing
