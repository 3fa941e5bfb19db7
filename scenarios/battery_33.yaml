# IEEE 33-bus year with a 2 MWh / 0.5 MW battery at bus 18 (the end of the main feeder),
# on its own rule (charge from export, discharge above 0.3 MW of import); see
# twin/components/battery.py and twin/wiring.py for the plant section.
name: battery_33
network: ieee33
hours: 8760
seed: 33
description: year_33 with a battery at bus 18 on its own rule
start_hour: 0
controller: {name: nominal}
load: {model: rts79}
wind: {model: weibull, weibull_k: 2.0, weibull_c_m_s: 8.0, lag1_autocorr: 0.85}
solar: {model: lognormal, latitude_deg: 35.0}
evaluation: {episodes: 100, episode_hours: 100, seed: 7}
outputs: {tables: [metrics, buses, generators, renewables, devices], format: parquet, plots: true,
          checkpoint_every_h: 1000}
plant:
  components:
    battery:
      model: battery
      params: {bus: 18, e_max_mwh: 2.0, p_charge_max_mw: 0.5, p_discharge_max_mw: 0.5,
               s_max_mva: 0.6, eta_charge: 0.95, eta_discharge: 0.95, soc_min: 0.1,
               soc_max: 0.9, soc_initial: 0.5, self_discharge_per_h: 0.0001,
               peak_import_mw: 0.3}
  connections:
    - {from: load.p_load_mw, to: battery.p_load_mw}
    - {from: controller.gen_p_mw, to: battery.gen_p_mw}
    - {from: thermal.p_mw, to: battery.thermal_p_mw}
    - {from: grid.p_loss_mw, to: battery.p_loss_mw, delayed: true}
    - {from: battery.bus_p_mw, to: grid.bus_p_inj_mw}
    - {from: battery.bus_q_mvar, to: grid.bus_q_inj_mvar}
