"""``mavlink_bridge`` node: the tracking loop's ROS side <-> a PX4 / ArduPlane autopilot.

A managed (lifecycle) node: constructed = **unconfigured** (parameters declared, no link);
**configure** loads the signing key, opens the MAVLink link, starts the receive thread and
relays the vehicle's telemetry (state, clock, link state, diagnostics, the static transform
``map`` -> ``manoeuvre``) without commanding anything; **activate** commands: the offboard
handshake starts afresh (a yield or a mode denial of an earlier activation cleared: this is
what the former ``~/engage`` service did), setpoints stream; **deactivate** stops
commanding (no setpoint, mode or arming command: the autopilot's offboard-loss failsafe
acts); **cleanup** closes the link; an exception in a transition callback is logged with
its traceback and **on_error** does what cleanup does (commanding stops, the link closes,
the node is unconfigured; a teardown that raises too finalizes it and ends its process,
status 1). When the vehicle leaves OFFBOARD / GUIDED (a pilot, a
GCS or a failsafe took over) the node deactivates itself; ``activate`` engages again. With
``autostart`` it configures and activates itself at start (a failed configure: status 1).

Vehicle -> ROS (receive thread; every message through :class:`~..mavlink.link.MavlinkLink`:
source filter, CRC/truncation/NaN drops, signing):

* ``uav/state`` (Odometry in ``manoeuvre``, child ``base_link``, QoS ``state_qos``,
  :func:`~..ros.conversions.state_to_odometry`) on every
  LOCAL_POSITION_NED: x, y, h, chi, gamma from position and velocity
  (:mod:`..mavlink.mapping`), V = VFR_HUD airspeed (if fresh) or |v|, bank mu = -roll
  of the last ATTITUDE;
* ``/clock`` (with ``publish_clock``): the vehicle's ``time_boot_ms`` + ``clock_offset_s``,
  monotone, so every other node (``use_sim_time: true``) runs on the vehicle's time --
  a simulated vehicle with a speed factor, or a real one. State stamps are then vehicle
  time too; without ``publish_clock`` they are the node clock at reception.

ROS -> vehicle:

* ``robust_traj/controls`` (JointState [C_L, mu, delta_T]) -> SET_ATTITUDE_TARGET
  (roll = -mu, pitch = gamma + (C_L - C_L0)/C_La, thrust = delta_T; body rates ignored,
  type_mask 7; the quaternion's yaw is the vehicle's current yaw; gamma is predicted to the
  send time from the last LOCAL_POSITION_NED and its rate). A setpoint is sent
  for every new control at once, and the last one is re-sent at ``setpoint_rate_hz``
  (wall) as keep-alive (PX4 needs > 2 Hz). Controls outside the model's bounds and
  setpoints outside ``max_roll_deg`` / pitch limits / [0, 1] thrust, or non-finite, are
  not sent (counted, reported).
* Control stamps: ``header.stamp`` is judged against the bridge's ROS time -- the
  vehicle's clock + ``clock_offset_s`` with ``publish_clock`` (the ``/clock`` the
  controller, on ``use_sim_time``, stamps its controls with), else the node clock; an
  unset stamp (0) is the receipt time on it. A control is refused -- not sent, not held
  for the plan start, no controller input for the watchdog; counted, the reason in
  diagnostics ``last_control_refusal``, a warning at most every 2 s -- when it is not
  newer than the last accepted one (``controls_out_of_order``: out of order, repeated, a
  replayed bag, a second publisher), older than ``control_timeout_s`` on arrival
  (``controls_stale``: delayed transport; the age in wall seconds, at the vehicle's time
  rate with ``publish_clock``), more than 0.25 s ahead of the clock (``controls_future``:
  another clock domain; the controller's own tolerance for its inputs), or arrives before
  the bridge has a clock (``controls_without_clock``: ``publish_clock`` and no vehicle
  time yet). A last accepted stamp the clock has fallen more than 0.25 s behind (the clock
  went back) no longer counts (``controls_stamp_resets``). The ``control_timeout_s``
  watchdog runs from the newest accepted stamp, not from its arrival: no setpoint is sent
  from a control older than that.
* ``hold_controls`` (optional): streamed while no controller control of the plan has
  arrived yet, so the offboard handshake can complete before a manoeuvre starts (e.g.
  the trim); with ``hold_until_plan_start`` the controller's output stamped before the
  reference's start (its "hold before the plan start" = the plan's initial control) is
  held back and released the moment the vehicle's clock (as extrapolated from its
  telemetry; a wall timer re-checks every 20 ms, every position message checks too)
  reaches the plan start, so the manoeuvre starts on time rather than one control
  period plus the loop latency late. A held control older than ``control_timeout_s`` at
  the start (the controller went quiet) is not released (``controls_stale``): the hold
  setpoint flies on until the next control.
* ``~/applied_controls`` (JointState, same names): the controls each sent setpoint
  encodes (C_L after the alpha clamp), stamped with the vehicle time of sending -- what
  the vehicle actually flies, for an estimator (remap its ``robust_traj/controls``).
* ``/tf_static`` (where ``tf2_msgs`` is installed): ``map`` (ENU, origin at the autopilot's
  local NED origin) -> ``manoeuvre`` from ``course_origin_deg``, ``origin_north_m``,
  ``origin_east_m``, ``h_offset_m`` (:func:`~..ros.conversions.manoeuvre_transform`).

Supervision (:class:`~..mavlink.offboard.OffboardSupervisor`, wall clock): streams only
with a live vehicle HEARTBEAT, fresh telemetry and fresh controller input; requests
OFFBOARD (PX4, after ``offboard_lead_s`` of streaming) / GUIDED (ArduPlane) only with
``allow_mode_change``, arms only with ``allow_arming`` (both false by default); yields
to a pilot's mode change (the node deactivates itself; ``activate`` engages again).

Also: own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, 1 Hz); MAV_CMD_SET_MESSAGE_INTERVAL
for LOCAL_POSITION_NED, ATTITUDE, VFR_HUD (with ``airspeed_source: vfr_hud``) at
``telemetry_rate_hz`` and GLOBAL_POSITION_INT (10 Hz; ``telemetry_rate_hz`` with
``altitude_source: relative``) when the vehicle appears (again after a heartbeat loss
or a reboot); ``diagnostics`` (1 Hz: link state, vehicle
mode, armed, all counters); ``~/link_state`` (String, latched, on every change:
``state: reason``). A stream connection (``tcp:``) that the vehicle closes is reported at
once: ``~/link_state`` ends in ``; connection closed by the peer (end of stream)``,
diagnostics ``connection_closed`` and level ERROR, counter ``link_closed``; the receive
thread then sleeps instead of polling the dead socket (configure again to reconnect).

The node is the ROS shell of a :class:`~robust_traj_ros.mavlink.session.BridgeSession`
(everything above that is not ROS). Parameters (the table :func:`parameters`; invalid
values stop the node at start, :class:`BridgeConfigError`, exit status 1; only
``allow_mode_change`` and ``allow_arming`` can be changed live):

* ``config_file`` (string, read-only; default ''): problem YAML file, a path or a shipped
  config's name ('' = the shipped uav_climb.yaml)
* ``autostart`` (bool, read-only; default false): configure and activate at start,
  without a lifecycle manager (ros2 lifecycle, a launch file or the bringup drive the
  transitions otherwise)
* ``connection`` (string, read-only; default 'udpin:127.0.0.1:14540'): pymavlink
  connection string (PX4 SITL offboard API: udpin:127.0.0.1:14540; ArduPilot SITL:
  udpin:127.0.0.1:14550 or tcp:127.0.0.1:5760; serial: /dev/ttyACM0,921600)
* ``autopilot`` (string, read-only; default 'px4'; px4 | ardupilot): mode numbers,
  OFFBOARD vs GUIDED
* ``target_system`` (integer, read-only; default 1; [1, 255]): sysid of the vehicle
* ``target_component`` (integer, read-only; default 1; [1, 255]): compid of the
  autopilot
* ``source_system`` (integer, read-only; default 1; [1, 255]): our sysid (a companion
  usually shares the vehicle sysid)
* ``source_component`` (integer, read-only; default 191; [1, 255]): our compid (191 =
  MAV_COMP_ID_ONBOARD_COMPUTER)
* ``filter_source`` (bool, read-only; default true): accept only messages from
  (target_system, target_component)
* ``vehicle_address`` (string, read-only; default ''): UDP: the vehicle's host:port; '' =
  the address of the first valid message with the vehicle's ids. The bridge binds to it:
  messages with the vehicle's ids from any other address are dropped and reported,
  setpoints go to it only
* ``signing_key_file`` (string, read-only; default ''): MAVLink2 signing key file (32
  bytes or 64 hex digits); set: sign outgoing, refuse unsigned incoming
* ``setpoint_rate_hz`` (double, read-only; default 20; [2.5, 500]): keep-alive re-send
  rate of the last setpoint [Hz wall] (>= 2 for PX4); new controls are sent at once
* ``telemetry_rate_hz`` (double, read-only; default 50; [0, 500]): rate requested for
  LOCAL_POSITION_NED, ATTITUDE, VFR_HUD [Hz vehicle time]; 0: do not request
* ``course_origin_deg`` (double, read-only; default 0; [-360, 360]): heading of the
  manoeuvre x axis [deg clockwise from north]
* ``origin_north_m`` (double, read-only; default 0; [-1e+07, 1e+07]): local-NED north of
  the manoeuvre frame origin [m]
* ``origin_east_m`` (double, read-only; default 0; [-1e+07, 1e+07]): local-NED east of
  the manoeuvre frame origin [m]
* ``h_offset_m`` (double, read-only; default 0; [-100000, 100000]): h = -z_ned +
  h_offset_m (altitude_source local) [m]
* ``altitude_source`` (string, read-only; default 'local'; local | relative): local:
  LOCAL_POSITION_NED z; relative: GLOBAL_POSITION_INT.relative_alt
* ``airspeed_source`` (string, read-only; default 'vfr_hud'; vfr_hud | ground_velocity):
  vfr_hud: VFR_HUD.airspeed (|v| if stale); ground_velocity: |v|
* ``lift_cl0`` (double, read-only; default 0.3; [-2, 2]): lift coefficient at alpha = 0
* ``lift_cla_per_rad`` (double, read-only; default 5; [0.1, 20]): lift-curve slope
  [1/rad]
* ``alpha_min_deg`` (double, read-only; default -6; [-30, 30]): angle-of-attack lower
  clamp [deg] (< alpha_max_deg)
* ``alpha_max_deg`` (double, read-only; default 15; [-30, 30]): angle-of-attack upper
  clamp [deg]
* ``gamma_prediction`` (bool, read-only; default true): pitch = gamma + alpha uses gamma
  predicted to the send time (last LOCAL_POSITION_NED + its finite-difference rate x the
  sample age), compensating the telemetry-to-setpoint delay
* ``gamma_lead_s`` (double, read-only; default 0; [0, 1]): extra prediction horizon for
  the delay to the vehicle [s vehicle time]
* ``rate_limit_factor`` (double, read-only; default 2; [0, 100]): setpoints move at most
  this times the model's control rate limits (0: no rate limit)
* ``max_roll_deg`` (double, read-only; default 35; [1, 89]): setpoints with |roll| above
  this are not sent [deg]
* ``min_pitch_deg`` (double, read-only; default -40; [-89, 89]): setpoints with pitch
  below this are not sent [deg] (< max_pitch_deg)
* ``max_pitch_deg`` (double, read-only; default 45; [-89, 89]): setpoints with pitch
  above this are not sent [deg]
* ``heartbeat_timeout_s`` (double, read-only; default 3; [0.1, 60]): vehicle HEARTBEAT
  older than this: link lost [s wall]
* ``telemetry_timeout_s`` (double, read-only; default 0.5; [0.02, 60]):
  LOCAL_POSITION_NED older than this: telemetry stale [s wall]
* ``control_timeout_s`` (double, read-only; default 0.5; [0.02, 60]): controller input
  older than this (from its header stamp): stop streaming; a control already older on
  arrival is refused [s wall]
* ``offboard_lead_s`` (double, read-only; default 1.2; [0, 30]): PX4: stream this long
  before requesting OFFBOARD [s wall]
* ``command_timeout_s`` (double, read-only; default 1; [0.05, 30]): wait this long for
  COMMAND_ACK [s wall]
* ``retry_interval_s`` (double, read-only; default 2; [0.1, 600]): retry a refused mode
  request after this [s wall]
* ``max_mode_attempts`` (integer, read-only; default 3; [1, 100]): mode requests before
  giving up until the next activation
* ``allow_mode_change`` (bool; default false): may request OFFBOARD / GUIDED (live)
* ``allow_arming`` (bool; default false): may arm the vehicle in OFFBOARD / GUIDED
  (live)
* ``hold_controls`` (double[], read-only; default [0]; [0.0] or 3 values, C_L in [0, 1],
  mu in [-0.523599, 0.523599], delta_T in [0, 1]): [C_L, mu, delta_T] streamed until the
  first controller control of the plan; [0.0] = none
* ``hold_until_plan_start`` (bool, read-only; default true): with hold_controls:
  controls stamped before the start of the plan (header.stamp of robust_traj/reference)
  are held back and the latest is released when the vehicle clock reaches the start; the
  hold setpoint streams until then
* ``publish_clock`` (bool, read-only; default false): publish /clock from the vehicle
  time_boot_ms (other nodes: use_sim_time true)
* ``clock_offset_s`` (double, read-only; default 1; (0, 1e+09]): ROS time = time_boot_ms
  / 1000 + this (> 0: ROS time 0 means 'no clock')
* ``state_qos`` (string, read-only; default 'reliable'; reliable | sensor_data): QoS
  profile of the published state: reliable (the simulated loop) or sensor_data (best
  effort, depth 5: a radio link); the same value for every node of a loop
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.exceptions import ParameterException
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.problem import Problem, load_problem
from robust_traj_ros.mavlink.link import (
    LinkError,
    MavlinkLink,
    SigningKeyError,
    load_signing_key,
    port_problem,
    udp_address,
)
from robust_traj_ros.mavlink.mapping import AttitudeLimits, FrameConfig, LiftCurve
from robust_traj_ros.mavlink.offboard import Autopilot, State, SupervisorConfig
from robust_traj_ros.mavlink.session import (
    AIRSPEED_SOURCES,
    ALTITUDE_SOURCES,
    BridgeSession,
    SessionConfig,
    SessionOutputs,
)
from robust_traj_ros.nodes.runner import (
    autostart,
    destroy_entities,
    finished,
    logged_transition,
    on_error,
    run_node,
)
from robust_traj_ros.ros import topics
from robust_traj_ros.ros.conversions import (
    MessageError,
    controls_to_joint_state,
    joint_state_to_controls,
    manoeuvre_transform,
    stamp_of_serialized,
    stamp_or_receipt,
    state_to_odometry,
    to_time_msg,
)
from robust_traj_ros.ros.params import (
    AUTOSTART,
    CONFIG_FILE,
    Param,
    declare_config_file,
    declare_parameters,
    state_qos_param,
)
from robust_traj_ros.ros.throttle import KeyedThrottle

NODE_NAME = 'mavlink_bridge'
_LOG_THROTTLE_S = 2.0
_RO = True
#: the parameters that may change live
LIVE_PARAMETERS = ('allow_mode_change', 'allow_arming')


class BridgeConfigError(ConfigError):
    """The bridge's parameters are invalid at start."""


def _not_empty(v) -> Optional[str]:
    return None if v else 'must not be empty'


def parameters(problem: Problem) -> tuple[Param, ...]:
    """The bridge's parameter table (see :mod:`robust_traj_ros.ros.params`)."""
    m = problem.model
    hold_bounds = ', '.join(f'{c.name} in [{c.lower:g}, {c.upper:g}]' for c in m.controls
                            if c.name in ('C_L', 'mu', 'delta_T'))
    P = Param
    return (
        CONFIG_FILE,            # (the model's control names and bounds)
        AUTOSTART,
        P('connection', 'udpin:127.0.0.1:14540', 'pymavlink connection string (PX4 SITL '
          'offboard API: udpin:127.0.0.1:14540; ArduPilot SITL: udpin:127.0.0.1:14550 or '
          'tcp:127.0.0.1:5760; serial: /dev/ttyACM0,921600)', check=_not_empty,
          read_only=_RO),
        P('autopilot', 'px4', 'mode numbers, OFFBOARD vs GUIDED',
          choices=tuple(a.value for a in Autopilot), read_only=_RO),
        P('target_system', 1, 'sysid of the vehicle', range=(1, 255), read_only=_RO),
        P('target_component', 1, 'compid of the autopilot', range=(1, 255), read_only=_RO),
        P('source_system', 1, 'our sysid (a companion usually shares the vehicle sysid)',
          range=(1, 255), read_only=_RO),
        P('source_component', 191, 'our compid (191 = MAV_COMP_ID_ONBOARD_COMPUTER)',
          range=(1, 255), read_only=_RO),
        P('filter_source', True, 'accept only messages from (target_system, '
          'target_component)', read_only=_RO),
        P('vehicle_address', '', "UDP: the vehicle's host:port; '' = the address of the first "
          "valid message with the vehicle's ids. The bridge binds to it: messages with the "
          "vehicle's ids from any other address are dropped and reported, setpoints go to "
          "it only", read_only=_RO),
        P('signing_key_file', '', 'MAVLink2 signing key file (32 bytes or 64 hex digits); set: '
          'sign outgoing, refuse unsigned incoming', read_only=_RO),
        P('setpoint_rate_hz', 20.0, 'keep-alive re-send rate of the last setpoint [Hz wall] '
          '(>= 2 for PX4); new controls are sent at once', range=(2.5, 500.0), read_only=_RO),
        P('telemetry_rate_hz', 50.0, 'rate requested for LOCAL_POSITION_NED, ATTITUDE, VFR_HUD '
          '[Hz vehicle time]; 0: do not request', range=(0.0, 500.0), read_only=_RO),
        P('course_origin_deg', 0.0, 'heading of the manoeuvre x axis [deg clockwise from '
          'north]', range=(-360.0, 360.0), read_only=_RO),
        P('origin_north_m', 0.0, 'local-NED north of the manoeuvre frame origin [m]',
          range=(-1e7, 1e7), read_only=_RO),
        P('origin_east_m', 0.0, 'local-NED east of the manoeuvre frame origin [m]',
          range=(-1e7, 1e7), read_only=_RO),
        P('h_offset_m', 0.0, 'h = -z_ned + h_offset_m (altitude_source local) [m]',
          range=(-1e5, 1e5), read_only=_RO),
        P('altitude_source', 'local', 'local: LOCAL_POSITION_NED z; relative: '
          'GLOBAL_POSITION_INT.relative_alt', choices=ALTITUDE_SOURCES, read_only=_RO),
        P('airspeed_source', 'vfr_hud', 'vfr_hud: VFR_HUD.airspeed (|v| if stale); '
          'ground_velocity: |v|', choices=AIRSPEED_SOURCES, read_only=_RO),
        P('lift_cl0', 0.3, 'lift coefficient at alpha = 0', range=(-2.0, 2.0), read_only=_RO),
        P('lift_cla_per_rad', 5.0, 'lift-curve slope [1/rad]', range=(0.1, 20.0),
          read_only=_RO),
        P('alpha_min_deg', -6.0, 'angle-of-attack lower clamp [deg] (< alpha_max_deg)',
          range=(-30.0, 30.0), read_only=_RO),
        P('alpha_max_deg', 15.0, 'angle-of-attack upper clamp [deg]', range=(-30.0, 30.0),
          read_only=_RO),
        P('gamma_prediction', True, 'pitch = gamma + alpha uses gamma predicted to the send '
          'time (last LOCAL_POSITION_NED + its finite-difference rate x the sample age), '
          'compensating the telemetry-to-setpoint delay', read_only=_RO),
        P('gamma_lead_s', 0.0, 'extra prediction horizon for the delay to the vehicle [s '
          'vehicle time]', range=(0.0, 1.0), read_only=_RO),
        P('rate_limit_factor', 2.0, "setpoints move at most this times the model's control "
          "rate limits (0: no rate limit)", range=(0.0, 100.0), read_only=_RO),
        P('max_roll_deg', 35.0, 'setpoints with |roll| above this are not sent [deg]',
          range=(1.0, 89.0), read_only=_RO),
        P('min_pitch_deg', -40.0, 'setpoints with pitch below this are not sent [deg] '
          '(< max_pitch_deg)', range=(-89.0, 89.0), read_only=_RO),
        P('max_pitch_deg', 45.0, 'setpoints with pitch above this are not sent [deg]',
          range=(-89.0, 89.0), read_only=_RO),
        P('heartbeat_timeout_s', 3.0, 'vehicle HEARTBEAT older than this: link lost [s wall]',
          range=(0.1, 60.0), read_only=_RO),
        P('telemetry_timeout_s', 0.5, 'LOCAL_POSITION_NED older than this: telemetry stale '
          '[s wall]', range=(0.02, 60.0), read_only=_RO),
        P('control_timeout_s', 0.5, 'controller input older than this (from its header '
          'stamp): stop streaming; a control already older on arrival is refused [s wall]',
          range=(0.02, 60.0), read_only=_RO),
        P('offboard_lead_s', 1.2, 'PX4: stream this long before requesting OFFBOARD [s wall]',
          range=(0.0, 30.0), read_only=_RO),
        P('command_timeout_s', 1.0, 'wait this long for COMMAND_ACK [s wall]',
          range=(0.05, 30.0), read_only=_RO),
        P('retry_interval_s', 2.0, 'retry a refused mode request after this [s wall]',
          range=(0.1, 600.0), read_only=_RO),
        P('max_mode_attempts', 3, 'mode requests before giving up until the next activation',
          range=(1, 100), read_only=_RO),
        P('allow_mode_change', False, 'may request OFFBOARD / GUIDED (live)'),
        P('allow_arming', False, 'may arm the vehicle in OFFBOARD / GUIDED (live)'),
        P('hold_controls', [0.0], '[C_L, mu, delta_T] streamed until the first controller '
          'control of the plan; [0.0] = none', constraint=f'[0.0] or 3 values, {hold_bounds}',
          read_only=_RO),
        P('hold_until_plan_start', True, 'with hold_controls: controls stamped before the '
          'start of the plan (header.stamp of robust_traj/reference) are held back and the '
          'latest is released when the vehicle clock reaches the start; the hold setpoint '
          'streams until then', read_only=_RO),
        P('publish_clock', False, 'publish /clock from the vehicle time_boot_ms (other nodes: '
          'use_sim_time true)', read_only=_RO),
        P('clock_offset_s', 1.0, "ROS time = time_boot_ms / 1000 + this (> 0: ROS time 0 "
          "means 'no clock')", range=(0.0, 1e9), open_low=True, read_only=_RO),
        state_qos_param('published'),
    )


def session_config(p: dict, problem: Problem) -> SessionConfig:
    """The :class:`SessionConfig` of the bridge's parameter values ``p``; ValueError naming
    the parameter(s) if they do not fit together (an address that is not ``host:port``,
    a lower limit not below its upper one)."""
    m = problem.model
    why = port_problem(p['connection'])
    if why:
        raise ValueError(f'connection: {why}')
    if p['vehicle_address']:
        try:
            udp_address(p['vehicle_address'])
        except LinkError as e:
            raise ValueError(f"vehicle_address: {e}") from None
    for lo, hi in (('alpha_min_deg', 'alpha_max_deg'), ('min_pitch_deg', 'max_pitch_deg')):
        if not p[lo] < p[hi]:
            raise ValueError(f'{lo} = {p[lo]:g} must be below {hi} = {p[hi]:g}')
    hold = [float(v) for v in p['hold_controls']]
    return SessionConfig(
        control_names=tuple(m.control_names), u_lower=tuple(m.u_lb), u_upper=tuple(m.u_ub),
        frame=FrameConfig(p['course_origin_deg'], p['origin_north_m'], p['origin_east_m'],
                          p['h_offset_m']),
        lift=LiftCurve(p['lift_cl0'], p['lift_cla_per_rad'], math.radians(p['alpha_min_deg']),
                       math.radians(p['alpha_max_deg'])),
        limits=AttitudeLimits(math.radians(p['max_roll_deg']), math.radians(p['min_pitch_deg']),
                              math.radians(p['max_pitch_deg'])),
        supervisor=SupervisorConfig(
            autopilot=p['autopilot'], allow_mode_change=p['allow_mode_change'],
            allow_arming=p['allow_arming'], heartbeat_timeout=p['heartbeat_timeout_s'],
            telemetry_timeout=p['telemetry_timeout_s'], control_timeout=p['control_timeout_s'],
            offboard_lead=p['offboard_lead_s'], command_timeout=p['command_timeout_s'],
            retry_interval=p['retry_interval_s'], max_mode_attempts=p['max_mode_attempts']),
        target=(p['target_system'], p['target_component']), source_system=p['source_system'],
        source_component=p['source_component'],
        altitude_source=p['altitude_source'], airspeed_source=p['airspeed_source'],
        telemetry_rate_hz=p['telemetry_rate_hz'], setpoint_rate_hz=p['setpoint_rate_hz'],
        gamma_prediction=p['gamma_prediction'], gamma_lead_s=p['gamma_lead_s'],
        hold_controls=None if hold == [0.0] else tuple(hold),
        hold_until_plan_start=p['hold_until_plan_start'], publish_clock=p['publish_clock'],
        clock_offset_s=p['clock_offset_s'], rate_lower=tuple(m.rate_lb),
        rate_upper=tuple(m.rate_ub), rate_limit_factor=p['rate_limit_factor'])


class _RosOutputs(SessionOutputs):
    """The session's outputs on the node's publishers, clock, timers and logger."""

    def __init__(self, node: 'MavlinkBridgeNode'):
        self.node = node
        self._throttle = KeyedThrottle(_LOG_THROTTLE_S)   # per key (the session's kinds)

    def ros_time(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def publish_state(self, stamp, x, mu) -> bool:
        try:
            odo = state_to_odometry(stamp, x, mu=mu)
        except MessageError:
            return False
        self.node.pub_state.publish(odo)
        return True

    def publish_clock(self, t) -> None:
        msg = Clock()
        msg.clock = to_time_msg(t)
        self.node.pub_clock.publish(msg)

    def publish_applied(self, stamp, u) -> None:
        try:
            msg = controls_to_joint_state(stamp, u, self.node.model.control_names)
        except MessageError:
            return
        self.node.pub_applied.publish(msg)

    def publish_link_state(self, text) -> None:
        self.node.pub_link_state.publish(String(data=text))

    def set_release_timer(self, wait) -> None:
        self.node._set_release_timer(wait)

    def log(self, level, text, key=None, throttle=None) -> None:
        if throttle and not self._throttle.allow(key, throttle):
            return
        # (one call site per severity: rclpy ties a call site to its severity)
        logger = self.node.get_logger()
        if level == 'error':
            logger.error(text)
        elif level == 'warning':
            logger.warning(text)
        else:
            logger.info(text)


class MavlinkBridgeNode(LifecycleNode):
    """The ``mavlink_bridge`` node (see the module docstring): the ROS shell of a
    :class:`~robust_traj_ros.mavlink.session.BridgeSession`. ``problem``: the parsed
    problem; None: load ``config_file``."""

    def __init__(self, problem: Optional[Problem] = None, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.link: Optional[MavlinkLink] = None
        self.session: Optional[BridgeSession] = None
        self._rx_thread: Optional[threading.Thread] = None
        self._rx_stop = threading.Event()
        self._release_timer = None
        self._entities: list = []
        self.configure_error: Optional[str] = None
        try:
            cfg = declare_config_file(self)
            self.problem = problem if problem is not None else load_problem(cfg or None)
            self.model = self.problem.model
            p, self._params = declare_parameters(self, parameters(self.problem))
            self.params = p
            if p['publish_clock'] and self.get_parameter('use_sim_time').value:
                raise ValueError('publish_clock: the bridge is the clock source; it must run '
                                 'with use_sim_time false')
            self.config = session_config(p, self.problem)
        except (ConfigError, ParameterException, ValueError) as e:
            self.destroy_node()
            raise BridgeConfigError(f'mavlink_bridge: invalid configuration: {e}') from e
        self.add_post_set_parameters_callback(self._apply_parameters)
        autostart(self, p['autostart'], BridgeConfigError)

    # ------------------------------------------------------------ lifecycle
    @logged_transition
    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self._configure()
        except (ConfigError, ValueError, LinkError, SigningKeyError, OSError) as e:
            self.configure_error = f'mavlink_bridge: configure failed: {e}'
            self.get_logger().error(self.configure_error)
            self._teardown()
            return TransitionCallbackReturn.FAILURE
        self.configure_error = None
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        p, config = self.params, self.config
        key = None
        if p['signing_key_file']:
            key, warnings = load_signing_key(p['signing_key_file'])
            for w in warnings:
                self.get_logger().warning(w)
        target = config.target
        self.link = MavlinkLink(p['connection'], p['source_system'], p['source_component'],
                                allowed_sources=[target] if p['filter_source'] else None,
                                signing_key=key, peer=p['vehicle_address'] or None)
        signing = key is not None
        del key
        self.pub_state = self.create_publisher(Odometry, topics.STATE_TOPIC,
                                               topics.state_qos(p['state_qos']))
        self.pub_clock = self.create_publisher(Clock, topics.CLOCK_TOPIC, topics.CLOCK_QOS) \
            if p['publish_clock'] else None
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC,
                                              topics.DIAGNOSTICS_QOS)
        self.pub_link_state = self.create_publisher(String, topics.LINK_STATE_TOPIC,
                                                    topics.LINK_STATE_QOS)
        self.pub_applied = self.create_publisher(JointState, topics.APPLIED_CONTROLS_TOPIC,
                                                 topics.APPLIED_CONTROLS_QOS)
        self._entities = [e for e in (self.pub_state, self.pub_clock, self.pub_diag,
                                      self.pub_link_state, self.pub_applied) if e is not None]
        self.session = BridgeSession(config, self.link, _RosOutputs(self), signing=signing,
                                     active=False)
        self.pub_link_state.publish(String(data=self.session.INACTIVE_TEXT))
        self._publish_static_transform()
        self._entities.append(self.create_subscription(
            JointState, topics.CONTROLS_TOPIC, self._on_controls, topics.CONTROLS_QOS))
        if config.hold_controls is not None and config.hold_until_plan_start:
            self._entities.append(self.create_subscription(
                JointTrajectory, topics.REFERENCE_TOPIC, self._on_reference,
                topics.REFERENCE_QOS, raw=True))
        self._entities += [self.create_timer(1.0, self.session.heartbeat),
                           self.create_timer(1.0 / p['setpoint_rate_hz'], self._tick),
                           self.create_timer(1.0, self._publish_diagnostics)]
        self._rx_stop.clear()
        self._rx_thread = threading.Thread(target=self._rx_loop, name='mavlink_rx', daemon=True)
        self._rx_thread.start()
        self.get_logger().info(
            f'mavlink bridge configured: {p["connection"]}, {p["autopilot"]} vehicle '
            f'{target[0]}/{target[1]}, signing {"on" if signing else "off"}, '
            f'source filter {"on" if p["filter_source"] else "OFF"}, mode change '
            f'{"allowed" if p["allow_mode_change"] else "not allowed"}, arming '
            f'{"allowed" if p["allow_arming"] else "not allowed"}, clock '
            f'{"published from the vehicle" if p["publish_clock"] else "not published"}; '
            'not commanding until activated')

    def _publish_static_transform(self) -> None:
        """``map`` -> ``manoeuvre`` on ``/tf_static``, where tf2_msgs is installed."""
        try:
            from tf2_msgs.msg import TFMessage  # noqa: PLC0415 (optional: not in every install)
        except ImportError:
            self.get_logger().info('tf2_msgs not installed: no static transform map -> '
                                   f'{topics.MANOEUVRE_FRAME} published')
            return
        p = self.params
        tf = manoeuvre_transform(self.get_clock().now().nanoseconds * 1e-9,
                                 p['course_origin_deg'], p['origin_north_m'],
                                 p['origin_east_m'], p['h_offset_m'])
        pub = self.create_publisher(TFMessage, topics.TF_STATIC_TOPIC, topics.TF_STATIC_QOS)
        pub.publish(TFMessage(transforms=[tf]))
        self._entities.append(pub)

    @logged_transition
    def on_activate(self, state) -> TransitionCallbackReturn:
        d = self.session.activate()
        self.get_logger().info(f'activated: {d.text}')
        return super().on_activate(state)

    @logged_transition
    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.session.deactivate()
        self.get_logger().info('deactivated: not commanding')
        return super().on_deactivate(state)

    @logged_transition
    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    @logged_transition
    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._teardown()
        finished(self)                 # the node's process ends (nodes/runner.py)
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        # a transition callback raised (logged by logged_transition): undo the configure
        return on_error(self, self._teardown)

    def _teardown(self) -> None:
        self._shutdown_link()
        self._set_release_timer(None)
        destroy_entities(self, self._entities)
        self._entities = []
        self.session = None

    def _tick(self) -> None:
        """The keep-alive timer; a yield to the pilot deactivates the node."""
        session = self.session
        if session is None:
            return
        session.tick()
        self._deactivate_on_yield(session)

    def _deactivate_on_yield(self, session) -> None:
        """A yield to the pilot (seen by the keep-alive tick or a control message's
        service) deactivates the node at once."""
        d = session.decision
        if d is not None and d.state is State.YIELDED and session.active:
            self.get_logger().warning(f'{d.text}: deactivating; activate to engage again')
            self.trigger_deactivate()
            self.pub_link_state.publish(String(data=f'{session.INACTIVE_TEXT}; {d.text}'))

    # ----------------------------------------------------------- parameters
    def _apply_parameters(self, params) -> None:
        for prm in params:
            if prm.name in LIVE_PARAMETERS:
                self.params[prm.name] = prm.value
                self.config = session_config(self.params, self.problem)
                if self.session is not None:
                    self.session.set_permissions(**{prm.name: bool(prm.value)})
                self.get_logger().info(f'parameter {prm.name} set to {prm.value!r}')

    # ------------------------------------------------------- session access
    @property
    def counters(self):
        return self.session.counters

    @property
    def supervisor(self):
        return self.session.supervisor

    @property
    def link_state(self) -> Optional[str]:
        return self.session.link_state

    def diagnostics_values(self) -> dict:
        return self.session.diagnostics_values()

    # ------------------------------------------------------------ callbacks
    def _rx_loop(self) -> None:
        link, session = self.link, self.session
        while not self._rx_stop.is_set():
            try:
                # (waits on the socket; sleeps on a stream link whose peer closed it, which
                # stays readable: no busy loop)
                link.wait(0.05)
                session.receive()
            except Exception as e:  # noqa: BLE001 - the receive loop must survive anything
                if not self.context.ok():
                    return                       # shutting down: publishers are gone
                session.counters['rx_errors'] += 1
                self.get_logger().error(f'receive error: {e!r}',
                                        throttle_duration_sec=_LOG_THROTTLE_S)
                time.sleep(0.01)

    def _set_release_timer(self, wait: Optional[float]) -> None:
        if self._release_timer is not None:
            self.destroy_timer(self._release_timer)
            self._release_timer = None
        if wait is not None:
            self._release_timer = self.create_timer(wait, self.session.release_timer_fired)

    def _on_reference(self, data: bytes) -> None:
        # (serialized: only the header is read, a large plan costs nothing here)
        try:
            start = stamp_of_serialized(data)
        except MessageError:
            self.session.counters['references_invalid'] += 1
            return
        self.session.plan_start(start)

    def _on_controls(self, msg: JointState) -> None:
        try:
            stamp, u = joint_state_to_controls(msg, self.model.control_names)
        except MessageError as e:
            self.session.counters['controls_invalid'] += 1
            self.get_logger().warning(f'control message rejected: {e}',
                                      throttle_duration_sec=_LOG_THROTTLE_S)
            return
        # an unset stamp (0) is the receipt time on the session's clock (the vehicle's with
        # publish_clock), the one the session judges stamps by
        self.session.controls(stamp_or_receipt(stamp, self.session.ros_time()), u)
        self._deactivate_on_yield(self.session)

    # ----------------------------------------------------------- reporting
    def _publish_diagnostics(self) -> None:
        vals = self.diagnostics_values()
        d = self.session.decision
        st = DiagnosticStatus()
        st.name = f'{self.get_fully_qualified_name()}: link'
        st.hardware_id = self.params['connection']
        if vals.get('connection_closed'):
            st.level = DiagnosticStatus.ERROR        # the vehicle closed the stream link
        elif not self.session.active:
            st.level = DiagnosticStatus.WARN
        elif d is None or d.state in (State.LINK_LOST,):
            st.level = DiagnosticStatus.ERROR
        elif d.state is State.ACTIVE:
            st.level = DiagnosticStatus.OK
        else:
            st.level = DiagnosticStatus.WARN
        st.message = self.session.link_state or 'starting'
        st.values = [KeyValue(key=str(k), value=str(v)) for k, v in vals.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [st]
        self.pub_diag.publish(msg)

    # -------------------------------------------------------------- teardown
    def _shutdown_link(self) -> None:
        self._rx_stop.set()
        if self._rx_thread is not None:
            self._rx_thread.join(timeout=2.0)
            self._rx_thread = None
        if self.link is not None:
            self.link.close()
            self.link = None

    def destroy_node(self):
        self._shutdown_link()
        return super().destroy_node()


def main(args=None) -> int:
    """Entry point ``mavlink_bridge_node``; takes ``--ros-args`` (-p, --params-file)."""
    return run_node(MavlinkBridgeNode, NODE_NAME, args=args)


if __name__ == '__main__':
    sys.exit(main())
