# The modified IEEE 118-bus radial distribution system of the paper (Table ieee_model):
# MATPOWER case118zh (Zhang et al. 2007) with 4 thermal, 15 wind and 15 PV units.
#
# The paper gives the counts of units but not where they sit or how large they are.
# The choices below follow three rules, stated once here and applied in every system file:
#   1. Spread: units sit on every feeder and lateral, towards their ends, where a unit
#      changes voltages most (the base case's lowest voltages are at the feeder ends).
#      One unit per bus, never at the substation (bus 1, the slack).
#   2. Renewables can exceed the load: the wind and PV ratings add up to about 1.35x
#      the peak load (here 30 MW against 22.71 MW), so at high availability the feeder
#      exports, voltages rise and curtailment becomes a real choice.
#   3. Thermal units can carry the load alone: their ratings add up to more than the
#      peak load plus losses (here 26 MW against 22.71 + 1.30 MW).
system: ieee118
description: MATPOWER case118zh (Zhang et al. 2007) with 4 thermal, 15 wind and 15 PV units
case: case118zh
base_mva: 100          # the paper's base (the case file uses 10 MVA; voltages do not change)
base_kv: 11
slack_vm_pu: 1.0       # substation voltage, as in the case file
load_vm_pu: [0.95, 1.05]   # Eq. cons_load_voltage: the usual +-5 % band of distribution codes

# rateA is zero (unrated) in the case file. Rating rule: each branch is rated at twice
# its apparent-power flow in the published base case (peak load, no units), and at
# least 2.0 MVA. Twice the peak flow is the headroom a planner leaves on a feeder. The
# floor is about the output of the wind and PV units that share one lateral, so a
# lateral's own units at full output into an unloaded lateral do not overload its
# thinnest branch. Reverse flows and the reactive power that voltage-holding units draw
# can still overload branches: that is the hosting limit a controller has to respect.
branch_rating:
  rule: peak_flow_margin
  factor: 2.0
  min_mva: 2.0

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
  # thermal: one on each heavily loaded branch of the three feeders: 30-54 (from bus 31),
  # 66-77 (the lowest voltages of the base case; bus 70), 101-113 (bus 107) and 18-27 (bus 20)
  - {name: T1, kind: thermal, bus: 31,  p_max_mw: 7.0}
  - {name: T2, kind: thermal, bus: 70,  p_max_mw: 7.0}
  - {name: T3, kind: thermal, bus: 107, p_max_mw: 6.0}
  - {name: T4, kind: thermal, bus: 20,  p_max_mw: 6.0}
  # wind: the ends of the laterals (54, 77, 113, 27, 46, 62, 85, 99, 118, 17, 9, 37, 111, 88)
  # and one mid-lateral site (74)
  - {name: W1,  kind: wind, bus: 54,  p_max_mw: 1.2}
  - {name: W2,  kind: wind, bus: 77,  p_max_mw: 1.2}
  - {name: W3,  kind: wind, bus: 113, p_max_mw: 1.2}
  - {name: W4,  kind: wind, bus: 27,  p_max_mw: 1.2}
  - {name: W5,  kind: wind, bus: 46,  p_max_mw: 1.2}
  - {name: W6,  kind: wind, bus: 62,  p_max_mw: 1.2}
  - {name: W7,  kind: wind, bus: 85,  p_max_mw: 1.2}
  - {name: W8,  kind: wind, bus: 99,  p_max_mw: 1.2}
  - {name: W9,  kind: wind, bus: 118, p_max_mw: 1.2}
  - {name: W10, kind: wind, bus: 17,  p_max_mw: 1.2}
  - {name: W11, kind: wind, bus: 9,   p_max_mw: 1.2}
  - {name: W12, kind: wind, bus: 37,  p_max_mw: 1.2}
  - {name: W13, kind: wind, bus: 111, p_max_mw: 1.2}
  - {name: W14, kind: wind, bus: 74,  p_max_mw: 1.2}
  - {name: W15, kind: wind, bus: 88,  p_max_mw: 1.2}
  # PV: inside the same laterals, nearer the middle, one per lateral
  - {name: S1,  kind: pv, bus: 50,  p_max_mw: 0.8}
  - {name: S2,  kind: pv, bus: 72,  p_max_mw: 0.8}
  - {name: S3,  kind: pv, bus: 109, p_max_mw: 0.8}
  - {name: S4,  kind: pv, bus: 24,  p_max_mw: 0.8}
  - {name: S5,  kind: pv, bus: 42,  p_max_mw: 0.8}
  - {name: S6,  kind: pv, bus: 58,  p_max_mw: 0.8}
  - {name: S7,  kind: pv, bus: 82,  p_max_mw: 0.8}
  - {name: S8,  kind: pv, bus: 96,  p_max_mw: 0.8}
  - {name: S9,  kind: pv, bus: 116, p_max_mw: 0.8}
  - {name: S10, kind: pv, bus: 14,  p_max_mw: 0.8}
  - {name: S11, kind: pv, bus: 6,   p_max_mw: 0.8}
  - {name: S12, kind: pv, bus: 35,  p_max_mw: 0.8}
  - {name: S13, kind: pv, bus: 104, p_max_mw: 0.8}
  - {name: S14, kind: pv, bus: 68,  p_max_mw: 0.8}
  - {name: S15, kind: pv, bus: 93,  p_max_mw: 0.8}
