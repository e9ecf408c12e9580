# Parameters of the planner node and their defaults for the shipped problem
# (config/uav_climb.yaml), one comment each: description (type; range or choices).
# Those whose default comes from the problem file are commented out (the node takes
# the default of its config_file); uncomment one to fix it.
# Generated from the node's parameter table by
# `python -m robust_traj_ros.nodes.params_files`; do not edit by hand (a test compares).
# Use: <node>_node --ros-args --params-file <this file>, or parameters=[<this file>]
# in a launch file. The key /**/<node> matches any namespace.
/**/planner:
  ros__parameters:
    # problem YAML file, a path or a shipped config's name ('' = the shipped uav_climb.yaml)
    #   (string; read-only)
    config_file: ''
    # state i of the weight w_i0 set by sensitivity_weight (string; read-only; x | y | h | chi
    #   | gamma | V)
    sensitivity_state: x
    # flight: the config's ocp + flight options (plans for a sampled, rate-limited loop with
    #   the estimator in it); article: ocp alone (string; flight | article)
    formulation: flight
    # OCP case of spec Table 3: 0 min tf, 1 open-loop sensitivity, 2 closed-loop (feedback), 3
    #   predicted feedback (integer; [0, 3])
    case: 3
    # number N of collocation intervals (>= ocp.gain_hold of the problem) (integer; [10, 2000];
    #   default: ocp.nodes of the problem)
    # nodes: 100
    # transcription (string; trapezoidal | hermite-simpson; default: ocp.method of the problem)
    # method: trapezoidal
    # w_i0 of cost (1) for (state sensitivity_state, parameter CD0); the other weights come
    #   from the config (double; [0, 1e+12]; default: the config's weight of that pair)
    # sensitivity_weight: 2.0e-06
    # element-wise lower gain bound K_lb of (11)/(30) (double; [-1e+06, 0]; default:
    #   ocp.gain_bounds of the problem)
    # gain_lower: -0.5
    # element-wise upper gain bound K_ub of (11)/(30) (double; [0, 1e+06]; default:
    #   ocp.gain_bounds of the problem)
    # gain_upper: 0.5
    # upper bound of the free final time tf [s] (double; [1, 1e+09]; default: the
    #   formulation's: flight.final_time_upper (flight) or final_time.upper (article) of the
    #   problem (range from its lower bound))
    # final_time_upper: 12.0
    # IPOPT iteration limit (integer; [1, 2147483647]; default: solver.max_iter of the problem
    #   or 3000)
    # max_iter: 3000
    # time [s, ROS clock] of t = 0 of the plan; < 0: the time of the first publication +
    #   start_delay. Re-plans keep it. (double; read-only; <= 2147483647)
    start_time: -1.0
    # the first publication waits until this many subscribers of the reference are matched
    #   (then t = 0 is stamped), so that a plan that starts soon after its publication is not
    #   missed by a late-discovered controller (integer; read-only; [0, 1000])
    min_subscribers: 0
    # with start_time < 0: t = 0 of the plan is this long after the first publication [s], so
    #   that subscribers have the plan before it starts (double; read-only; [0, 3600])
    start_delay: 0.0
    # a plan file of robust-traj solve --out to publish at start instead of solving ('' =
    #   solve); checked against the problem (names, sizes, bounds, dynamics, version) and the
    #   case parameter; re-plans solve, warm-started from it (string; read-only)
    plan_file: ''
