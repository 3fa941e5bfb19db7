"""The type gate: mypy with the project's settings (pyproject.toml [tool.mypy]) finds nothing.

mypy checks the package twin, the bodies of unannotated functions included, and reports
``# type: ignore`` comments that have nothing left to silence. The controllers live in the
folder controllers/ and install as twin.controllers (setuptools package-dir), a mapping mypy
cannot follow: the check runs in a tree of links under tmp_path where twin/controllers points
at controllers/, so they are checked as the modules they are. The cache goes to tmp_path too:
nothing is written in the repository, and every run is a cold one (about a minute here).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytest.importorskip("mypy", reason="the type gate needs mypy: pip install -e '.[test]'")


def _mypy(*args: str, cwd: Path, cache: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"),
                           "--cache-dir", str(cache), *args],
                          cwd=cwd, capture_output=True, text=True, timeout=600)


def _linked_package(tree: Path) -> Path:
    """``tree``/twin: a link to each entry of twin/, and controllers/ as twin/controllers."""
    pkg = tree / "twin"
    pkg.mkdir(parents=True)
    for entry in (ROOT / "twin").iterdir():
        if entry.name != "__pycache__":
            os.symlink(entry, pkg / entry.name)
    os.symlink(ROOT / "controllers", pkg / "controllers")
    return tree


def test_mypy_finds_nothing_in_the_package(tmp_path):
    tree = _linked_package(tmp_path / "tree")
    res = _mypy(cwd=tree, cache=tmp_path / "cache")       # the packages of [tool.mypy]
    assert res.returncode == 0, res.stdout + res.stderr
    # the controllers were checked too: at least every module of twin/ and controllers/
    found = re.search(r"no issues found in (\d+) source files", res.stdout)
    modules = [*(ROOT / "twin").rglob("*.py"), *(ROOT / "controllers").rglob("*.py")]
    assert found and int(found[1]) >= len(modules), res.stdout


def test_the_gate_fails_on_a_type_error(tmp_path):
    (tmp_path / "bad.py").write_text('x: int = "a"\n')
    res = _mypy("bad.py", cwd=tmp_path, cache=tmp_path / "cache")
    assert res.returncode == 1, res.stdout + res.stderr
    assert "bad.py:1: error" in res.stdout and "[assignment]" in res.stdout
