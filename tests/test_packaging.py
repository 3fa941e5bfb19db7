"""The installed package: twin and its controllers as ``twin.controllers``, nothing else at top level.

The controllers' folder stays ``controllers/`` in the repository; ``pyproject.toml`` maps it
onto ``twin.controllers`` (setuptools ``package-dir``) and lists the packages by name, so a
package folder added without a line there would be left out of a wheel. These tests read the
configuration and the folders, so they fail on the omission itself.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _setuptools() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]


def _package_folders() -> dict[str, Path]:
    """Every folder with an ``__init__.py`` by the dotted name it installs under."""
    out = {}
    for prefix, top in (("twin", ROOT / "twin"), ("twin.controllers", ROOT / "controllers"),
                        ("twin.scenarios", ROOT / "scenarios")):
        for init in sorted(top.rglob("__init__.py")):
            rel = init.parent.relative_to(top).parts
            out[".".join((prefix, *rel))] = init.parent
    return out


def test_every_package_folder_is_listed_and_nothing_else():
    listed = set(_setuptools()["packages"])
    folders = set(_package_folders())
    assert folders - listed == set(), "package folders missing from pyproject's packages"
    assert listed - folders == set(), "pyproject lists packages that have no folder"


def test_the_only_top_level_package_is_twin():
    cfg = _setuptools()
    assert {p.split(".")[0] for p in cfg["packages"]} == {"twin"}
    assert cfg["package-dir"] == {"twin.controllers": "controllers", "twin.scenarios": "scenarios"}


def test_the_controllers_import_as_twin_controllers():
    import twin.controllers.lqp as lqp

    assert Path(lqp.__file__).resolve().parent == ROOT / "controllers" / "lqp"


def test_the_shipped_scenarios_are_found_by_name_from_any_directory(tmp_path, monkeypatch):
    from twin.scenario import ScenarioError, find_scenario, load_scenario, shipped_scenarios
    monkeypatch.chdir(tmp_path)
    names = shipped_scenarios()
    assert {"year_33", "year_69", "year_118"} <= set(names)
    assert find_scenario("year_118") == (ROOT / "scenarios" / "year_118.yaml").resolve()
    assert load_scenario("year_33.yaml").name == "year_33"
    (tmp_path / "year_33.yaml").write_text("network: ieee69\nname: mine\n")
    assert load_scenario("year_33").name == "year_33"         # a name is the shipped one
    assert load_scenario("year_33.yaml").name == "mine"       # a file in the folder shadows it
    try:
        load_scenario("year_3")
    except ScenarioError as exc:
        assert "did you mean 'year_33'" in str(exc) and "year_118" in str(exc)
    else:
        raise AssertionError("an unknown scenario name was accepted")
