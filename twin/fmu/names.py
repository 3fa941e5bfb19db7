"""How twin's ports become FMI scalar variables, and what an FMU tells twin of its ports.

FMI 2.0 has no arrays, so a port with axes becomes one scalar variable per element, named
``<port>_<label>`` (two axes: ``<port>_<label>_<label>``), row-major; a port of one value
per scenario keeps its name. The labels are the ones a grid engineer reads:

=============  ===============================================  ==============
axis           labels                                           example
=============  ===============================================  ==============
``bus``        ``B`` and the system file's bus number           ``vm_pu_B18``
``gen``        the generator's name in the system file          ``gen_p_mw_W3``
``thermal``    the thermal units' names                         ``p_mw_T1``
``wind``       the wind farms' names                            ``p_avail_mw_W3``
``pv``         the PV plants' names                             ``p_avail_mw_S2``
``branch``     ``L`` and the branch's position, from 1          ``branch_p_mw_L7``
``quantile``   ``q`` and the quantile's position, from 1        ``p_quantiles_mw_W3_q2``
``unit``       a component's own units: the names of its kind   ``p_avail_mw_W3``
=============  ===============================================  ==============

Time: an FMU's time is in seconds, as FMI's is by convention; one twin hour is one
communication step of :data:`STEP_S` seconds, and hour ``k`` starts at ``k * STEP_S``.

Units: twin's unit strings (``MW``, ``MVAr``, ``p.u.``, ``rad``, ``1``, ``$/h``) are the
FMU's unit names, declared in its ``UnitDefinitions``; a flag (unit ``1``: converged, on,
violation) is a Real 0.0 / 1.0.

An FMU that twin exported also carries twin's own description of its ports in the model
description's ``VendorAnnotations`` (tool :data:`ANNOTATION_TOOL`), a JSON list of
:func:`port_record` entries, so that importing it again needs no mapping.
"""

from __future__ import annotations

from itertools import product
from typing import Mapping, Sequence

import numpy as np

__all__ = ["ANNOTATION_TOOL", "STEP_S", "axis_labels", "port_record", "scalar_names"]

STEP_S = 3600.0
"""One twin hour in FMU time (seconds)."""
ANNOTATION_TOOL = "twin"
"""The ``Tool`` name of twin's entry in an exported FMU's ``VendorAnnotations``."""

_KIND_OF_AXIS = {"thermal": "thermal", "wind": "wind", "pv": "pv"}


def axis_labels(net, axis: str, *, n: int | None = None, unit_kind: str | None = None
                ) -> tuple[str, ...]:
    """The labels of ``axis`` on network ``net``.

    ``n``: the axis's length where the network does not fix it (``quantile``);
    ``unit_kind``: for the ``unit`` axis, the kind of generator the component's units are
    (``thermal``, ``wind``, ``pv``).
    """
    names, kinds = np.asarray(net.gens.name), np.asarray(net.gens.kind)
    if axis == "bus":
        return tuple(f"B{int(b)}" for b in sorted(net.bus_index, key=net.bus_index.get))
    if axis == "gen":
        return tuple(str(x) for x in names)
    if axis == "branch":
        return tuple(f"L{k + 1}" for k in range(net.n_branch))
    if axis == "quantile":
        if n is None:
            raise ValueError("the quantile axis needs its length (n)")
        return tuple(f"q{k + 1}" for k in range(int(n)))
    kind = _KIND_OF_AXIS.get(axis) if axis != "unit" else unit_kind
    if kind is None:
        raise ValueError(f"no labels for axis {axis!r}" + (
            " without the kind of the component's units (unit_kind)" if axis == "unit" else ""))
    return tuple(str(x) for x in names[kinds == kind])


def scalar_names(port: str, labels: Sequence[Sequence[str]]) -> list[str]:
    """The scalar variables of ``port`` with the given labels per axis, row-major:
    ``scalar_names("vm_pu", [("B1", "B2")])`` is ``["vm_pu_B1", "vm_pu_B2"]``; no axes:
    ``[port]``."""
    if not labels:
        return [port]
    return ["_".join((port,) + combo) for combo in product(*labels)]


def port_record(name: str, unit: str, causality: str, shape: Sequence[str],
                labels: Sequence[Sequence[str]], description: str = "") -> dict:
    """One port in an exported FMU's twin annotation: twin's port and its scalars, in order."""
    return {"name": name, "unit": unit, "causality": causality, "shape": list(shape),
            "labels": [list(x) for x in labels], "description": description,
            "variables": scalar_names(name, labels)}


def check_record(record: Mapping) -> None:
    """Refuse an annotation entry that is not a :func:`port_record` (names the entry)."""
    need = {"name", "unit", "causality", "shape", "labels", "variables"}
    missing = need - set(record)
    if missing:
        raise ValueError(f"twin annotation entry {record.get('name', '?')!r} lacks "
                         f"{', '.join(sorted(missing))}")
