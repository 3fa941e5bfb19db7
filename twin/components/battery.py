"""A battery storage at one bus of the feeder: energy, power limits, efficiencies, an inverter.

Each hour the battery charges ``p_charge_mw`` or discharges ``p_discharge_mw`` (AC side, never
both) and injects ``p_mw = p_discharge_mw - p_charge_mw`` and ``q_mvar`` at its bus, which the
grid's power flow takes through its ``bus_p_inj_mw`` / ``bus_q_inj_mvar`` inputs. The stored
energy follows (dt_h hours, self-discharge a fraction ``self_discharge_per_h`` of the stored
energy per hour)::

    e' = e - self_discharge_per_h * dt_h * e + eta_charge * p_charge * dt_h
           - p_discharge * dt_h / eta_discharge

inside ``[soc_min, soc_max] * e_max_mwh`` (a charge or discharge that would leave it is cut
to the limit; where self-discharge alone would take it below ``soc_min``, the battery charges
what it takes to stay there, as a battery management system does). The power is held inside
the charge and discharge limits and the inverter rating ``s_max_mva``; Q within what the
rating leaves: ``q^2 <= s_max^2 - p^2``.

A controller sees it as a device (:class:`~twin.components.base.Device`: its state of charge
and the next hour's window ``p_lo_mw``..``p_hi_mw``) and may set ``p_set_mw`` and
``q_set_mvar``; a setpoint outside the window is held at its edge. Its own rule (where no
controller sets ``p_set_mw``: NaN or not wired): from the hour's same-hour inputs it estimates
the feeder's import (load + last hour's losses - renewable setpoints - thermal output);
it charges from an export (what the feeder would otherwise send upstream), and discharges
what the import exceeds ``peak_import_mw`` (the feeder's import peak); Q is ``q_mvar``.
The energy totals (charge, discharge, self-discharge) are its state, saved in checkpoints,
and :meth:`Battery.summary` gives them to the run's summary.

The hour is one function, :meth:`Battery.hour`, which changes nothing: the step runs it, and
so does the optimizers' hour model (:meth:`Battery.device_hour`, from the stored energy the
battery showed the controller), so that a candidate scores what the run records.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from twin.arrays import row_sum
from twin.components.base import Component, Device, Port
from twin.grid import Network

_N = ("bus",)


def _problem(problems: list[str], ok: bool, text: str) -> None:
    if not ok:
        problems.append(text)


class Battery(Component):
    """One battery at bus ``bus`` (the system file's bus number); see the module docstring."""

    ports = (
        Port("p_load_mw", "MW", "input", _N, "the hour's load per bus"),
        Port("gen_p_mw", "MW", "input", ("gen",), "the controller's setpoints"),
        Port("thermal_p_mw", "MW", "input", ("thermal",), "the thermal units' output"),
        Port("p_loss_mw", "MW", "input", (), "last hour's losses (delayed)"),
        Port("p_set_mw", "MW", "input", (), "a controller's request, + discharge (optional)"),
        Port("q_set_mvar", "MVAr", "input", (), "a controller's reactive request (optional)"),
        Port("p_mw", "MW", "output", (), "active injection at its bus, + discharging"),
        Port("q_mvar", "MVAr", "output", (), "reactive injection at its bus"),
        Port("bus_p_mw", "MW", "output", _N, "p_mw at its bus, 0 elsewhere"),
        Port("bus_q_mvar", "MVAr", "output", _N, "q_mvar at its bus, 0 elsewhere"),
        Port("p_charge_mw", "MW", "output", (), "AC power taken to charge"),
        Port("p_discharge_mw", "MW", "output", (), "AC power given by discharging"),
        Port("self_discharge_mw", "MW", "output", (), "energy lost to self-discharge per hour"),
        Port("e_mwh", "MWh", "output", (), "stored energy after the hour"),
        Port("soc", "1", "output", (), "state of charge after the hour, e / e_max"),
        Port("p_lo_mw", "MW", "output", (), "the next hour's lowest injection (charging most)"),
        Port("p_hi_mw", "MW", "output", (), "the next hour's highest injection"),
        Port("at_bus", "1", "output", _N, "1 at its bus, 0 elsewhere (where it injects)"),
    )
    device = Device(observe=("soc", "e_mwh", "p_lo_mw", "p_hi_mw", "at_bus"),
                    settable=("p_set_mw", "q_set_mvar"))
    """A controller sees its state of charge and the next hour's window, and may set P and Q."""

    def __init__(self, name: str, net: Network, *, bus: int, e_max_mwh: float = 1.0,
                 p_charge_max_mw: float = 0.5, p_discharge_max_mw: float = 0.5,
                 s_max_mva: float = 0.6, eta_charge: float = 0.95, eta_discharge: float = 0.95,
                 soc_min: float = 0.1, soc_max: float = 0.9, soc_initial: float = 0.5,
                 self_discharge_per_h: float = 0.0001, peak_import_mw: float = 2.0,
                 q_mvar: float = 0.0) -> None:
        super().__init__(name)
        problems: list[str] = []
        buses = net.bus_index
        _problem(problems, isinstance(bus, int) and not isinstance(bus, bool) and bus in buses,
                 f"bus: no bus {bus!r} in {net.name} (buses {min(buses)}..{max(buses)}); "
                 "give the system file's bus number")
        for key, value in (("e_max_mwh", e_max_mwh), ("s_max_mva", s_max_mva)):
            _problem(problems, value > 0, f"{key}: must be > 0, got {value}")
        for key, value in (("p_charge_max_mw", p_charge_max_mw),
                           ("p_discharge_max_mw", p_discharge_max_mw)):
            _problem(problems, value >= 0, f"{key}: must be >= 0, got {value}")
        for key, value in (("eta_charge", eta_charge), ("eta_discharge", eta_discharge)):
            _problem(problems, 0 < value <= 1, f"{key}: must be in (0, 1], got {value}")
        _problem(problems, 0 <= soc_min <= soc_max <= 1,
                 f"soc_min: must satisfy 0 <= soc_min <= soc_max <= 1, got {soc_min}, {soc_max}")
        _problem(problems, soc_min <= soc_initial <= soc_max,
                 f"soc_initial: must be in soc_min..soc_max ({soc_min}..{soc_max}), "
                 f"got {soc_initial}")
        _problem(problems, 0 <= self_discharge_per_h < 1,
                 f"self_discharge_per_h: must be in [0, 1), got {self_discharge_per_h}")
        if not problems:
            # the charge must be able to make up self-discharge at soc_min
            need = self_discharge_per_h * soc_min * e_max_mwh / eta_charge
            _problem(problems, p_charge_max_mw >= need,
                     f"p_charge_max_mw: must make up self-discharge at soc_min, >= {need:g}")
        if problems:
            raise ValueError("; ".join(problems))
        self.net = net
        self.bus = int(bus)
        self.bus_index = buses[self.bus]
        self.e_max_mwh = float(e_max_mwh)
        self.p_charge_max_mw = min(float(p_charge_max_mw), float(s_max_mva))
        self.p_discharge_max_mw = min(float(p_discharge_max_mw), float(s_max_mva))
        self.s_max_mva = float(s_max_mva)
        self.eta_charge, self.eta_discharge = float(eta_charge), float(eta_discharge)
        self.e_min_mwh, self.e_hi_mwh = soc_min * self.e_max_mwh, soc_max * self.e_max_mwh
        self.e_initial_mwh = soc_initial * self.e_max_mwh
        self.self_discharge_per_h = float(self_discharge_per_h)
        self.peak_import_mw = float(peak_import_mw)
        self.q_mvar = float(q_mvar)
        self.renewable = np.flatnonzero(np.array(net.gens.kind) != "thermal")

    # -- protocol -------------------------------------------------------------------------
    def _setup(self) -> None:
        b = self.n_scenarios
        self._e = np.full(b, self.e_initial_mwh)
        self._totals = {k: np.zeros(b) for k in ("charge_mwh", "discharge_mwh",
                                                  "self_discharge_mwh")}
        self._publish(np.zeros(b), np.zeros(b), np.zeros(b), np.zeros(b))

    def _step(self, t_h: float, dt_h: float) -> None:
        out, loss = self.hour(self._e, self._in, dt_h)
        self._e = out["e_mwh"].copy()
        t = self._totals
        t["charge_mwh"] = t["charge_mwh"] + out["p_charge_mw"] * dt_h
        t["discharge_mwh"] = t["discharge_mwh"] + out["p_discharge_mw"] * dt_h
        t["self_discharge_mwh"] = t["self_discharge_mwh"] + loss
        self._out = out

    def hour(self, e_mwh: np.ndarray, inp: Mapping, dt_h: float = 1.0
             ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """One hour from the stored energy ``e_mwh`` (B,) and the inputs ``inp`` (this
        component's input ports): its outputs (the stored energy after the hour among them)
        and the hour's self-discharge, MWh. Changes nothing: the step and the optimizers'
        hour model (:meth:`device_hour`) both run the hour with it."""
        e = np.asarray(e_mwh, dtype=float)
        loss, c_min, c_max, d_max = self.window(e, dt_h)
        e0 = e - loss
        # a controller's setpoint where it gives one (not NaN), else the battery's own rule
        given = np.broadcast_to(np.asarray(inp.get("p_set_mw", np.nan), float), e.shape)
        want = np.where(np.isnan(given), self.rule_p_mw(inp), given)
        p = np.clip(want, -c_max, d_max)
        p = np.where(c_min > 0, -np.maximum(c_min, -p), p)          # make up self-discharge
        charge, discharge = np.maximum(-p, 0.0), np.maximum(p, 0.0)
        e_new = e0 + self.eta_charge * charge * dt_h - discharge * dt_h / self.eta_discharge
        e_new = np.clip(e_new, self.e_min_mwh, self.e_hi_mwh)       # rounding only
        q_room = np.sqrt(np.maximum(self.s_max_mva ** 2 - p ** 2, 0.0))
        q_given = np.broadcast_to(np.asarray(inp.get("q_set_mvar", np.nan), float), e.shape)
        q_want = np.where(np.isnan(q_given), self.q_mvar, q_given)
        out = self._outputs(e_new, p, np.clip(q_want, -q_room, q_room), charge, discharge,
                            loss / dt_h)
        return out, loss

    def device_hour(self, seen: Mapping, inp: Mapping, dt_h: float = 1.0
                    ) -> dict[str, np.ndarray]:
        """The hour's outputs from what it showed the controller (``seen``: its stored energy
        ``e_mwh``) and the inputs ``inp``: :meth:`hour`, for :class:`twin.hour.HourModel`."""
        return self.hour(seen["e_mwh"], inp, dt_h)[0]

    def window(self, e_mwh: np.ndarray, dt_h: float = 1.0):
        """The hour's self-discharge (MWh) and charge and discharge limits (MW, AC side) from
        the stored energy ``e_mwh``: ``(loss, c_min, c_max, d_max)``; ``c_min`` > 0 where the
        battery must charge to stay at soc_min."""
        loss = self.self_discharge_per_h * dt_h * e_mwh
        e0 = e_mwh - loss
        c_max = np.clip((self.e_hi_mwh - e0) / (self.eta_charge * dt_h), 0.0,
                        self.p_charge_max_mw)
        c_min = np.clip((self.e_min_mwh - e0) / (self.eta_charge * dt_h), 0.0, c_max)
        d_max = np.clip((e0 - self.e_min_mwh) * self.eta_discharge / dt_h, 0.0,
                        self.p_discharge_max_mw)
        return loss, c_min, c_max, d_max

    def rule_p_mw(self, inp: Mapping) -> np.ndarray:
        """(B,) its own rule: charge from an export, discharge above ``peak_import_mw``."""
        load = row_sum(inp["p_load_mw"])
        ren = row_sum(np.asarray(inp["gen_p_mw"])[:, self.renewable])
        thermal = row_sum(inp["thermal_p_mw"]) if "thermal_p_mw" in inp else 0.0
        loss = np.asarray(inp.get("p_loss_mw", 0.0), float)
        import_mw = load + loss - ren - thermal
        return np.where(import_mw < 0, import_mw,
                        np.maximum(import_mw - self.peak_import_mw, 0.0))

    def _publish(self, p, q, charge, discharge) -> None:
        self._out = self._outputs(self._e, p, q, charge, discharge, np.zeros(self.n_scenarios))

    def _outputs(self, e, p, q, charge, discharge, self_loss_mw) -> dict[str, np.ndarray]:
        """The output ports of an hour that leaves the stored energy ``e`` (B,)."""
        b, n = e.shape[0], self.net.n_bus
        bus_p, bus_q = np.zeros((b, n)), np.zeros((b, n))
        bus_p[:, self.bus_index] = p
        bus_q[:, self.bus_index] = q
        return {"p_mw": p, "q_mvar": q, "bus_p_mw": bus_p, "bus_q_mvar": bus_q,
                "p_charge_mw": charge, "p_discharge_mw": discharge,
                "self_discharge_mw": self_loss_mw, "e_mwh": e.copy(),
                "soc": e / self.e_max_mwh, **self._next_window(e)}

    def _next_window(self, e) -> dict[str, np.ndarray]:
        """The next hour's reachable injection from the stored energy ``e``: [-c_max, d_max],
        or -c_min at most where it must charge."""
        _, c_min, c_max, d_max = self.window(e)
        at = np.zeros((e.shape[0], self.net.n_bus))
        at[:, self.bus_index] = 1.0
        return {"p_lo_mw": -c_max, "p_hi_mw": np.where(c_min > 0, -c_min, d_max), "at_bus": at}

    def summary(self) -> dict:
        """Energy totals per scenario (mean over scenarios), MWh, and the balance's residual:
        stored change - (charge * eta_c - discharge / eta_d - self-discharge)."""
        t = self._totals
        change = self._e - self.e_initial_mwh
        residual = change - (self.eta_charge * t["charge_mwh"]
                             - t["discharge_mwh"] / self.eta_discharge
                             - t["self_discharge_mwh"])
        return {"bus": self.bus, "charge_mwh": float(t["charge_mwh"].mean()),
                "discharge_mwh": float(t["discharge_mwh"].mean()),
                "self_discharge_mwh": float(t["self_discharge_mwh"].mean()),
                "stored_change_mwh": float(change.mean()),
                "balance_residual_mwh": float(np.abs(residual).max())}

    def _get_state(self) -> dict:
        return {"e_mwh": self._e.copy(), **{k: v.copy() for k, v in self._totals.items()}}

    def _set_state(self, state: Mapping) -> None:
        self._e = np.array(state["e_mwh"], dtype=float)
        self._totals = {k: np.array(state[k], dtype=float) for k in self._totals}
