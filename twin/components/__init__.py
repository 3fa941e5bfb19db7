"""Time-stepped components of the twin (FMI 2.0 co-simulation shaped); see :mod:`twin.components.base`."""

from twin.components.base import HOURS_PER_YEAR, Component, ComponentError, Port, component_rng

__all__ = ["HOURS_PER_YEAR", "Component", "ComponentError", "Port", "component_rng"]
