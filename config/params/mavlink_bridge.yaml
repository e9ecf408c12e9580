# Parameters of the mavlink_bridge node and their defaults for the shipped problem
# (config/uav_climb.yaml), one comment each: description (type; range or choices).
# Those whose default comes from the problem file are commented out (the node takes
# the default of its config_file); uncomment one to fix it.
# Generated from the node's parameter table by
# `python -m robust_traj_ros.nodes.params_files`; do not edit by hand (a test compares).
# Use: <node>_node --ros-args --params-file <this file>, or parameters=[<this file>]
# in a launch file. The key /**/<node> matches any namespace.
/**/mavlink_bridge:
  ros__parameters:
    # problem YAML file, a path or a shipped config's name ('' = the shipped uav_climb.yaml)
    #   (string; read-only)
    config_file: ''
    # configure and activate at start, without a lifecycle manager (ros2 lifecycle, a launch
    #   file or the bringup drive the transitions otherwise) (bool; read-only)
    autostart: false
    # pymavlink connection string (PX4 SITL offboard API: udpin:127.0.0.1:14540; ArduPilot
    #   SITL: udpin:127.0.0.1:14550 or tcp:127.0.0.1:5760; serial: /dev/ttyACM0,921600)
    #   (string; read-only)
    connection: 'udpin:127.0.0.1:14540'
    # mode numbers, OFFBOARD vs GUIDED (string; read-only; px4 | ardupilot)
    autopilot: px4
    # sysid of the vehicle (integer; read-only; [1, 255])
    target_system: 1
    # compid of the autopilot (integer; read-only; [1, 255])
    target_component: 1
    # our sysid (a companion usually shares the vehicle sysid) (integer; read-only; [1, 255])
    source_system: 1
    # our compid (191 = MAV_COMP_ID_ONBOARD_COMPUTER) (integer; read-only; [1, 255])
    source_component: 191
    # accept only messages from (target_system, target_component) (bool; read-only)
    filter_source: true
    # UDP: the vehicle's host:port; '' = the address of the first valid message with the
    #   vehicle's ids. The bridge binds to it: messages with the vehicle's ids from any other
    #   address are dropped and reported, setpoints go to it only (string; read-only)
    vehicle_address: ''
    # MAVLink2 signing key file (32 bytes or 64 hex digits); set: sign outgoing, refuse
    #   unsigned incoming (string; read-only)
    signing_key_file: ''
    # keep-alive re-send rate of the last setpoint [Hz wall] (>= 2 for PX4); new controls are
    #   sent at once (double; read-only; [2.5, 500])
    setpoint_rate_hz: 20.0
    # rate requested for LOCAL_POSITION_NED, ATTITUDE, VFR_HUD [Hz vehicle time]; 0: do not
    #   request (double; read-only; [0, 500])
    telemetry_rate_hz: 50.0
    # heading of the manoeuvre x axis [deg clockwise from north] (double; read-only; [-360,
    #   360])
    course_origin_deg: 0.0
    # local-NED north of the manoeuvre frame origin [m] (double; read-only; [-1e+07, 1e+07])
    origin_north_m: 0.0
    # local-NED east of the manoeuvre frame origin [m] (double; read-only; [-1e+07, 1e+07])
    origin_east_m: 0.0
    # h = -z_ned + h_offset_m (altitude_source local) [m] (double; read-only; [-100000,
    #   100000])
    h_offset_m: 0.0
    # local: LOCAL_POSITION_NED z; relative: GLOBAL_POSITION_INT.relative_alt (string;
    #   read-only; local | relative)
    altitude_source: local
    # vfr_hud: VFR_HUD.airspeed (|v| if stale); ground_velocity: |v| (string; read-only;
    #   vfr_hud | ground_velocity)
    airspeed_source: vfr_hud
    # lift coefficient at alpha = 0 (double; read-only; [-2, 2])
    lift_cl0: 0.3
    # lift-curve slope [1/rad] (double; read-only; [0.1, 20])
    lift_cla_per_rad: 5.0
    # angle-of-attack lower clamp [deg] (< alpha_max_deg) (double; read-only; [-30, 30])
    alpha_min_deg: -6.0
    # angle-of-attack upper clamp [deg] (double; read-only; [-30, 30])
    alpha_max_deg: 15.0
    # pitch = gamma + alpha uses gamma predicted to the send time (last LOCAL_POSITION_NED +
    #   its finite-difference rate x the sample age), compensating the telemetry-to-setpoint
    #   delay (bool; read-only)
    gamma_prediction: true
    # extra prediction horizon for the delay to the vehicle [s vehicle time] (double;
    #   read-only; [0, 1])
    gamma_lead_s: 0.0
    # setpoints move at most this times the model's control rate limits (0: no rate limit)
    #   (double; read-only; [0, 100])
    rate_limit_factor: 2.0
    # setpoints with |roll| above this are not sent [deg] (double; read-only; [1, 89])
    max_roll_deg: 35.0
    # setpoints with pitch below this are not sent [deg] (< max_pitch_deg) (double; read-only;
    #   [-89, 89])
    min_pitch_deg: -40.0
    # setpoints with pitch above this are not sent [deg] (double; read-only; [-89, 89])
    max_pitch_deg: 45.0
    # vehicle HEARTBEAT older than this: link lost [s wall] (double; read-only; [0.1, 60])
    heartbeat_timeout_s: 3.0
    # LOCAL_POSITION_NED older than this: telemetry stale [s wall] (double; read-only; [0.02,
    #   60])
    telemetry_timeout_s: 0.5
    # controller input older than this (from its header stamp): stop streaming; a control
    #   already older on arrival is refused [s wall] (double; read-only; [0.02, 60])
    control_timeout_s: 0.5
    # PX4: stream this long before requesting OFFBOARD [s wall] (double; read-only; [0, 30])
    offboard_lead_s: 1.2
    # wait this long for COMMAND_ACK [s wall] (double; read-only; [0.05, 30])
    command_timeout_s: 1.0
    # retry a refused mode request after this [s wall] (double; read-only; [0.1, 600])
    retry_interval_s: 2.0
    # mode requests before giving up until the next activation (integer; read-only; [1, 100])
    max_mode_attempts: 3
    # may request OFFBOARD / GUIDED (live) (bool)
    allow_mode_change: false
    # may arm the vehicle in OFFBOARD / GUIDED (live) (bool)
    allow_arming: false
    # [C_L, mu, delta_T] streamed until the first controller control of the plan; [0.0] = none
    #   (double[]; read-only; [0.0] or 3 values, C_L in [0, 1], mu in [-0.523599, 0.523599],
    #   delta_T in [0, 1])
    hold_controls: [0.0]
    # with hold_controls: controls stamped before the start of the plan (header.stamp of
    #   robust_traj/reference) are held back and the latest is released when the vehicle clock
    #   reaches the start; the hold setpoint streams until then (bool; read-only)
    hold_until_plan_start: true
    # publish /clock from the vehicle time_boot_ms (other nodes: use_sim_time true) (bool;
    #   read-only)
    publish_clock: false
    # ROS time = time_boot_ms / 1000 + this (> 0: ROS time 0 means 'no clock') (double;
    #   read-only; (0, 1e+09])
    clock_offset_s: 1.0
    # QoS profile of the published state: reliable (the simulated loop) or sensor_data (best
    #   effort, depth 5: a radio link); the same value for every node of a loop (string;
    #   read-only; reliable | sensor_data)
    state_qos: reliable
