"""Export a twin :class:`~twin.grid.network.Network` to pandapower, an independent solver.

This is for cross-checking twin's power flow (and for benchmarking it)
against pandapower: :func:`to_pandapower` builds an equivalent pandapower
network at one operating point, so that ``pandapower.runpp`` and
:func:`twin.grid.solve` can be compared bus by bus and branch by branch;
:func:`set_operating_point` moves a built network to another point in place
(building one costs far more than solving it). pandapower is a
test/bench-only dependency, imported only when called.

Index correspondence of the built network:

- pandapower bus ``i`` is twin's internal bus ``i`` (``name`` = the file's bus number);
- pandapower load ``i`` is the load of bus ``i`` (every bus has one, zero where unloaded);
- pandapower line ``k`` is twin's branch row ``k`` (open branches are lines with
  ``in_service=False``);
- each twin generator is a pandapower ``gen`` (voltage-controlling units) or an
  ``sgen`` (PQ units) named ``net.gens.name[j]``, in twin's order within each
  table; :func:`generator_elements` gives the (table, index) of each.

Branches are lines, so tap changers and phase shifters are not exported.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from twin.grid.network import Network

if TYPE_CHECKING:  # pragma: no cover
    import pandapower

BIG_I_KA = 1e6
"""Line current rating given to pandapower: twin's ratings are in MVA and checked by twin."""


def to_pandapower(net: Network, *, p_load_mw=None, q_load_mvar=None, gen_p_mw=None,
                  gen_vm_pu=None, gen_q_mvar=None,
                  voltage_control=None) -> "pandapower.pandapowerNet":
    """An equivalent pandapower network of ``net`` at one operating point.

    Parameters
    ----------
    p_load_mw, q_load_mvar : array (n_bus,), optional
        Bus loads; default the case's loads.
    gen_p_mw, gen_vm_pu : array (n_gen,), optional
        Active power of every unit and the voltage setpoint of the
        voltage-controlling ones; default the network's setpoints.
    gen_q_mvar : array (n_gen,), optional
        Reactive power of the PQ units; default their setpoints.
    voltage_control : bool array (n_gen,), optional
        Which units hold their bus voltage (a pandapower ``gen``) instead of
        injecting a set q (an ``sgen``); default ``net.gens.voltage_control``.

    Reactive limits are passed to pandapower where finite but are only
    enforced if ``runpp`` is called with ``enforce_q_lims=True`` (twin's
    :func:`~twin.grid.solve` does not enforce them by default).

    Raises
    ------
    ImportError
        pandapower is not installed.
    NotImplementedError
        An in-service branch has an off-nominal tap or a phase shift.
    """
    pp = _import_pandapower()
    _check_supported(net)
    pv = _voltage_control(net, voltage_control)
    ppnet = pp.create_empty_network(name=net.name, sn_mva=float(net.base_mva))
    _add_buses(pp, ppnet, net)
    _add_lines(pp, ppnet, net)
    pp.create_ext_grid(ppnet, bus=int(net.slack), vm_pu=float(net.slack_vm_pu), va_degree=0.0,
                       name="slack")
    pp.create_loads(ppnet, buses=np.arange(net.n_bus), p_mw=0.0, q_mvar=0.0,
                    index=np.arange(net.n_bus))
    _add_shunts(pp, ppnet, net)
    _add_generators(pp, ppnet, net, pv)
    set_operating_point(ppnet, net, p_load_mw=p_load_mw, q_load_mvar=q_load_mvar,
                        gen_p_mw=gen_p_mw, gen_vm_pu=gen_vm_pu, gen_q_mvar=gen_q_mvar,
                        voltage_control=pv)
    return ppnet


def set_operating_point(ppnet: "pandapower.pandapowerNet", net: Network, *, p_load_mw=None,
                        q_load_mvar=None, gen_p_mw=None, gen_vm_pu=None, gen_q_mvar=None,
                        voltage_control=None) -> None:
    """Set the loads and generator setpoints of ``ppnet`` (built by :func:`to_pandapower`) in place.

    Arguments as :func:`to_pandapower`; one left out takes the network's
    default, not the previous point's value. ``voltage_control`` must be the
    one the network was built with.
    """
    gens = net.gens
    pv = _voltage_control(net, voltage_control)
    p_load = _vector(p_load_mw, net.p_load_mw, net.n_bus, "p_load_mw")
    q_load = _vector(q_load_mvar, net.q_load_mvar, net.n_bus, "q_load_mvar")
    gen_p = _vector(gen_p_mw, gens.p_set_mw, net.n_gen, "gen_p_mw")
    gen_vm = _vector(gen_vm_pu, gens.vm_set_pu, net.n_gen, "gen_vm_pu")
    gen_q = _vector(gen_q_mvar, gens.q_set_mvar, net.n_gen, "gen_q_mvar")
    if len(ppnet.gen) != pv.sum() or len(ppnet.sgen) != (~pv).sum():
        raise ValueError("voltage_control differs from the one the pandapower network was "
                         "built with")
    ppnet.load["p_mw"] = p_load
    ppnet.load["q_mvar"] = q_load
    ppnet.gen["p_mw"] = gen_p[pv]
    ppnet.gen["vm_pu"] = gen_vm[pv]
    ppnet.sgen["p_mw"] = gen_p[~pv]
    ppnet.sgen["q_mvar"] = gen_q[~pv]


def generator_elements(net: Network, voltage_control=None) -> list[tuple[str, int]]:
    """For each twin generator, the pandapower table (``gen`` or ``sgen``) and index built for it.

    ``voltage_control`` as given to :func:`to_pandapower`.
    """
    out: list[tuple[str, int]] = []
    n_gen = n_sgen = 0
    for pv in _voltage_control(net, voltage_control):
        if pv:
            out.append(("gen", n_gen))
            n_gen += 1
        else:
            out.append(("sgen", n_sgen))
            n_sgen += 1
    return out


# -- building blocks ----------------------------------------------------------------


def _import_pandapower() -> Any:
    try:
        import pandapower as pp
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("twin.grid.interop needs pandapower, a test/benchmark-only "
                          "dependency of twin: pip install pandapower") from exc
    return pp


def _check_supported(net: Network) -> None:
    on = np.asarray(net.in_service, dtype=bool)
    rows = np.flatnonzero(on & ((net.tap != 1.0) | (net.shift_rad != 0.0)))
    if rows.size:
        k = int(rows[0])
        raise NotImplementedError(
            f"{net.name}: branch row {k + 1} has tap {net.tap[k]:g} / shift "
            f"{math.degrees(net.shift_rad[k]):g} deg; only lines are exported to pandapower, "
            "not transformers")


def _voltage_control(net: Network, value) -> np.ndarray:
    pv = np.asarray(net.gens.voltage_control if value is None else value, dtype=bool)
    if pv.shape != (net.n_gen,):
        raise ValueError(f"voltage_control: expected shape ({net.n_gen},), got {pv.shape}")
    return pv


def _vector(value, default: np.ndarray, width: int, name: str) -> np.ndarray:
    arr = np.asarray(default if value is None else value, dtype=float)
    if arr.shape != (width,):
        raise ValueError(f"{name}: expected shape ({width},), got {arr.shape}")
    return arr


def _add_buses(pp, ppnet, net: Network) -> None:
    pp.create_buses(ppnet, net.n_bus, vn_kv=net.base_kv.astype(float), index=np.arange(net.n_bus),
                    name=[str(int(b)) for b in net.bus_id], min_vm_pu=net.vm_min_pu.astype(float),
                    max_vm_pu=net.vm_max_pu.astype(float))


def _z_base_ohm(base_kv: np.ndarray, base_mva: float) -> np.ndarray:
    return base_kv ** 2 / base_mva


def _add_lines(pp, ppnet, net: Network) -> None:
    """One 1 km line per branch row, impedance in ohms on the from-bus base voltage.

    pandapower converts a line back to p.u. with its from-bus ``vn_kv`` and
    ``sn_mva`` = ``base_mva``, so the exported branch has exactly twin's p.u. values.
    """
    if net.n_branch == 0:
        return
    z_base = _z_base_ohm(net.base_kv[net.f_bus].astype(float), float(net.base_mva))
    c_nf = net.b_pu / z_base / (2.0 * math.pi * float(ppnet.f_hz)) * 1e9
    names = [f"{int(net.bus_id[f])}-{int(net.bus_id[t])}" for f, t in zip(net.f_bus, net.t_bus)]
    pp.create_lines_from_parameters(
        ppnet, from_buses=net.f_bus.astype(int), to_buses=net.t_bus.astype(int), length_km=1.0,
        r_ohm_per_km=net.r_pu * z_base, x_ohm_per_km=net.x_pu * z_base, c_nf_per_km=c_nf,
        max_i_ka=BIG_I_KA, index=np.arange(net.n_branch), in_service=net.in_service.astype(bool),
        name=names)


def _add_shunts(pp, ppnet, net: Network) -> None:
    """Bus shunts; pandapower's shunt ``q_mvar`` is consumed, twin's ``bs_mvar`` injected."""
    buses = np.flatnonzero((net.gs_mw != 0) | (net.bs_mvar != 0))
    if buses.size:
        pp.create_shunts(ppnet, buses=buses, p_mw=net.gs_mw[buses], q_mvar=-net.bs_mvar[buses])


def _finite_or_nan(a: np.ndarray) -> np.ndarray:
    """pandapower's "no limit" is NaN."""
    a = np.asarray(a, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def _add_generators(pp, ppnet, net: Network, voltage_control: np.ndarray) -> None:
    """The units as ``gen`` (voltage control) and ``sgen`` (PQ), setpoints zero until set."""
    g = net.gens
    pv = np.flatnonzero(voltage_control)
    pq = np.flatnonzero(~voltage_control)
    if pv.size:
        pp.create_gens(ppnet, buses=g.bus[pv].astype(int), p_mw=0.0, vm_pu=1.0,
                       name=[g.name[j] for j in pv], min_q_mvar=_finite_or_nan(g.q_min_mvar[pv]),
                       max_q_mvar=_finite_or_nan(g.q_max_mvar[pv]), index=np.arange(pv.size))
    if pq.size:
        pp.create_sgens(ppnet, buses=g.bus[pq].astype(int), p_mw=0.0, q_mvar=0.0,
                        name=[g.name[j] for j in pq], index=np.arange(pq.size))
