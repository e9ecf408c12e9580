# Parameters of the drag_estimator node and their defaults for the shipped problem
# (config/uav_climb.yaml), one comment each: description (type; range or choices).
# Those whose default comes from the problem file are commented out (the node takes
# the default of its config_file); uncomment one to fix it.
# Generated from the node's parameter table by
# `python -m robust_traj_ros.nodes.params_files`; do not edit by hand (a test compares).
# Use: <node>_node --ros-args --params-file <this file>, or parameters=[<this file>]
# in a launch file. The key /**/<node> matches any namespace.
/**/drag_estimator:
  ros__parameters:
    # problem YAML file, a path or a shipped config's name ('' = the shipped uav_climb.yaml)
    #   (string; read-only)
    config_file: ''
    # prior mean of CD0 (double; read-only; [0, 1e+06]; default: p0)
    # cd0_initial: 0.015
    # prior standard deviation of CD0 (double; read-only; (0, 1e+06]; default: half width of P)
    # cd0_sigma0: 0.0045
    # clamp range lower end (double; read-only; [0, 1e+06]; default: P widened by its width, >=
    #   0)
    # cd0_min: 0.0015000000000000013
    # clamp range upper end (double; read-only; [0, 1e+06]; default: P widened by its width)
    # cd0_max: 0.028499999999999998
    # no learning below this airspeed [m/s] (double; read-only; (0, 1e+06])
    v_floor: 8.0
    # a longer gap between samples restarts the energy differencing [s] (double; read-only; (0,
    #   1e+06])
    max_dt: 0.1
    # energy averaging block length [s] (DEFAULT_WINDOW_S) (double; read-only; (0, 1e+06])
    window: 0.5
    # altitude measurement noise std [m] (double; read-only; [0, 1e+06])
    sigma_h: 0.05
    # airspeed measurement noise std [m/s] (double; read-only; [0, 1e+06])
    sigma_V: 0.05
    # random-walk std of CD0 [1/sqrt(s)] (double; read-only; [0, 1e+06])
    process_noise_std: 1.0e-05
    # white model error of dE/dt [m^2/s^3] (double; read-only; [0, 1e+06])
    rate_model_sigma: 0.05
    # a block measurement whose innovation exceeds this many standard deviations is not fused
    #   (double; read-only; (0, 1e+06])
    innovation_gate: 5.0
    # this many consecutive measurements refused by the innovation gate widen the variance to
    #   the clamp range (integer; read-only; [1, 1000000])
    gate_rejection_limit: 5
    # QoS profile of the subscribed state: reliable (the simulated loop) or sensor_data (best
    #   effort, depth 5: a radio link); the same value for every node of a loop (string;
    #   read-only; reliable | sensor_data)
    state_qos: reliable
