# Regression suite over the bundled networks: `tsdit-sumo regress networks/suite.yaml --out runs/regress`.
# Paths are relative to this file. Baseline: networks/suite-baseline.json (--update-baseline rewrites it).
# 4 scenarios x 3 policies x 1 seed, 600 steps (60 s) each: about two minutes on 2 cores.
name: bundled
description: native SUMO, constant-velocity and the bundled TSDiT checkpoint on the four bundled networks
steps: 600
seeds: [0]
policies: [sumo, cv, tsdit]
learned: all
scenarios:
  - grid/grid.sumocfg
  - arterial/arterial.sumocfg
  - highway/highway.sumocfg
  - roundabout/roundabout.sumocfg
metrics:
  # safety counts: a few events of slack, or 20 %, whichever is larger
  events.collisions: {abs: 2, rel: 0.2, worse: higher}
  events.teleports: {abs: 1, rel: 0.2, worse: higher}
  events.emergency_brakes: {abs: 3, rel: 0.2, worse: higher}
  monitor.all.collisions: {abs: 2, rel: 0.2, worse: higher}
  monitor.all.offroad_events: {abs: 2, rel: 0.2, worse: higher}
  monitor.all.red_light_violations: {abs: 3, rel: 0.2, worse: higher}
  # traffic: 5 % less speed or distance is a regression
  traffic.mean_speed_mps: {rel: 0.05, worse: lower}
  vehicle_km: {rel: 0.05, worse: lower}
