"""Vehicle <-> manoeuvre-frame mapping between MAVLink telemetry/setpoints and the spec's model.

Frames
------
*Local NED* (MAVLink ``LOCAL_POSITION_NED``): north n, east e, down d; headings
psi are measured from north toward east (clockwise seen from above); attitude
is roll/pitch/yaw of the FRD body axes (ZYX Euler angles), roll positive right
wing down, pitch positive nose up.

*Manoeuvre frame* (``map`` of ``docs/ros_interfaces.md``): right-handed, z up.
Its x axis points along the heading ``course_origin_deg`` = psi0 (degrees
clockwise from north; default 0: x = north), y points to the LEFT of x,
z = h up. The course angle chi is measured from x toward y (counter-clockwise
seen from above), the bank angle mu is positive in the turn toward +y (a left
turn). With the local-NED position of the frame origin (n0, e0)::

    x =  (n - n0) cos psi0 + (e - e0) sin psi0       n = n0 + x cos psi0 + y sin psi0
    y =  (n - n0) sin psi0 - (e - e0) cos psi0       e = e0 + x sin psi0 - y cos psi0
    h = -d + h_offset                                d = h_offset - h

(psi0 = 0: x = n - n0, y = -(e - e0): the left of north is west.)

Angles::

    chi   = psi0 - psi_course,  psi_course = atan2(v_e, v_n)   (wrapped to (-pi, pi])
    gamma = atan2(-v_d, sqrt(v_n^2 + v_e^2))                     (climb positive)
    V     = airspeed (VFR_HUD) if available, else |v|            (no wind model)

A right turn in NED (psi increasing) is a decreasing chi (toward -y); a
right-wing-down roll turns right, so the bank angle maps as

    roll_NED = -mu.

Controls -> SET_ATTITUDE_TARGET (the autopilot flies attitude and thrust)::

    roll   = -mu
    alpha  = clamp((C_L - C_L0) / C_La, alpha_min, alpha_max)   linear lift curve
    pitch  = gamma + alpha                                     (exact wings level;
                                                               O(alpha mu^2) otherwise)
    yaw    = not controlled (fixed-wing attitude loops track roll and pitch;
             the quaternion carries the vehicle's current yaw, body rates ignored)
    thrust = delta_T                                           (0..1)

and the inverse, used by the simulated vehicle (:mod:`.sitl`)::

    mu = -roll,   C_L = C_L0 + C_La (pitch - gamma),   delta_T = thrust.

The round trip controls -> attitude -> controls is exact (to float rounding)
while alpha stays inside [alpha_min, alpha_max]. Everything here is pure
Python/NumPy; no MAVLink or ROS import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

__all__ = [
    'FrameConfig', 'LiftCurve', 'AttitudeLimits', 'wrap_pi', 'wrap_2pi',
    'ned_to_map', 'map_to_ned', 'velocity_to_angles', 'angles_to_velocity',
    'heading_to_chi', 'chi_to_heading', 'vehicle_state', 'state_to_ned',
    'controls_to_attitude', 'attitude_to_controls', 'euler_to_quaternion',
    'quaternion_to_euler', 'check_attitude_setpoint',
]


def wrap_pi(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def wrap_2pi(a: float) -> float:
    """Angle wrapped to [0, 2 pi)."""
    a = math.fmod(a, 2.0 * math.pi)
    return a + 2.0 * math.pi if a < 0.0 else a


def _finite(name: str, v: float) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f'{name}: must be finite, got {v}')
    return v


@dataclass(frozen=True)
class FrameConfig:
    """Where the manoeuvre frame sits in the vehicle's local NED frame."""

    course_origin_deg: float = 0.0   # heading of the x axis [deg clockwise from north]
    origin_north_m: float = 0.0      # local-NED position of the frame origin
    origin_east_m: float = 0.0
    h_offset_m: float = 0.0          # h = -d + h_offset

    def __post_init__(self):
        for k in ('course_origin_deg', 'origin_north_m', 'origin_east_m', 'h_offset_m'):
            _finite(k, getattr(self, k))

    @property
    def psi0(self) -> float:
        return math.radians(self.course_origin_deg)


@dataclass(frozen=True)
class LiftCurve:
    """Linear lift curve C_L = C_L0 + C_La alpha, with alpha limited to [alpha_min, alpha_max].

    Defaults: a small fixed-wing UAV (C_L0 = 0.3 at alpha = 0, lift slope
    5 /rad, alpha in [-6, 15] deg): the model's C_L range [0, 1] maps to
    alpha in [-3.4, 8.0] deg, inside the limits, so the round trip is exact.
    """

    C_L0: float = 0.3
    C_La: float = 5.0                     # per rad
    alpha_min: float = math.radians(-6.0)
    alpha_max: float = math.radians(15.0)

    def __post_init__(self):
        for k in ('C_L0', 'C_La', 'alpha_min', 'alpha_max'):
            _finite(k, getattr(self, k))
        if self.C_La <= 0:
            raise ValueError(f'C_La: lift slope must be > 0 per rad, got {self.C_La}')
        if not self.alpha_min < self.alpha_max:
            raise ValueError(f'alpha limits: need alpha_min < alpha_max, got '
                             f'[{self.alpha_min}, {self.alpha_max}] rad')
        if not (-math.pi / 2 < self.alpha_min and self.alpha_max < math.pi / 2):
            raise ValueError('alpha limits: must lie inside (-90, 90) deg')

    def alpha(self, C_L: float) -> tuple[float, bool]:
        """(alpha, clamped) for a lift coefficient."""
        a = (float(C_L) - self.C_L0) / self.C_La
        c = min(max(a, self.alpha_min), self.alpha_max)
        return c, c != a

    def lift_coefficient(self, alpha: float) -> tuple[float, bool]:
        """(C_L, clamped) for an angle of attack (alpha clamped to the limits first)."""
        c = min(max(float(alpha), self.alpha_min), self.alpha_max)
        return self.C_L0 + self.C_La * c, c != alpha


@dataclass(frozen=True)
class AttitudeLimits:
    """Bounds an outgoing attitude setpoint must satisfy (else it is not sent)."""

    max_roll: float = math.radians(35.0)
    min_pitch: float = math.radians(-40.0)
    max_pitch: float = math.radians(45.0)
    min_thrust: float = 0.0
    max_thrust: float = 1.0

    def __post_init__(self):
        for k in ('max_roll', 'min_pitch', 'max_pitch', 'min_thrust', 'max_thrust'):
            _finite(k, getattr(self, k))
        if not 0 < self.max_roll < math.pi / 2:
            raise ValueError(f'max_roll: must be in (0, 90) deg, got '
                             f'{math.degrees(self.max_roll)}')
        if not -math.pi / 2 < self.min_pitch < self.max_pitch < math.pi / 2:
            raise ValueError('pitch limits: need -90 < min_pitch < max_pitch < 90 deg')
        if not 0.0 <= self.min_thrust < self.max_thrust <= 1.0:
            raise ValueError('thrust limits: need 0 <= min_thrust < max_thrust <= 1')


# ------------------------------------------------------------------ position
def ned_to_map(n: float, e: float, d: float, frame: FrameConfig = FrameConfig()):
    """Local NED position -> manoeuvre-frame (x, y, h)."""
    c, s = math.cos(frame.psi0), math.sin(frame.psi0)
    dn, de = n - frame.origin_north_m, e - frame.origin_east_m
    return dn * c + de * s, dn * s - de * c, -d + frame.h_offset_m


def map_to_ned(x: float, y: float, h: float, frame: FrameConfig = FrameConfig()):
    """Manoeuvre-frame (x, y, h) -> local NED position (n, e, d)."""
    c, s = math.cos(frame.psi0), math.sin(frame.psi0)
    return (frame.origin_north_m + x * c + y * s, frame.origin_east_m + x * s - y * c,
            frame.h_offset_m - h)


# ------------------------------------------------------------------ angles
def heading_to_chi(psi: float, frame: FrameConfig = FrameConfig()) -> float:
    """NED heading/course (clockwise from north) -> chi (from x toward y), in (-pi, pi]."""
    return wrap_pi(frame.psi0 - psi)


def chi_to_heading(chi: float, frame: FrameConfig = FrameConfig()) -> float:
    """chi -> NED heading in [0, 2 pi)."""
    return wrap_2pi(frame.psi0 - chi)


def velocity_to_angles(vn: float, ve: float, vd: float, frame: FrameConfig = FrameConfig()):
    """NED velocity -> (chi, gamma, |v|). At zero ground speed chi = 0 (undefined)."""
    gs = math.hypot(vn, ve)
    chi = heading_to_chi(math.atan2(ve, vn), frame) if gs > 0.0 else 0.0
    return chi, math.atan2(-vd, gs), math.sqrt(gs * gs + vd * vd)


def angles_to_velocity(chi: float, gamma: float, V: float, frame: FrameConfig = FrameConfig()):
    """(chi, gamma, V) -> NED velocity (v_n, v_e, v_d) (no wind: ground = air velocity)."""
    psi = frame.psi0 - chi
    gs = V * math.cos(gamma)
    return gs * math.cos(psi), gs * math.sin(psi), -V * math.sin(gamma)


def vehicle_state(pos_ned: Sequence[float], vel_ned: Sequence[float],
                  airspeed: Optional[float] = None,
                  frame: FrameConfig = FrameConfig(), h: Optional[float] = None) -> np.ndarray:
    """The model state (x, y, h, chi, gamma, V) from local-NED position and velocity.

    ``airspeed``: V if given (finite, > 0), else the velocity norm. ``h``: overrides
    the altitude (e.g. GLOBAL_POSITION_INT.relative_alt). Raises ValueError on
    non-finite input.
    """
    n, e, d = (_finite('position', v) for v in pos_ned)
    vn, ve, vd = (_finite('velocity', v) for v in vel_ned)
    x, y, hh = ned_to_map(n, e, d, frame)
    if h is not None:
        hh = _finite('h', h)
    chi, gamma, speed = velocity_to_angles(vn, ve, vd, frame)
    V = speed
    if airspeed is not None and math.isfinite(airspeed) and airspeed > 0.0:
        V = float(airspeed)
    return np.array([x, y, hh, chi, gamma, V])


def state_to_ned(x_state: Sequence[float], frame: FrameConfig = FrameConfig()):
    """Model state -> ((n, e, d), (v_n, v_e, v_d)); the inverse of :func:`vehicle_state`."""
    x, y, h, chi, gamma, V = (float(v) for v in x_state)
    return map_to_ned(x, y, h, frame), angles_to_velocity(chi, gamma, V, frame)


# ---------------------------------------------------------------- controls
def controls_to_attitude(u: Sequence[float], gamma: float, lift: LiftCurve = LiftCurve()):
    """Controls (C_L, mu, delta_T) at flight-path angle gamma -> (roll, pitch, thrust, clamped).

    ``clamped`` is True when alpha had to be limited (then the round trip is not exact).
    """
    C_L, mu, delta_T = (float(v) for v in u)
    alpha, clamped = lift.alpha(C_L)
    return -mu, float(gamma) + alpha, delta_T, clamped


def attitude_to_controls(roll: float, pitch: float, thrust: float, gamma: float,
                         lift: LiftCurve = LiftCurve()):
    """Inverse mapping -> (C_L, mu, delta_T, clamped): mu = -roll, alpha = pitch - gamma."""
    C_L, clamped = lift.lift_coefficient(float(pitch) - float(gamma))
    return C_L, -float(roll), float(thrust), clamped


# --------------------------------------------------------------- quaternions
def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """ZYX Euler angles -> MAVLink quaternion [w, x, y, z] (q = Rz(yaw) Ry(pitch) Rx(roll))."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def quaternion_to_euler(q: Sequence[float]) -> tuple[float, float, float]:
    """MAVLink quaternion [w, x, y, z] -> (roll, pitch, yaw), ZYX. Normalizes q; raises
    ValueError if q is not finite or not (within 1e-3) of unit norm."""
    v = [float(c) for c in q]
    if len(v) != 4 or not all(math.isfinite(c) for c in v):
        raise ValueError(f'quaternion: expected 4 finite values, got {q!r}')
    nrm = math.hypot(*v)                  # (scaled: no overflow before the result's)
    if abs(nrm - 1.0) > 1e-3:
        raise ValueError(f'quaternion: norm {nrm:.6g} is not 1 (within 1e-3)')
    w, x, y, z = (c / nrm for c in v)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def check_attitude_setpoint(roll: float, pitch: float, thrust: float,
                            limits: AttitudeLimits = AttitudeLimits(),
                            q: Optional[Sequence[float]] = None) -> Optional[str]:
    """None if the setpoint may be sent, else the reason it must not be."""
    vals = {'roll': roll, 'pitch': pitch, 'thrust': thrust}
    bad = [k for k, v in vals.items() if not (isinstance(v, (int, float, np.floating))
                                             and math.isfinite(v))]
    if q is not None and not all(math.isfinite(float(c)) for c in q):
        bad.append('q')
    if bad:
        return f'non-finite setpoint field(s) {bad}'
    if abs(roll) > limits.max_roll:
        return (f'roll {math.degrees(roll):.2f} deg outside +-{math.degrees(limits.max_roll):.1f} '
                'deg')
    if not limits.min_pitch <= pitch <= limits.max_pitch:
        return (f'pitch {math.degrees(pitch):.2f} deg outside '
                f'[{math.degrees(limits.min_pitch):.1f}, '
                f'{math.degrees(limits.max_pitch):.1f}] deg')
    if not limits.min_thrust <= thrust <= limits.max_thrust:
        return f'thrust {thrust:.4g} outside [{limits.min_thrust:g}, {limits.max_thrust:g}]'
    if q is not None:
        nrm = math.sqrt(sum(float(c) ** 2 for c in q))
        if abs(nrm - 1.0) > 1e-6:
            return f'quaternion norm {nrm:.9g} is not 1'
    return None
