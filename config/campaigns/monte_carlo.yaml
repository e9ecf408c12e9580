# Monte Carlo dispersion of the flown climb (robust-traj campaign, docs/campaign.md).
# The plans are the problem file's (CD0 +-30 % is the plan's uncertainty model); the
# draws set the TRUE vehicle: CD0 over P, and mass and maximum thrust that the plan and
# the in-loop EKF do not know about (truth-only dispersions).
format: robust_traj_ros/campaign/1
name: monte_carlo
description: CD0 over P, mass and thrust dispersed, cases 0-3 flown at 50 Hz with the EKF
problem:
  config: ../uav_climb.yaml        # relative to this file, or a shipped config name
cases: [0, 1, 2, 3]
plan_options: flight               # cases 2, 3 with the flight options (as robust-traj stress)
dispersions:
  CD0:  {dist: uniform}                                         # on P = [0.0105, 0.0195]
  m:    {dist: normal, sigma: 0.1, clip: true, lower: 5.7, upper: 6.3}   # kg, truth only
  Tmax: {dist: normal, sigma_rel: 0.02}                         # N, unclipped, truth only
samples: 200                       # draws per case (no grid)
seed: 2024
loop:
  simulator: flown                 # sampled controller + saturating actuators + noise
  rate_hz: 50
  estimator: true                  # the CD0 EKF in the loop
  noise_std: {h: 0.05, V: 0.05}
execution:
  batch_size: 50                   # draws per task
report:
  ellipse: [x, h]                  # final-deviation dispersion ellipse
