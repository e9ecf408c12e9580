"""The spec's simulated UAV behind a MAVLink endpoint (``robust-traj sitl``).

:class:`SimVehicle` runs the point-mass model of spec section 4
(:class:`~robust_traj_ros.core.sim.vehicle.VehicleSim`: fixed-step RK4 at the true
CD0, controls held and saturated), or another registered vehicle by name (``vehicle``:
``jsbsim`` is the 6-DOF JSBSim aircraft ``aircraft``, registered by
:mod:`robust_traj_ros.jsbsim`, which the caller imports; its ATTITUDE reports the
airframe's own roll, pitch and heading), on wall time times a speed factor, and
speaks MAVLink 2 like a small fixed-wing autopilot (PX4 by default, or
ArduPlane):

* HEARTBEAT ``MAV_TYPE_FIXED_WING``, autopilot PX4 (12) / ArduPilotMega (3),
  base_mode with ``CUSTOM_MODE_ENABLED`` and ``SAFETY_ARMED``, custom_mode the
  current mode (PX4: ``main << 16 | sub << 24``; ArduPlane: mode number);
* telemetry at rates in *vehicle* time (like PX4 SITL with a speed factor, every
  rate scales with it): ATTITUDE 50 Hz, LOCAL_POSITION_NED 30 Hz,
  GLOBAL_POSITION_INT 10 Hz (flat-earth around the configured home),
  VFR_HUD 10 Hz, ATTITUDE_TARGET 10 Hz (echo of the applied setpoint), HEARTBEAT,
  SYS_STATUS, EXTENDED_SYS_STATE 1 Hz; HOME_POSITION and AUTOPILOT_VERSION on
  request; any stream's rate can be set with MAV_CMD_SET_MESSAGE_INTERVAL;
* COMMAND_LONG / COMMAND_INT: SET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
  REQUEST_AUTOPILOT_CAPABILITIES, DO_SET_MODE, COMPONENT_ARM_DISARM, each
  answered with COMMAND_ACK (others: MAV_RESULT_UNSUPPORTED); TIMESYNC answered;
* SET_ATTITUDE_TARGET in OFFBOARD (PX4) / GUIDED (ArduPlane), armed: the inverse
  mapping of :mod:`.mapping` (mu = -roll, C_L = C_L0 + C_La (pitch - gamma),
  delta_T = thrust). ``attitude_hold='alpha'`` (default) evaluates alpha =
  pitch - gamma when the setpoint arrives and holds the resulting C_L until the
  next one (an ideal inner loop holding the angle of attack); ``'pitch'`` holds
  the pitch attitude, so alpha follows gamma between setpoints.

PX4 rules that the bridge has to respect: OFFBOARD is accepted only after a
setpoint stream of >= 1 s without a gap > 0.5 s (else COMMAND_ACK
``MAV_RESULT_TEMPORARILY_REJECTED`` and a STATUSTEXT); in OFFBOARD, no
setpoint for ``offboard_loss_timeout`` (PX4's COM_OF_LOSS_T, default 1 s) is the
offboard-loss failsafe: the vehicle switches to POSCTL (COM_OBL_RC_ACT = 0).
ArduPlane: GUIDED is always accepted; without a setpoint for the guided timeout
(default 3 s) the vehicle stays in GUIDED and flies level. Disarming in the air
is refused unless forced (param2 = 21196).

Not commanded (another mode, disarmed, or no fresh setpoint), the vehicle flies
wings level with the trim controls of the initial state (computed from the model
at the true CD0, :func:`~robust_traj_ros.core.model.trim.trim_control`) plus small
proportional corrections toward gamma = 0 and V = V0: at the manoeuvre's initial
state (h = 30 m, V = 17 m/s, gamma = 0) the corrections are zero and h, chi,
gamma, V stay constant while x advances.

Time: vehicle time starts at 0 (``time_boot_ms`` = 0) and runs at ``speed`` x
wall time; physics in whole steps of 1 / ``physics_rate_hz`` (500 Hz); the loop
waits on its sockets, so an incoming setpoint is applied from the vehicle time
of its arrival (the physics is first advanced to that time with the previous
controls). A loop that falls more than 0.25 s of wall time behind slips
instead of spiralling.
"""

from __future__ import annotations

import collections
import json
import math
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from robust_traj_ros.core.atomic import write_text
from robust_traj_ros.core.model.trim import trim_control
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.core.sim.vehicles import vehicle_factory, vehicle_options as resolve_options
from robust_traj_ros.mavlink.link import MavlinkLink, mavlink
from robust_traj_ros.mavlink.mapping import (
    FrameConfig,
    LiftCurve,
    attitude_to_controls,
    chi_to_heading,
    euler_to_quaternion,
    quaternion_to_euler,
    state_to_ned,
    wrap_pi,
)
from robust_traj_ros.mavlink.offboard import (
    ARDUPLANE_MODES,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    PX4_MODES,
    Autopilot,
    custom_mode_for,
    mode_name,
)

__all__ = ['SimVehicle', 'SitlConfig', 'DEFAULT_CONNECT', 'DEFAULT_HOME', 'DEFAULT_RATES_HZ']

#: Where MAVSDK / PX4-style offboard tools listen (PX4 SITL's offboard API port).
DEFAULT_CONNECT = 'udpout:127.0.0.1:14540'
#: PX4 SITL's default home (lat deg, lon deg, alt m MSL).
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
#: Telemetry rates [Hz of vehicle time]; 0 = off unless requested.
DEFAULT_RATES_HZ = {
    'HEARTBEAT': 1.0, 'SYS_STATUS': 1.0, 'EXTENDED_SYS_STATE': 1.0, 'ATTITUDE': 50.0,
    'LOCAL_POSITION_NED': 30.0, 'GLOBAL_POSITION_INT': 10.0, 'VFR_HUD': 10.0,
    'ATTITUDE_TARGET': 10.0, 'ATTITUDE_QUATERNION': 0.0, 'HOME_POSITION': 0.0,
}
_EARTH_R = 6378137.0
_FORCE_DISARM = 21196
_MAX_LAG_WALL_S = 0.25
_IDLE_WAIT_S = 0.005


@dataclass(frozen=True)
class SitlConfig:
    autopilot: str = 'px4'
    system_id: int = 1
    component_id: int = 1
    speed: float = 1.0
    physics_rate_hz: float = 500.0
    home: tuple = DEFAULT_HOME
    frame: FrameConfig = FrameConfig()
    lift: LiftCurve = LiftCurve()
    attitude_hold: str = 'alpha'            # 'alpha' | 'pitch'
    armed: bool = True
    initial_mode: Optional[str] = None      # PX4 'ALTCTL', ArduPlane 'CRUISE'
    failsafe_mode: Optional[str] = None     # PX4 'POSCTL'; ArduPlane: stays GUIDED
    offboard_min_stream_s: float = 1.0
    offboard_stream_gap_s: float = 0.5
    offboard_loss_timeout_s: Optional[float] = None   # PX4 1.0 (COM_OF_LOSS_T), ArduPlane 3.0
    hold_gain_gamma: float = 2.0            # C_L per rad of gamma error
    hold_gain_speed: float = 0.1            # delta_T per m/s of airspeed error
    rates_hz: dict = field(default_factory=dict)

    def __post_init__(self):
        Autopilot(self.autopilot)
        if not (math.isfinite(self.speed) and 0.01 <= self.speed <= 100.0):
            raise ValueError(f'speed: must be in [0.01, 100], got {self.speed!r}')
        if not (math.isfinite(self.physics_rate_hz) and 10.0 <= self.physics_rate_hz <= 10000.0):
            raise ValueError(f'physics_rate_hz: must be in [10, 10000], got '
                             f'{self.physics_rate_hz}')
        for k in ('system_id', 'component_id'):
            v = getattr(self, k)
            if not (isinstance(v, int) and 1 <= v <= 255):
                raise ValueError(f'{k}: must be an integer 1..255, got {v!r}')
        lat, lon, alt = (float(v) for v in self.home)
        if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise ValueError(f'home: (lat, lon, alt) out of range: {self.home!r}')
        if self.attitude_hold not in ('alpha', 'pitch'):
            raise ValueError(f"attitude_hold: 'alpha' or 'pitch', got {self.attitude_hold!r}")
        unknown = sorted(set(self.rates_hz) - set(DEFAULT_RATES_HZ))
        if unknown:
            raise ValueError(f'rates_hz: unknown stream(s) {unknown}; known '
                             f'{sorted(DEFAULT_RATES_HZ)}')

    @property
    def px4(self) -> bool:
        return Autopilot(self.autopilot) is Autopilot.PX4

    @property
    def offboard_mode(self) -> str:
        return 'OFFBOARD' if self.px4 else 'GUIDED'

    @property
    def loss_timeout(self) -> float:
        if self.offboard_loss_timeout_s is not None:
            return float(self.offboard_loss_timeout_s)
        return 1.0 if self.px4 else 3.0


class SimVehicle:
    """The simulated fixed-wing UAV as a MAVLink vehicle (see the module docstring).

    ``connections``: pymavlink connection strings (``udpout:127.0.0.1:PORT`` to
    reach a bridge/MAVSDK listening there, ``udpin:127.0.0.1:PORT`` to wait for a
    GCS). Use :meth:`run` (blocking) or :meth:`start` / :meth:`stop` (thread).
    ``vehicle`` / ``vehicle_options``: what flies, a registered vehicle
    (:func:`~robust_traj_ros.core.sim.vehicles.vehicle_factory`; default the point
    mass; ``'jsbsim'`` with ``{'aircraft': NAME}``).
    """

    def __init__(self, connections: Sequence[str] = (DEFAULT_CONNECT,), problem=None,
                 true_cd0: Optional[float] = None, config: SitlConfig = SitlConfig(),
                 signing_key: Optional[bytes] = None, initial_state=None,
                 vehicle: str = 'point_mass', vehicle_options: Optional[dict] = None):

        self.config = config
        self.mav = mavlink()
        self.problem = problem if problem is not None else load_problem()
        m = self.model = self.problem.model
        for n in ('C_L', 'mu', 'delta_T'):
            if n not in m.control_names:
                raise ValueError(f'the model has no control {n!r} (controls {m.control_names})')
        p_true = m.p0.copy()
        if true_cd0 is not None:
            if not (math.isfinite(true_cd0) and 0.0 < true_cd0 <= 0.2):
                raise ValueError(f'true_cd0: {true_cd0} is outside (0, 0.2]')
            p_true[m.parameter_names.index('CD0')] = float(true_cd0)
        x0 = np.array([s.initial if s.initial is not None else 0.0 for s in m.states]) \
            if initial_state is None else np.asarray(initial_state, float)
        self.dt = 1.0 / config.physics_rate_hz
        self.vehicle_kind = vehicle
        self.vehicle_options = resolve_options(vehicle, vehicle_options)
        make = vehicle_factory(vehicle, self.vehicle_options)
        self.vehicle = make(m, p_true, x0, self.dt, t0=0.0)
        self.trim = trim_control(m, x0, p_true)
        self.V0 = float(x0[m.state_names.index('V')])
        self._si = {n: i for i, n in enumerate(m.state_names)}
        self._ci = {n: i for i, n in enumerate(m.control_names)}
        self.links = [MavlinkLink(c, config.system_id, config.component_id,
                                  allowed_sources=None, signing_key=signing_key,
                                  signing_link_id=i) for i, c in enumerate(connections)]
        ap = Autopilot(config.autopilot)
        self.mode = (config.initial_mode or ('ALTCTL' if ap is Autopilot.PX4
                                             else 'CRUISE')).upper()
        self.failsafe_mode = (config.failsafe_mode or ('POSCTL' if ap is Autopilot.PX4
                                                       else 'GUIDED')).upper()
        for mname in (self.mode, self.failsafe_mode):
            custom_mode_for(config.autopilot, mname)       # validates the names
        self.armed = bool(config.armed)
        self.rates = dict(DEFAULT_RATES_HZ)
        self.rates.update({k: float(v) for k, v in config.rates_hz.items()})
        self._ids = {name: getattr(self.mav, f'MAVLINK_MSG_ID_{name}') for name in self.rates}
        self._names_by_id = {v: k for k, v in self._ids.items()}
        self._next_step: dict = {}
        self._reschedule_all()
        # setpoint state (vehicle time)
        self.setpoint = None              # dict(roll, pitch, thrust, C_L, q, type_mask, t)
        self._stream_start: Optional[float] = None
        self._last_sp_t: Optional[float] = None
        self.counters = collections.Counter()
        self.events: collections.deque = collections.deque(maxlen=200)   # (t, text)
        #: (t, x, u, mode, armed, commanded) at every LOCAL_POSITION_NED emission
        self.history: collections.deque = collections.deque(maxlen=200000)
        #: (t, roll, pitch, thrust, C_L applied, gamma at arrival, mode) of every accepted setpoint
        self.setpoint_log: collections.deque = collections.deque(maxlen=200000)
        #: the last sent GLOBAL_POSITION_INT / ATTITUDE values (for client checks)
        self.sent: dict = {k: collections.deque(maxlen=600) for k in
                           ('GLOBAL_POSITION_INT', 'ATTITUDE', 'VFR_HUD', 'LOCAL_POSITION_NED')}
        self.commanded = False
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._wall0 = self._t_anchor = None
        self._failure_reported = False
        self._mode_log = [(0.0, self.mode, self.armed)]

    # ------------------------------------------------------------- schedule
    def _every(self, rate: float) -> Optional[int]:
        if rate <= 0:
            return None
        return max(1, int(round(1.0 / (rate * self.dt))))

    def _reschedule_all(self) -> None:
        steps = self.vehicle.steps
        for name, rate in self.rates.items():
            n = self._every(rate)
            self._next_step[name] = None if n is None else (steps // n + 1) * n
        self._next_step['HEARTBEAT'] = steps        # heartbeat right away

    def _set_rate(self, name: str, rate: float) -> None:
        self.rates[name] = rate
        n = self._every(rate)
        self._next_step[name] = None if n is None else self.vehicle.steps + 1

    # ------------------------------------------------------------ properties
    @property
    def t(self) -> float:
        return self.vehicle.t

    @property
    def time_boot_ms(self) -> int:
        return int(round(self.vehicle.t * 1000.0)) & 0xFFFFFFFF

    @property
    def x(self) -> np.ndarray:
        return self.vehicle.x.copy()

    @property
    def custom_mode(self) -> int:
        return custom_mode_for(self.config.autopilot, self.mode)

    @property
    def base_mode(self) -> int:
        b = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 16     # custom + stabilize
        if self.mode == self.config.offboard_mode:
            b |= 8                                     # guided
        if self.armed:
            b |= MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def snapshot(self) -> dict:
        with self._lock:
            return {'t': self.t, 'x': self.vehicle.x.tolist(),
                    'u': self.vehicle.u_applied.tolist(), 'mode': self.mode, 'armed': self.armed,
                    'commanded': self.commanded, 'counters': dict(self.counters),
                    'failure': self.vehicle.failure}

    # ----------------------------------------------------------------- modes
    def set_mode(self, name: str, reason: str = 'pilot') -> None:
        """Change the flight mode as a pilot (RC switch) or a failsafe would."""
        name = name.upper()
        custom_mode_for(self.config.autopilot, name)
        with self._lock:
            if name != self.mode:
                self.mode = name
                self._mode_log.append((self.t, name, self.armed))
                self._text(6, f'{reason}: mode {name}')
                self._next_step['HEARTBEAT'] = self.vehicle.steps   # announce it at once

    def _text(self, severity: int, text: str) -> None:
        self.events.append((self.t, text))
        msg = self.mav.MAVLink_statustext_message(severity, text[:50].encode('ascii', 'replace'))
        self._broadcast(msg)

    # --------------------------------------------------------------- control
    def _commanded(self) -> bool:
        c = self.config
        if not (self.armed and self.mode == c.offboard_mode and self.setpoint is not None):
            return False
        return self.t - self.setpoint['t'] <= c.loss_timeout

    def _hold_controls(self, x) -> np.ndarray:
        c, si = self.config, self._si
        u = self.trim.copy()
        u[self._ci['mu']] = 0.0
        u[self._ci['C_L']] += c.hold_gain_gamma * (0.0 - x[si['gamma']])
        u[self._ci['delta_T']] += c.hold_gain_speed * (self.V0 - x[si['V']])
        if not self.armed:
            u[self._ci['delta_T']] = 0.0
        return np.clip(u, self.model.u_lb, self.model.u_ub)

    def _controls(self) -> np.ndarray:
        x = self.vehicle.x
        # offboard-loss failsafe
        c = self.config
        if self.mode == c.offboard_mode and self.armed and self.setpoint is not None and \
                self.t - self.setpoint['t'] > c.loss_timeout and not self.setpoint.get('lost'):
            self.setpoint['lost'] = True
            self.counters['offboard_loss'] += 1
            if self.failsafe_mode != self.mode:
                self.set_mode(self.failsafe_mode, f'failsafe: no setpoint for '
                                                  f'{c.loss_timeout:g} s')
            else:
                self._text(4, f'guided: no setpoint for {c.loss_timeout:g} s, level')
        self.commanded = self._commanded()
        if not self.commanded:
            return self._hold_controls(x)
        sp = self.setpoint
        u = np.zeros(self.model.nu)
        if c.attitude_hold == 'pitch':
            C_L, mu, dT, _ = attitude_to_controls(sp['roll'], sp['pitch'], sp['thrust'],
                                                  x[self._si['gamma']], c.lift)
        else:
            C_L, mu, dT = sp['C_L'], -sp['roll'], sp['thrust']
        u[self._ci['C_L']], u[self._ci['mu']], u[self._ci['delta_T']] = C_L, mu, dT
        return u

    # ------------------------------------------------------------------ step
    def advance_steps(self, n: int) -> None:
        """Advance the physics by n steps, sending telemetry at its due steps."""
        v = self.vehicle
        max_chunk = 5 if self.config.attitude_hold == 'pitch' else 50
        while n > 0:
            due = [s for s in self._next_step.values() if s is not None]
            to_due = (min(due) - v.steps) if due else n
            k = max(0, min(n, to_due, max_chunk))
            if k > 0:
                u = self._controls()
                if v.ok:
                    v.step(u, k * self.dt)
                else:
                    v.hold(u, k * self.dt)
                    if not self._failure_reported:
                        self._failure_reported = True
                        self._text(2, f'sim failure: {v.failure}'[:50])
                n -= k
            self._emit_due()

    def _emit_due(self) -> None:
        steps = self.vehicle.steps
        # LOCAL_POSITION_NED last: a receiver assembling a state on it then has the
        # ATTITUDE / VFR_HUD / GLOBAL_POSITION_INT of the same instant
        order = sorted(self._next_step.items(), key=lambda kv: kv[0] == 'LOCAL_POSITION_NED')
        for name, s in order:
            if s is not None and s <= steps:
                every = self._every(self.rates[name])
                self._next_step[name] = None if every is None else (steps // every + 1) * every
                self._send_stream(name)

    # ------------------------------------------------------------ telemetry
    def _broadcast(self, msg) -> None:
        for ln in self.links:
            ln.send(msg)

    def _derived(self):
        m, v = self.model, self.vehicle
        x = v.x
        u = v.u_applied if np.all(np.isfinite(v.u_applied)) else self._hold_controls(x)
        xd = np.array(m.f(x, u, v.p_true)).ravel()
        chi, gamma, V = x[self._si['chi']], x[self._si['gamma']], x[self._si['V']]
        fr = self.config.frame
        (n, e, d), (vn, ve, vd) = state_to_ned(x, fr)
        heading = chi_to_heading(chi, fr)
        attitude = getattr(v, 'body_attitude', None)
        if attitude is not None:        # a 6-DOF vehicle: its own airframe's attitude
            roll, pitch, crab = attitude()
            heading = wrap_pi(heading + crab)
        else:                           # the point mass: the attitude its controls mean
            roll, pitch = -u[self._ci['mu']], gamma + self.config.lift.alpha(
                u[self._ci['C_L']])[0]
        return dict(x=x, u=u, xd=xd, n=n, e=e, d=d, vn=vn, ve=ve, vd=vd, chi=chi, gamma=gamma,
                    V=V, heading=heading, roll=roll, pitch=pitch, h=x[self._si['h']])

    def _latlon(self, n: float, e: float):
        lat0, lon0, _ = self.config.home
        lat = lat0 + math.degrees(n / _EARTH_R)
        lon = lon0 + math.degrees(e / (_EARTH_R * math.cos(math.radians(lat0))))
        return lat, lon

    def _send_stream(self, name: str) -> None:
        mav, tb = self.mav, self.time_boot_ms
        if name == 'HEARTBEAT':
            msg = mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_FIXED_WING,
                mav.MAV_AUTOPILOT_PX4 if self.config.px4 else mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                self.base_mode, self.custom_mode,
                mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY, 3)
            self._broadcast(msg)
            return
        if name == 'SYS_STATUS':
            sensors = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x8000   # gyro accel mag baro gps ahrs
            msg = mav.MAVLink_sys_status_message(sensors, sensors, sensors, 150, 12600, -1, 100,
                                                 0, 0, 0, 0, 0, 0)
            self._broadcast(msg)
            return
        if name == 'EXTENDED_SYS_STATE':
            self._broadcast(mav.MAVLink_extended_sys_state_message(
                mav.MAV_VTOL_STATE_UNDEFINED, mav.MAV_LANDED_STATE_IN_AIR))
            return
        if name == 'HOME_POSITION':
            self._broadcast(self._home_message())
            return
        if name == 'ATTITUDE_TARGET':
            sp = self.setpoint
            if sp is None:
                return
            self._broadcast(mav.MAVLink_attitude_target_message(
                tb, sp['type_mask'], sp['q'], 0.0, 0.0, 0.0, sp['thrust']))
            return
        d = self._derived()
        if name == 'ATTITUDE':
            xd = d['xd']
            vals = (d['roll'], d['pitch'], wrap_pi(d['heading']), 0.0,
                    float(xd[self._si['gamma']]), -float(xd[self._si['chi']]))
            msg = mav.MAVLink_attitude_message(tb, *vals)
            self.sent['ATTITUDE'].append((self.t, tb) + tuple(float(np.float32(v)) for v in vals))
        elif name == 'ATTITUDE_QUATERNION':
            q = euler_to_quaternion(d['roll'], d['pitch'], wrap_pi(d['heading']))
            msg = mav.MAVLink_attitude_quaternion_message(tb, *q, 0.0, float(d['xd'][4]),
                                                          -float(d['xd'][3]))
        elif name == 'LOCAL_POSITION_NED':
            vals = (d['n'], d['e'], d['d'], d['vn'], d['ve'], d['vd'])
            msg = mav.MAVLink_local_position_ned_message(tb, *vals)
            self.sent['LOCAL_POSITION_NED'].append((self.t, tb) + vals)
            with self._lock:
                self.history.append((self.t, d['x'].copy(), d['u'].copy(), self.mode, self.armed,
                                     self.commanded))
        elif name == 'GLOBAL_POSITION_INT':
            lat, lon = self._latlon(d['n'], d['e'])
            alt = self.config.home[2] + d['h']
            hdg = int(round(math.degrees(d['heading']) * 100)) % 36000

            def cms(v):
                return int(max(-32768, min(32767, round(v * 100))))
            vals = (tb, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                    int(round(d['h'] * 1000)), cms(d['vn']), cms(d['ve']), cms(d['vd']), hdg)
            msg = mav.MAVLink_global_position_int_message(*vals)
            self.sent['GLOBAL_POSITION_INT'].append((self.t,) + vals)
        elif name == 'VFR_HUD':
            thr = int(round(100 * d['u'][self._ci['delta_T']]))
            vals = (d['V'], d['V'] * math.cos(d['gamma']),
                    int(round(math.degrees(d['heading']))) % 360, thr,
                    self.config.home[2] + d['h'], d['V'] * math.sin(d['gamma']))
            msg = mav.MAVLink_vfr_hud_message(*vals)
            self.sent['VFR_HUD'].append((self.t,) + vals)
        else:
            return
        self._broadcast(msg)

    def _home_message(self):
        lat, lon, alt = self.config.home
        return self.mav.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

    def _autopilot_version(self):
        mav = self.mav
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET |
                mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
        return mav.MAVLink_autopilot_version_message(
            caps, (1 << 24) | (15 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
            0x5349544c)

    # -------------------------------------------------------------- receive
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, 'target_system', 0)
        tc = getattr(msg, 'target_component', 0)
        return ts in (0, self.config.system_id) and tc in (0, self.config.component_id)

    def _ack(self, link: MavlinkLink, msg, command: int, result: int) -> None:
        link.send(self.mav.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        self.counters[f'ack_{result}'] += 1

    def handle(self, link: MavlinkLink, msg) -> None:
        """Process one accepted message from ``link``."""
        t = msg.get_type()
        self.counters[f'rx_{t}'] += 1
        if t == 'SET_ATTITUDE_TARGET':
            if self._for_us(msg):
                self._on_setpoint(msg)
        elif t in ('COMMAND_LONG', 'COMMAND_INT'):
            if self._for_us(msg):
                self._on_command(link, msg)
        elif t == 'SET_MODE':
            if msg.target_system in (0, self.config.system_id):
                self._on_set_mode(link, msg, int(msg.base_mode), int(msg.custom_mode), None)
        elif t == 'TIMESYNC':
            if msg.tc1 == 0:
                link.send(self.mav.MAVLink_timesync_message(int(self.t * 1e9), msg.ts1))

    def _on_setpoint(self, msg) -> None:
        c = self.config
        mask = int(msg.type_mask)
        prev = self.setpoint
        try:
            if mask & 128:            # attitude ignored: keep the previous one
                if prev is None:
                    raise ValueError('attitude ignored and no previous attitude')
                roll, pitch, q = prev['roll'], prev['pitch'], prev['q']
            else:
                q = [float(v) for v in msg.q]
                roll, pitch, _ = quaternion_to_euler(q)
            if mask & 64:             # throttle ignored
                if prev is None:
                    raise ValueError('thrust ignored and no previous thrust')
                thrust = prev['thrust']
            else:
                thrust = float(msg.thrust)
                if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
                    raise ValueError(f'thrust {thrust} outside [0, 1]')
        except ValueError as e:
            self.counters['setpoints_rejected'] += 1
            self.events.append((self.t, f'setpoint rejected: {e}'))
            return
        gamma = float(self.vehicle.x[self._si['gamma']])
        C_L, _, _, _ = attitude_to_controls(roll, pitch, thrust, gamma, c.lift)
        now = self.t
        if self._last_sp_t is None or now - self._last_sp_t > c.offboard_stream_gap_s:
            self._stream_start = now
        self._last_sp_t = now
        self.setpoint = {'roll': roll, 'pitch': pitch, 'thrust': thrust, 'C_L': C_L, 'q': q,
                         'type_mask': mask, 't': now}
        self.counters['setpoints'] += 1
        self.setpoint_log.append((now, roll, pitch, thrust, C_L, gamma, self.mode))

    def _stream_ok(self) -> bool:
        c = self.config
        if self._last_sp_t is None or self.t - self._last_sp_t > c.offboard_stream_gap_s:
            return False
        return self.t - self._stream_start >= c.offboard_min_stream_s

    def _on_set_mode(self, link, msg, base_mode: int, custom_mode: int, command) -> None:
        mav, c = self.mav, self.config
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            if command is not None:
                self._ack(link, msg, command, mav.MAV_RESULT_DENIED)
            return
        name = mode_name(c.autopilot, base_mode, custom_mode)
        known = name in PX4_MODES if c.px4 else name in ARDUPLANE_MODES.values()
        if not known:
            result = mav.MAV_RESULT_DENIED
        elif name == 'OFFBOARD' and c.px4 and not self._stream_ok():
            result = mav.MAV_RESULT_TEMPORARILY_REJECTED
            self._text(4, 'Switching to Offboard is currently not available')
        else:
            result = mav.MAV_RESULT_ACCEPTED
            self.set_mode(name, 'command')
        if command is not None:
            self._ack(link, msg, command, result)

    def _on_command(self, link, msg) -> None:
        mav = self.mav
        cmd = int(msg.command)
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == 'COMMAND_LONG':
            p += [msg.param5, msg.param6, msg.param7]
        else:
            p += [float(msg.x), float(msg.y), msg.z]
        result = mav.MAV_RESULT_ACCEPTED
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = self._names_by_id.get(int(p[0]) if math.isfinite(p[0]) else -1)
            if name is None or not math.isfinite(p[1]):
                result = mav.MAV_RESULT_DENIED
            else:
                us = p[1]
                if us < 0:
                    self._set_rate(name, 0.0)
                elif us == 0:
                    self._set_rate(name, DEFAULT_RATES_HZ[name])
                else:
                    self._set_rate(name, min(1e6 / us, self.config.physics_rate_hz))
        elif cmd in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
                mid = int(p[0]) if math.isfinite(p[0]) else -1
            else:
                mid = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            if mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(link, msg, cmd, result)
                link.send(self._autopilot_version())
                return
            if mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
                self._ack(link, msg, cmd, result)
                link.send(self._home_message())
                return
            name = self._names_by_id.get(mid)
            if name is None:
                result = mav.MAV_RESULT_DENIED
            else:
                self._ack(link, msg, cmd, result)
                self._send_stream(name)
                return
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                result = mav.MAV_RESULT_DENIED
            else:
                base = int(p[0])
                if self.config.px4:
                    sub = int(p[2]) if math.isfinite(p[2]) else 0
                    custom = (int(p[1]) << 16) | (sub << 24)
                else:
                    custom = int(p[1])
                self._on_set_mode(link, msg, base, custom, cmd)
                return
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                result = mav.MAV_RESULT_DENIED
            elif p[0] >= 0.5:
                if not self.armed:
                    self.armed = True
                    self._next_step['HEARTBEAT'] = self.vehicle.steps
                    self._mode_log.append((self.t, self.mode, True))
                    self._text(6, 'Armed by command')
            elif self.armed:
                if (int(p[1]) if math.isfinite(p[1]) else 0) == _FORCE_DISARM:
                    self.armed = False
                    self._next_step['HEARTBEAT'] = self.vehicle.steps
                    self._mode_log.append((self.t, self.mode, False))
                    self._text(4, 'Disarmed by command (forced, in air)')
                else:
                    result = mav.MAV_RESULT_DENIED
                    self._text(4, 'Disarming denied: not landed')
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        self._ack(link, msg, cmd, result)

    def poll_links(self) -> int:
        n = 0
        for ln in self.links:
            for m in ln.poll(0.0):
                with self._lock:
                    try:
                        self.handle(ln, m)
                    except Exception as e:  # noqa: BLE001 - no message may stop the vehicle
                        self.counters['handler_errors'] += 1
                        self.events.append((self.t, f'handler error on {m.get_type()}: {e!r}'))
                n += 1
        return n

    # ------------------------------------------------------------------ run
    def _anchor(self) -> None:
        self._wall0 = time.monotonic()
        self._t_anchor = self.vehicle.steps

    def service(self, wait: float = _IDLE_WAIT_S) -> None:
        """One loop iteration: wait for input (at most ``wait`` s or until the next
        telemetry instant), advance the physics to the current wall time, process input."""
        if self._wall0 is None:
            self._anchor()
        speed = self.config.speed
        due = [s for s in self._next_step.values() if s is not None]
        if due:
            dt_wall = (min(due) - self.vehicle.steps) * self.dt / speed
            wait = max(0.0, min(wait, dt_wall))
        fds = [ln.fileno() for ln in self.links if ln.fileno() is not None]
        if fds and wait > 0:
            try:
                select.select(fds, [], [], wait)
            except (OSError, ValueError):
                time.sleep(wait)
        elif wait > 0:
            time.sleep(wait)
        target = self._t_anchor + int((time.monotonic() - self._wall0) * speed / self.dt)
        lag = target - self.vehicle.steps
        if lag * self.dt / speed > _MAX_LAG_WALL_S:
            self.counters['slips'] += 1
            self._anchor()
            lag = int(_MAX_LAG_WALL_S * speed / self.dt)
        if lag > 0:
            with self._lock:
                self.advance_steps(lag)
        self.poll_links()

    def run(self, duration: Optional[float] = None, stop: Optional[threading.Event] = None):
        """Run until ``duration`` seconds of vehicle time passed or ``stop`` is set."""
        stop = stop or self._stop
        end = None if duration is None else self.t + float(duration)
        self._anchor()
        while not stop.is_set():
            self.service()
            if end is not None and self.t >= end:
                break

    def start(self) -> threading.Thread:
        """Run in a daemon thread until :meth:`stop`."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name='sitl', daemon=True)
        self._thread.start()
        return self._thread

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def close(self) -> None:
        self.stop()
        for ln in self.links:
            ln.close()

    def link_counters(self) -> list:
        return [dict(ln.counters) for ln in self.links]

    def log_json(self) -> str:
        """The state history and the setpoint log as JSON text (for offline checks)."""
        with self._lock:
            data = {'state_names': self.model.state_names,
                    'control_names': self.model.control_names,
                    'history': [[t, x.tolist(), u.tolist(), mode, armed, cmd]
                                for t, x, u, mode, armed, cmd in self.history],
                    'setpoints': [list(r) for r in self.setpoint_log],
                    'summary': self.summary()}
        return json.dumps(data, default=float)

    def write_log(self, path) -> None:
        """Write :meth:`log_json` to ``path`` (atomically: complete or absent)."""
        write_text(path, self.log_json())

    def summary(self) -> dict:
        s = self.snapshot()
        names = self.model.state_names
        s['state'] = {n: v for n, v in zip(names, s.pop('x'))}
        s['link_counters'] = self.link_counters()
        s['modes'] = [list(m) for m in self._mode_log]
        s['events'] = [list(e) for e in list(self.events)[-20:]]
        s['true_cd0'] = float(self.vehicle.p_true[self.model.parameter_names.index('CD0')])
        s['vehicle'] = self.vehicle_kind
        s['aircraft'] = self.vehicle_options.get('aircraft')
        s['trim'] = self.trim.tolist()
        return s
