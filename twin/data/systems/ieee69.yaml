# The modified IEEE 69-bus radial distribution system of the paper (Table ieee_model):
# MATPOWER case69 (Baran & Wu 1989) with 3 thermal, 10 wind and 10 PV units.
#
# The paper gives the counts of units but not where they sit or how large they are.
# The choices below follow three rules, stated once here and applied in every system file:
#   1. Spread: units sit on every feeder and lateral, towards their ends, where a unit
#      changes voltages most (the base case's lowest voltages are at the feeder ends).
#      One unit per bus, never at the substation (bus 1, the slack).
#   2. Renewables can exceed the load: the wind and PV ratings add up to about 1.35x
#      the peak load (here 5.0 MW against 3.80 MW), so at high availability the feeder
#      exports, voltages rise and curtailment becomes a real choice.
#   3. Thermal units can carry the load alone: their ratings add up to more than the
#      peak load plus losses (here 4.2 MW against 3.80 + 0.22 MW).
system: ieee69
description: MATPOWER case69 (Baran & Wu 1989) with 3 thermal, 10 wind and 10 PV units
case: case69
base_mva: 100          # the paper's base (the case file uses 10 MVA; voltages do not change)
base_kv: 12.66
slack_vm_pu: 1.0       # substation voltage, as in the case file
load_vm_pu: [0.95, 1.05]   # Eq. cons_load_voltage: the usual +-5 % band of distribution codes

# rateA is zero (unrated) in the case file. Rating rule: each branch is rated at twice
# its apparent-power flow in the published base case (peak load, no units), and at
# least 0.5 MVA. Twice the peak flow is the headroom a planner leaves on a feeder. The
# floor is about the output of the wind and PV units that share one lateral, so a
# lateral's own units at full output into an unloaded lateral do not overload its
# thinnest branch. Reverse flows and the reactive power that voltage-holding units draw
# can still overload branches: that is the hosting limit a controller has to respect.
branch_rating:
  rule: peak_flow_margin
  factor: 2.0
  min_mva: 0.5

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
  # thermal: the 1.24 MW load at bus 61 on lateral 53-65, the main feeder at bus 11
  # before its long tail, and lateral 47-50 (385 kW at buses 49 and 50)
  - {name: T1, kind: thermal, bus: 61, p_max_mw: 1.6}
  - {name: T2, kind: thermal, bus: 11, p_max_mw: 1.4}
  - {name: T3, kind: thermal, bus: 49, p_max_mw: 1.2}
  # wind: the ends of the main feeder (27) and of laterals 28-35, 36-46, 53-65, 68-69,
  # 51-52, and mid-feeder sites
  - {name: W1,  kind: wind, bus: 27, p_max_mw: 0.3}
  - {name: W2,  kind: wind, bus: 35, p_max_mw: 0.3}
  - {name: W3,  kind: wind, bus: 46, p_max_mw: 0.3}
  - {name: W4,  kind: wind, bus: 65, p_max_mw: 0.3}
  - {name: W5,  kind: wind, bus: 18, p_max_mw: 0.3}
  - {name: W6,  kind: wind, bus: 22, p_max_mw: 0.3}
  - {name: W7,  kind: wind, bus: 40, p_max_mw: 0.3}
  - {name: W8,  kind: wind, bus: 57, p_max_mw: 0.3}
  - {name: W9,  kind: wind, bus: 69, p_max_mw: 0.3}
  - {name: W10, kind: wind, bus: 52, p_max_mw: 0.3}
  # PV: beside the wind sites on the same feeders, and on laterals 47-50 and 66-67
  - {name: S1,  kind: pv, bus: 24, p_max_mw: 0.2}
  - {name: S2,  kind: pv, bus: 31, p_max_mw: 0.2}
  - {name: S3,  kind: pv, bus: 43, p_max_mw: 0.2}
  - {name: S4,  kind: pv, bus: 63, p_max_mw: 0.2}
  - {name: S5,  kind: pv, bus: 15, p_max_mw: 0.2}
  - {name: S6,  kind: pv, bus: 20, p_max_mw: 0.2}
  - {name: S7,  kind: pv, bus: 50, p_max_mw: 0.2}
  - {name: S8,  kind: pv, bus: 55, p_max_mw: 0.2}
  - {name: S9,  kind: pv, bus: 67, p_max_mw: 0.2}
  - {name: S10, kind: pv, bus: 59, p_max_mw: 0.2}
