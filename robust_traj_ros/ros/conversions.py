"""Conversions between ROS messages and core objects (pure functions, no Node).

Every ``*_to_<core>`` function validates its message and raises
:class:`MessageError` (a ``ValueError``) naming the problem; none returns a
partially valid result. Times are float seconds; the contract is
``docs/ros_interfaces.md``.

Reference message (``trajectory_msgs/JointTrajectory``)
-------------------------------------------------------
:func:`plan_to_trajectory` writes the self-describing table of the contract:
columns ``x/<state>``, ``u/<control>``, ``S/<state>/<param>`` (cases 1-3),
``K/<control>/<state>`` (cases 2, 3), ``meta/case``, ``meta/method`` (0
trapezoidal, 1 Hermite-Simpson), ``p0/<param>``, ``p_lb/<param>``,
``p_ub/<param>``. ``positions`` hold the values, ``velocities`` the time
derivatives (states: f, S: Sdot, controls/gains: right-hand slope of the
piecewise-linear interpolant, the last node repeating the last interval's
slope as :meth:`Plan.control_rate` does; constant columns: 0). Hermite-Simpson
plans are sent as 2N+1 points: node, midpoint, node, ..., the midpoint rows
carrying ``x_mid``/``xdot_mid``/``S_mid``/``Sdot_mid`` and the linear-interpolant
controls and gains.

:func:`trajectory_to_plan` rebuilds the plan. Every value column round-trips
bit-exactly (float64 in, float64 out). The time grid is carried by
``time_from_start`` (``builtin_interfaces/Duration``), which has a resolution of
1 ns: times come back rounded to the nearest nanosecond (|error| <= 0.5 ns).
Control and gain velocities are redundant (the receiver recomputes slopes
from the values) and are only checked for being finite; the midpoint
controls and gains of a Hermite-Simpson message must equal the linear
interpolant of their nodes (otherwise the sender's controls were not
piecewise linear and the plan cannot be rebuilt faithfully). Solver
statistics, costs and the source config are not part of the message.

State message (``nav_msgs/Odometry``)
-------------------------------------
pose.position = (x, y, h); orientation = the quaternion of roll = -mu,
pitch = -gamma, yaw = chi (ZYX, ROS FLU convention, q = Rz(chi) Ry(-gamma)
Rx(-mu)); twist.linear.x = V. The UAV state (x, y, h, chi, gamma, V) has no
bank angle, so :func:`state_to_odometry` writes roll = 0 unless ``mu`` is
given; :func:`odometry_to_state` ignores the roll (read it with
:func:`odometry_bank_angle`). Valid for |gamma| < 90 deg (no gimbal lock in
the flight envelope, |gamma| <= 30 deg).
"""

from __future__ import annotations

import math
import struct
from types import SimpleNamespace
from typing import Optional, Sequence

import numpy as np
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import PoseStamped, Quaternion, TransformStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from robust_traj_ros.core.ocp.plan import Plan, PlanFileError, SolverStats
from robust_traj_ros.mavlink import mapping as frames
from robust_traj_ros.ros.topics import BASE_FRAME, MANOEUVRE_FRAME, MAP_FRAME, VARIANCE_SUFFIX

#: ``meta/method`` codes of the two transcriptions.
METHOD_CODES = {'trapezoidal': 0, 'hermite-simpson': 1}
_METHOD_NAMES = {v: k for k, v in METHOD_CODES.items()}
#: Order of the UAV state in :func:`state_to_odometry` / :func:`odometry_to_state`.
ODOMETRY_STATE_NAMES = ('x', 'y', 'h', 'chi', 'gamma', 'V')

_INT32_MAX = 2**31 - 1
#: the latest ROS time [s] (``builtin_interfaces/Time`` has int32 seconds)
TIME_MAX_S = float(_INT32_MAX)
_NS = 1_000_000_000
#: The largest reference a receiver accepts: points of the message (the planner sends at most
#: 2 * 2000 + 1) and bytes of its serialized form (checked before it is deserialized: a
#: 20 000-point case-3 plan is ~13 MB; 100 000 points took 448 MB of memory to convert).
MAX_REFERENCE_POINTS = 50_000
MAX_REFERENCE_BYTES = 32 * 1024 * 1024


class MessageError(ValueError):
    """A message is malformed or inconsistent; the text says what is wrong."""


# ================================================================== time
def _split_seconds(t: float, what: str) -> tuple[int, int]:
    try:
        t = float(t)
    except (TypeError, ValueError) as e:
        raise MessageError(f'{what}: expected a number of seconds, got {t!r}') from e
    if not math.isfinite(t):
        raise MessageError(f'{what}: time must be finite, got {t}')
    sec = math.floor(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= _NS:
        sec, nsec = sec + 1, nsec - _NS
    if not -_INT32_MAX - 1 <= sec <= _INT32_MAX:
        raise MessageError(f'{what}: {t} s does not fit the int32 seconds field')
    return int(sec), nsec


def to_time_msg(t: float) -> Time:
    """float seconds (>= 0) -> ``builtin_interfaces/Time`` (rounded to 1 ns).

    float64 resolves epoch-scale times (~1.7e9 s) to ~0.2 us.
    """
    sec, nsec = _split_seconds(t, 'time')
    if sec < 0:
        raise MessageError(f'time: ROS time cannot be negative, got {t} s')
    return Time(sec=sec, nanosec=nsec)


def from_time_msg(msg) -> float:
    """``builtin_interfaces/Time`` -> float seconds."""
    if not 0 <= msg.nanosec < _NS:
        raise MessageError(f'time: nanosec = {msg.nanosec} outside [0, 1e9)')
    return msg.sec + msg.nanosec * 1e-9


def stamp_or_receipt(t: float, now: Optional[float]) -> float:
    """A message's stamp ``t`` [s], or the receipt time ``now`` where the stamp is unset
    (exactly 0; ros_interfaces.md, "The state message"); ``t`` as it is while there is no
    clock (``now`` None). A stamp before the epoch is not unset: it stays what it is, as
    old as it says, so the freshness checks see it."""
    return now if t == 0.0 and now is not None else t


def stamp_of_serialized(data: bytes) -> float:
    """``header.stamp`` [s] of a serialized (CDR) message whose first field is a
    ``std_msgs/Header``, without deserializing the rest (a large reference costs the
    executor thread nothing). Raises :class:`MessageError` for a malformed buffer."""
    data = bytes(data[:12])
    if len(data) < 12:
        raise MessageError(f'serialized message: {len(data)} bytes, too short for a header')
    order = {b'\x00\x00': '>', b'\x00\x01': '<', b'\x00\x02': '>', b'\x00\x03': '<'}
    end = order.get(data[:2])
    if end is None:
        raise MessageError(f'serialized message: unknown CDR encapsulation {data[:2].hex()}')
    sec, nsec = struct.unpack(end + 'iI', data[4:12])
    return from_time_msg(SimpleNamespace(sec=sec, nanosec=nsec))


def to_duration_msg(t: float) -> Duration:
    """float seconds -> ``builtin_interfaces/Duration`` (rounded to 1 ns)."""
    sec, nsec = _split_seconds(t, 'duration')
    return Duration(sec=sec, nanosec=nsec)


def from_duration_msg(msg) -> float:
    """``builtin_interfaces/Duration`` -> float seconds."""
    if not 0 <= msg.nanosec < _NS:
        raise MessageError(f'duration: nanosec = {msg.nanosec} outside [0, 1e9)')
    return msg.sec + msg.nanosec * 1e-9


# ============================================================= helpers
def _finite_vector(values, n: Optional[int], what: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as e:
        raise MessageError(f'{what}: not a numeric vector ({e})') from e
    if v.ndim != 1:
        raise MessageError(f'{what}: expected a vector, got shape {v.shape}')
    if n is not None and v.shape[0] != n:
        raise MessageError(f'{what}: expected {n} value(s), got {v.shape[0]}')
    bad = ~np.isfinite(v)
    if bad.any():
        raise MessageError(f'{what}: non-finite value(s) at index {np.flatnonzero(bad).tolist()}')
    return v


def _check_frame(header, frame_id: Optional[str], what: str) -> None:
    if frame_id is not None and header.frame_id != frame_id:
        raise MessageError(f'{what}: header.frame_id is {header.frame_id!r}, '
                           f'expected {frame_id!r}')


def _check_names(names: Sequence[str], what: str) -> list[str]:
    names = [str(n) for n in names]
    if len(set(names)) != len(names):
        raise MessageError(f'{what}: duplicate names in {names}')
    return names


# ========================================================== reference
def reference_columns(plan: Plan) -> list[str]:
    """Column names of the reference message of ``plan``, in message order."""
    sn, cn, pn = plan.state_names, plan.control_names, plan.parameter_names
    cols = [f'x/{s}' for s in sn] + [f'u/{c}' for c in cn]
    if plan.S is not None:
        cols += [f'S/{s}/{p}' for s in sn for p in pn]
    if plan.K is not None:
        cols += [f'K/{c}/{s}' for c in cn for s in sn]
    cols += ['meta/case', 'meta/method']
    cols += [f'{kind}/{p}' for kind in ('p0', 'p_lb', 'p_ub') for p in pn]
    return cols


def _validate_plan_for_message(plan: Plan) -> None:
    try:
        plan.check()
    except PlanFileError as e:
        raise MessageError(f'plan: {e}') from e
    if plan.method not in METHOD_CODES:
        raise MessageError(f'plan: method {plan.method!r} is not one of {list(METHOD_CODES)}')
    if plan.case not in (0, 1, 2, 3):
        raise MessageError(f'plan: case {plan.case!r} is not one of [0, 1, 2, 3]')
    for kind, names in (('state', plan.state_names), ('control', plan.control_names),
                        ('parameter', plan.parameter_names)):
        if not names:
            raise MessageError(f'plan: no {kind} names')
        for n in names:
            if not n or '/' in n:
                raise MessageError(f'plan: {kind} name {n!r} is empty or contains "/"')
    if (plan.S is None) != (plan.case == 0):
        raise MessageError(f'plan: case {plan.case} must {"not " if plan.case == 0 else ""}'
                           'carry sensitivities S')
    if (plan.K is None) != (plan.case < 2):
        raise MessageError(f'plan: case {plan.case} must {"not " if plan.case < 2 else ""}'
                           'carry gains K')
    if plan.Sdot is None and plan.S is not None:
        raise MessageError('plan: S without Sdot')
    if plan.method == 'hermite-simpson':
        N, nx, npar = plan.N, len(plan.state_names), len(plan.parameter_names)
        need = {'x_mid': (N, nx), 'xdot_mid': (N, nx)}
        if plan.S is not None:
            need.update({'S_mid': (N, nx, npar), 'Sdot_mid': (N, nx, npar)})
        for key, shape in need.items():
            arr = getattr(plan, key)
            if arr is None or arr.shape != shape or not np.all(np.isfinite(arr)):
                raise MessageError(f'plan: Hermite-Simpson field {key!r} missing, non-finite or '
                                   f'not of shape {shape}')


def _slopes(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Right-hand slopes of a piecewise-linear interpolant at the nodes (last: last interval)."""
    h = np.diff(t).reshape((-1,) + (1,) * (y.ndim - 1))
    d = np.diff(y, axis=0) / h
    return np.concatenate([d, d[-1:]], axis=0)


def plan_to_trajectory(plan: Plan, stamp: float,
                       frame_id: str = MANOEUVRE_FRAME) -> JointTrajectory:
    """The reference message of ``plan``; ``stamp`` = time at which t = 0 of the plan occurs."""
    _validate_plan_for_message(plan)
    N, n1 = plan.N, plan.N + 1
    const = np.concatenate([[float(plan.case), float(METHOD_CODES[plan.method])],
                            plan.p0, plan.p_lb, plan.p_ub])

    def table(x, xd, u, ud, S, Sd, K, Kd):
        m = len(x)
        pos = [x, u]
        vel = [xd, ud]
        if S is not None:
            pos.append(S.reshape(m, -1))
            vel.append(Sd.reshape(m, -1))
        if K is not None:
            pos.append(K.reshape(m, -1))
            vel.append(Kd.reshape(m, -1))
        pos.append(np.tile(const, (m, 1)))
        vel.append(np.zeros((m, len(const))))
        return np.hstack(pos), np.hstack(vel)

    ud = _slopes(plan.t, plan.u)
    Kd = _slopes(plan.t, plan.K) if plan.K is not None else None
    P, V = table(plan.x, plan.xdot, plan.u, ud, plan.S, plan.Sdot, plan.K, Kd)
    times = plan.t
    if plan.method == 'hermite-simpson':
        um = 0.5 * (plan.u[:-1] + plan.u[1:])
        Km = 0.5 * (plan.K[:-1] + plan.K[1:]) if plan.K is not None else None
        Pm, Vm = table(plan.x_mid, plan.xdot_mid, um, ud[:-1], plan.S_mid, plan.Sdot_mid, Km,
                       Kd[:-1] if Kd is not None else None)
        Pa = np.empty((2 * N + 1, P.shape[1]))
        Va = np.empty_like(Pa)
        Pa[0::2], Pa[1::2], Va[0::2], Va[1::2] = P, Pm, V, Vm
        P, V = Pa, Va
        times = np.empty(2 * N + 1)
        times[0::2] = plan.t
        times[1::2] = 0.5 * (plan.t[:-1] + plan.t[1:])
    assert P.shape[0] == len(times) and (plan.method != 'trapezoidal' or len(times) == n1)

    msg = JointTrajectory()
    msg.header.stamp = to_time_msg(stamp)
    msg.header.frame_id = frame_id
    msg.joint_names = reference_columns(plan)
    points = []
    for k in range(len(times)):
        pt = JointTrajectoryPoint()
        pt.positions = P[k].tolist()
        pt.velocities = V[k].tolist()
        pt.time_from_start = to_duration_msg(times[k])
        points.append(pt)
    msg.points = points
    return msg


def _parse_columns(names: list[str]) -> dict:
    """Group column names by kind; raise on unknown or malformed names."""
    cols = {'x': [], 'u': [], 'S': [], 'K': [], 'meta': [], 'p0': [], 'p_lb': [], 'p_ub': []}
    parts_expected = {'x': 2, 'u': 2, 'S': 3, 'K': 3, 'meta': 2, 'p0': 2, 'p_lb': 2, 'p_ub': 2}
    for j, name in enumerate(names):
        parts = name.split('/')
        kind = parts[0]
        if kind not in cols:
            raise MessageError(f'reference: unknown column {name!r} (allowed prefixes: '
                               f'{sorted(cols)})')
        if len(parts) != parts_expected[kind] or not all(parts[1:]):
            raise MessageError(f'reference: malformed column name {name!r}')
        cols[kind].append((tuple(parts[1:]), j))
    return cols


def trajectory_to_plan(msg, frame_id: Optional[str] = MANOEUVRE_FRAME) -> tuple[Plan, float]:
    """Rebuild ``(plan, stamp)`` from a reference message; raise :class:`MessageError`.

    ``frame_id=None`` skips the frame check.
    """
    _check_frame(msg.header, frame_id, 'reference')
    stamp = from_time_msg(msg.header.stamp)
    names = _check_names(msg.joint_names, 'reference: joint_names')
    cols = _parse_columns(names)
    for kind in ('x', 'u', 'p0'):
        if not cols[kind]:
            raise MessageError(f'reference: no {kind}/... columns')
    col = {name: j for j, name in enumerate(names)}
    for key in ('meta/case', 'meta/method'):
        if key not in col:
            raise MessageError(f'reference: missing column {key!r}')
    extra_meta = [n for (n,), _ in cols['meta'] if n not in ('case', 'method')]
    if extra_meta:
        raise MessageError(f'reference: unknown meta column(s) {extra_meta}')
    sn = [n for (n,), _ in cols['x']]
    cn = [n for (n,), _ in cols['u']]
    pn = [n for (n,), _ in cols['p0']]
    for kind in ('p_lb', 'p_ub'):
        got = [n for (n,), _ in cols[kind]]
        if sorted(got) != sorted(pn):
            missing = sorted(set(pn) - set(got))
            extra = sorted(set(got) - set(pn))
            raise MessageError(f'reference: {kind} columns do not match p0/: missing '
                               f'{[f"{kind}/{m}" for m in missing]}, unexpected '
                               f'{[f"{kind}/{m}" for m in extra]}')

    # ---- the table
    pts = list(msg.points)
    if len(pts) > MAX_REFERENCE_POINTS:
        raise MessageError(f'reference: {len(pts)} points exceed the limit of '
                           f'{MAX_REFERENCE_POINTS}')
    if len(pts) < 2:
        raise MessageError(f'reference: needs at least 2 points, got {len(pts)}')
    ncol = len(names)
    P = np.empty((len(pts), ncol))
    V = np.empty((len(pts), ncol))
    times = np.empty(len(pts))
    for k, pt in enumerate(pts):
        if len(pt.positions) != ncol:
            raise MessageError(f'reference: point {k} has {len(pt.positions)} positions, '
                               f'expected {ncol} (one per joint name)')
        if len(pt.velocities) != ncol:
            raise MessageError(f'reference: point {k} has {len(pt.velocities)} velocities, '
                               f'expected {ncol} (one per joint name)')
        P[k] = pt.positions
        V[k] = pt.velocities
        times[k] = from_duration_msg(pt.time_from_start)
    for arr, what in ((P, 'positions'), (V, 'velocities')):
        bad = ~np.isfinite(arr)
        if bad.any():
            k, j = np.argwhere(bad)[0]
            raise MessageError(f'reference: non-finite {what} (first at point {k}, column '
                               f'{names[j]!r})')
    dt = np.diff(times)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise MessageError(f'reference: time_from_start not strictly increasing at point {k + 1} '
                           f'({times[k]} s -> {times[k + 1]} s)')

    # ---- constant columns
    def constant(name):
        c = P[:, col[name]]
        if np.any(c != c[0]):
            raise MessageError(f'reference: column {name!r} must be constant over all points')
        return c[0]

    case_v, method_v = constant('meta/case'), constant('meta/method')
    if case_v not in (0.0, 1.0, 2.0, 3.0):
        raise MessageError(f'reference: meta/case = {case_v} is not one of [0, 1, 2, 3]')
    if method_v not in (0.0, 1.0):
        raise MessageError(f'reference: meta/method = {method_v} is not 0 (trapezoidal) or '
                           '1 (hermite-simpson): unknown method')
    case, method = int(case_v), _METHOD_NAMES[int(method_v)]
    p0 = np.array([constant(f'p0/{p}') for p in pn])
    p_lb = np.array([constant(f'p_lb/{p}') for p in pn])
    p_ub = np.array([constant(f'p_ub/{p}') for p in pn])
    if np.any(p_lb >= p_ub) or np.any(p0 < p_lb) or np.any(p0 > p_ub):
        raise MessageError(f'reference: parameter interval inconsistent: need p_lb < p_ub and '
                           f'p_lb <= p0 <= p_ub, got p_lb={p_lb.tolist()}, p0={p0.tolist()}, '
                           f'p_ub={p_ub.tolist()}')

    # ---- S and K columns
    def block(kind, rows, cols_, needed):
        present = {key for key, _ in cols[kind]}
        for key in present:
            if key[0] not in rows or key[1] not in cols_:
                raise MessageError(f'reference: column {kind + "/" + "/".join(key)!r} names an '
                                   f'unknown variable')
        if not needed:
            if present:
                raise MessageError(f'reference: a case {case} plan must not carry {kind}/... '
                                   'columns')
            return None
        idx = []
        for r in rows:
            for c in cols_:
                name = f'{kind}/{r}/{c}'
                if name not in col:
                    raise MessageError(f'reference: missing column {name!r} (case {case})')
                idx.append(col[name])
        return idx

    iS = block('S', sn, pn, case >= 1)
    iK = block('K', cn, sn, case >= 2)
    ix = [col[f'x/{s}'] for s in sn]
    iu = [col[f'u/{c}'] for c in cn]
    nx, nu, npar = len(sn), len(cn), len(pn)

    # ---- split nodes and midpoints
    if method == 'hermite-simpson':
        if len(pts) % 2 != 1:
            raise MessageError(f'reference: a Hermite-Simpson plan has 2N+1 points (node, '
                               f'midpoint, node, ...), got {len(pts)}')
        nodes, mids = slice(0, None, 2), slice(1, None, 2)
        tn, tm = times[nodes], times[mids]
        if np.any(np.abs(tm - 0.5 * (tn[:-1] + tn[1:])) > 2e-9):
            raise MessageError('reference: Hermite-Simpson midpoint times are not the interval '
                               'midpoints')
    else:
        nodes, mids = slice(None), None
    Pn, Vn = P[nodes], V[nodes]
    t = times[nodes]
    m = len(t)
    x, xdot = Pn[:, ix], Vn[:, ix]
    u = Pn[:, iu]
    S = Pn[:, iS].reshape(m, nx, npar) if iS else None
    Sdot = Vn[:, iS].reshape(m, nx, npar) if iS else None
    K = Pn[:, iK].reshape(m, nu, nx) if iK else None
    mid = {}
    if mids is not None:
        Pm, Vm = P[mids], V[mids]
        mid['x_mid'], mid['xdot_mid'] = Pm[:, ix], Vm[:, ix]
        if iS:
            mid['S_mid'] = Pm[:, iS].reshape(m - 1, nx, npar)
            mid['Sdot_mid'] = Vm[:, iS].reshape(m - 1, nx, npar)
        for what, idx, vals in (('controls', iu, u), ('gains', iK, K)):
            if not idx:
                continue
            got = Pm[:, idx].reshape((m - 1,) + vals.shape[1:])
            lin = 0.5 * (vals[:-1] + vals[1:])
            if np.any(np.abs(got - lin) > 1e-9 * (1.0 + np.abs(lin))):
                raise MessageError(f'reference: Hermite-Simpson midpoint {what} differ from the '
                                   'linear interpolant of their nodes (controls and gains must '
                                   'be piecewise linear)')
    plan = Plan(case=case, method=method, t=t, x=x, u=u, xdot=xdot, S=S, Sdot=Sdot, K=K,
                state_names=sn, control_names=cn, parameter_names=pn, p0=p0, p_lb=p_lb,
                p_ub=p_ub, cost={}, stats=SolverStats('from_message', 0, 0.0, True),
                config={}, versions={}, **mid)
    try:
        plan.check()
    except PlanFileError as e:
        raise MessageError(f'reference: {e}') from e
    return plan, stamp


# =============================================================== path
def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> Quaternion:
    """ZYX Euler angles -> ``geometry_msgs/Quaternion`` (q = Rz(yaw) Ry(pitch) Rx(roll);
    the rotation of :func:`~robust_traj_ros.mavlink.mapping.euler_to_quaternion`)."""
    w, x, y, z = frames.euler_to_quaternion(roll, pitch, yaw)
    return Quaternion(w=w, x=x, y=y, z=z)


def quaternion_to_euler(q) -> tuple[float, float, float]:
    """``geometry_msgs/Quaternion`` -> (roll, pitch, yaw), ZYX
    (:func:`~robust_traj_ros.mavlink.mapping.quaternion_to_euler`); rejects non-finite and
    non-unit quaternions (norm not within 1e-3 of 1) with a :class:`MessageError`."""
    v = _finite_vector([q.w, q.x, q.y, q.z], 4, 'orientation')
    try:
        return frames.quaternion_to_euler(v)
    except ValueError as e:
        raise MessageError(f'orientation: {e}') from None


def _orientation(chi: float, gamma: float, mu: float = 0.0) -> Quaternion:
    return euler_to_quaternion(-mu, -gamma, chi)


def plan_to_path(plan: Plan, stamp: float, step: Optional[float] = None,
                 frame_id: str = MANOEUVRE_FRAME) -> Path:
    """Nominal (x, y, h) poses of ``plan`` as ``nav_msgs/Path``.

    ``step`` None: one pose per plan node (Hermite-Simpson midpoints are not
    included); otherwise a uniform grid of ``step`` seconds, plus tf. Pose
    stamps are ``stamp + t``; orientation from (chi, gamma), roll 0 (the
    nominal bank angle is a control; :func:`state_to_odometry` is where it is
    attached for a flying UAV).
    """
    if step is not None:
        if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
            raise MessageError(f'path: step must be a finite number > 0, got {step!r}')
        t = np.arange(plan.t[0], plan.tf, float(step))
        t = np.append(t, plan.tf) if t[-1] < plan.tf else t
    else:
        t = plan.t
    X = plan.state(t)
    to = {n: i for i, n in enumerate(plan.state_names)}
    missing = [n for n in ('x', 'y', 'h') if n not in to]
    if missing:
        raise MessageError(f'path: plan has no state(s) {missing}')
    msg = Path()
    msg.header.stamp = to_time_msg(stamp)
    msg.header.frame_id = frame_id
    poses = []
    for k, tk in enumerate(t):
        ps = PoseStamped()
        ps.header.stamp = to_time_msg(stamp + tk)
        ps.header.frame_id = frame_id
        ps.pose.position.x = float(X[k, to['x']])
        ps.pose.position.y = float(X[k, to['y']])
        ps.pose.position.z = float(X[k, to['h']])
        chi = float(X[k, to['chi']]) if 'chi' in to else 0.0
        gamma = float(X[k, to['gamma']]) if 'gamma' in to else 0.0
        ps.pose.orientation = _orientation(chi, gamma)
        poses.append(ps)
    msg.poses = poses
    return msg


# =========================================================== odometry
def state_to_odometry(t: float, x, mu: Optional[float] = None, frame_id: str = MANOEUVRE_FRAME,
                      child_frame_id: str = BASE_FRAME) -> Odometry:
    """UAV state (x, y, h, chi, gamma, V) at time ``t`` -> ``nav_msgs/Odometry``.

    Orientation: roll = -mu (0 if ``mu`` is None), pitch = -gamma, yaw = chi.
    """
    x = _finite_vector(x, 6, 'state')
    if mu is not None and not math.isfinite(float(mu)):
        raise MessageError(f'state: bank angle mu must be finite, got {mu}')
    msg = Odometry()
    msg.header.stamp = to_time_msg(t)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = \
        (float(v) for v in x[:3])
    msg.pose.pose.orientation = _orientation(float(x[3]), float(x[4]),
                                             0.0 if mu is None else float(mu))
    msg.twist.twist.linear.x = float(x[5])
    return msg


def odometry_to_state(msg, frame_id: Optional[str] = MANOEUVRE_FRAME,
                      child_frame_id: Optional[str] = BASE_FRAME) -> tuple[float, np.ndarray]:
    """``nav_msgs/Odometry`` -> (t, x) with x = (x, y, h, chi, gamma, V); MessageError for
    another ``header.frame_id`` or ``child_frame_id`` (None: either taken as it is)."""
    _check_frame(msg.header, frame_id, 'state')
    if child_frame_id is not None and msg.child_frame_id != child_frame_id:
        raise MessageError(f'state: child_frame_id is {msg.child_frame_id!r}, expected '
                           f'{child_frame_id!r} (the vehicle)')
    t = from_time_msg(msg.header.stamp)
    p = msg.pose.pose.position
    pos = _finite_vector([p.x, p.y, p.z], 3, 'state: position')
    _, pitch, yaw = quaternion_to_euler(msg.pose.pose.orientation)
    V = _finite_vector([msg.twist.twist.linear.x], 1, 'state: twist.linear.x (V)')
    return t, np.array([pos[0], pos[1], pos[2], yaw, -pitch, V[0]])


def odometry_bank_angle(msg) -> float:
    """Bank angle mu = -roll of an odometry message."""
    roll, _, _ = quaternion_to_euler(msg.pose.pose.orientation)
    return -roll


# ========================================================= joint states
def _joint_state(t: float, names: Sequence[str], values) -> JointState:
    msg = JointState()
    msg.header.stamp = to_time_msg(t)
    msg.name = list(names)
    msg.position = [float(v) for v in values]
    return msg


def _read_joint_state(msg, names: Sequence[str], what: str) -> tuple[float, np.ndarray]:
    t = from_time_msg(msg.header.stamp)
    got = list(msg.name)
    if len(msg.position) != len(got):
        raise MessageError(f'{what}: {len(got)} name(s) but {len(msg.position)} position(s)')
    index = {}
    for j, n in enumerate(got):
        if n in index:
            raise MessageError(f'{what}: duplicate name {n!r}')
        index[n] = j
    missing = [n for n in names if n not in index]
    if missing:
        raise MessageError(f'{what}: missing name(s) {missing} (got {got})')
    pos = np.asarray(msg.position, dtype=float)
    vals = pos[[index[n] for n in names]]
    bad = [n for n, v in zip(names, vals) if not math.isfinite(v)]
    if bad:
        raise MessageError(f'{what}: non-finite value(s) for {bad}')
    return t, vals


def controls_to_joint_state(t: float, u, names: Sequence[str]) -> JointState:
    """Applied controls -> ``sensor_msgs/JointState`` (name = control names, position = u)."""
    names = _check_names(names, 'controls: names')
    u = _finite_vector(u, len(names), 'controls')
    return _joint_state(t, names, u)


def joint_state_to_controls(msg, names: Sequence[str]) -> tuple[float, np.ndarray]:
    """``sensor_msgs/JointState`` -> (t, u) in the order of ``names`` (matched by name)."""
    return _read_joint_state(msg, list(names), 'controls')


def estimate_names(names: Sequence[str]) -> list[str]:
    """JointState names of an estimate: the parameters, then ``<param>.variance`` each."""
    names = _check_names(names, 'estimate: names')
    return names + [n + VARIANCE_SUFFIX for n in names]


def estimate_to_joint_state(t: float, p, var, names: Sequence[str]) -> JointState:
    """Parameter estimate and its variance -> JointState [p..., p.variance...]."""
    full = estimate_names(names)
    p = _finite_vector(p, len(names), 'estimate')
    var = _finite_vector(var, len(names), 'estimate: variance')
    if np.any(var < 0):
        raise MessageError(f'estimate: variance must be >= 0, got {var.tolist()}')
    return _joint_state(t, full, np.concatenate([p, var]))


def joint_state_to_estimate(msg, names: Sequence[str], partial: bool = False
                            ) -> tuple[float, np.ndarray, np.ndarray]:
    """JointState -> (t, p, var) for the parameters ``names`` (matched by name).

    ``partial``: the message may carry only some of the parameters, each with its variance
    (an estimator of a subset: the drag EKF estimates CD0 alone); the others come back as
    NaN, value and variance. At least one must be there, and a value without its variance,
    or a variance without its value, is an error."""
    names = carried = list(names)
    if partial:
        got = set(msg.name)
        carried = [n for n in names if n in got or n + VARIANCE_SUFFIX in got]
        if not carried:
            raise MessageError(f'estimate: none of the parameters {names} '
                               f'(got {list(msg.name)})')
    t, vals = _read_joint_state(msg, estimate_names(carried), 'estimate')
    if np.any(vals[len(carried):] < 0):
        raise MessageError(f'estimate: variance must be >= 0, got '
                           f'{vals[len(carried):].tolist()}')
    p, var = np.full(len(names), np.nan), np.full(len(names), np.nan)
    idx = [names.index(n) for n in carried]
    p[idx], var[idx] = vals[:len(carried)], vals[len(carried):]
    return t, p, var


# ============================================================ frames
def manoeuvre_in_map(course_origin_deg: float, origin_north_m: float = 0.0,
                     origin_east_m: float = 0.0, h_offset_m: float = 0.0
                     ) -> tuple[tuple[float, float, float], float]:
    """The pose of the manoeuvre frame in the ENU ``map`` of REP-105, whose origin is the
    autopilot's local NED origin: ``(translation (east, north, up) [m], yaw [rad])``.

    The manoeuvre frame's x axis points along ``course_origin_deg`` (clockwise from north),
    y to its left, z up; its origin is at local NED (``origin_north_m``, ``origin_east_m``)
    and at h = 0, i.e. ``h_offset_m`` below the NED origin (h = -z_ned + h_offset_m). In ENU
    its x axis has the yaw pi/2 - course (counter-clockwise from east). A point
    (x, y, h) of the manoeuvre frame is in ``map`` at
    ``R_z(yaw) (x, y, h) + translation``."""
    yaw = math.pi / 2 - math.radians(float(course_origin_deg))
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    return (float(origin_east_m), float(origin_north_m), -float(h_offset_m)), yaw


def manoeuvre_transform(stamp: float, course_origin_deg: float, origin_north_m: float = 0.0,
                        origin_east_m: float = 0.0, h_offset_m: float = 0.0,
                        parent: str = MAP_FRAME, child: str = MANOEUVRE_FRAME
                        ) -> TransformStamped:
    """``geometry_msgs/TransformStamped`` ``parent`` (``map``) -> ``child`` (``manoeuvre``) of
    :func:`manoeuvre_in_map`, for ``/tf_static``."""
    (e, n, u), yaw = manoeuvre_in_map(course_origin_deg, origin_north_m, origin_east_m,
                                      h_offset_m)
    msg = TransformStamped()
    msg.header.stamp = to_time_msg(stamp)
    msg.header.frame_id = parent
    msg.child_frame_id = child
    msg.transform.translation.x, msg.transform.translation.y = e, n
    msg.transform.translation.z = u
    msg.transform.rotation = euler_to_quaternion(0.0, 0.0, yaw)
    return msg

