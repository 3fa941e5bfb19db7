"""twin: a co-simulation digital twin of a radial power distribution network.

- :mod:`twin.grid`: MATPOWER case reading, the modified IEEE 33/69/118-bus test
  systems, and a fast AC power flow (single and batched).
- :mod:`twin.components`, :mod:`twin.scheduler`, :mod:`twin.control`: the
  FMU-shaped components, the SimPy scheduler that steps them hour by hour, and
  the controller protocol and registry.
- :mod:`twin.plant`, :mod:`twin.hour`: the hour's steps, written once, and the
  hour model the optimizers score candidates with (the same steps).
- :mod:`twin.scenario` (its schema :mod:`twin.schema`), :mod:`twin.build`,
  :mod:`twin.run`: scenario files, the twin they build, and
  ``python -m twin.run SCENARIO``.
- :mod:`twin.metrics`: the paper's costs, reward and evaluation metrics.
- :mod:`twin.env`, :mod:`twin.sb3`: the twin as a Gymnasium environment, registered here as
  ``twin/Grid-v0``, and its batched form as a Stable-Baselines3 ``VecEnv``.
"""

from __future__ import annotations

import sys

__version__ = "0.1.0"

ENV_ID = "twin/Grid-v0"
EPISODE_HOURS = 128
"""The environment's default episode length, its spec's ``max_episode_steps``."""


def _register(gymnasium) -> None:
    """Register ``twin/Grid-v0`` with ``gymnasium``; the entry points are strings, so nothing of
    twin.env is imported until an environment is made."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="twin.env:TwinEnv",
                           vector_entry_point="twin.env:TwinVectorEnv",
                           max_episode_steps=EPISODE_HOURS)


class _RegisterWithGymnasium:
    """Registers twin's environment the moment gymnasium has been imported, if twin came first.

    ``import twin`` takes about 2 ms and ``import gymnasium`` 0.15 to 0.8 s (numpy with it), so
    twin does not import it; this finder, on ``sys.meta_path`` until gymnasium is imported,
    lets the other finders find it and runs :func:`_register` after its module has run.
    """

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        import importlib.util                        # here: twin's own import stays bare

        sys.meta_path.remove(self)                   # once, and not found again just below
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _ThenRegister(spec.loader)     # type: ignore[assignment]  # a loader by protocol
        return spec


class _ThenRegister:
    """gymnasium's own loader, then :func:`_register`."""

    def __init__(self, loader) -> None:
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module) -> None:
        module.__loader__ = module.__spec__.loader = self.loader     # gymnasium keeps its own
        self.loader.exec_module(module)
        _register(module)


if "gymnasium" in sys.modules:
    _register(sys.modules["gymnasium"])
else:
    sys.meta_path.insert(0, _RegisterWithGymnasium())
