# Parameters of the sim_uav node and their defaults for the shipped problem
# (config/uav_climb.yaml), one comment each: description (type; range or choices).
# Those whose default comes from the problem file are commented out (the node takes
# the default of its config_file); uncomment one to fix it.
# Generated from the node's parameter table by
# `python -m robust_traj_ros.nodes.params_files`; do not edit by hand (a test compares).
# Use: <node>_node --ros-args --params-file <this file>, or parameters=[<this file>]
# in a launch file. The key /**/<node> matches any namespace.
/**/sim_uav:
  ros__parameters:
    # problem YAML file, a path or a shipped config's name ('' = the shipped uav_climb.yaml)
    #   (string; read-only)
    config_file: ''
    # true CD0 of the simulated aircraft; may change in flight (double; physical range (0,
    #   0.2]; default: the nominal CD0)
    # true_cd0: 0.015
    # physics (RK4) rate [Hz] (double; read-only; [10, 100000])
    rate_hz: 500.0
    # state publication rate [Hz of simulated time], <= rate_hz (double; read-only; [0.1,
    #   100000])
    publish_rate_hz: 50.0
    # standalone mode: simulated seconds per wall second (double; [0.01, 1000])
    speed_factor: 1.0
    # measurement noise std per state ['x', 'y', 'h', 'chi', 'gamma', 'V'] (SI units), or one
    #   value for all; [0.0] = noise-free (double[]; read-only; 1 or 6 finite values >= 0)
    noise_std: [0.0]
    # seed of the measurement noise (integer; read-only; [0, 4294967295])
    seed: 0
    # simulated time at start [s] (> 0) (double; read-only; [1e-09, 1e+09])
    initial_time: 1.0
    # launch-rail hold of the initial state (string; read-only; none | control |
    #   reference_start)
    hold_until: none
    # initial state ['x', 'y', 'h', 'chi', 'gamma', 'V'] (SI units, radians) (double[];
    #   read-only; 6 finite values within the states' bounds; default: the problem's initial
    #   values)
    # initial_state: [0.0, 0.0, 30.0, 0.0, 0.0, 17.0]
    # what flies: the point mass or a 6-DOF JSBSim aircraft (string; read-only; point_mass |
    #   jsbsim)
    vehicle: point_mass
    # vehicle jsbsim: the aircraft (the package's own or one of the jsbsim wheel's, by name)
    #   (string; read-only)
    aircraft: rtr_uav
    # QoS profile of the published state: reliable (the simulated loop) or sensor_data (best
    #   effort, depth 5: a radio link); the same value for every node of a loop (string;
    #   read-only; reliable | sensor_data)
    state_qos: reliable
