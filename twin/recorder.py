"""Recorders: preallocated arrays filled hour by hour, turned into tables at the end.

A :class:`Recorder` is a scheduler observer. It copies the outputs it was
asked for into arrays of shape (hours, B, ...) allocated once for the whole
run, so recording costs a few array copies per hour. Tables are long format,
one row per (hour, scenario), loadable with ``pandas.read_parquet``:

=============  ==============================================================
table          columns (besides ``t_h``, ``scenario``, ``hour_of_year``, ``timestamp``)
=============  ==============================================================
metrics        reward and its terms, J_vol/J_RER/J_gen, violations, energy
               flows, costs, convergence (see :mod:`twin.components.reward`)
buses          ``vm_pu_<bus>``: voltage magnitude of every bus
generators     ``p_set_mw_<unit>``, ``vm_set_pu_<unit>``, ``p_mw_<unit>``,
               ``q_mvar_<unit>``, ``in_service_<unit>``
renewables     ``p_avail_mw_<unit>``, ``p_mw_<unit>``, ``curtailed_mw_<unit>``
branches       ``loading_percent_<from>_<to>``
devices        ``<device>_<port>``: every one-value output of each device of the
               plant (a battery's ``p_mw``, ``soc``, ``e_mwh``, ...), if any
=============  ==============================================================

Column types: ``t_h``, ``scenario``, ``hour_of_year`` and every count (``n_violated``,
``n_vm_violations``, ``n_iter``, ``n_clipped``, ...) are int64; every yes/no (``converged``,
the four constraint classes ``load_voltage``, ``gen_q``, ``branch_rating``,
``power_balance``, ``in_service_<unit>``) is bool; the rest float64. ``timestamp`` is the
simulated hour's start on the calendar: ``outputs.start_date`` (2018-01-01 by default) at
00:00 plus the scenario's start hour plus ``t_h``, without a time zone; it runs on past
31 December in a run longer than the year, while ``hour_of_year`` wraps. Each column's
unit (:meth:`Recorder.units`: ``MW``, ``p.u.``, ``$/h``, ``1`` for a pure number) is in
its name where it has one, and in the Parquet field metadata (``b"unit"``) the run writes.

Besides, :meth:`Recorder.timing_table` gives each hour's wall time of the
controller, the power flow and the other components (not a simulation
result: it differs between runs, so it is kept out of the tables above).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from twin.components.base import HOURS_PER_YEAR
from twin.components.reward import OUTPUTS as METRIC_OUTPUTS

FLOAT, COUNT, FLAG = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_)


class Column(NamedTuple):
    """One recorded port: the column (or, per bus or unit, the columns' prefix) it becomes."""

    name: str
    component: str
    port: str
    unit: str
    """Written into the Parquet field's metadata (``b"unit"``); "1": a pure number."""
    dtype: np.dtype = FLOAT


# The metrics component declares its outputs without units (twin.components.reward): here
# they are, and what each holds. A count (of constraint classes, buses, units, iterations) is
# int64 and a yes/no is bool: a port's unit "1" does not tell a count, a flag and a ratio
# apart, so each port is decided here by name. The two costs get their unit in the name.
_METRIC_KINDS: dict[str, tuple[str, str, np.dtype]] = {
    "reward": ("reward", "1", FLOAT), "r_vol": ("r_vol", "1", FLOAT),
    "r_rer": ("r_rer", "1", FLOAT), "r_gen": ("r_gen", "1", FLOAT),
    "penalty": ("penalty", "1", FLOAT), "n_violated": ("n_violated", "1", COUNT),
    "j_vol": ("j_vol", "p.u.", FLOAT), "j_rer": ("j_rer", "1", FLOAT),
    "j_gen": ("j_gen", "$/h", FLOAT), "objective": ("objective", "1", FLOAT),
    "load_voltage": ("load_voltage", "1", FLAG), "gen_q": ("gen_q", "1", FLAG),
    "branch_rating": ("branch_rating", "1", FLAG), "power_balance": ("power_balance", "1", FLAG),
    "n_vm_violations": ("n_vm_violations", "1", COUNT),
    "n_gen_q_violations": ("n_gen_q_violations", "1", COUNT),
    "n_branch_overloads": ("n_branch_overloads", "1", COUNT),
    "p_load_mw": ("p_load_mw", "MW", FLOAT),
    "p_renewable_avail_mw": ("p_renewable_avail_mw", "MW", FLOAT),
    "p_renewable_mw": ("p_renewable_mw", "MW", FLOAT),
    "p_curtailed_mw": ("p_curtailed_mw", "MW", FLOAT),
    "p_thermal_mw": ("p_thermal_mw", "MW", FLOAT), "p_slack_mw": ("p_slack_mw", "MW", FLOAT),
    "p_loss_mw": ("p_loss_mw", "MW", FLOAT),
    "balance_error_mw": ("balance_error_mw", "MW", FLOAT),
    "thermal_cost": ("thermal_cost_usd_per_h", "$/h", FLOAT),
    "renewable_cost": ("renewable_cost_usd_per_h", "$/h", FLOAT),
    "vm_min_pu": ("vm_min_pu", "p.u.", FLOAT), "vm_max_pu": ("vm_max_pu", "p.u.", FLOAT),
}


def _metric(port: str) -> Column:
    name, unit, dtype = _METRIC_KINDS[port]
    return Column(name, "metrics", port, unit, dtype)


_SPEC: dict[str, list[Column]] = {
    "metrics": [_metric(m) for m in METRIC_OUTPUTS]
    + [Column("converged", "grid", "converged", "1", FLAG),
       Column("n_iter", "grid", "n_iter", "1", COUNT),
       Column("n_clipped", "controller", "n_clipped", "1", COUNT)],
    "buses": [Column("vm_pu", "grid", "vm_pu", "p.u.")],
    "generators": [Column("p_set_mw", "controller", "gen_p_mw", "MW"),
                   Column("vm_set_pu", "controller", "gen_vm_pu", "p.u."),
                   Column("p_mw", "grid", "gen_p_mw", "MW"),
                   Column("q_mvar", "grid", "gen_q_mvar", "MVAr"),
                   Column("in_service", "grid", "gen_in_service", "1", FLAG)],
    "renewables": [Column("p_avail_mw", "controller", "p_avail_mw", "MW"),
                   Column("p_mw", "grid", "gen_p_mw", "MW")],
    "branches": [Column("loading_percent", "grid", "branch_loading_percent", "%")],
}
_INDEX_UNITS = {"t_h": "h", "scenario": "1", "hour_of_year": "h"}
MAX_BYTES = 4 * 2 ** 30


def _device_columns(twin) -> list[Column]:
    """The ``devices`` table's columns: each device's outputs of one value per scenario.

    A device's port declares its unit but not whether it counts or flags anything, so
    every one is recorded as a float (a battery's are all measured quantities).
    """
    plant = getattr(twin, "plant", None)
    devices = plant.devices if plant is not None else {}
    return [Column(f"{name}_{p.name}", name, p.name, p.unit) for name, cls in devices.items()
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
            for column in self.spec[table]:
                sel = ren if table == "renewables" else None
                width = self._width(table, net, sel)
                shape = (self.hours, b) if width is None else (self.hours, b, width)
                size += int(np.prod(shape)) * column.dtype.itemsize
                if size > max_bytes:
                    raise ValueError(f"recording table {table!r} for {b} scenarios x "
                                     f"{self.hours} h needs more than {max_bytes / 2 ** 30:g} "
                                     "GiB; record fewer tables (outputs.tables: [metrics])")
                arr = np.zeros(shape, column.dtype)
                self.arrays[(table, column.name)] = arr
                self._probes.append((arr, column.component, column.port, sel))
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
        """Wall time of each hour's parts, seconds (all scenarios of the hour together), and
        ``compile_s``: the time the power flow's kernels took to make ready before the first
        hour recorded (compiled, or loaded from numba's cache), apart from that hour's work."""
        n = self.filled
        t = self.timing[:n]
        compile_s = np.zeros(n)
        kernels = getattr(self.twin, "kernels", None)
        if n and kernels is not None:
            compile_s[0] = kernels.seconds
        return pd.DataFrame({"t_h": (self.t0_h + np.arange(n)).astype(np.int64),
                             "controller_s": t[:, 0], "power_flow_s": t[:, 1],
                             "other_components_s": t[:, 2], "compile_s": compile_s})

    def table(self, name: str) -> pd.DataFrame:
        """The long table of ``name`` over the hours recorded so far (dtypes: :meth:`units`)."""
        n, b = self.filled, self.twin.n_scenarios
        t_h = np.repeat(self.t0_h + np.arange(n), b).astype(np.int64)
        scen = np.tile(np.arange(b, dtype=np.int64), n)
        hour = np.tile(np.asarray(self.twin.start_hours, dtype=np.int64), n) + t_h
        start = np.datetime64(self.twin.scenario.outputs.start_date, "h")
        data = {"t_h": t_h, "scenario": scen, "hour_of_year": hour % HOURS_PER_YEAR,
                "timestamp": (start + hour.astype("timedelta64[h]")).astype("datetime64[ns]")}
        for key, column, j in self._layout(name):
            arr = self.arrays[(name, column.name)][:n]
            data[key] = arr.reshape(-1) if j is None else arr.reshape(n * b, arr.shape[-1])[:, j]
        if name == "renewables":
            for unit in self.columns[name]:
                data[f"curtailed_mw_{unit}"] = np.maximum(
                    data[f"p_avail_mw_{unit}"] - data[f"p_mw_{unit}"], 0.0)
        return pd.DataFrame(data)

    def units(self, name: str) -> dict[str, str]:
        """The unit of each column of :meth:`table` ``name`` but ``timestamp`` (its type says it)."""
        out = dict(_INDEX_UNITS)
        out.update({key: column.unit for key, column, _ in self._layout(name)})
        if name == "renewables":
            out.update({f"curtailed_mw_{unit}": "MW" for unit in self.columns[name]})
        return out

    def _layout(self, name: str):
        """(column name, recorded port, position along the bus or unit axis or None) of ``name``."""
        for column in self.spec[name]:
            if name not in self.columns:
                yield column.name, column, None
                continue
            for j, unit in enumerate(self.columns[name]):
                yield (unit if name == "buses" else f"{column.name}_{unit}"), column, j


def arrow_table(df: pd.DataFrame, units: dict[str, str]):
    """``df`` as a :class:`pyarrow.Table` whose fields carry their unit (``{b"unit": b"MW"}``).

    pandas' own ``to_parquet`` writes no field metadata; the pandas metadata that
    ``read_parquet`` uses to restore the frame is kept.
    """
    import pyarrow as pa  # type: ignore[import-untyped]

    table = pa.Table.from_pandas(df, preserve_index=False)
    fields = [f.with_metadata({b"unit": units[f.name].encode()}) if f.name in units else f
              for f in table.schema]
    return table.cast(pa.schema(fields, metadata=table.schema.metadata))
