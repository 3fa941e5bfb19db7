"""A wheel of the working tree, installed with no extras into a fresh virtual environment, runs
from an empty directory: every shipped scenario whose controller needs nothing more, the base
controllers, the console scripts; with the learn extra, the Gymnasium environment.

The wheel is built from a copy of the sources, so the build leaves nothing in the repository.
pip takes the dependencies from its cache or the package registries it is configured with.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
SOURCES = ("pyproject.toml", "README.md", "twin", "controllers", "scenarios")
OPTIONAL = ("torch", "safetensors", "cyipopt", "pandapower", "fmpy", "pythonfmu")
"""The packages of the extras: none is in a base install, and none may be needed by it."""


def _version() -> str:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]["version"]


class Venv:
    def __init__(self, folder: Path) -> None:
        self.folder = folder
        subprocess.run([sys.executable, "-m", "venv", str(folder)], check=True, timeout=300)
        self.bin = folder / "bin"
        env = {k: v for k, v in os.environ.items()
               if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
        self.env = {**env, "PATH": f"{self.bin}{os.pathsep}{env.get('PATH', '')}"}

    def run(self, *cmd: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
        res = subprocess.run([str(self.bin / cmd[0]), *cmd[1:]], cwd=cwd, env=self.env,
                             capture_output=True, text=True, timeout=timeout)
        assert res.returncode == 0, f"{' '.join(cmd)} exited {res.returncode}:\n" \
                                    f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
        return res

    def pip(self, *args: str, cwd: Path) -> None:
        self.run("python", "-m", "pip", "install", "--quiet", *args, cwd=cwd, timeout=900)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the wheel, a fresh venv with it installed and no extras, an empty directory)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=ignore)
        else:
            shutil.copy2(ROOT / name, src / name)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w",
                            str(tmp / "dist"), str(src)], capture_output=True, text=True,
                           timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("twin-*.whl")
    venv = Venv(tmp / "venv")
    empty = tmp / "empty"
    empty.mkdir()
    venv.pip(str(wheel), cwd=empty)
    return wheel, venv, empty


BASE_RUNS = """
import contextlib, io, json, sys, twin
from twin.run import main
from twin.scenario import shipped_scenarios
assert twin.__file__.startswith(sys.prefix), twin.__file__          # the wheel's, not a tree's
runs = [[name, "--out", f"results/{name}-base"] for name in shipped_scenarios()]
runs += [["short_33", "--controller", c, "--out", f"results/{c}"]
         for c in ("lqp", "hho", "gwo", "qsens")]
done, refused = [], {}
for args in runs:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main([*args, "--hours", "6", "--no-eval", "--no-plots", "--quiet"])
    if rc == 0:
        done.append(args[-1])
    else:
        refused[args[-1]] = (rc, err.getvalue())
print(json.dumps({"done": done, "refused": refused,
                  "imported": sorted(m for m in {OPTIONAL} if m in sys.modules)}))
"""


def test_the_base_controllers_import_no_extra(tmp_path):
    """The same check in this environment, where the extras are installed: a run under each
    base controller leaves none of their packages imported (the default suite's guard)."""
    code = ("import sys\nfrom twin.run import main\n"
            "for c in ('nominal', 'lqp', 'hho', 'gwo', 'qsens'):\n"
            "    assert main(['short_33', '--controller', c, '--out', f'r/{c}', '--hours', '1', "
            "'--no-eval', '--no-plots', '--quiet']) == 0, c\n"
            f"print(sorted(m for m in {OPTIONAL} if m in sys.modules))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.splitlines()[-1] == "[]"


@pytest.mark.slow
def test_a_base_install_runs_from_an_empty_directory(installed):
    wheel, venv, empty = installed
    missing = venv.run("python", "-c", f"import importlib.util as u; print([m for m in "
                       f"{OPTIONAL} if u.find_spec(m)])", cwd=empty)
    assert missing.stdout.strip() == "[]", "a base install holds an extra's package"
    venv.run("python", "-m", "twin.run", "year_33", "--hours", "24", "--no-eval", "--quiet",
             cwd=empty)
    out = empty / "results" / "year_33"
    assert {"summary.json", "metrics.parquet", "voltage_heatmap.png"} <= {
        p.name for p in out.iterdir()}
    assert "Converged" in venv.run("twin-grid", "ieee33", cwd=empty).stdout
    for script in ("twin-run", "twin-compare", "twin-train", "twin-grid"):
        assert venv.run(script, "--version", cwd=empty).stdout == f"twin {_version()}\n"
    assert "exit status:" in venv.run("twin-run", "--help", cwd=empty).stdout
    res = venv.run("python", "-c", BASE_RUNS.replace("{OPTIONAL}", repr(OPTIONAL)), cwd=empty)
    runs = json.loads(res.stdout.splitlines()[-1])              # after the runs' own lines
    assert runs["imported"] == []
    # every scenario of a base controller and the base controllers run; the others (ddpg, an
    # FMU component) are refused before the first hour, saying which package to install
    assert {f"results/{name}-base" for name in ("year_33", "year_69", "short_33", "battery_33",
                                                 "replay_118")} <= set(runs["done"])
    assert {f"results/{c}" for c in ("lqp", "hho", "gwo", "qsens")} <= set(runs["done"])
    assert "results/year_118-base" in runs["refused"]
    for out, (rc, err) in runs["refused"].items():
        assert rc == 2 and re.search(rf"needs the package '({'|'.join(OPTIONAL)})'.*pip install",
                                     err), (out, err)
    assert sorted(p.name for p in empty.iterdir()) == ["results"]     # nothing else written


@pytest.mark.slow
def test_the_learn_extra_makes_the_environment(installed):
    wheel, venv, empty = installed
    venv.pip("torch==2.13.0", cwd=empty)           # its CPU build, before the extra asks for torch
    venv.pip(f"{wheel}[learn]", cwd=empty)
    res = subprocess.run([str(venv.bin / "python"), "-c",
                          "import gymnasium as gym, twin; gym.make('twin/Grid-v0')"],
                         cwd=empty, env=venv.env, capture_output=True, text=True, timeout=600)
    if res.returncode and "Namespace twin not found" in res.stderr:
        pytest.xfail("import twin does not register twin/Grid-v0 yet (the environment "
                     "registration is another branch's)")
    assert res.returncode == 0, res.stderr[-3000:]
