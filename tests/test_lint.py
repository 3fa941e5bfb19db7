"""The lint gate: ruff with the project's rules (pyproject.toml [tool.ruff]) finds nothing.

The rules are the ones that are bugs, not taste (F: undefined and unused names, E9: syntax
errors) and a complexity limit (C901, 20 branches); the functions over it say so in place.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytest.importorskip("ruff", reason="the lint gate needs ruff: pip install -e '.[test]'")


def _ruff(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_ruff_finds_nothing_in_the_project():
    res = _ruff("twin", "controllers", "tests", "bench")
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_gate_fails_on_an_unused_import_and_a_tangled_function(tmp_path):
    branches = "\n".join(f"    if x == {i}:\n        return {i}" for i in range(25))
    (tmp_path / "bad.py").write_text(f"import os\n\n\ndef f(x):\n{branches}\n    return -1\n")
    res = _ruff("--config", str(ROOT / "pyproject.toml"), "bad.py", cwd=tmp_path)
    assert res.returncode == 1
    assert "F401" in res.stdout and "C901" in res.stdout
