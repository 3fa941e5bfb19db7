# A year of the modified IEEE 118-bus system on measured data: the RTS-GMLC 2020 hourly
# load of area 1 (normalised by its peak), wind and utility PV plants (normalised by rating).
name: replay_118
description: IEEE 118-bus, 8760 h replaying RTS-GMLC 2020 load, wind and PV
network: ieee118
hours: 8760
seed: 118
controller: {name: nominal}
load: {model: replay, area: 1}
wind: {model: replay}
solar: {model: replay}
outputs: {tables: [metrics, buses, generators, renewables], format: parquet}
