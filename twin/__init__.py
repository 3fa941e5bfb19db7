"""twin: a co-simulation digital twin of a radial power distribution network.

The grid core lives in :mod:`twin.grid`: MATPOWER case reading, the modified
IEEE 33/69/118-bus test systems, and a fast AC power flow (single and batched).
"""

__version__ = "0.1.0"
