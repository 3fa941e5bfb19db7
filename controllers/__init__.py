"""Controllers twin can swap into a scenario (see :mod:`twin.control` for the protocol and registry)."""
