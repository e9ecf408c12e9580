"""The MAVLink bridge's session: everything between the vehicle link and ROS that is not ROS.

:class:`BridgeSession` is the bridge node without its ROS glue. It

* reads the vehicle's messages (:meth:`BridgeSession.receive`, from the link): vehicle
  time, telemetry fusion into the model state (:func:`~.mapping.vehicle_state`: x, y, h,
  chi, gamma from position and velocity, V from VFR_HUD if fresh else |v|, bank mu =
  -roll of the last ATTITUDE if fresh, else none), heartbeats, acknowledgements and status
  texts for the :class:`~.offboard.OffboardSupervisor`; ATTITUDE and VFR_HUD with
  impossible values (:func:`telemetry_problem`) are refused and counted; what the link
  refused (:data:`LINK_REFUSALS`: a warning per kind at most every 2 s, with the count and
  the reason naming the message and the field) and each source its filter dropped (once)
  is logged;
* maps the vehicle's ``time_boot_ms`` to ROS time (``+ clock_offset_s``) and extrapolates
  the vehicle clock between messages (:meth:`BridgeSession.vehicle_time`: every sample is
  a lower bound, the tightest of the last 64 counts; the vehicle's time rate is measured,
  1 for a real vehicle, the speed factor of a simulated one); a reboot re-anchors
  ``time_boot_ms`` where the extrapolated clock had got to, so vehicle time, the published
  clock and every stamp stay continuous and monotone;
* reports a stream link closed by the vehicle (:attr:`~.link.MavlinkLink.closed`) in the
  link state;
* turns controller controls into SET_ATTITUDE_TARGET setpoints (roll = -mu, pitch =
  gamma + alpha(C_L), thrust = delta_T; gamma predicted to the send time from the last
  LOCAL_POSITION_NED and its rate), sends them at once and re-sends the last one at
  ``setpoint_rate_hz`` as keep-alive, refuses controls outside the model's bounds and
  setpoints outside the attitude limits, and rate-limits what it sends: each setpoint's
  controls move from the previous setpoint's by at most ``rate_limit_factor`` x the
  model's control rate limits (Table 2) x the vehicle time since it was sent (the first
  setpoint, the first after the hold, and the first after a pause in streaming are only
  bounded, as the controller's first output is); a controller bang-banging mu between
  +-30 deg at 50 Hz reaches the vehicle as a ramp, not as 60-deg steps;
* reports, in the link state, messages with the vehicle's ids that the link dropped
  because they came from another address than the one it is bound to (a spoofer, or a
  second vehicle with the same ids: :class:`~.link.MavlinkLink`, counter
  ``conflicting_sender``), while they last;
* judges every controller control by its stamp before it counts (section "Control
  stamps" below) and refuses the late, the out-of-order and the future ones;
* streams the hold controls until the plan starts and releases the controller's output
  when the vehicle's clock reaches the plan start (``hold_until_plan_start``);
* follows the supervisor's decisions (stream or not, mode and arming commands) while it is
  active (:meth:`BridgeSession.activate`, the bridge node's lifecycle ``activate``); while
  inactive (:meth:`BridgeSession.deactivate`) it relays telemetry and commands nothing.

Control stamps. A control's stamp is ROS time, judged against the bridge's ROS time
(:meth:`BridgeSession.ros_time`: the vehicle's clock + ``clock_offset_s`` with
``publish_clock``, which is the ``/clock`` the controller stamps with; the host's clock
otherwise). The host gives the session a number: an unset stamp (exactly 0) it replaces by
:meth:`BridgeSession.ros_time` at receipt first, as every node of the package does. A
control is refused -- not sent, not held for the plan start, not controller input for
the supervisor; counted, the reason in ``last_control_refusal`` and a throttled warning
-- when

* its stamp is not finite: ``controls_invalid``;
* the bridge has no clock to judge it by (``publish_clock`` and no vehicle time yet, or a
  host clock at 0): ``controls_without_clock``;
* it is stamped more than :data:`FUTURE_TOLERANCE_S` (the controller's own tolerance for
  its inputs) ahead of the bridge's clock (a clock of another domain, or badly off):
  ``controls_future``;
* it is older than ``control_timeout`` on arrival (its age in ROS time, in wall seconds:
  at the vehicle's measured time rate with ``publish_clock``, as the release timer
  converts it; as it is on the host's clock): delayed transport; ``controls_stale``;
* it is not newer than the last accepted one (out of order, repeated, a replayed bag, a
  second publisher): ``controls_out_of_order``. A last accepted stamp that the clock has
  fallen more than the future tolerance behind (the clock went back: a simulation
  restarted) no longer counts (``controls_stamp_resets``).

An accepted control is controller input from its stamp on, not from its arrival: the
keep-alive stops ``control_timeout`` after the newest accepted stamp (at most after its
arrival), so no setpoint is sent from a control older than that. A control held until
the plan start is released only if it is still within ``control_timeout`` of its stamp
when the start comes (``controls_stale`` otherwise: the hold setpoint flies on, and the
next control is forwarded).

What it needs from its host (publishing, the node clock, a one-shot timer, logging) goes
through a :class:`SessionOutputs`, whose methods do nothing by default; times are wall
seconds of the injectable ``clock`` (``time.monotonic``). Every public method takes the
session's lock: the host may call them from its receive thread and its executor.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence

import numpy as np

from robust_traj_ros.core.checks import FUTURE_TOLERANCE_S
from robust_traj_ros.mavlink.link import mavlink
from robust_traj_ros.mavlink.mapping import (
    AttitudeLimits,
    FrameConfig,
    LiftCurve,
    check_attitude_setpoint,
    controls_to_attitude,
    euler_to_quaternion,
    vehicle_state,
)
from robust_traj_ros.mavlink.offboard import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    Autopilot,
    Decision,
    OffboardSupervisor,
    State,
    SupervisorConfig,
)

__all__ = ["SessionConfig", "SessionOutputs", "BridgeSession", "control_problem",
           "telemetry_problem", "BRIDGE_CONTROLS", "ALTITUDE_SOURCES", "AIRSPEED_SOURCES",
           "MAX_AIRSPEED", "MAX_LOCAL_POSITION", "MAX_LOCAL_SPEED", "FUTURE_TOLERANCE_S",
           "LINK_REFUSALS", "GAMMA_RATE_BASELINE_S"]

#: The controls a setpoint encodes, by model name.
BRIDGE_CONTROLS = ("C_L", "mu", "delta_T")
ALTITUDE_SOURCES = ("local", "relative")
AIRSPEED_SOURCES = ("vfr_hud", "ground_velocity")
_TYPE_MASK_RATES_IGNORED = 0b0000_0111      # body roll/pitch/yaw rates ignored
_LOG_THROTTLE_S = 2.0
#: The largest VFR_HUD airspeed taken as a measurement [m/s].
MAX_AIRSPEED = 1000.0
#: The largest LOCAL_POSITION_NED position [m] and speed [m/s] taken as a measurement.
MAX_LOCAL_POSITION = 1.0e6
MAX_LOCAL_SPEED = MAX_AIRSPEED
_ANGLE_TOL = 1e-6                             # float32 rounding of +-pi, +-pi/2
#: s of vehicle time: the shortest baseline of gamma's finite-difference rate (the gamma
#: prediction); under a 50 Hz stream's 20 ms, over a burst's spacing
GAMMA_RATE_BASELINE_S = 0.015
#: the link's counters of refused input reported in a throttled warning with the reason
LINK_REFUSALS = ('bad_data', 'bad_signature', 'truncated', 'non_finite', 'read_errors')


#: s: a ``time_boot_ms`` this far behind the last one (a reboot) or ahead of the vehicle
#: clock's estimate is a jump, taken only when the next message confirms it
TIME_JUMP_S = 1.0


def telemetry_problem(msg) -> Optional[tuple]:
    """(counter, reason) if the finite values ``msg`` carries are physically impossible:
    ATTITUDE |roll| > pi, |pitch| > pi/2, |yaw| > 2 pi; VFR_HUD airspeed outside
    [0, :data:`MAX_AIRSPEED`]; LOCAL_POSITION_NED a position (its distance from the
    origin) beyond :data:`MAX_LOCAL_POSITION` or a speed (the norm of the velocity) beyond
    :data:`MAX_LOCAL_SPEED`. None if ``msg`` is fine (or of another type)."""
    t = msg.get_type()
    if t == 'LOCAL_POSITION_NED':
        dist = math.sqrt(msg.x ** 2 + msg.y ** 2 + msg.z ** 2)
        speed = math.sqrt(msg.vx ** 2 + msg.vy ** 2 + msg.vz ** 2)
        bad = [f'{n} = {v:.6g}' for n, v, lim in
               (('|(x, y, z)|', dist, MAX_LOCAL_POSITION), ('|(vx, vy, vz)|', speed,
                                                            MAX_LOCAL_SPEED))
               if not v <= lim]
        return ('position_out_of_range', f'LOCAL_POSITION_NED: {"; ".join(bad)} beyond '
                f'{MAX_LOCAL_POSITION:g} m / {MAX_LOCAL_SPEED:g} m/s') if bad else None
    if t == 'ATTITUDE':
        bad = [f'{n} = {v:.6g} outside [-{lim:.6g}, {lim:.6g}]' for n, v, lim in
               (('roll', msg.roll, math.pi), ('pitch', msg.pitch, math.pi / 2),
                ('yaw', msg.yaw, 2 * math.pi)) if not abs(v) <= lim + _ANGLE_TOL]
        return ('attitude_out_of_range', f'ATTITUDE: {"; ".join(bad)}') if bad else None
    if t == 'VFR_HUD' and not 0.0 <= msg.airspeed <= MAX_AIRSPEED:
        return ('airspeed_out_of_range', f'VFR_HUD: airspeed = {msg.airspeed:.6g} outside '
                f'[0, {MAX_AIRSPEED:g}] m/s')
    return None


def control_problem(u, names: Sequence[str], lower, upper, tol: float = 1e-9) -> Optional[str]:
    """Why the control vector ``u`` is refused (non-finite, or outside [lower, upper]), or
    None."""
    if not np.all(np.isfinite(u)):
        return 'non-finite control'
    bad = [f'{n} = {v:.6g} outside [{lo:.6g}, {hi:.6g}]'
           for n, v, lo, hi in zip(names, u, lower, upper) if not lo - tol <= v <= hi + tol]
    return '; '.join(bad) if bad else None


@dataclass(frozen=True)
class SessionConfig:
    """The session's settings (the bridge node's parameters, see its table).

    ``control_names``, ``u_lower``, ``u_upper``: the model's controls and bounds (they must
    include :data:`BRIDGE_CONTROLS`). ``hold_controls``: [C_L, mu, delta_T] streamed until
    the first controller control of the plan, within the bounds; None = none.
    ``rate_lower``, ``rate_upper``: the model's control rate limits [unit/s] (None: no
    rate limit); ``rate_limit_factor``: the setpoints' rate limit is this times the
    model's (0: none; > 1 leaves room for the jitter of the controls' arrival).
    """

    control_names: tuple
    u_lower: tuple
    u_upper: tuple
    frame: FrameConfig = field(default_factory=FrameConfig)
    lift: LiftCurve = field(default_factory=LiftCurve)
    limits: AttitudeLimits = field(default_factory=AttitudeLimits)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    target: tuple = (1, 1)
    source_system: int = 1
    source_component: int = 191
    altitude_source: str = 'local'
    airspeed_source: str = 'vfr_hud'
    telemetry_rate_hz: float = 50.0
    setpoint_rate_hz: float = 20.0
    gamma_prediction: bool = True
    gamma_lead_s: float = 0.0
    hold_controls: Optional[tuple] = None
    hold_until_plan_start: bool = True
    publish_clock: bool = False
    clock_offset_s: float = 1.0
    rate_lower: Optional[tuple] = None
    rate_upper: Optional[tuple] = None
    rate_limit_factor: float = 2.0

    def __post_init__(self):
        names = list(self.control_names)
        for n in BRIDGE_CONTROLS:
            if n not in names:
                raise ValueError(f'the model has no control {n!r} (controls {names})')
        f = self.rate_limit_factor
        if not (isinstance(f, (int, float)) and math.isfinite(f) and 0.0 <= f <= 100.0):
            raise ValueError(f'rate_limit_factor: {f!r} is outside the allowed range [0, 100]')
        if (self.rate_lower is None) != (self.rate_upper is None):
            raise ValueError('rate_lower, rate_upper: give both or neither')
        if self.rate_lower is not None:
            lo, hi = np.asarray(self.rate_lower, float), np.asarray(self.rate_upper, float)
            if lo.shape != (len(names),) or hi.shape != (len(names),) or \
                    not (np.all(lo <= 0) and np.all(hi >= 0)):
                raise ValueError(f'rate_lower, rate_upper: one rate limit <= 0 and >= 0 per '
                                 f'control {names}, got {lo.tolist()}, {hi.tolist()}')
        if self.hold_controls is not None:
            hold = [float(v) for v in self.hold_controls]
            if len(hold) != len(BRIDGE_CONTROLS):
                raise ValueError(f'hold_controls: expected [C_L, mu, delta_T] or [0.0], got '
                                 f'{hold}')
            reason = control_problem(self.hold_u(), names, self.u_lower, self.u_upper)
            if reason:
                raise ValueError(f'hold_controls: {reason}')

    @property
    def control_index(self) -> list:
        """Indices of C_L, mu, delta_T in the model's controls."""
        return [list(self.control_names).index(n) for n in BRIDGE_CONTROLS]

    @property
    def rate_limited(self) -> bool:
        """Are the setpoints rate-limited (model rate limits given, factor > 0)?"""
        return self.rate_lower is not None and self.rate_limit_factor > 0

    def hold_u(self) -> Optional[np.ndarray]:
        """The hold controls as a model control vector (other controls 0), or None."""
        if self.hold_controls is None:
            return None
        u = np.zeros(len(self.control_names))
        u[self.control_index] = [float(v) for v in self.hold_controls]
        return u


class SessionOutputs:
    """What a :class:`BridgeSession` asks of its host. Every method does nothing here."""

    def ros_time(self) -> float:
        """The host's clock [s] (the stamps of states and applied controls without
        ``publish_clock``)."""
        return 0.0

    def publish_state(self, stamp: float, x: np.ndarray, mu: Optional[float]) -> bool:
        """Publish the model state x (bank angle mu) stamped ``stamp``; False if it could not
        be (an invalid message)."""
        return True

    def publish_clock(self, t: float) -> None:
        """Publish the clock: ROS time t [s] (only with ``publish_clock``)."""

    def publish_applied(self, stamp: float, u: np.ndarray) -> None:
        """Publish the controls a setpoint just sent encodes (C_L after the alpha clamp)."""

    def publish_link_state(self, text: str) -> None:
        """Publish the link state ``state: reason`` (on every change)."""

    def set_release_timer(self, wait: Optional[float]) -> None:
        """Cancel the pending release timer; with ``wait``, call
        :meth:`BridgeSession.release_timer_fired` once after ``wait`` wall seconds."""

    def log(self, level: str, text: str, key: Optional[str] = None,
            throttle: Optional[float] = None) -> None:
        """Log ``text`` at ``level`` ('info', 'warning', 'error'); with ``throttle``, the
        messages of one ``key`` at most once per ``throttle`` seconds."""


class BridgeSession:
    """See the module docstring. ``link``: a :class:`~.link.MavlinkLink` (``send``, ``poll``,
    ``mav``, ``counters``, ``last_bad_reason``)."""

    def __init__(self, config: SessionConfig, link, outputs: Optional[SessionOutputs] = None,
                 clock: Callable[[], float] = time.monotonic, signing: bool = False,
                 active: bool = True):
        self.config = config
        self.link = link
        self.out = outputs if outputs is not None else SessionOutputs()
        self._clock = clock
        self.signing = bool(signing)
        self.supervisor = OffboardSupervisor(config.supervisor)
        self._ml = mavlink()
        self._ci = config.control_index
        self.hold_u = config.hold_u()
        self.expected_autopilot = MAV_AUTOPILOT_PX4 if Autopilot(
            config.supervisor.autopilot) is Autopilot.PX4 else MAV_AUTOPILOT_ARDUPILOTMEGA

        self._lock = threading.RLock()
        self.counters = collections.Counter()
        self._u: Optional[np.ndarray] = None          # last valid controller control
        self._last_send_t: Optional[float] = None
        self._last_reject: Optional[str] = None
        self._att = None                               # (roll, pitch, yaw, wall t)
        self._vfr = None                               # (airspeed, wall t)
        self._gpi = None                               # (relative alt m, wall t)
        self._gamma = None               # (gamma, yaw, wall t, vehicle t, gamma rate)
        self._gamma_base = None          # (gamma, vehicle t): the rate's older sample
        #: (wall, vehicle t) samples; vehicle t is continuous across reboots (_boot_base)
        self._vt_hist: collections.deque = collections.deque(maxlen=64)
        self._clock_t = -math.inf
        self._clock_offset = float(config.clock_offset_s)
        self._boot_base = 0.0            # s added to time_boot_ms (re-anchored on a reboot)
        self._last_boot_ms: Optional[int] = None
        self._last_boot_wall = 0.0
        #: a time_boot_ms that jumped, held until the next message: (ms, wall t, back)
        self._time_jump: Optional[tuple] = None
        self._applied_stamp = -math.inf
        self._last_text: Optional[str] = None
        self._last_refusal: Optional[str] = None       # the last telemetry refused
        self._vehicle_seen = False
        self._intervals_requested = False
        self._autopilot_warned = False
        self._decision: Optional[Decision] = None
        self.state_count = 0
        self._t0 = self._clock()
        self._plan_start: Optional[float] = None
        self._pending_u: Optional[np.ndarray] = None
        self._pending_stamp: Optional[float] = None   # the stamp of _pending_u
        self._released = False
        self._control_stamp: Optional[float] = None   # the last accepted control's stamp
        self._last_control_refusal: Optional[str] = None
        self._sent_u: Optional[np.ndarray] = None     # controls of the last setpoint sent
        self._sent_t: Optional[float] = None          # (wall) when it was sent
        self._was_streaming = False
        self._conflicts_seen = 0                      # the link's conflicting_sender count
        self._conflict_t: Optional[float] = None      # (wall) when the last was seen
        self._link_text: Optional[str] = None         # the link state as published
        self._closed_reason: Optional[str] = None     # why the (stream) link closed, if it did
        #: link refusal counter -> (its count when last reported, wall time of the report)
        self._refusals_reported: dict = {}
        self._sources_reported: set = set()           # foreign (sysid, compid) logged
        self._active = bool(active)

    # ------------------------------------------------------------ settings
    def set_permissions(self, **allow) -> None:
        """Change ``allow_mode_change`` / ``allow_arming`` of the supervisor (live)."""
        with self._lock:
            cfg = replace(self.supervisor.config, **allow)
            self.config = replace(self.config, supervisor=cfg)
            self.supervisor.config = cfg

    # ------------------------------------------------------------- helpers
    def _continuous(self, boot_ms: int) -> float:
        """The vehicle time [s] of a ``time_boot_ms``, continuous across reboots."""
        return boot_ms / 1000.0 + self._boot_base

    def _stamp(self, boot_ms: Optional[int]) -> float:
        if self.config.publish_clock and boot_ms is not None:
            return self._continuous(boot_ms) + self._clock_offset
        return self.out.ros_time()

    def _log(self, level: str, text: str, key: Optional[str] = None,
             throttle: Optional[float] = None) -> None:
        self.out.log(level, text, key, throttle)

    # -------------------------------------------------------------- receive
    def receive(self) -> int:
        """Handle every message the link has now; returns how many."""
        with self._lock:
            msgs = self.link.poll(0.0)
            now = self._clock()
            n = getattr(self.link, 'counters', {}).get('conflicting_sender', 0)
            if n > self._conflicts_seen:
                self._conflicts_seen = n
                self._conflict_t = now
            for msg in msgs:
                self._handle(msg, now)
            self._check_closed(now)
            self._report_link_refusals(now)
        return len(msgs)

    def _report_link_refusals(self, now: float) -> None:
        """Log what the link refused since the last report: a warning per kind of
        :data:`LINK_REFUSALS` (at most every 2 s, with the count and the last reason, which
        names the message and the field), and each new source the source filter dropped
        (once, with the ids the bridge listens to)."""
        counters = getattr(self.link, 'counters', {})
        reasons = getattr(self.link, 'last_reasons', {})
        for kind in LINK_REFUSALS:
            n = counters.get(kind, 0)
            seen, t = self._refusals_reported.get(kind, (0, None))
            if n <= seen or (t is not None and now - t < _LOG_THROTTLE_S):
                continue
            self._refusals_reported[kind] = (n, now)
            self._log('warning', f'MAVLink input refused ({kind}, {n - seen} since the last '
                      f'report): {reasons.get(kind) or "no reason recorded"}')
        target = tuple(self.config.target)
        for src in list(getattr(self.link, 'unexpected_sources', {})):
            if src not in self._sources_reported:
                self._sources_reported.add(src)
                self._log('info', f'ignoring messages from system/component {src[0]}/{src[1]}: '
                          f'not the vehicle (target_system/target_component '
                          f'{target[0]}/{target[1]})')

    def _check_closed(self, now: float) -> None:
        """Report a stream link whose peer closed the connection (:attr:`.link.MavlinkLink.
        closed`) in the link state at once, and its return (a ``tcpin:`` link's next peer)."""
        closed = bool(getattr(self.link, 'closed', False))
        if closed == (self._closed_reason is not None):
            return
        if closed:
            self._closed_reason = self.link.last_bad_reason or 'connection closed'
            self._log('error', f'MAVLink {self._closed_reason}: no telemetry, nothing sent')
        else:
            self._closed_reason = None
            self._log('info', 'MAVLink connection open again')
        if not self._active:
            self._publish_inactive()
        elif self._decision is not None:
            self._publish_link_text(self._decision, now)

    def _closed_note(self) -> str:
        return '' if self._closed_reason is None else f'; {self._closed_reason}'

    def _inactive_text(self) -> str:
        return self.INACTIVE_TEXT + self._closed_note()

    def _publish_inactive(self) -> None:
        self._link_text = self._inactive_text()
        self.out.publish_link_state(self._link_text)

    def _vehicle_time(self, boot_ms: int) -> bool:
        """Take the ``time_boot_ms`` of a message into the vehicle clock; False if the
        message is to be dropped: its time jumped (more than :data:`TIME_JUMP_S` behind
        the last one, or ahead of the extrapolated clock) and is held until the next
        message confirms it (then a reboot re-anchors the clock; a clock really ahead is
        taken as it is). One message with a wrong time is dropped, and the clock, its
        measured rate and the setpoints' rate limit never see it."""
        now = self._clock()
        if self._last_boot_ms is not None:
            back = boot_ms + 1000.0 * TIME_JUMP_S < self._last_boot_ms
            ahead = not back and \
                self._continuous(boot_ms) > self.vehicle_time(now) + TIME_JUMP_S
            held = self._time_jump
            if held is not None and not (back or ahead):
                self._refuse_jump(held)              # the clock went on as before
            elif back or ahead:
                if held is None or not self._confirms(held, boot_ms, back, now):
                    if held is not None:
                        self._refuse_jump(held)
                    self._time_jump = (boot_ms, now, back)
                    self.counters['vehicle_time_held'] += 1
                    return False
                self._time_jump = None
                self.counters['vehicle_time_jumps'] += 1
                if back:
                    # the vehicle rebooted (or its clock was set back): time_boot_ms
                    # continues from the old clock as extrapolated to the first message
                    # after it, so vehicle time (and ROS time) stays monotone and keeps
                    # its rate; the samples in _vt_hist and _gamma are continuous vehicle
                    # times and stay valid
                    anchor = self.vehicle_time(held[1])
                    self._boot_base = anchor - held[0] / 1000.0
                    # a rebooted autopilot has forgotten the message intervals asked for:
                    # ask again at its next HEARTBEAT
                    self._intervals_requested = False
                    self._log('warning', f'vehicle time_boot_ms jumped back to {held[0]} ms: '
                              f'vehicle clock re-anchored at {anchor:.3f} s')
                else:
                    # the vehicle's clock is ahead of the estimate (a simulation that
                    # sped up): taken; the rate is measured afresh from here
                    self._vt_hist.clear()
                    self._log('warning', f'vehicle time_boot_ms jumped ahead to {held[0]} '
                              'ms: vehicle clock taken as it is, its rate measured afresh')
        self._last_boot_ms = boot_ms
        self._last_boot_wall = now
        if self.config.publish_clock:
            t = self._continuous(boot_ms) + self._clock_offset
            if t > self._clock_t:
                self._clock_t = t
                self.out.publish_clock(t)
        return True

    def _confirms(self, held: tuple, boot_ms: int, back: bool, now: float) -> bool:
        """``boot_ms`` continues the held jump's time ``held`` = (its time_boot_ms, wall
        time, back): in the same direction, and no further from it than the wall time
        since, at up to 100 vehicle seconds per wall second (the measured rate's bound),
        plus :data:`TIME_JUMP_S`."""
        ms, wall, was_back = held
        reach = 1000.0 * (TIME_JUMP_S + 100.0 * max(now - wall, 0.0))
        return back == was_back and ms - 1000.0 * TIME_JUMP_S <= boot_ms <= ms + reach

    def _refuse_jump(self, held: tuple) -> None:
        self._time_jump = None
        self.counters['vehicle_time_refused'] += 1
        self._log('warning', f'a message with time_boot_ms {held[0]} ms (a jump '
                  f'{"back" if held[2] else "ahead"} of the vehicle clock) was not confirmed '
                  'by the next: dropped', 'vehicle_time_refused', _LOG_THROTTLE_S)

    def _handle(self, msg, now: float) -> None:
        t = msg.get_type()
        target = tuple(self.config.target)
        if (msg.get_srcSystem(), msg.get_srcComponent()) != target:
            # only with filter_source false: never take vehicle data from anyone else
            self.counters['ignored_other_source'] += 1
            return
        problem = telemetry_problem(msg)
        if problem is not None:
            # finite but impossible (the link drops non-finite ones): not used at all
            self.counters[problem[0]] += 1
            self._last_refusal = problem[1]
            self._log('warning', f'telemetry refused: {problem[1]}', 'telemetry_refused',
                      _LOG_THROTTLE_S)
            return
        boot_ms = getattr(msg, 'time_boot_ms', None)
        if boot_ms is not None and t in ('ATTITUDE', 'LOCAL_POSITION_NED',
                                         'GLOBAL_POSITION_INT', 'ATTITUDE_TARGET'):
            if not self._vehicle_time(int(boot_ms)):
                return                      # its time jumped: held until confirmed
        if t == 'HEARTBEAT':
            if not self._vehicle_seen:
                self._vehicle_seen = True
                self._log('info', f'vehicle {target[0]}/{target[1]} found')
            if msg.autopilot != self.expected_autopilot and not self._autopilot_warned:
                self._autopilot_warned = True
                self._log('warning', f'vehicle reports autopilot {msg.autopilot}, expected '
                          f'{self.expected_autopilot} ({self.config.supervisor.autopilot})')
            self.supervisor.heartbeat(now, msg.base_mode, msg.custom_mode, msg.system_status)
            if not self._intervals_requested:
                self._request_intervals()
        elif t == 'ATTITUDE':
            self._att = (msg.roll, msg.pitch, msg.yaw, now)
        elif t == 'VFR_HUD':
            self._vfr = (msg.airspeed, now)
        elif t == 'GLOBAL_POSITION_INT':
            self._gpi = (msg.relative_alt / 1000.0, now)
        elif t == 'LOCAL_POSITION_NED':
            self._on_position(msg, now)
        elif t == 'COMMAND_ACK':
            # the answer to our command: addressed to us, system and component (an ACK
            # to another component of our system answers its command, not ours)
            if msg.target_system in (0, self.config.source_system) and \
                    getattr(msg, 'target_component', 0) in (0, self.config.source_component):
                self.counters[f'ack_{msg.command}_{msg.result}'] += 1
                self.supervisor.command_ack(now, msg.command, msg.result)
                if msg.result != 0:
                    self._log('warning', f'vehicle refused command {msg.command}: result '
                              f'{msg.result}')
        elif t == 'STATUSTEXT':
            text = ''.join(ch for ch in str(msg.text) if ch.isprintable())[:50]
            self._last_text = text
            self._log('info', f'vehicle: {text}', 'statustext', 0.5)

    def _on_position(self, msg, now: float) -> None:
        cfg = self.config
        timeout = cfg.supervisor.telemetry_timeout
        airspeed = None
        if cfg.airspeed_source == 'vfr_hud' and self._vfr is not None and \
                now - self._vfr[1] <= timeout:
            airspeed = self._vfr[0]
        h = None
        if cfg.altitude_source == 'relative':
            if self._gpi is None or now - self._gpi[1] > timeout:
                self.counters['state_without_altitude'] += 1
                self._log('warning', 'LOCAL_POSITION_NED not used: altitude_source relative '
                          'and no GLOBAL_POSITION_INT within telemetry_timeout_s',
                          'state_without_altitude', _LOG_THROTTLE_S)
                return
            h = self._gpi[0]
        try:
            x = vehicle_state((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), airspeed,
                              cfg.frame, h=h)
        except ValueError:
            self.counters['state_invalid'] += 1
            return
        att = self._att if self._att is not None and now - self._att[3] <= timeout else None
        # a stale ATTITUDE (older than the telemetry timeout) gives neither yaw nor bank
        yaw = att[2] if att is not None else math.atan2(msg.vy, msg.vx)
        mu = -att[0] if att is not None else None
        tv = self._continuous(msg.time_boot_ms)
        if self._gamma is not None and tv <= self._gamma[3]:
            # not newer than the last position (out of order, or repeated): not a state,
            # and no sign of live telemetry for the watchdog
            self.counters['position_not_newer'] += 1
            self._log('warning', f'LOCAL_POSITION_NED refused: time_boot_ms '
                      f'{msg.time_boot_ms} ms is not newer than the last position\'s',
                      'position_not_newer', _LOG_THROTTLE_S)
            return
        # the rate of gamma as a finite difference over at least GAMMA_RATE_BASELINE_S of
        # vehicle time: positions closer than that (a burst, an uneven stream) keep the
        # last rate, since the velocity noise over 1 ms would read as rad/s of pitch
        rate, gamma = 0.0, float(x[4])
        base = self._gamma_base
        dtv = tv - base[1] if base is not None else math.inf
        if dtv < GAMMA_RATE_BASELINE_S:
            rate = self._gamma[4]
        else:
            if dtv <= 0.2:
                rate = (gamma - base[0]) / dtv
            self._gamma_base = (gamma, tv)
        self._gamma = (gamma, float(yaw), now, tv, rate)
        self._vt_hist.append((now, tv))
        if self._plan_start is not None and not self._released and self._u is None and \
                self._vehicle_now(now) >= self._plan_start - 0.0005:
            self._release(now)                   # telemetry says the start has come
        self.supervisor.telemetry(now)
        if self.out.publish_state(self._stamp(msg.time_boot_ms), x, mu):
            self.state_count += 1
        else:
            self.counters['state_invalid'] += 1

    def _request_intervals(self) -> None:
        rate = float(self.config.telemetry_rate_hz)
        self._intervals_requested = True
        if rate <= 0:
            return
        mav = self._ml
        streams = [mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE]
        if self.config.airspeed_source == 'vfr_hud':
            streams.append(mav.MAVLINK_MSG_ID_VFR_HUD)
        gpi_rate = rate if self.config.altitude_source == 'relative' else 10.0
        for mid, r in [(s, rate) for s in streams] + [(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                                       gpi_rate)]:
            self._command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (float(mid), 1e6 / r))
        self.counters['interval_requests'] += 1

    # ------------------------------------------------------------- sending
    def _command(self, command: int, params) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        target = self.config.target
        self.link.send(self.link.mav.command_long_encode(target[0], target[1], command, 0, *p))
        self.counters[f'command_{command}'] += 1

    def heartbeat(self) -> None:
        """Send our HEARTBEAT (1 Hz); after a lost vehicle heartbeat, ask for the telemetry
        intervals again when it comes back."""
        ml = self._ml
        with self._lock:
            self.link.send(self.link.mav.heartbeat_encode(ml.MAV_TYPE_ONBOARD_CONTROLLER,
                                                          ml.MAV_AUTOPILOT_INVALID, 0, 0,
                                                          ml.MAV_STATE_ACTIVE))
            hb = self.supervisor.vehicle.heartbeat_t
            if self._vehicle_seen and hb is not None and \
                    self._clock() - hb > self.config.supervisor.heartbeat_timeout:
                self._intervals_requested = False      # ask again when it comes back

    def _reject(self, reason: str) -> None:
        self.counters['setpoints_rejected'] += 1
        self._last_reject = reason
        self._log('warning', f'setpoint not sent: {reason}', 'setpoint_rejected', _LOG_THROTTLE_S)

    def vehicle_time_rate(self) -> float:
        """Vehicle seconds per wall second, from the telemetry stamps (1 for a real vehicle,
        the speed factor of a simulated one); 1 until 0.2 s of telemetry are in."""
        h = self._vt_hist
        if len(h) < 2 or h[-1][0] - h[0][0] < 0.2:
            return 1.0
        r = (h[-1][1] - h[0][1]) / (h[-1][0] - h[0][0])
        return min(max(r, 0.01), 100.0)

    def _send_setpoint(self, now: float) -> None:
        u = self._u if self._u is not None else self.hold_u
        if u is None:
            return
        if self._gamma is None:
            self._reject('no flight-path angle from telemetry yet')
            return
        cfg = self.config
        gamma, yaw, w_k, tv_k, rate = self._gamma
        if cfg.gamma_prediction:
            age = self.vehicle_time(now) - tv_k if self._last_boot_ms is not None else \
                (now - w_k) * self.vehicle_time_rate()
            gamma += rate * min(max(age + float(cfg.gamma_lead_s), 0.0), 0.2)
        u = self._rate_limit(u, now)
        C_L, mu, dT = (float(u[i]) for i in self._ci)
        roll, pitch, thrust, clamped = controls_to_attitude((C_L, mu, dT), gamma, cfg.lift)
        if clamped:
            self.counters['alpha_clamped'] += 1
        q = euler_to_quaternion(roll, pitch, yaw)
        reason = check_attitude_setpoint(roll, pitch, thrust, cfg.limits, q)
        if reason:
            self._reject(reason)
            return
        mav = self.link.mav
        boot_ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        if self.link.send(mav.set_attitude_target_encode(boot_ms, cfg.target[0], cfg.target[1],
                                                         _TYPE_MASK_RATES_IGNORED, q, 0.0, 0.0,
                                                         0.0, thrust)):
            self.counters['setpoints_sent'] += 1
            self._last_send_t = now
            self._sent_u, self._sent_t = np.array(u, dtype=float), now
            self.supervisor.setpoint_sent(now)
            ua = np.array(u, dtype=float)
            ua[self._ci[0]] = cfg.lift.lift_coefficient(pitch - gamma)[0] if clamped else C_L
            stamp = self._vehicle_now(now)
            if stamp <= self._applied_stamp:
                stamp = self._applied_stamp + 1e-6
            self._applied_stamp = stamp
            self.out.publish_applied(stamp, ua)

    def _rate_limit(self, u: np.ndarray, now: float) -> np.ndarray:
        """``u`` moved from the last sent setpoint's controls by at most the rate limit x
        the vehicle time since (the whole of ``u`` after a reset of the limiter)."""
        cfg = self.config
        if not cfg.rate_limited or self._sent_u is None:
            return u
        dt = max(now - self._sent_t, 0.0) * self.vehicle_time_rate() * cfg.rate_limit_factor
        lo = self._sent_u + np.asarray(cfg.rate_lower) * dt
        hi = self._sent_u + np.asarray(cfg.rate_upper) * dt
        limited = np.minimum(np.maximum(u, lo), hi)
        if np.any(limited != u):
            self.counters['setpoints_rate_limited'] += 1
        return limited

    def _reset_rate_limit(self) -> None:
        """The next setpoint is only bounded (a new source: the first setpoint, the
        controller after the hold, streaming again after a pause)."""
        self._sent_u = self._sent_t = None

    def _vehicle_now(self, now: float) -> float:
        """ROS time of 'now': the vehicle's time extrapolated from its last message with
        publish_clock, else the host's clock."""
        if self.config.publish_clock and self._last_boot_ms is not None:
            return self.vehicle_time(now) + self._clock_offset
        return self.out.ros_time()

    def _ros_clock(self, now: float) -> Optional[float]:
        """The bridge's ROS time at wall time ``now`` (:meth:`_vehicle_now`), or None while
        it has none: ``publish_clock`` and no vehicle time yet, or the host's clock at 0."""
        if self.config.publish_clock and self._last_boot_ms is None:
            return None
        t = self._vehicle_now(now)
        return t if t > 0.0 else None

    def _wall_seconds(self, ros_seconds: float) -> float:
        """A span of ROS time in wall seconds: at the vehicle's measured time rate with
        ``publish_clock`` (ROS time is the vehicle's), else as it is (the host's clock is
        taken to run with the wall clock)."""
        return ros_seconds / self.vehicle_time_rate() if self.config.publish_clock else \
            ros_seconds

    def vehicle_time(self, now: float) -> float:
        """The vehicle's clock [s] at wall time ``now``, extrapolated from its telemetry: every
        sample is a lower bound (it was sent before it arrived); the tightest of the last 64
        is used. Continuous across reboots: ``time_boot_ms`` after a reboot is re-anchored
        where the clock before it, extrapolated, had got to."""
        rate = self.vehicle_time_rate()
        best = self._continuous(self._last_boot_ms) + (now - self._last_boot_wall) * rate
        for w, tv in self._vt_hist:
            best = max(best, tv + (now - w) * rate)
        return best

    def _service(self, now: float, new_control: bool) -> None:
        if not self._active:
            return                                  # inactive: command nothing
        if self._u is None and self.hold_u is not None:
            self.supervisor.control(now)            # the hold setpoint counts as input
        d = self.supervisor.tick(now)
        self._decision = d
        for a in d.actions:
            self._command(a.command, a.params)
            self._log('info', f'{a.kind}: MAV_CMD {a.command} {a.params}')
        if d.stream:
            if not self._was_streaming:
                self._reset_rate_limit()
            period = 1.0 / float(self.config.setpoint_rate_hz)
            if new_control or self._last_send_t is None or now - self._last_send_t >= 0.9 * period:
                self._send_setpoint(now)
        self._was_streaming = d.stream
        self._publish_link_text(d, now)

    def _publish_link_text(self, d: Decision, now: float) -> None:
        """Publish the link state (the decision's text, the notes on conflicting senders
        and on a closed connection) if it changed."""
        text = d.text + self._conflict_note(now) + self._closed_note()
        if text != self._link_text:
            self._link_text = text
            self.out.publish_link_state(text)
            bad = d.state in (State.LINK_LOST, State.YIELDED, State.MODE_DENIED) or \
                text != d.text
            self._log('warning' if bad else 'info', f'link: {text}')

    def _conflict_note(self, now: float) -> str:
        """The link state's note on messages with the vehicle's ids from other senders
        (while they keep coming: within the heartbeat timeout of the last)."""
        if self._conflict_t is None or \
                now - self._conflict_t > self.config.supervisor.heartbeat_timeout:
            return ''
        n = len(getattr(self.link, 'conflicting_senders', {})) or 1
        peer = getattr(self.link, 'peer', None)
        bound = f' {peer[0]}:{peer[1]}' if peer else ''
        return (f'; ignoring messages with the vehicle\'s ids from {n} other sender(s), not '
                f'the bound vehicle{bound}')

    def tick(self) -> None:
        """The keep-alive timer (``setpoint_rate_hz``, wall): supervise, re-send if due."""
        with self._lock:
            self._service(self._clock(), False)

    # ---------------------------------------------------- plan start, controls
    def plan_start(self, start: float) -> None:
        """The reference's start time (ROS time of the plan's t = 0)."""
        with self._lock:
            if self._plan_start is None:
                self._log('info', f'plan starts at {start:.3f} s: hold setpoint until then')
            self._plan_start = start
            self._schedule_release()

    def _schedule_release(self) -> None:
        """Release now if the vehicle's clock has reached the plan start, else look again in
        min(remaining, 20 ms) of wall time."""
        if self._u is not None or self._plan_start is None:
            return
        self.out.set_release_timer(None)
        now = self._clock()
        if self.config.publish_clock and self._last_boot_ms is None:
            self.out.set_release_timer(0.05)      # no vehicle time yet: look again soon
            return
        wait = self._wall_seconds(self._plan_start - self._vehicle_now(now))
        if wait <= 0.0005:
            self._release(now)
            return
        # look again at least every 20 ms: the estimate of the vehicle's clock improves with
        # every message (and a simulated vehicle may pause when its host is starved)
        self.out.set_release_timer(min(wait, 0.02))

    def release_timer_fired(self) -> None:
        """The one-shot timer of :meth:`SessionOutputs.set_release_timer` has fired."""
        with self._lock:
            self.out.set_release_timer(None)
            self._schedule_release()             # fires the release once the time has come

    def _release(self, now: float) -> None:
        """The plan starts now: the controller's latest output (its 'hold before the plan
        start' = the plan's initial control) replaces the hold setpoint at once."""
        if self._u is not None or self._released:
            return
        self._released = True
        vt = self._vehicle_now(now)
        self._log('info', f'plan start {self._plan_start:.3f} s: releasing the controller '
                  f'output at {vt:.3f} s')
        if self._pending_u is None:
            return                               # the next control is forwarded
        u, stamp = self._pending_u, self._pending_stamp
        self._pending_u = self._pending_stamp = None
        problem = self._age_problem(stamp, self._ros_clock(now))
        if problem is not None:
            # the controller went quiet before the start: its last output is no plan
            # control any more; the hold setpoint flies on, the next control is forwarded
            self._refuse_control(problem[0], f'held for the plan start, {problem[1]}')
            return
        self._u = u
        self._reset_rate_limit()                 # the plan's first control: only bounded
        self.counters['controls'] += 1
        self.counters['released_at_plan_start'] += 1
        self._service(now, True)

    def ros_time(self) -> Optional[float]:
        """The bridge's ROS time now [s], the clock control stamps are judged by (the
        vehicle's with ``publish_clock``, else the host's), or None while it has none. The
        host replaces an unset control stamp (0) by it."""
        with self._lock:
            return self._ros_clock(self._clock())

    def _age_problem(self, stamp: float, clock: Optional[float]) -> Optional[tuple]:
        """(counter, reason) if a control stamped ``stamp`` cannot be flown at the bridge's
        ROS time ``clock``: no clock, stamped ahead of it by more than
        :data:`FUTURE_TOLERANCE_S`, or older than ``control_timeout`` (wall seconds)."""
        if not math.isfinite(stamp):
            return ('controls_invalid', f'stamp {stamp!r} s is not finite')
        if clock is None:
            why = 'publish_clock and no vehicle time yet' if self.config.publish_clock else \
                'its ROS time is 0'
            return ('controls_without_clock', f'stamp {stamp:.6f} s: the bridge has no clock '
                    f'to judge it by ({why})')
        if stamp - clock > FUTURE_TOLERANCE_S:
            return ('controls_future', f'stamp {stamp:.6f} s is {stamp - clock:.6g} s ahead of '
                    f'the bridge\'s clock {clock:.6f} s (limit {FUTURE_TOLERANCE_S:g} s)')
        age, limit = self._wall_seconds(clock - stamp), self.config.supervisor.control_timeout
        if age > limit:
            return ('controls_stale', f'stamp {stamp:.6f} s is {age:.6g} s old at the bridge\'s '
                    f'clock {clock:.6f} s (limit control_timeout_s = {limit:g} s)')
        return None

    def _stamp_problem(self, stamp: float, clock: Optional[float]) -> Optional[tuple]:
        """(counter, reason) if a control stamped ``stamp`` is refused on arrival: see
        :meth:`_age_problem`, or not newer than the last accepted one."""
        problem = self._age_problem(stamp, clock)
        if problem is not None:
            return problem
        last = self._control_stamp
        if last is not None and last > clock + FUTURE_TOLERANCE_S:
            # the clock went back behind the last accepted stamp (a simulation restarted):
            # that stamp is of another run and no longer the one to follow
            self._control_stamp = last = None
            self.counters['controls_stamp_resets'] += 1
            self._log('warning', f'the bridge\'s clock ({clock:.6f} s) went back behind the '
                      'last accepted control stamp: the order of controls starts afresh')
        if last is not None and stamp <= last:
            return ('controls_out_of_order', f'stamp {stamp:.6f} s is not after the last '
                    f'accepted control\'s {last:.6f} s')
        return None

    def _refuse_control(self, counter: str, reason: str) -> None:
        self.counters[counter] += 1
        self._last_control_refusal = reason
        self._log('warning', f'control refused ({counter}): {reason}', 'control_refused',
                  _LOG_THROTTLE_S)

    def controls(self, stamp: float, u) -> None:
        """A controller control (model control vector) stamped ``stamp`` (ROS time; the host
        replaces an unset stamp by :meth:`ros_time`). Judged by its stamp first (module
        docstring, "Control stamps")."""
        cfg = self.config
        u = np.asarray(u, dtype=float)
        reason = control_problem(u, cfg.control_names, cfg.u_lower, cfg.u_upper)
        stamp = float(stamp)
        with self._lock:
            if reason:
                self.counters['controls_out_of_bounds'] += 1
                self._reject(f'control outside the model bounds: {reason}')
                return
            now = self._clock()
            clock = self._ros_clock(now)
            problem = self._stamp_problem(stamp, clock)
            if problem is not None:
                self._refuse_control(*problem)
                return
            self._control_stamp = stamp
            # controller input from its stamp on (at the latest from its arrival)
            computed = now - max(self._wall_seconds(clock - stamp), 0.0)
            if self._u is None and self.hold_u is not None and cfg.hold_until_plan_start and \
                    not self._released and (self._plan_start is None
                                            or stamp < self._plan_start - 1e-6):
                # before the plan starts: the controller is alive, the hold setpoint flies;
                # its output is released when the vehicle's clock reaches the plan start
                self.counters['controls_before_plan_start'] += 1
                self._pending_u, self._pending_stamp = u, stamp
                self.supervisor.control(computed)
                self._service(now, False)
                return
            if self._u is None:
                self._reset_rate_limit()         # the controller takes over: only bounded
            self._u = u
            self.counters['controls'] += 1
            self.supervisor.control(computed)
            self._service(now, True)

    #: The link state while inactive.
    INACTIVE_TEXT = 'inactive: not commanding (lifecycle state inactive)'

    @property
    def active(self) -> bool:
        return self._active

    def activate(self) -> Decision:
        """Start commanding (the bridge's lifecycle ``activate``): the handshake starts
        afresh, a yield or a mode denial of an earlier activation is cleared."""
        with self._lock:
            self._active = True
            self.supervisor.engage(self._clock())
            d = self.supervisor.tick(self._clock())
            self._decision = d
            self._link_text = d.text + self._closed_note()
            self.out.publish_link_state(self._link_text)
        return d

    def deactivate(self) -> None:
        """Stop commanding (the bridge's lifecycle ``deactivate``): no setpoint, mode or
        arming command is sent until :meth:`activate`; the autopilot's offboard-loss failsafe
        acts as on any loss of input."""
        with self._lock:
            self._active = False
            self._decision = None
            self._was_streaming = False         # the rate limiter restarts on activation
            self._publish_inactive()

    # ----------------------------------------------------------- reporting
    @property
    def decision(self) -> Optional[Decision]:
        return self._decision

    @property
    def link_state(self) -> Optional[str]:
        """``state: reason`` as last published (with the notes on conflicting senders and
        on a closed connection)."""
        if not self._active:
            return self._inactive_text()
        if self._decision is None:
            return None
        return self._link_text or self._decision.text

    def diagnostics_values(self) -> dict:
        with self._lock:
            sup = self.supervisor
            v = sup.vehicle
            now = self._clock()
            d = self._decision
            vals = {
                'state': 'inactive' if not self._active else d.state.value if d
                else 'starting',
                'reason': d.reason if d else '',
                'vehicle_mode': sup.vehicle_mode, 'vehicle_armed': v.armed,
                'heartbeat_age_s': None if v.heartbeat_t is None
                else round(now - v.heartbeat_t, 3),
                'telemetry_age_s': None if v.telemetry_t is None
                else round(now - v.telemetry_t, 3),
                'signing': self.signing,
                'allow_mode_change': sup.config.allow_mode_change,
                'allow_arming': sup.config.allow_arming,
                'states_published': self.state_count,
                'last_setpoint_rejection': self._last_reject or '',
                'last_vehicle_text': self._last_text or '',
                'last_telemetry_refusal': self._last_refusal or '',
                'last_control_refusal': self._last_control_refusal or '',
                'last_ack': '' if sup.last_ack is None
                else f'{sup.last_ack[1]}: {sup.last_ack[2]}',
                'link_last_bad': self.link.last_bad_reason or '',
                'connection_closed': self._closed_reason or '',
                'vehicle_address': _address_text(getattr(self.link, 'peer', None)),
                'conflicting_senders': ', '.join(
                    f'{_address_text(a)} ({n})' for a, n in
                    getattr(self.link, 'conflicting_senders', {}).items()),
                'rate_limit_factor': self.config.rate_limit_factor
                if self.config.rate_limited else 0.0,
            }
            vals.update({f'link_{k}': v for k, v in self.link.counters.items()})
            vals.update(dict(self.counters))
        return vals


def _address_text(addr) -> str:
    return '' if not addr else f'{addr[0]}:{addr[1]}'
