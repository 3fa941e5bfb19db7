"""setup.sh: the README's two commands and CI set up through it; system packages go in without
sudo as root, through sudo otherwise, and are named where neither can install them.

The system-package step runs for real (``--system-only``) with apt-get, sudo, id and pkg-config
replaced by stubs that log their arguments, on a PATH that holds nothing else but bash and the
few tools the script calls: so whether this machine has sudo or IPOPT does not matter.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
IPOPT = "coinor-libipopt-dev liblapack-dev libblas-dev libmumps-seq-dev pkg-config"
TOOLS = ("bash", "env", "sed", "cat", "dirname")
"""What setup.sh calls besides the stubbed commands and Python (before its venv step)."""


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block, "the README has no bash block"
    return [line for line in block.group(1).splitlines() if line and not line.startswith("#")]


def test_the_readme_commands_and_ci_set_up_through_the_script():
    main_job, tests = _readme_commands()
    assert main_job.startswith("./setup.sh && ") and "twin.run year_118" in main_job
    assert tests.startswith("./setup.sh --test && ") and "pytest" in tests
    assert "sudo" not in main_job + tests
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert ci[-1] == tests, "CI runs the README's test command as written"
    for script in (ROOT / "setup.sh", ROOT / ".ci" / "run"):
        assert os.access(script, os.X_OK), f"{script.name} is not executable"


def _stub(folder: Path, name: str, body: str) -> None:
    path = folder / name
    path.write_text("#!/bin/sh\n" + body + "\n", encoding="utf-8")
    path.chmod(0o755)


@pytest.fixture
def machine(tmp_path):
    """A copy of setup.sh and a PATH of stubs; ``run(*args, uid=, sudo=, ipopt=)`` runs the
    script's system step and returns (exit status, stdout+stderr, the stubs' log)."""
    shutil.copy2(ROOT / "setup.sh", tmp_path / "setup.sh")
    log = tmp_path / "log"

    def run(*args: str, uid: int = 0, sudo: bool = False, ipopt: bool = False,
            compiler: bool = True):
        bin_ = tmp_path / f"bin-{uid}-{sudo}-{ipopt}-{compiler}"
        bin_.mkdir(exist_ok=True)
        for tool in TOOLS:
            found = shutil.which(tool)
            assert found, tool
            if not (bin_ / tool).exists():
                (bin_ / tool).symlink_to(found)
        _stub(bin_, "id", f'[ "$1" = -u ] && echo {uid}')
        _stub(bin_, "apt-get", f'echo "apt-get $*" >> {log}')
        _stub(bin_, "pkg-config", "exit 0" if ipopt else "exit 1")
        if sudo:
            _stub(bin_, "sudo", f'echo "sudo $*" >> {log}; exec "$@"')
        if compiler:
            _stub(bin_, "cc", "exit 0")
        log.write_text("")
        env = {"PATH": str(bin_), "PYTHON": sys.executable, "HOME": str(tmp_path)}
        res = subprocess.run([str(bin_ / "bash"), str(tmp_path / "setup.sh"), "--system-only",
                              *args], capture_output=True, text=True, env=env, timeout=60)
        return res.returncode, res.stdout + res.stderr, log.read_text().splitlines()
    return run


def test_as_root_apt_get_runs_directly(machine):
    rc, out, log = machine(uid=0)
    assert rc == 0, out
    assert log[0] == "apt-get update -qq"
    assert log[1].startswith(f"apt-get install -y -qq --no-install-recommends {IPOPT}")
    assert "system packages in place" in out


def test_another_user_goes_through_sudo(machine):
    rc, out, log = machine(uid=1000, sudo=True)
    assert rc == 0, out
    assert log[0] == "sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq"
    assert log[2].startswith("sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "
                             f"--no-install-recommends {IPOPT}")


def test_without_root_or_sudo_it_names_what_to_install_and_stops(machine):
    rc, out, log = machine(uid=1000, sudo=False)
    assert rc == 1 and log == []
    assert f"not root, no sudo): {IPOPT}" in out
    assert f"As root: apt-get update && apt-get install -y {IPOPT}" in out
    assert "--extras 'learn,fmu'" in out                       # how to go on without ip
    rc, out, _ = machine("--test", uid=1000, compiler=False)
    assert rc == 1 and f"{IPOPT} gcc" in out and "--extras 'learn,fmu,test'" in out


def test_nothing_is_installed_where_nothing_is_missing_or_ip_is_not_asked_for(machine):
    rc, out, log = machine(uid=1000, ipopt=True)
    assert rc == 0 and not any("coinor" in line for line in log), out
    rc, out, log = machine("--extras", "learn,fmu", uid=1000)
    assert rc == 0 and log == [], out


def test_an_unknown_option_is_named(machine):
    rc, out, log = machine("--tests")
    assert rc == 1 and "unknown option '--tests'" in out and log == []
