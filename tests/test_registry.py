"""One registry: controllers and plant components resolve names the same way (twin.registry)."""

from __future__ import annotations

import pytest

from twin.components.base import Component
from twin.control import (Controller, ControllerNameError, ControllerUnavailable,
                          resolve_controller)
from twin.registry import resolve
from twin.wiring import resolve_component


@pytest.mark.parametrize("name, message", [
    ("nominl", r"unknown controller 'nominl' \(did you mean 'nominal'\?\); known: .*ddpg.*"),
    ("os.path:join()", r"controller 'os.path:join\(\)' is not 'module:Class'"),
    ("twin.nope:Thing", r"controller 'twin.nope:Thing': cannot import twin.nope:Thing"),
    ("twin.wiring:Plant", r"twin.wiring:Plant is not a twin.control.Controller subclass"),
])
def test_a_bad_controller_name_says_what_and_why(name, message):
    with pytest.raises(ControllerNameError, match=message):
        resolve_controller(name)


@pytest.mark.parametrize("name, message", [
    ("batery", r"unknown component model 'batery' \(did you mean 'battery'\?\)"),
    ("__import__('os'):x", r"is not 'module:Class'"),
    ("twin.nominal:NominalController",
     r"twin.nominal:NominalController is not a twin.components.base.Component subclass"),
])
def test_a_bad_component_name_says_what_and_why(name, message):
    with pytest.raises(ValueError, match=message):
        resolve_component(name)


def test_aliases_and_module_class_names_give_the_same_class():
    assert resolve_controller("nominal") is resolve_controller("twin.nominal:NominalController")
    battery = resolve_component("battery")
    assert issubclass(battery, Component)
    assert resolve_component(f"{battery.__module__}:{battery.__qualname__}") is battery


def test_a_missing_optional_package_gives_its_install_hint():
    hint = {"needs": ({"no_such_package_xyz"}, "pip install no-such-package-xyz")}
    with pytest.raises(ControllerUnavailable, match=r"controller 'needs' needs the package "
                                                     r"'no_such_package_xyz', which is not "
                                                     r"installed: pip install no-such-package"):
        resolve("needs", {"needs": "no_such_package_xyz:Thing"}, what="controller",
                base=Controller, optional=hint, error=ControllerNameError,
                unavailable=ControllerUnavailable)
