# Robustness against flight time: sweep the sensitivity weight w on S_x = dx/dCD0 and
# fly every plan at the same 100 draws of CD0 over P (robust-traj campaign).
format: robust_traj_ros/campaign/1
name: pareto_weights
description: w_x sweep, cases 1 (open loop) and 3 (predicted update), tf against x deviation
problem:
  config: ../uav_climb.yaml
cases: [1, 3]
plan_options: flight
sweep:
  mode: product
  points:
    ocp.sensitivity_weights.x.CD0: [0.0, 2.0e-7, 2.0e-6, 2.0e-5, 2.0e-4]
dispersions:
  CD0: {dist: uniform}
samples: 100
seed: 7
loop:
  simulator: flown
  estimator: true
execution:
  batch_size: 50
