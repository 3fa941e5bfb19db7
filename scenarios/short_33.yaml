# Two days of the 33-bus system with a thermal-unit failure: the scenario the tests run.
name: short_33
network: ieee33
start_hour: 4000
hours: 48
seed: 3
controller: nominal
faults:
  - {generator: T1, start_h: 10, duration_h: 6}
  - {generator: W2, start_h: 20, duration_h: 3}
evaluation: {episodes: 8, episode_hours: 24, seed: 1}
outputs: {format: csv, checkpoint_every_h: 12}
