"""Every command: a console script, --version, and help in plain text that lists the controllers
and the exit codes the command really returns."""

from __future__ import annotations

import ast
import importlib
import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from twin import cli
from twin.control import known_controllers

ROOT = Path(__file__).parents[1]

COMMANDS = {"twin.run": "twin-run", "twin.compare": "twin-compare", "twin.train": "twin-train",
            "twin.grid.__main__": "twin-grid"}
"""The commands twin has, by module, and their console scripts (twin-fmu is tested with
twin.fmu)."""

TAKES_A_CONTROLLER = {"twin.run", "twin.compare", "twin.train"}
MARKUP = re.compile(r"``|:(func|mod|class|meth|data|attr):`")


def _scripts() -> dict[str, str]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]["scripts"]


def test_every_module_with_a_main_is_a_console_script():
    targets = {target.partition(":")[0] for target in _scripts().values()}
    for path in sorted((ROOT / "twin").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        if any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            assert module in targets, f"{module} has a main() and no console script"
    for module, script in COMMANDS.items():
        assert _scripts()[script] == f"{module}:main"
    assert _scripts()["twin-fmu"] == "twin.fmu.__main__:main"


@pytest.mark.parametrize("module", COMMANDS)
def test_version_prints_the_installed_version(module, capsys):
    with pytest.raises(SystemExit) as stop:
        importlib.import_module(module).main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"twin {metadata.version('twin')}\n"


@pytest.mark.parametrize("module", COMMANDS)
def test_help_is_plain_text_with_the_controllers_and_exit_codes(module):
    mod = importlib.import_module(module)
    text = mod.build_parser().format_help()
    assert not MARKUP.search(text), MARKUP.search(text)
    assert "exit status:" in text
    for code, what in mod.EXIT_CODES.items():
        assert re.search(rf"^  {code} +{re.escape(what.split()[0])}", text, re.M), code
    assert set(mod.EXIT_CODES) >= {0, 2}
    if module in TAKES_A_CONTROLLER:
        listed = text[text.index("controllers ("):]
        for alias in known_controllers():
            assert re.search(rf"\b{alias}\b", listed), alias
        assert "ip needs the ip extra" in listed and "ddpg needs the learn extra" in listed
        assert "year_118" in text                          # the shipped scenarios by name


def test_the_usage_line_names_the_command_as_it_was_started(monkeypatch):
    from twin.run import build_parser

    monkeypatch.setattr("sys.argv", ["/somewhere/bin/twin-run", "year_33"])
    assert build_parser().prog == "twin-run"
    monkeypatch.setattr("sys.argv", ["/repo/twin/run.py", "year_33"])
    assert build_parser().prog == "python -m twin.run"


def test_the_controllers_that_need_an_extra_are_known_and_declared():
    with open(ROOT / "pyproject.toml", "rb") as f:
        extras = tomllib.load(f)["project"]["optional-dependencies"]
    for alias, extra in cli.EXTRAS.items():
        assert alias in known_controllers() and extra in extras


# -- the exit codes the help lists are the ones returned --------------------------------------
def test_bad_input_exits_2_everywhere(tmp_path, capsys):
    from twin.compare import main as compare
    from twin.grid.__main__ import main as grid
    from twin.run import main as run

    missing = str(tmp_path / "missing.yaml")
    assert run([missing, "--out", str(tmp_path / "r")]) == 2
    assert compare([missing, "--out", str(tmp_path / "c")]) == 2
    assert grid(["ieee34"]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


def test_train_exits_1_on_a_failed_run_2_on_bad_input_and_130_when_interrupted(
        tmp_path, monkeypatch, capsys):
    pytest.importorskip("torch")
    import twin.train
    from twin.components.base import ComponentError

    args = ["year_33", "--episodes", "1", "--quiet", "--out", str(tmp_path)]
    assert twin.train.main([*args, "--clone", "qsens", "--init", "p.safetensors"]) == 2

    def fails(*a, **k):
        raise ComponentError("grid", 3.0, "the power flow raised")

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(twin.train, "train", fails)
    assert twin.train.main(args) == 1
    assert "grid" in capsys.readouterr().err
    monkeypatch.setattr(twin.train, "train", interrupted)
    assert twin.train.main(args) == 130
    assert "--resume" in capsys.readouterr().err
