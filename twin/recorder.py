"""Recorders: preallocated arrays filled hour by hour, turned into tables at the end.

A :class:`Recorder` is a scheduler observer. It copies the outputs it was
asked for into arrays of shape (hours, B, ...) allocated once for the whole
run, so recording costs a few array copies per hour. Tables are long format,
one row per (hour, scenario), loadable with ``pandas.read_parquet``:

=============  ==============================================================
table          columns (besides ``t_h``, ``scenario``, ``hour_of_year``)
=============  ==============================================================
metrics        reward and its terms, J_vol/J_RER/J_gen, violations, energy
               flows, convergence (see :mod:`twin.components.reward`)
buses          ``vm_pu_<bus>``: voltage magnitude of every bus
generators     ``p_set_mw_<unit>``, ``vm_set_pu_<unit>``, ``p_mw_<unit>``,
               ``q_mvar_<unit>``, ``on_<unit>``
renewables     ``p_avail_mw_<unit>``, ``p_mw_<unit>``, ``curtailed_mw_<unit>``
branches       ``loading_percent_<from>_<to>``
devices        ``<device>_<port>``: every one-value output of each device of the
               plant (a battery's ``p_mw``, ``soc``, ``e_mwh``, ...), if any
=============  ==============================================================

Besides, :meth:`Recorder.timing_table` gives each hour's wall time of the
controller, the power flow and the other components (not a simulation
result: it differs between runs, so it is kept out of the tables above).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from twin.components.base import HOURS_PER_YEAR
from twin.components.reward import OUTPUTS as METRIC_OUTPUTS

# (table, column prefix, component, port, dtype, which units)
_SPEC = {
    "metrics": [(m, "metrics", m) for m in METRIC_OUTPUTS]
    + [("converged", "grid", "converged"), ("n_iter", "grid", "n_iter"),
       ("n_clipped", "controller", "n_clipped")],
    "buses": [("vm_pu", "grid", "vm_pu")],
    "generators": [("p_set_mw", "controller", "gen_p_mw"), ("vm_set_pu", "controller", "gen_vm_pu"),
                   ("p_mw", "grid", "gen_p_mw"), ("q_mvar", "grid", "gen_q_mvar"),
                   ("in_service", "grid", "gen_in_service")],
    "renewables": [("p_avail_mw", "controller", "p_avail_mw"), ("p_mw", "grid", "gen_p_mw")],
    "branches": [("loading_percent", "grid", "branch_loading_percent")],
}
MAX_BYTES = 4 * 2 ** 30


def _device_columns(twin) -> list[tuple[str, str, str]]:
    """The ``devices`` table's columns: each device's outputs of one value per scenario."""
    plant = getattr(twin, "plant", None)
    devices = plant.devices if plant is not None else {}
    return [(f"{name}_{p.name}", name, p.name) for name, cls in devices.items()
            for p in cls.ports if p.causality == "output" and p.shape == ()]


class Recorder:
    """Records ``tables`` of a run of ``hours`` hours starting at run time ``t0_h``."""

    def __init__(self, twin, tables, hours: int, t0_h: float = 0.0,
                 max_bytes: int = MAX_BYTES) -> None:
        self.twin = twin
        self.tables = tuple(tables)
        self.hours = int(hours)
        self.t0_h = float(t0_h)
        net = twin.net
        b = twin.n_scenarios
        self.columns: dict[str, list[str]] = {}
        self.arrays: dict[tuple[str, str], np.ndarray] = {}
        self._probes: list[tuple[np.ndarray, str, str, np.ndarray | None]] = []
        names = list(net.gens.name)
        ren = twin.index["renewable"]
        size = 0
        self.spec = {t: _SPEC[t] if t != "devices" else _device_columns(twin)
                     for t in self.tables}
        for table in self.tables:
            for col, comp, port in self.spec[table]:
                sel = ren if table == "renewables" else None
                width = self._width(table, net, sel)
                shape = (self.hours, b) if width is None else (self.hours, b, width)
                size += int(np.prod(shape)) * 8
                if size > max_bytes:
                    raise ValueError(f"recording table {table!r} for {b} scenarios x "
                                     f"{self.hours} h needs more than {max_bytes / 2 ** 30:g} "
                                     "GiB; record fewer tables (outputs.tables: [metrics])")
                arr = np.zeros(shape)
                self.arrays[(table, col)] = arr
                self._probes.append((arr, comp, port, sel))
            if table == "buses":
                self.columns[table] = [f"vm_pu_{int(i)}" for i in net.bus_id]
            elif table == "generators":
                self.columns[table] = names
            elif table == "renewables":
                self.columns[table] = [names[i] for i in ren]
            elif table == "branches":
                self.columns[table] = [f"{int(net.bus_id[f])}_{int(net.bus_id[t])}"
                                       for f, t in zip(net.f_bus, net.t_bus)]
        self.timing = np.zeros((self.hours, 3))
        """Wall time per hour (controller, power flow, other components), seconds: not a
        simulation result (it differs from run to run), so kept apart from the tables."""
        self.filled = 0
        """Hours recorded so far."""

    @staticmethod
    def _width(table, net, sel):
        return {"metrics": None, "buses": net.n_bus, "generators": net.n_gen,
                "branches": net.n_branch}.get(table, None if sel is None else sel.size)

    def __call__(self, t_h: float, outputs: dict) -> None:
        k = int(round(t_h - self.t0_h))
        for arr, comp, port, sel in self._probes:
            value = outputs[comp][port]
            arr[k] = value if sel is None else value[:, sel]
        times = self.twin.scheduler.hour_times
        ctrl, pf = times.get("controller", 0.0), times.get("grid", 0.0)
        self.timing[k] = ctrl, pf, sum(times.values()) - ctrl - pf
        self.filled = k + 1

    # -- state (for checkpoints) ---------------------------------------------------------
    def get_state(self) -> dict:
        return {"filled": self.filled, "t0_h": self.t0_h,
                "timing": self.timing[:self.filled],
                "arrays": {f"{t}/{c}": a[:self.filled] for (t, c), a in self.arrays.items()}}

    def set_state(self, state: dict) -> None:
        n = int(state["filled"])
        for key, a in self.arrays.items():
            a[:n] = state["arrays"][f"{key[0]}/{key[1]}"]
        self.timing[:n] = state["timing"]
        self.filled = n

    # -- tables ---------------------------------------------------------------------------
    def timing_table(self) -> pd.DataFrame:
        """Wall time of each hour's parts, seconds (all scenarios of the hour together)."""
        n = self.filled
        t = self.timing[:n]
        return pd.DataFrame({"t_h": (self.t0_h + np.arange(n)).astype(np.int64),
                             "controller_s": t[:, 0], "power_flow_s": t[:, 1],
                             "other_components_s": t[:, 2]})

    def table(self, name: str) -> pd.DataFrame:
        """The long table of ``name`` over the hours recorded so far."""
        n, b = self.filled, self.twin.n_scenarios
        t_h = np.repeat(self.t0_h + np.arange(n), b).astype(np.int64)
        scen = np.tile(np.arange(b), n)
        start = np.tile(np.asarray(self.twin.start_hours), n)
        data = {"t_h": t_h, "scenario": scen,
                "hour_of_year": (start + t_h) % HOURS_PER_YEAR}
        for col, comp, port in self.spec[name]:
            arr = self.arrays[(name, col)][:n]
            if arr.ndim == 2:
                data[col] = arr.reshape(-1)
                continue
            flat = arr.reshape(n * b, arr.shape[-1])     # -1 cannot be inferred at n = 0
            for j, unit in enumerate(self.columns[name]):
                key = unit if name == "buses" else f"{col}_{unit}"
                data[key] = flat[:, j]
        if name == "renewables":
            for unit in self.columns[name]:
                data[f"curtailed_mw_{unit}"] = np.maximum(
                    data[f"p_avail_mw_{unit}"] - data[f"p_mw_{unit}"], 0.0)
        df = pd.DataFrame(data)
        for col in ("converged", "load_voltage", "gen_q", "branch_rating", "power_balance"):
            if col in df:
                df[col] = df[col].astype(bool)
        return df
