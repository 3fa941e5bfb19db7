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
"""

__version__ = "0.1.0"
