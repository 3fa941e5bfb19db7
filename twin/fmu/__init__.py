"""FMI in and out: twin's components exported as FMI 2.0 co-simulation FMUs (pythonfmu), and
FMI 2.0 / 3.0 co-simulation FMUs imported as plant components (fmpy). Needs the ``fmu`` extra.

The conventions both directions share (scalar names, time, units) are in :mod:`twin.fmu.names`.
"""
