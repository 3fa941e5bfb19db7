import json
import subprocess
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
SCENARIOS = Path(__file__).parents[1] / "scenarios"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def short_cli_runs(tmp_path_factory) -> dict[str, Path]:
    """``python -m twin.run`` on 30 hours of short_33 (its evaluation cut to 2 x 4 h), as a user
    starts it, from an empty directory: ``"beside"`` with the protocol in a second process
    (the default), ``"serial"`` with ``--serial``. Each its own fresh process; the results
    folders, which the CLI and output tests read (one pair of runs for both)."""
    root = tmp_path_factory.mktemp("cli")
    text = (SCENARIOS / "short_33.yaml").read_text()
    old = "evaluation: {episodes: 8, episode_hours: 24, seed: 1}"
    assert old in text
    scenario = root / "short.yaml"
    scenario.write_text(text.replace(old, "evaluation: {episodes: 2, episode_hours: 4, seed: 1}"))
    runs = {}
    for how, flags in (("serial", ["--serial"]), ("beside", [])):
        runs[how] = root / how
        done = subprocess.run([sys.executable, "-m", "twin.run", str(scenario), "--hours", "30",
                               "--quiet", "--out", str(runs[how]), *flags],
                              capture_output=True, text=True, timeout=600, cwd=root)
        assert done.returncode == 0, done.stderr
        summary = json.loads((runs[how] / "summary.json").read_text())
        assert summary["evaluation"]["n_episodes"] == 2
    assert sorted(p.name for p in root.iterdir()) == ["beside", "serial", "short.yaml"]
    return runs
