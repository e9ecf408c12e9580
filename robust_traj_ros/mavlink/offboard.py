"""Offboard / GUIDED handshake and link watchdog: a pure state machine, time injected.

:class:`OffboardSupervisor` decides, at every :meth:`~OffboardSupervisor.tick`,
whether the bridge may stream attitude setpoints and which commands (mode
change, arming) it should send. It never sends anything itself and reads no
clock: every input carries the caller's time ``t`` in seconds (the bridge uses
a monotonic wall clock). States (:class:`State`), in priority order:

``waiting_for_vehicle``  no HEARTBEAT from the vehicle yet: no setpoints.
``link_lost``            the vehicle's HEARTBEAT is older than ``heartbeat_timeout``, or
                         its telemetry (the state messages) older than
                         ``telemetry_timeout``: stop commanding, report. (The pitch
                         setpoint is gamma + alpha: without a fresh gamma it must not
                         be sent.)
``yielded``              the vehicle was in OFFBOARD/GUIDED and left it (a pilot, a GCS
                         or the autopilot's failsafe changed the mode), or its mode changed
                         to another one while OFFBOARD/GUIDED was being requested (the
                         pilot's choice: a retry would override it): stop commanding
                         and stay out until :meth:`engage` is called. Never re-requests
                         the mode by itself.
``no_input``             no controller input yet, or it is older than ``control_timeout``:
                         stop streaming, so the autopilot's own offboard-loss failsafe
                         acts (PX4: COM_OF_LOSS_T, then COM_OBL_RC_ACT; ArduPlane: the
                         guided attitude override times out).
``active``               the vehicle is in OFFBOARD (PX4) / GUIDED (ArduPlane): commanding.
                         With ``allow_arming`` a disarmed vehicle is armed (once per
                         engagement: a vehicle that was armed during this engagement
                         and is then disarmed is never re-armed).
``streaming``            setpoints are streamed, the vehicle is in another mode. With
                         ``allow_mode_change`` the mode is requested once the stream has
                         run ``offboard_lead`` seconds without a gap (PX4 accepts OFFBOARD
                         only after > 1 s of a > 2 Hz stream; ArduPlane needs no lead);
                         otherwise the pilot may engage it.
``mode_requested``       MAV_CMD_DO_SET_MODE sent, waiting for its COMMAND_ACK (and the
                         HEARTBEAT showing the mode) for ``command_timeout``.
``mode_denied``          the request was refused (the MAV_RESULT name is in the reason) or
                         timed out ``max_mode_attempts`` times: streaming continues (a pilot
                         can still engage), no further requests until :meth:`engage`.
                         Before the last attempt a refusal is retried after
                         ``retry_interval``.

The supervisor never arms or changes the mode unless ``allow_arming`` /
``allow_mode_change`` is true (both default false), never disarms, and never
asks for a mode other than OFFBOARD / GUIDED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Optional

__all__ = ['Autopilot', 'State', 'SupervisorConfig', 'OffboardSupervisor', 'Decision',
           'Action', 'px4_custom_mode', 'px4_mode_name', 'mode_name', 'is_offboard_mode',
           'offboard_mode_request', 'MAV_RESULT_NAMES', 'mav_result_name', 'PX4_MODES',
           'ARDUPLANE_MODES', 'custom_mode_for', 'MAV_MODE_FLAG_SAFETY_ARMED',
           'MAV_MODE_FLAG_CUSTOM_MODE_ENABLED', 'MAV_CMD_DO_SET_MODE',
           'MAV_CMD_COMPONENT_ARM_DISARM']

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

MAV_RESULT_NAMES = {0: 'ACCEPTED', 1: 'TEMPORARILY_REJECTED', 2: 'DENIED', 3: 'UNSUPPORTED',
                    4: 'FAILED', 5: 'IN_PROGRESS', 6: 'CANCELLED', 7: 'COMMAND_LONG_ONLY',
                    8: 'COMMAND_INT_ONLY', 9: 'COMMAND_UNSUPPORTED_MAV_FRAME'}


def mav_result_name(result: int) -> str:
    return 'MAV_RESULT_' + MAV_RESULT_NAMES.get(int(result), f'UNKNOWN({int(result)})')


class Autopilot(str, Enum):
    PX4 = 'px4'
    ARDUPILOT = 'ardupilot'


# PX4: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h)
_PX4_MAIN = {1: 'MANUAL', 2: 'ALTCTL', 3: 'POSCTL', 4: 'AUTO', 5: 'ACRO', 6: 'OFFBOARD',
             7: 'STABILIZED', 8: 'RATTITUDE'}
_PX4_AUTO_SUB = {1: 'READY', 2: 'TAKEOFF', 3: 'LOITER', 4: 'MISSION', 5: 'RTL', 6: 'LAND',
                 8: 'FOLLOW_TARGET', 9: 'PRECLAND'}
#: PX4 mode name -> (main mode, sub mode)
PX4_MODES = {n: (m, 0) for m, n in _PX4_MAIN.items() if n != 'AUTO'}
PX4_MODES.update({f'AUTO_{n}': (4, s) for s, n in _PX4_AUTO_SUB.items()})
#: ArduPlane custom modes (mode number -> name)
ARDUPLANE_MODES = {0: 'MANUAL', 1: 'CIRCLE', 2: 'STABILIZE', 3: 'TRAINING', 4: 'ACRO',
                   5: 'FBWA', 6: 'FBWB', 7: 'CRUISE', 8: 'AUTOTUNE', 10: 'AUTO', 11: 'RTL',
                   12: 'LOITER', 13: 'TAKEOFF', 14: 'AVOID_ADSB', 15: 'GUIDED',
                   17: 'QSTABILIZE', 18: 'QHOVER', 19: 'QLOITER', 20: 'QLAND', 21: 'QRTL',
                   22: 'QAUTOTUNE', 23: 'QACRO', 24: 'THERMAL', 25: 'LOITER_ALT_QLAND'}
ARDUPLANE_GUIDED = 15


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def px4_mode_name(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return 'AUTO_' + _PX4_AUTO_SUB.get(sub, f'SUB{sub}')
    return _PX4_MAIN.get(main, f'MAIN{main}')


def custom_mode_for(autopilot: str, name: str) -> int:
    """custom_mode of a mode name (PX4: 'OFFBOARD', 'AUTO_LOITER'...; ArduPlane: 'GUIDED'...)."""
    name = name.upper()
    if Autopilot(autopilot) is Autopilot.PX4:
        if name not in PX4_MODES:
            raise ValueError(f'unknown PX4 mode {name!r}; known {sorted(PX4_MODES)}')
        return px4_custom_mode(*PX4_MODES[name])
    inv = {v: k for k, v in ARDUPLANE_MODES.items()}
    if name not in inv:
        raise ValueError(f'unknown ArduPlane mode {name!r}; known {sorted(inv)}')
    return inv[name]


def mode_name(autopilot: str, base_mode: int, custom_mode: int) -> str:
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f'BASE_MODE_{base_mode}'
    if Autopilot(autopilot) is Autopilot.PX4:
        return px4_mode_name(custom_mode)
    return ARDUPLANE_MODES.get(int(custom_mode), f'MODE{int(custom_mode)}')


def is_offboard_mode(autopilot: str, base_mode: int, custom_mode: int) -> bool:
    """True in PX4 OFFBOARD / ArduPlane GUIDED."""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return False
    if Autopilot(autopilot) is Autopilot.PX4:
        return (custom_mode >> 16) & 0xFF == 6
    return int(custom_mode) == ARDUPLANE_GUIDED


def offboard_mode_request(autopilot: str) -> tuple[float, float, float]:
    """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for OFFBOARD / GUIDED."""
    if Autopilot(autopilot) is Autopilot.PX4:
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUPLANE_GUIDED), 0.0


class State(str, Enum):
    WAITING_FOR_VEHICLE = 'waiting_for_vehicle'
    LINK_LOST = 'link_lost'
    YIELDED = 'yielded'
    NO_INPUT = 'no_input'
    STREAMING = 'streaming'
    MODE_REQUESTED = 'mode_requested'
    MODE_DENIED = 'mode_denied'
    ACTIVE = 'active'


#: States in which setpoints are streamed.
STREAMING_STATES = (State.STREAMING, State.MODE_REQUESTED, State.MODE_DENIED, State.ACTIVE)


@dataclass(frozen=True)
class SupervisorConfig:
    autopilot: str = 'px4'
    allow_mode_change: bool = False
    allow_arming: bool = False
    heartbeat_timeout: float = 3.0
    telemetry_timeout: float = 0.5
    control_timeout: float = 0.5
    offboard_lead: float = 1.2        # stream this long (no gap) before requesting OFFBOARD
    max_stream_gap: float = 0.5       # a longer gap between setpoints restarts the lead (2 Hz)
    command_timeout: float = 1.0      # wait this long for COMMAND_ACK / the mode to show
    retry_interval: float = 2.0
    max_mode_attempts: int = 3

    def __post_init__(self):
        Autopilot(self.autopilot)
        for k in ('heartbeat_timeout', 'telemetry_timeout', 'control_timeout', 'max_stream_gap',
                  'command_timeout', 'retry_interval'):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{k}: must be a finite number of seconds > 0, got {v!r}')
        if not (math.isfinite(self.offboard_lead) and self.offboard_lead >= 0):
            raise ValueError(f'offboard_lead: must be >= 0 s, got {self.offboard_lead!r}')
        if not (isinstance(self.max_mode_attempts, int) and self.max_mode_attempts >= 1):
            raise ValueError(f'max_mode_attempts: must be an integer >= 1, got '
                             f'{self.max_mode_attempts!r}')

    @property
    def lead(self) -> float:
        """Stream lead before a mode request: PX4 needs one, ArduPlane does not."""
        return self.offboard_lead if Autopilot(self.autopilot) is Autopilot.PX4 else 0.0


@dataclass(frozen=True)
class Action:
    """A command the bridge should send now: ``kind`` 'set_mode' or 'arm'."""

    kind: str
    command: int
    params: tuple = ()


@dataclass(frozen=True)
class Decision:
    state: State
    reason: str
    stream: bool                       # send setpoints now
    actions: tuple = ()
    changed: bool = False              # state or reason differs from the previous tick

    @property
    def text(self) -> str:
        return f'{self.state.value}: {self.reason}'


@dataclass
class _Vehicle:
    heartbeat_t: Optional[float] = None
    telemetry_t: Optional[float] = None
    base_mode: int = 0
    custom_mode: int = 0
    armed: bool = False
    system_status: int = 0


class OffboardSupervisor:
    """See the module docstring. All times in seconds on one caller-chosen clock."""

    def __init__(self, config: SupervisorConfig = SupervisorConfig()):
        self.config = config
        self.vehicle = _Vehicle()
        self._control_t: Optional[float] = None
        self._stream_start: Optional[float] = None
        self._last_sent: Optional[float] = None
        self._was_active = False
        self._armed_this_engagement = False
        self._yield_reason: Optional[str] = None
        self._pending: Optional[dict] = None        # outstanding mode request
        self._attempts = 0
        self._last_request_t = -math.inf
        self._denied_reason: Optional[str] = None
        self._request_mode: Optional[str] = None    # the vehicle's mode at the first request
        self._arm_pending: Optional[float] = None
        self._arm_attempts = 0
        self._last_arm_t = -math.inf
        self._prev_text: Optional[str] = None
        self.events: list = []                      # (t, text), bounded
        self.last_ack: Optional[tuple] = None       # (t, command, result name)

    # --------------------------------------------------------------- inputs
    def heartbeat(self, t: float, base_mode: int, custom_mode: int, system_status: int = 0):
        v = self.vehicle
        v.heartbeat_t, v.base_mode, v.custom_mode = t, int(base_mode), int(custom_mode)
        v.armed = bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        v.system_status = int(system_status)
        if v.armed:         # in whatever state: a vehicle disarmed after it is not re-armed
            self._armed_this_engagement = True

    def telemetry(self, t: float) -> None:
        self.vehicle.telemetry_t = t

    def control(self, t: float) -> None:
        """A new, valid controller input, as of ``t`` (the bridge: when it was computed, from
        its stamp, at the latest its arrival)."""
        self._control_t = t

    def setpoint_sent(self, t: float) -> None:
        if self._last_sent is None or t - self._last_sent > self.config.max_stream_gap:
            self._stream_start = t
        self._last_sent = t

    def command_ack(self, t: float, command: int, result: int) -> None:
        self.last_ack = (t, int(command), mav_result_name(result))
        if command == MAV_CMD_DO_SET_MODE and self._pending is not None:
            if result == 0:
                self._pending['accepted_t'] = t
            elif result == 5:       # IN_PROGRESS: keep waiting
                pass
            else:
                self._pending = None
                self._refused(t, f'DO_SET_MODE {self._mode_label()} refused by the vehicle: '
                                 f'{mav_result_name(result)}')
        elif command == MAV_CMD_COMPONENT_ARM_DISARM and self._arm_pending is not None:
            self._arm_pending = None
            if result != 0:
                self._event(t, f'arming refused by the vehicle: {mav_result_name(result)}')

    def engage(self, t: float) -> None:
        """Operator re-engagement: the handshake starts afresh. A yield and a mode denial are
        cleared, and so are requests still unanswered from before (a DO_SET_MODE or arming
        request left without COMMAND_ACK at deactivation is forgotten, not counted as a
        failed attempt of this engagement): new requests are allowed at once."""
        self._yield_reason = None
        self._was_active = False
        self._denied_reason = None
        self._pending = None
        self._attempts = 0
        self._last_request_t = -math.inf
        self._request_mode = None
        self._armed_this_engagement = False
        self._arm_pending = None
        self._arm_attempts = 0
        self._last_arm_t = -math.inf
        self._event(t, 'engage requested')

    # ------------------------------------------------------------ internals
    def _mode_label(self) -> str:
        return 'OFFBOARD' if Autopilot(self.config.autopilot) is Autopilot.PX4 else 'GUIDED'

    def _event(self, t: float, text: str) -> None:
        self.events.append((t, text))
        del self.events[:-50]

    def _refused(self, t: float, reason: str) -> None:
        self._attempts += 1
        self._last_request_t = t
        if self._attempts >= self.config.max_mode_attempts:
            self._denied_reason = (f'{reason} ({self._attempts} attempt(s)); no further requests '
                                   'until engage')
        else:
            self._denied_reason = f'{reason}; retry in {self.config.retry_interval:g} s'
        self._event(t, self._denied_reason)

    @property
    def vehicle_in_offboard(self) -> bool:
        v = self.vehicle
        return v.heartbeat_t is not None and is_offboard_mode(self.config.autopilot, v.base_mode,
                                                              v.custom_mode)

    @property
    def vehicle_mode(self) -> str:
        v = self.vehicle
        if v.heartbeat_t is None:
            return 'unknown'
        return mode_name(self.config.autopilot, v.base_mode, v.custom_mode)

    def stream_duration(self, t: float) -> float:
        if self._stream_start is None or self._last_sent is None or \
                t - self._last_sent > self.config.max_stream_gap:
            return 0.0
        return t - self._stream_start

    # ------------------------------------------------------------------ tick
    def tick(self, t: float) -> Decision:
        d = self._decide(t)
        if not d.stream:
            self._stream_start = None
            self._last_sent = None
        changed = d.text != self._prev_text
        if changed:
            self._prev_text = d.text
            self._event(t, d.text)
        return Decision(d.state, d.reason, d.stream, d.actions, changed)

    def _decide(self, t: float) -> Decision:
        c, v = self.config, self.vehicle
        if v.heartbeat_t is None:
            return Decision(State.WAITING_FOR_VEHICLE, 'no HEARTBEAT from the vehicle yet', False)
        hb_age = t - v.heartbeat_t
        if hb_age > c.heartbeat_timeout:
            self._pending = None
            return Decision(State.LINK_LOST, f'vehicle HEARTBEAT lost (none for more than '
                                             f'{c.heartbeat_timeout:g} s): not commanding', False)
        if v.telemetry_t is None or t - v.telemetry_t > c.telemetry_timeout:
            self._pending = None
            what = 'no telemetry yet' if v.telemetry_t is None else \
                f'telemetry stale (none for more than {c.telemetry_timeout:g} s)'
            return Decision(State.LINK_LOST, f'{what}: not commanding', False)
        in_ob = self.vehicle_in_offboard
        mode = self.vehicle_mode
        if self._was_active and not in_ob and self._yield_reason is None:
            self._yield_reason = (f'vehicle left {self._mode_label()} (now {mode}): yielded, not '
                                  'commanding until engage')
            self._pending = None
        if (self._request_mode is not None and not in_ob and mode != self._request_mode
                and self._yield_reason is None):
            self._yield_reason = (f'vehicle mode changed from {self._request_mode} to {mode} '
                                  f'while {self._mode_label()} was requested: yielded, not '
                                  'requesting again until engage')
            self._pending = None
        if self._yield_reason is not None:
            return Decision(State.YIELDED, self._yield_reason, False)
        if self._control_t is None:
            return Decision(State.NO_INPUT, 'no controller input yet: not streaming', False)
        if t - self._control_t > c.control_timeout:
            self._pending = None
            return Decision(State.NO_INPUT, f'controller input stale (none for more than '
                                            f'{c.control_timeout:g} s): not streaming, the '
                                            "autopilot's failsafe acts", False)
        if in_ob:
            self._was_active = True
            self._pending = None
            self._denied_reason = None
            self._request_mode = None
            actions = ()
            reason = f'vehicle in {mode}: commanding'
            if not v.armed:
                if c.allow_arming and not self._armed_this_engagement:
                    if self._arm_pending is not None and t - self._arm_pending > c.command_timeout:
                        self._arm_pending = None
                        self._event(t, 'no COMMAND_ACK for the arming request')
                    if self._arm_pending is None and t - self._last_arm_t >= c.retry_interval \
                            and self._arm_attempts < c.max_mode_attempts:
                        self._arm_pending = t
                        self._last_arm_t = t
                        self._arm_attempts += 1
                        actions = (Action('arm', MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0)),)
                    reason += '; vehicle disarmed: arming requested'
                elif self._armed_this_engagement:
                    reason += '; vehicle was disarmed during this engagement: not re-arming'
                else:
                    reason += '; vehicle disarmed (arming not allowed)'
            return Decision(State.ACTIVE, reason, True, actions)
        # streaming, vehicle in another mode
        if self._pending is not None:
            p = self._pending
            waited = t - p['t']
            if waited <= c.command_timeout or (p.get('accepted_t') is not None and
                                               t - p['accepted_t'] <= c.command_timeout):
                what = 'accepted, waiting for the HEARTBEAT to show it' if \
                    p.get('accepted_t') is not None else 'waiting for COMMAND_ACK'
                return Decision(State.MODE_REQUESTED, f'DO_SET_MODE {self._mode_label()} sent: '
                                                      f'{what}', True)
            self._pending = None
            self._refused(t, f'DO_SET_MODE {self._mode_label()}: ' + (
                'accepted but the vehicle did not switch' if p.get('accepted_t') is not None
                else f'no COMMAND_ACK within {c.command_timeout:g} s'))
        if self._denied_reason is not None and self._attempts >= c.max_mode_attempts:
            return Decision(State.MODE_DENIED, self._denied_reason, True)
        if not c.allow_mode_change:
            return Decision(State.STREAMING, f'streaming; vehicle in {mode}, mode change not '
                                             f'allowed: waiting for the pilot to engage '
                                             f'{self._mode_label()}', True)
        lead = self.stream_duration(t)
        if lead < c.lead:
            reason = (f'streaming for {c.lead:g} s before requesting {self._mode_label()} '
                      f'(vehicle in {mode})')
            if self._denied_reason is not None:
                return Decision(State.MODE_DENIED, self._denied_reason, True)
            return Decision(State.STREAMING, reason, True)
        if t - self._last_request_t < c.retry_interval:
            return Decision(State.MODE_DENIED, self._denied_reason or 'waiting to retry', True)
        self._pending = {'t': t}
        self._last_request_t = t
        if self._request_mode is None:
            self._request_mode = mode
        p1, p2, p3 = offboard_mode_request(c.autopilot)
        return Decision(State.MODE_REQUESTED, f'requesting {self._mode_label()} (vehicle in '
                                              f'{mode})', True,
                        (Action('set_mode', MAV_CMD_DO_SET_MODE, (p1, p2, p3)),))
