"""The distribution: one import root whose public names import and are documented, a wheel
that installs and runs on its own, and a codebase mypy finds clean."""

from __future__ import annotations

import importlib
import inspect
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

import omniwheel

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("plant", "planner", "mpc", "bridge")


def test_every_public_name_imports_and_is_documented():
    api = (ROOT / "docs" / "api.md").read_text()
    for name in omniwheel.__all__:
        if name == "__version__":
            continue
        value = getattr(omniwheel, name)  # loads on first use
        assert value is getattr(importlib.import_module(omniwheel._EXPORTS[name]), name)
        doc = inspect.getdoc(value)
        assert doc and len(doc) > 20, f"omniwheel.{name} has no docstring"
        assert f"`{name}`" in api, f"omniwheel.{name} is missing from docs/api.md"
    assert set(omniwheel.__all__) <= set(dir(omniwheel))  # the lazy names are listed too
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        omniwheel.nope  # noqa: B018


def test_import_omniwheel_stays_cheap():
    # the names load on first use: importing the root (and --version) loads no solver
    code = "import sys, omniwheel; print(sorted(m for m in ('casadi', 'zenoh', 'numpy') " \
           "if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.slow
def test_the_built_wheel_installs_and_runs(tmp_path):
    """``pip wheel`` the project, install it (no editable finder, no source tree on the path)
    into a fresh venv that borrows only the third-party packages, and run the command."""
    source = tmp_path / "src"  # a build writes build/ and *.egg-info: not into the checkout
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "*.egg-info", "__pycache__", ".hypothesis", ".mypy_cache",
        "results", ".pytest_cache"))
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                    "-q", "-w", str(wheels), str(source)], check=True, timeout=300,
                   capture_output=True)
    (wheel,) = wheels.glob("omniwheel-*.whl")
    env_dir = tmp_path / "fresh"
    venv.EnvBuilder(with_pip=False).create(env_dir)  # this pip installs into it: --python
    py = env_dir / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q",
                    "--no-deps", "--no-index", str(wheel)], check=True, timeout=300,
                   capture_output=True)
    # no install: from the clone's root the import root is a folder with the four packages
    spec = subprocess.run([str(py), "-c", "import importlib.util as u; "
                           "print(u.find_spec('omniwheel.planner').origin)"],
                          capture_output=True, text=True, cwd=ROOT, check=True)
    assert spec.stdout.strip() == str(ROOT / "omniwheel" / "planner" / "__init__.py")
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], capture_output=True, text=True, check=True
                          ).stdout.strip()
    # the third-party packages of this venv, after the wheel's own (no .pth of ours is read)
    (Path(site) / "_borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    installed = Path(site) / "omniwheel"
    assert (installed / "py.typed").is_file()
    assert (installed / "plant" / "robots" / "kilin2017.toml").is_file()
    assert not any((Path(site) / f).exists() for f in FOLDERS)  # no top-level plant, mpc...
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cli = env_dir / "bin" / "omniwheel"

    def run(*args):
        return subprocess.run([str(cli), *args], capture_output=True, text=True, timeout=300,
                              cwd=tmp_path, env=env)

    version = run("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"omniwheel {omniwheel.__version__}"
    where = subprocess.run([str(py), "-c", "import omniwheel.plant.model as m; print(m.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, env=env, check=True)
    assert where.stdout.strip().startswith(site)  # the wheel's copy, not this checkout
    show = run("robot", "show", "--json")
    assert show.returncode == 0, show.stderr
    assert '"wheels": 4' in show.stdout
    plan = run("plan", '{"task": {"type": "pose", "goal": [0.5, 0.2, 0.3]}}', "--json")
    assert plan.returncode == 0, plan.stderr
    assert '"status": "optimal"' in plan.stdout
    # installed (not editable) and run from the clone's root: the checkout's import root is
    # first on the path and is whole, so nothing is shadowed half-way
    root_run = subprocess.run([str(py), "-c", "import omniwheel; print(omniwheel.Planner, "
                               "omniwheel.Mpc)"], capture_output=True, text=True, cwd=ROOT,
                              env=env, timeout=120)
    assert root_run.returncode == 0, root_run.stderr


@pytest.mark.slow
def test_mypy_finds_the_package_clean_on_the_checkout(tmp_path):
    """mypy run on the checkout as it is (``omniwheel/`` links to the four folders): no
    symlink tree, no install hook, every module of the package checked."""
    cache = Path(os.environ.get("OMNIWHEEL_CACHE", tmp_path)) / "mypy"
    out = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(cache),
                          "-p", "omniwheel"], capture_output=True, text=True, cwd=ROOT,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-4000:]
    assert "Success: no issues found" in out.stdout
    checked = int(out.stdout.split("in ")[1].split()[0])
    modules = sum(1 for folder in FOLDERS for _ in (ROOT / folder).rglob("*.py"))
    assert checked >= modules, (checked, modules)  # the links were followed


def test_the_import_root_links_the_four_folders():
    """``omniwheel.X`` is a folder on disk for every tool: a link to the design's folder."""
    for name in FOLDERS:
        link = ROOT / "omniwheel" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve(), name


def test_every_error_of_the_package_derives_from_one_base():
    """Each exception class defined anywhere in the package derives from OmniwheelError (one
    ``except`` catches them all), and the ones for bad input stay ValueErrors."""
    import pkgutil

    from omniwheel.plant.errors import OmniwheelError

    found = {}
    for info in pkgutil.walk_packages(omniwheel.__path__, "omniwheel."):
        if info.name.endswith("__main__"):  # runs the command line
            continue
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if (inspect.isclass(value) and issubclass(value, BaseException)
                    and value.__module__ == info.name):
                found[f"{info.name}.{name}"] = value
    assert len(found) >= 10, sorted(found)  # the walk did reach the four folders
    strays = sorted(name for name, cls in found.items() if not issubclass(cls, OmniwheelError))
    assert strays == []
    from omniwheel.plant.robot import RobotFileError
    from omniwheel.planner.messages import MessageError

    assert issubclass(RobotFileError, ValueError) and issubclass(MessageError, ValueError)
