# Parameters of the controller node and their defaults for the shipped problem
# (config/uav_climb.yaml), one comment each: description (type; range or choices).
# Those whose default comes from the problem file are commented out (the node takes
# the default of its config_file); uncomment one to fix it.
# Generated from the node's parameter table by
# `python -m robust_traj_ros.nodes.params_files`; do not edit by hand (a test compares).
# Use: <node>_node --ros-args --params-file <this file>, or parameters=[<this file>]
# in a launch file. The key /**/<node> matches any namespace.
/**/controller:
  ros__parameters:
    # problem YAML file, a path or a shipped config's name ('' = the shipped uav_climb.yaml)
    #   (string; read-only)
    config_file: ''
    # configure and activate at start, without a lifecycle manager (ros2 lifecycle, a launch
    #   file or the bringup drive the transitions otherwise) (bool; read-only)
    autostart: false
    # control rate [Hz]; a live change re-creates the timer (integer; [1, 1000])
    rate_hz: 50
    # control law (string; open_loop | feedback | predicted)
    mode: predicted
    # a state older than this is stale (feedback falls back to predicted) [s] (double; [0.001,
    #   60])
    state_timeout_s: 0.25
    # an estimate older than this is stale (the last valid one is kept, and the mode says so)
    #   [s] (double; [0.001, 3600])
    estimate_timeout_s: 2.0
    # predicted law with fixed_parameter instead of the estimate (bool)
    use_fixed_parameter: false
    # fixed parameter value(s) for ['CD0'], within P (double[]; 1 finite value(s) for ['CD0']
    #   within P: CD0 in [0.0105, 0.0195]; default: p0)
    # fixed_parameter: [0.015]
    # take the reference and the update at the middle of the hold interval (lead = 0.5 /
    #   rate_hz): a sample-and-hold command then acts centred on the plan (bool; default:
    #   flight.hold_compensation of the problem)
    # hold_compensation: true
    # none: use the estimate as it is; shrink: weight it by its confidence (docs/method.md 8.6;
    #   no usable variance: p0) (string; none | shrink; default: flight.estimate_weighting of
    #   the problem)
    # estimate_weighting: none
    # QoS profile of the subscribed state: reliable (the simulated loop) or sensor_data (best
    #   effort, depth 5: a radio link); the same value for every node of a loop (string;
    #   read-only; reliable | sensor_data)
    state_qos: reliable
