# A year of hourly operation of the modified IEEE 118-bus system under the DDPG controller with
# the policy that ships for it (twin/data/policies/ieee118.safetensors, trained by twin.train):
# RTS-79 load shape (the case's load is the annual peak), Weibull wind and lognormal solar.
name: year_118
description: IEEE 118-bus, 8760 h, stochastic weather, DDPG controller (shipped policy)
network: ieee118
start_hour: 0
hours: 8760
seed: 118
controller: {name: ddpg, params: {checkpoint: ieee118}}
load: {model: rts79}
wind: {model: weibull, weibull_k: 2.0, weibull_c_m_s: 8.0, lag1_autocorr: 0.85}
solar: {model: lognormal, latitude_deg: 35.0}
evaluation: {episodes: 100, episode_hours: 100, seed: 7}
comparison: {controllers: [nominal, lqp, ip, hho, gwo, ddpg]}     # python -m twin.compare
outputs: {tables: [metrics, buses, generators, renewables], format: parquet, plots: true,
          checkpoint_every_h: 1000}
