"""How much can go wrong on each system under the ``nominal`` controller, over a year.

``python bench/control_matters.py [--hours N] [--systems 33,69,118]`` runs each
``scenarios/year_<n>.yaml`` with ``nominal`` (every voltage setpoint 1.0 p.u.)
and prints the share of hours with each violated constraint class, reverse
power flow at the substation and renewables above load. It then re-solves the
same hours with every unit at unity power factor (q = 0, no voltage holding),
the opposite extreme of voltage control: if both extremes violate something,
the setpoints a controller picks decide the reward, which is what a grid for
comparing controllers needs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from twin.build import build
from twin.grid import solve_batch
from twin.recorder import Recorder
from twin.scenario import load_scenario

ROOT = Path(__file__).parents[1]


def shares(system: str, hours: int) -> dict:
    sc = load_scenario(ROOT / "scenarios" / f"year_{system}.yaml", hours=hours)
    tw = build(sc)
    tw.setup()
    loads = []
    rec = Recorder(tw, ["metrics", "generators"], hours)
    tw.run(hours, [rec, lambda t, o: loads.append((o["load"]["p_load_mw"][0].copy(),
                                                   o["load"]["q_load_mvar"][0].copy()))])
    a = {k[1]: v[:, 0] for k, v in rec.arrays.items()}
    out = {"nominal " + k: float(np.mean(a[k])) for k in
           ("load_voltage", "gen_q", "branch_rating", "power_balance")}
    out["nominal reverse_flow"] = float(np.mean(a["p_slack_mw"] < 0))
    out["nominal renewables>load"] = float(np.mean(a["p_renewable_avail_mw"] > a["p_load_mw"]))
    net = tw.net
    p_load = np.array([x[0] for x in loads])
    q_load = np.array([x[1] for x in loads])
    on = a["in_service"].astype(bool)
    res = solve_batch(net, p_load_mw=p_load, q_load_mvar=q_load, gen_p_mw=a["p_mw"],
                      gen_q_mvar=np.zeros_like(a["p_mw"]), gen_in_service=on,
                      voltage_control=np.zeros_like(on))
    ok = res.converged
    vm_bad = res.vm_violation.any(axis=1) & ok
    out["unity-pf load_voltage"] = float(np.mean(vm_bad))
    out["unity-pf branch_rating"] = float(np.mean(res.branch_overload.any(axis=1) & ok))
    out["unity-pf power_balance"] = float(np.mean(~ok))
    out["unity-pf vm_min_pu (median)"] = float(np.median(res.vm_pu.min(axis=1)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=int, default=8760)
    ap.add_argument("--systems", default="33,69,118")
    args = ap.parse_args()
    systems = args.systems.split(",")
    rows = {s: shares(s, args.hours) for s in systems}
    keys = list(next(iter(rows.values())))
    print(f"share of {args.hours} hours (scenarios/year_<n>.yaml, seed of the file)")
    print(f"{'':32s}" + "".join(f"{'ieee' + s:>10s}" for s in systems))
    for k in keys:
        fmt = (lambda v: f"{v:10.3f}") if "vm_min" in k else (lambda v: f"{100 * v:9.1f}%")
        print(f"{k:32s}" + "".join(fmt(rows[s][k]) for s in systems))


if __name__ == "__main__":
    main()
