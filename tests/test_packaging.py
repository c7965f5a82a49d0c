"""Packaging: every package the source imports is declared (module-level imports as runtime
dependencies, optional ones as extras), the licence is an SPDX string, and the peers' C++
log lines stay out of the terminal."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

import dynmap

SRC = Path(dynmap.__file__).resolve().parent
PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _project() -> dict:
    return tomllib.loads(PYPROJECT.read_text())["project"]


def _names(requirements: list[str]) -> set[str]:
    return {re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0].lower().replace("_", "-")
            for r in requirements}


def _imports() -> dict[str, set[str]]:
    """Top-level package → ``{"module", "lazy"}``: imported at a module's top level, or
    only inside functions."""
    found: dict[str, set[str]] = {}
    for path in SRC.rglob("*.py"):
        tree = ast.parse(path.read_text())
        top = set()
        for node in tree.body:
            for sub in ast.walk(node) if isinstance(node, ast.If | ast.Try) else [node]:
                top.add(id(sub))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                mods = [node.module]
            else:
                continue
            for mod in mods:
                root = mod.split(".")[0]
                if root in sys.stdlib_module_names or root == "dynmap":
                    continue
                found.setdefault(root, set()).add("module" if id(node) in top else "lazy")
    return found


def test_every_imported_package_is_declared():
    project = _project()
    runtime = _names(project["dependencies"])
    extras = {name for deps in project["optional-dependencies"].values()
              for name in _names(deps)}
    dists = packages_distributions()
    problems = []
    for module, how in sorted(_imports().items()):
        names = {d.lower().replace("_", "-") for d in dists.get(module, [module])}
        if "module" in how and not names & runtime:
            problems.append(f"{module} is imported at module level but {names} is no runtime "
                            "dependency")
        elif not names & (runtime | extras):
            problems.append(f"{module} ({names}) is imported but declared nowhere")
    assert not problems, problems
    assert "scipy" in runtime  # geometry, odometry and the bag reader use it at run time


def test_licence_is_an_spdx_string():
    project = _project()
    assert isinstance(project["license"], str) and project["license"] == "MIT"
    build = tomllib.loads(PYPROJECT.read_text())["build-system"]["requires"]
    version = next(r for r in build if r.startswith("setuptools"))
    assert tuple(int(x) for x in version.split(">=")[1].split(".")) >= (77,)  # PEP 639


def test_dufomap_does_not_write_to_the_terminal():
    pytest.importorskip("dufomap")
    code = ("from dynmap.mapping.peers import DufoMapPeer\n"
            "import numpy as np\n"
            "p = DufoMapPeer()\n"
            "pts = np.random.default_rng(0).normal(size=(500, 3)) * 5\n"
            "p.insert(pts, np.eye(4)); p.dynamic_labels(pts, np.eye(4))\n"
            "print('done')\n")
    for setup in ("", "import dufomap\n"):  # also when dufomap was loaded before dynmap
        r = subprocess.run([sys.executable, "-c", setup + code], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == "done" and "dufomap" not in r.stderr, r.stderr
