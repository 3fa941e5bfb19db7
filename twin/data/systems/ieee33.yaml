# The modified IEEE 33-bus radial distribution system of the paper (Table ieee_model):
# MATPOWER case33bw (Baran & Wu 1989) with 2 thermal, 5 wind and 5 PV units.
#
# The paper gives the counts of units but not where they sit or how large they are.
# The choices below follow three rules, stated once here and applied in every system file:
#   1. Spread: units sit on every feeder and lateral, towards their ends, where a unit
#      changes voltages most (the base case's lowest voltages are at the feeder ends).
#      One unit per bus, never at the substation (bus 1, the slack).
#   2. Renewables can exceed the load: the wind and PV ratings add up to about 1.35x
#      the peak load (here 5.0 MW against 3.715 MW), so at high availability the feeder
#      exports, voltages rise and curtailment becomes a real choice.
#   3. Thermal units can carry the load alone: their ratings add up to more than the
#      peak load plus losses (here 4.0 MW against 3.715 + 0.20 MW).
system: ieee33
description: IEEE 33-bus (case33bw) with 2 thermal, 5 wind and 5 PV units
case: case33bw
base_mva: 100          # the paper's base (the case file uses 10 MVA; voltages do not change)
base_kv: 12.66
slack_vm_pu: 1.0       # substation voltage, as in the case file
load_vm_pu: [0.95, 1.05]   # Eq. cons_load_voltage: the usual +-5 % band of distribution codes

# rateA is zero (unrated) in the case file. Rating rule: each branch is rated at twice
# its apparent-power flow in the published base case (peak load, no units), and at
# least 1.0 MVA. Twice the peak flow is the headroom a planner leaves on a feeder. The
# floor is about the output of the wind and PV units that share one lateral, so a
# lateral's own units at full output into an unloaded lateral do not overload its
# thinnest branch. Reverse flows and the reactive power that voltage-holding units draw
# can still overload branches: that is the hosting limit a controller has to respect.
branch_rating:
  rule: peak_flow_margin
  factor: 2.0
  min_mva: 1.0

defaults:
  thermal:
    # Synchronous units: minimum stable output 20 % of rating (paper Sec. II-C
    # shuts down only from the lower limit); a fixed reactive range of -0.4..0.6 of the
    # rating (under-/over-excited capability of a small synchronous machine).
    p_min_fraction: 0.2
    q_min_fraction: -0.4
    q_max_fraction: 0.6
    vm_pu: [0.95, 1.05]    # Eq. cons_gen_voltage_thermal
  wind:
    # Inverter-coupled: p from 0 (full curtailment) to the rating; |q| <= sqrt(S^2 - p^2)
    # with S = 1.15 x rated p (an oversized inverter, the middle of the usual 1.1-1.2).
    s_factor: 1.15
    vm_pu: [0.95, 1.05]    # Eq. cons_gen_voltage_wind
  pv:
    s_factor: 1.15
    vm_pu: [0.95, 1.05]    # Eq. cons_gen_voltage_solar

generators:
  # thermal: one on the main feeder before its long tail, one on the heavily loaded
  # lateral 23-25 (420 kW at buses 24 and 25)
  - {name: T1, kind: thermal, bus: 7,  p_max_mw: 2.0}
  - {name: T2, kind: thermal, bus: 24, p_max_mw: 2.0}
  # wind: the ends of the main feeder and of laterals 19-22 and 26-33, plus two mid-feeder sites
  - {name: W1, kind: wind, bus: 18, p_max_mw: 0.6}
  - {name: W2, kind: wind, bus: 22, p_max_mw: 0.6}
  - {name: W3, kind: wind, bus: 33, p_max_mw: 0.6}
  - {name: W4, kind: wind, bus: 14, p_max_mw: 0.6}
  - {name: W5, kind: wind, bus: 29, p_max_mw: 0.6}
  # PV: next to the wind sites on each feeder, and on lateral 23-25
  - {name: S1, kind: pv, bus: 16, p_max_mw: 0.4}
  - {name: S2, kind: pv, bus: 21, p_max_mw: 0.4}
  - {name: S3, kind: pv, bus: 25, p_max_mw: 0.4}
  - {name: S4, kind: pv, bus: 31, p_max_mw: 0.4}
  - {name: S5, kind: pv, bus: 11, p_max_mw: 0.4}
