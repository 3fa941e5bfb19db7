# battery_33 with its battery swapped for the battery written in C, run as an FMU (FMI 2.0
# co-simulation; fmus/battery-fmi3.fmu is the FMI 3.0 build of the same source). Build both
# first with: python -m twin.fmu build-battery   (writes fmus/ in the working directory)
# The FMU takes the feeder's totals (load, renewable setpoints, thermal output) and last
# hour's losses, and gives its injection, which twin places at bus 18; the year equals
# battery_33's (tests/test_fmu_import.py). See docs/fmu.md and fmus/src/battery/README.md.
name: battery_fmu_33
network: ieee33
hours: 8760
seed: 33
description: battery_33 with the battery as an FMU written in C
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
      model: fmu
      params:
        path: fmus/battery-fmi2.fmu      # the scenario's folder first, then the working directory
        parameters: {e_max_mwh: 2.0, p_charge_max_mw: 0.5, p_discharge_max_mw: 0.5,
                     s_max_mva: 0.6, eta_charge: 0.95, eta_discharge: 0.95, soc_min: 0.1,
                     soc_max: 0.9, soc_initial: 0.5, self_discharge_per_h: 0.0001,
                     peak_import_mw: 0.3}
        ports:
          p_load_mw: {sum: load_mw, shape: [bus]}
          gen_p_mw: {sum: renewable_mw, shape: [gen], over: [W1, W2, W3, W4, W5, S1, S2, S3, S4, S5]}
          thermal_p_mw: {sum: thermal_mw, shape: [thermal]}
          p_loss_mw: p_loss_mw
          p_set_mw: p_set_mw
          q_set_mvar: q_set_mvar
          p_mw: p_mw
          q_mvar: q_mvar
          bus_p_mw: {var: p_mw, shape: [bus], at: B18}
          bus_q_mvar: {var: q_mvar, shape: [bus], at: B18}
          p_charge_mw: p_charge_mw
          p_discharge_mw: p_discharge_mw
          self_discharge_mw: self_discharge_mw
          e_mwh: e_mwh
          soc: soc
          p_lo_mw: p_lo_mw
          p_hi_mw: p_hi_mw
        device: {observe: [soc, e_mwh, p_lo_mw, p_hi_mw], settable: [p_set_mw, q_set_mvar]}
  connections:
    - {from: load.p_load_mw, to: battery.p_load_mw}
    - {from: controller.gen_p_mw, to: battery.gen_p_mw}
    - {from: thermal.p_mw, to: battery.thermal_p_mw}
    - {from: grid.p_loss_mw, to: battery.p_loss_mw, delayed: true}
    - {from: battery.bus_p_mw, to: grid.bus_p_inj_mw}
    - {from: battery.bus_q_mvar, to: grid.bus_q_inj_mvar}
