"""Tests of robust_traj_ros.ros.conversions (pure message <-> core conversions).

No node is created, so these run in-process (message classes only).
"""

import copy
import math

import numpy as np
import pytest

pytest.importorskip('rclpy')

from builtin_interfaces.msg import Duration, Time  # noqa: E402
from geometry_msgs.msg import Quaternion  # noqa: E402
from plan_cache import get_plan  # noqa: E402

from robust_traj_ros.ros import topics  # noqa: E402
from robust_traj_ros.ros.conversions import (  # noqa: E402
    METHOD_CODES,
    MessageError,
    controls_to_joint_state,
    estimate_names,
    estimate_to_joint_state,
    euler_to_quaternion,
    from_duration_msg,
    from_time_msg,
    joint_state_to_controls,
    joint_state_to_estimate,
    odometry_bank_angle,
    odometry_to_state,
    plan_to_path,
    plan_to_trajectory,
    quaternion_to_euler,
    reference_columns,
    state_to_odometry,
    to_duration_msg,
    to_time_msg,
    trajectory_to_plan,
)

METHODS = ('trapezoidal', 'hermite-simpson')
CASES = (0, 1, 2, 3)
ARRAYS = ('x', 'u', 'xdot', 'S', 'Sdot', 'K', 'x_mid', 'xdot_mid', 'S_mid', 'Sdot_mid',
          'p0', 'p_lb', 'p_ub')


# ================================================================ time
def test_time_msg_round_trip_and_rounding():
    m = to_time_msg(1.5)
    assert (m.sec, m.nanosec) == (1, 500_000_000)
    assert from_time_msg(m) == 1.5
    t = 1.7e9 + 0.123456789
    assert abs(from_time_msg(to_time_msg(t)) - t) < 1e-6     # float64 resolution at epoch scale
    m = to_time_msg(0.9999999999)                            # rounds up: carry into sec
    assert (m.sec, m.nanosec) == (1, 0)
    d = to_duration_msg(-0.25)
    assert (d.sec, d.nanosec) == (-1, 750_000_000) and from_duration_msg(d) == -0.25
    assert from_duration_msg(to_duration_msg(3.0000000004)) == pytest.approx(3.0, abs=1e-12)


@pytest.mark.parametrize('bad', [-1.0, math.nan, math.inf, 'x', 2.0**31])
def test_time_msg_rejects(bad):
    with pytest.raises(MessageError, match='time'):
        to_time_msg(bad)


def test_time_msg_rejects_bad_nanosec():
    with pytest.raises(MessageError, match='nanosec'):
        from_time_msg(Time(sec=1, nanosec=1_000_000_000))
    with pytest.raises(MessageError, match='nanosec'):
        from_duration_msg(Duration(sec=1, nanosec=2_000_000_000))


# =========================================================== reference
@pytest.mark.parametrize('method', METHODS)
@pytest.mark.parametrize('case', CASES)
def test_reference_round_trip(case, method):
    plan = get_plan(case, method)
    msg = plan_to_trajectory(plan, stamp=123.25)
    assert msg.header.frame_id == topics.MANOEUVRE_FRAME
    assert list(msg.joint_names) == reference_columns(plan)
    names = list(msg.joint_names)
    assert any(n.startswith('S/') for n in names) == (case >= 1)
    assert any(n.startswith('K/') for n in names) == (case >= 2)
    assert len(msg.points) == (plan.N + 1 if method == 'trapezoidal' else 2 * plan.N + 1)
    j = names.index('meta/method')
    assert msg.points[0].positions[j] == METHOD_CODES[method]

    back, stamp = trajectory_to_plan(msg)
    assert stamp == 123.25
    assert (back.case, back.method) == (plan.case, plan.method)
    assert (back.state_names, back.control_names, back.parameter_names) == \
        (plan.state_names, plan.control_names, plan.parameter_names)
    for key in ARRAYS:
        a, b = getattr(plan, key), getattr(back, key)
        assert (a is None) == (b is None), key
        if a is not None:
            assert np.array_equal(a, b), key        # values: bit-exact
    # times: builtin_interfaces/Duration has 1 ns resolution
    assert np.max(np.abs(back.t - plan.t)) <= 0.5e-9 + 1e-15
    # so the interpolants agree to that resolution times the slopes
    tt = np.linspace(0.0, plan.tf, 613)
    assert np.allclose(back.state(tt), plan.state(tt), rtol=0, atol=1e-7)
    assert np.allclose(back.control(tt), plan.control(tt), rtol=0, atol=1e-8)
    assert np.allclose(back.sensitivity(tt), plan.sensitivity(tt), rtol=1e-7, atol=1e-7)
    assert np.allclose(back.gain(tt), plan.gain(tt), rtol=0, atol=1e-8)


def test_reference_velocities_follow_the_contract():
    plan = get_plan(3, 'hermite-simpson')
    msg = plan_to_trajectory(plan, 0.0)
    names = list(msg.joint_names)
    P = np.array([p.positions for p in msg.points])
    V = np.array([p.velocities for p in msg.points])
    jx, ju, jS = names.index('x/V'), names.index('u/C_L'), names.index('S/x/CD0')
    assert np.array_equal(V[0::2, jx], plan.xdot[:, 5])
    assert np.array_equal(V[1::2, jx], plan.xdot_mid[:, 5])
    assert np.array_equal(V[0::2, jS], plan.Sdot[:, 0, 0])
    h = np.diff(plan.t)
    assert np.allclose(V[0:-1:2, ju], np.diff(plan.u[:, 0]) / h)   # right-hand slope
    assert np.allclose(V[1::2, ju], np.diff(plan.u[:, 0]) / h)     # midpoint: its interval
    assert np.allclose(P[1::2, ju], 0.5 * (plan.u[:-1, 0] + plan.u[1:, 0]))
    assert np.all(V[:, names.index('meta/case')] == 0)


def _table(msg):
    return list(msg.joint_names), [list(p.positions) for p in msg.points], \
        [list(p.velocities) for p in msg.points]


def _set(msg, names, pos, vel):
    msg.joint_names = names
    for p, a, b in zip(msg.points, pos, vel):
        p.positions, p.velocities = a, b
    return msg


def _drop(msg, column):
    names, pos, vel = _table(msg)
    j = names.index(column)
    return _set(msg, names[:j] + names[j + 1:], [r[:j] + r[j + 1:] for r in pos],
                [r[:j] + r[j + 1:] for r in vel])


def _set_column(msg, column, values, velocities=False):
    names, pos, vel = _table(msg)
    j = names.index(column)
    rows = vel if velocities else pos
    for r, v in zip(rows, np.broadcast_to(values, (len(rows),))):
        r[j] = float(v)
    return _set(msg, names, pos, vel)


def _add_column(msg, column, value=0.0):
    names, pos, vel = _table(msg)
    return _set(msg, names + [column], [r + [value] for r in pos], [r + [0.0] for r in vel])


@pytest.fixture(scope='module')
def msgs():
    return {(c, m): plan_to_trajectory(get_plan(c, m), 5.0) for c in CASES for m in METHODS}


def _fresh(msgs, case=3, method='trapezoidal'):
    return copy.deepcopy(msgs[(case, method)])


def _bad_time(msg):
    msg.points[4].time_from_start = copy.deepcopy(msg.points[3].time_from_start)
    return msg


def _swap_times(msg):
    a, b = msg.points[2].time_from_start, msg.points[5].time_from_start
    msg.points[2].time_from_start, msg.points[5].time_from_start = b, a
    return msg


def _short_positions(msg):
    msg.points[3].positions = list(msg.points[3].positions)[:-1]
    return msg


def _short_velocities(msg):
    msg.points[7].velocities = []
    return msg


def _nan_position(msg):
    r = list(msg.points[6].positions)
    r[2] = math.nan
    msg.points[6].positions = r
    return msg


def _inf_velocity(msg):
    r = list(msg.points[6].velocities)
    r[0] = math.inf
    msg.points[6].velocities = r
    return msg


def _case_varies(msg):
    names = list(msg.joint_names)
    r = list(msg.points[3].positions)
    r[names.index('meta/case')] = 2.0
    msg.points[3].positions = r
    return msg


def _dup_name(msg):
    names, pos, vel = _table(msg)
    names[1] = names[0]
    return _set(msg, names, pos, vel)


def _one_point(msg):
    msg.points = msg.points[:1]
    return msg


def _bad_nanosec(msg):
    msg.points[1].time_from_start.nanosec = 1_500_000_000
    return msg


def _frame(msg):
    msg.header.frame_id = 'odom'
    return msg


REJECTIONS = {
    'missing S column': (lambda m: _drop(m, 'S/x/CD0'), "missing column 'S/x/CD0'"),
    'missing K column': (lambda m: _drop(m, 'K/mu/chi'), "missing column 'K/mu/chi'"),
    'missing meta/case': (lambda m: _drop(m, 'meta/case'), "missing column 'meta/case'"),
    'missing meta/method': (lambda m: _drop(m, 'meta/method'), "missing column 'meta/method'"),
    'missing p_ub': (lambda m: _drop(m, 'p_ub/CD0'), r"missing \['p_ub/CD0'\]"),
    'state column gone (S refers to it)': (lambda m: _drop(m, 'x/V'), 'unknown variable'),
    'no control columns': (lambda m: [_drop(m, f'u/{c}') for c in ('C_L', 'mu', 'delta_T')][-1],
                           'no u/'),
    'unknown column': (lambda m: _add_column(m, 'foo/bar'), "unknown column 'foo/bar'"),
    'malformed column': (lambda m: _add_column(m, 'x/a/b'), "malformed column name 'x/a/b'"),
    'unknown meta': (lambda m: _add_column(m, 'meta/version'), 'unknown meta'),
    'duplicate name': (_dup_name, 'duplicate'),
    'wrong positions size': (_short_positions, 'point 3 has 37 positions, expected 38'),
    'wrong velocities size': (_short_velocities, 'point 7 has 0 velocities'),
    'NaN position': (_nan_position, 'non-finite positions'),
    'inf velocity': (_inf_velocity, 'non-finite velocities'),
    'equal times': (_bad_time, 'not strictly increasing'),
    'decreasing times': (_swap_times, 'not strictly increasing'),
    'bad nanosec': (_bad_nanosec, 'nanosec'),
    'unknown method': (lambda m: _set_column(m, 'meta/method', 2.0), 'unknown method'),
    'unknown case': (lambda m: _set_column(m, 'meta/case', 7.0), 'meta/case = 7.0'),
    'non-constant meta': (_case_varies, "'meta/case' must be constant"),
    'p0 outside P': (lambda m: _set_column(m, 'p0/CD0', 0.5), 'parameter interval'),
    'single point': (_one_point, 'at least 2 points'),
    'wrong frame': (_frame, "frame_id is 'odom'"),
}


@pytest.mark.parametrize('name', list(REJECTIONS))
def test_reference_rejections(msgs, name):
    mutate, match = REJECTIONS[name]
    msg = mutate(_fresh(msgs))
    with pytest.raises(MessageError, match=match):
        trajectory_to_plan(msg)


def test_reference_frame_check_can_be_skipped(msgs):
    msg = _frame(_fresh(msgs))
    plan, _ = trajectory_to_plan(msg, frame_id=None)
    assert plan.case == 3


def test_reference_case_columns_must_match_case(msgs):
    msg = _set_column(_fresh(msgs, 1), 'meta/case', 0.0)           # case 0 with S columns
    with pytest.raises(MessageError, match='case 0 plan must not carry S'):
        trajectory_to_plan(msg)
    msg = _set_column(_fresh(msgs, 2), 'meta/case', 1.0)           # case 1 with K columns
    with pytest.raises(MessageError, match='case 1 plan must not carry K'):
        trajectory_to_plan(msg)
    msg = _set_column(_fresh(msgs, 1), 'meta/case', 3.0)           # case 3 without K
    with pytest.raises(MessageError, match="missing column 'K/"):
        trajectory_to_plan(msg)


def test_reference_hermite_simpson_checks(msgs):
    msg = _fresh(msgs, 2, 'hermite-simpson')
    msg.points = msg.points[:-1]                                   # 2N points
    with pytest.raises(MessageError, match='2N\\+1 points'):
        trajectory_to_plan(msg)
    msg = _fresh(msgs, 2, 'hermite-simpson')
    r = list(msg.points[3].positions)
    r[list(msg.joint_names).index('u/delta_T')] += 0.01           # midpoint control off
    msg.points[3].positions = r
    with pytest.raises(MessageError, match='midpoint controls'):
        trajectory_to_plan(msg)
    msg = _fresh(msgs, 2, 'hermite-simpson')
    msg.points[3].time_from_start = to_duration_msg(
        from_duration_msg(msg.points[3].time_from_start) + 1e-3)
    with pytest.raises(MessageError, match='midpoint times'):
        trajectory_to_plan(msg)
    msg = _set_column(_fresh(msgs, 2, 'trapezoidal'), 'meta/method', 1.0)  # 31 points, not HS
    with pytest.raises(MessageError, match='midpoint'):
        trajectory_to_plan(msg)


def test_plan_to_trajectory_rejects_inconsistent_plans():
    plan = get_plan(2)
    plan.K = None
    with pytest.raises(MessageError, match="must carry gains K|lacks 'K'"):
        plan_to_trajectory(plan, 0.0)
    plan = get_plan(1)
    plan.x[3, 2] = math.nan
    with pytest.raises(MessageError, match='NaN'):
        plan_to_trajectory(plan, 0.0)
    plan = get_plan(0, 'hermite-simpson')
    plan.x_mid = None
    with pytest.raises(MessageError, match='x_mid'):
        plan_to_trajectory(plan, 0.0)
    plan = get_plan(0)
    plan.method = 'euler'
    with pytest.raises(MessageError, match='method'):
        plan_to_trajectory(plan, 0.0)
    plan = get_plan(0)
    with pytest.raises(MessageError, match='negative'):
        plan_to_trajectory(plan, -1.0)


# ================================================================ path
def test_plan_to_path():
    plan = get_plan(3)
    path = plan_to_path(plan, 10.0)
    assert path.header.frame_id == 'manoeuvre' and len(path.poses) == plan.N + 1
    for k in (0, 7, plan.N):
        ps = path.poses[k]
        p = ps.pose.position
        assert (p.x, p.y, p.z) == pytest.approx(tuple(plan.x[k, :3]), abs=1e-9)
        roll, pitch, yaw = quaternion_to_euler(ps.pose.orientation)
        assert (roll, pitch, yaw) == pytest.approx((0.0, -plan.x[k, 4], plan.x[k, 3]), abs=1e-9)
        assert from_time_msg(ps.header.stamp) == pytest.approx(10.0 + plan.t[k], abs=1e-9)
    fine = plan_to_path(plan, 0.0, step=0.1)
    ts = np.array([from_time_msg(ps.header.stamp) for ps in fine.poses])
    assert ts[-1] == pytest.approx(plan.tf, abs=1e-9) and ts[0] == 0.0
    assert np.allclose(np.diff(ts[:-1]), 0.1, atol=1e-9) and 0 < ts[-1] - ts[-2] <= 0.1 + 1e-9
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(MessageError, match='step'):
            plan_to_path(plan, 0.0, step=bad)


# ============================================================ odometry
def _rotate(q, v):
    w, x, y, z = q.w, q.x, q.y, q.z
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return R @ np.asarray(v, float)


def test_odometry_round_trip_and_convention():
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = np.array([rng.uniform(0, 500), rng.uniform(0, 50), rng.uniform(0, 150),
                      rng.uniform(-1.0, 1.0), rng.uniform(-0.5, 0.5), rng.uniform(5, 20)])
        mu = rng.uniform(-0.5, 0.5)
        msg = state_to_odometry(12.5, x, mu=mu)
        assert (msg.header.frame_id, msg.child_frame_id) == ('manoeuvre', 'base_link')
        t, back = odometry_to_state(msg)
        assert t == 12.5
        assert np.allclose(back, x, rtol=0, atol=1e-12)
        assert odometry_bank_angle(msg) == pytest.approx(mu, abs=1e-12)
        q = msg.pose.pose.orientation
        chi, gamma = x[3], x[4]
        # body x axis = velocity direction (16)-(18); body y (left wing) dips for mu > 0
        assert np.allclose(_rotate(q, [1, 0, 0]), [math.cos(chi) * math.cos(gamma),
                                                   math.sin(chi) * math.cos(gamma),
                                                   math.sin(gamma)], atol=1e-12)
        assert np.sign(_rotate(q, [0, 1, 0])[2]) == -np.sign(mu)
    assert odometry_bank_angle(state_to_odometry(0.0, x)) == 0.0      # no mu: roll 0


@pytest.mark.parametrize('mutate, match', [
    (lambda m: setattr(m.pose.pose.position, 'z', math.nan), 'position'),
    (lambda m: setattr(m.twist.twist.linear, 'x', math.inf), 'twist'),
    (lambda m: setattr(m.pose.pose, 'orientation', Quaternion(w=0.0)), 'norm'),
    (lambda m: setattr(m.pose.pose, 'orientation', Quaternion(w=1.0, x=0.5)), 'norm'),
    (lambda m: setattr(m.pose.pose.orientation, 'x', math.nan), 'orientation'),
    (lambda m: setattr(m.header, 'frame_id', 'odom'), 'frame_id'),
])
def test_odometry_rejections(mutate, match):
    msg = state_to_odometry(1.0, [0, 0, 30, 0.1, 0.05, 17])
    mutate(msg)
    with pytest.raises(MessageError, match=match):
        odometry_to_state(msg)


def test_state_to_odometry_rejects():
    with pytest.raises(MessageError, match='expected 6'):
        state_to_odometry(0.0, [1, 2, 3])
    with pytest.raises(MessageError, match='non-finite'):
        state_to_odometry(0.0, [0, 0, math.nan, 0, 0, 17])
    with pytest.raises(MessageError, match='mu'):
        state_to_odometry(0.0, [0, 0, 30, 0, 0, 17], mu=math.nan)


def test_quaternion_helpers_are_inverse():
    for r, p, y in [(0.1, -0.2, 0.3), (-0.5, 0.4, -2.0), (0, 0, math.pi / 2)]:
        assert quaternion_to_euler(euler_to_quaternion(r, p, y)) == pytest.approx((r, p, y))


# ======================================================= joint states
NAMES = ['C_L', 'mu', 'delta_T']


def test_controls_round_trip_order_independent():
    msg = controls_to_joint_state(2.5, [0.4, -0.1, 0.7], NAMES)
    assert list(msg.name) == NAMES and list(msg.position) == [0.4, -0.1, 0.7]
    t, u = joint_state_to_controls(msg, NAMES)
    assert t == 2.5 and u.tolist() == [0.4, -0.1, 0.7]
    msg.name = ['delta_T', 'extra', 'C_L', 'mu']                       # shuffled + extra
    msg.position = [0.7, 99.0, 0.4, -0.1]
    assert joint_state_to_controls(msg, NAMES)[1].tolist() == [0.4, -0.1, 0.7]


@pytest.mark.parametrize('names, position, match', [
    (['C_L', 'mu'], [0.4, 0.1], r"missing name\(s\) \['delta_T'\]"),
    (['C_L', 'mu', 'delta_T'], [0.4, 0.1], '3 name'),
    (['C_L', 'mu', 'delta_T', 'mu'], [0.4, 0.1, 0.5, 0.2], "duplicate name 'mu'"),
    (['C_L', 'mu', 'delta_T'], [0.4, math.nan, 0.5], r"non-finite value\(s\) for \['mu'\]"),
])
def test_controls_rejections(names, position, match):
    msg = controls_to_joint_state(0.0, [0, 0, 0], NAMES)
    msg.name, msg.position = names, position
    with pytest.raises(MessageError, match=match):
        joint_state_to_controls(msg, NAMES)


def test_controls_to_joint_state_rejects():
    with pytest.raises(MessageError, match='expected 3'):
        controls_to_joint_state(0.0, [1, 2], NAMES)
    with pytest.raises(MessageError, match='non-finite'):
        controls_to_joint_state(0.0, [1, math.inf, 2], NAMES)
    with pytest.raises(MessageError, match='duplicate'):
        controls_to_joint_state(0.0, [1, 2, 3], ['a', 'a', 'b'])


def test_estimate_round_trip_and_rejections():
    assert estimate_names(['CD0']) == ['CD0', 'CD0.variance']
    msg = estimate_to_joint_state(4.0, [0.016], [1e-6], ['CD0'])
    assert list(msg.name) == ['CD0', 'CD0.variance']
    t, p, var = joint_state_to_estimate(msg, ['CD0'])
    assert (t, p.tolist(), var.tolist()) == (4.0, [0.016], [1e-6])
    msg.name, msg.position = ['CD0.variance', 'CD0'], [1e-6, 0.016]
    assert joint_state_to_estimate(msg, ['CD0'])[1].tolist() == [0.016]
    msg.position = [-1.0, 0.016]
    with pytest.raises(MessageError, match='variance must be >= 0'):
        joint_state_to_estimate(msg, ['CD0'])
    msg.name, msg.position = ['CD0'], [0.016]
    with pytest.raises(MessageError, match='CD0.variance'):
        joint_state_to_estimate(msg, ['CD0'])
    with pytest.raises(MessageError, match='variance must be >= 0'):
        estimate_to_joint_state(0.0, [0.016], [-1.0], ['CD0'])
    with pytest.raises(MessageError, match='non-finite'):
        estimate_to_joint_state(0.0, [math.nan], [1.0], ['CD0'])


def test_a_partial_estimate_leaves_the_missing_parameters_nan():
    names = ['m', 'Tmax', 'CD0']
    msg = estimate_to_joint_state(4.0, [0.016], [1e-6], ['CD0'])
    with pytest.raises(MessageError, match="missing name"):
        joint_state_to_estimate(msg, names)                       # strict by default
    t, p, var = joint_state_to_estimate(msg, names, partial=True)
    assert t == 4.0 and p[2] == 0.016 and var[2] == 1e-6
    assert np.isnan(p[:2]).all() and np.isnan(var[:2]).all()
    msg.name, msg.position = ['CD0', 'CD0.variance', 'm'], [0.016, 1e-6, 6.1]
    with pytest.raises(MessageError, match='m.variance'):       # a value without its variance
        joint_state_to_estimate(msg, names, partial=True)
    msg.name, msg.position = ['x'], [1.0]
    with pytest.raises(MessageError, match='none of the parameters'):
        joint_state_to_estimate(msg, names, partial=True)


# ----------------------------------------------- serialized stamps, size limits, frames
def test_stamp_of_serialized_reads_the_header_of_any_header_first_message():
    from rclpy.serialization import serialize_message

    from robust_traj_ros.ros.conversions import stamp_of_serialized
    for t in (0.0, 1.02, 1797477046.123456789, 2.0**31 - 1):
        for msg in (state_to_odometry(t, [0, 0, 30, 0, 0, 17]),
                    estimate_to_joint_state(t, [0.016], [1e-6], ['CD0'])):
            got = stamp_of_serialized(serialize_message(msg))
            assert got == from_time_msg(msg.header.stamp)
    with pytest.raises(MessageError, match='too short'):
        stamp_of_serialized(b'\x00\x01\x00\x00')
    with pytest.raises(MessageError, match='encapsulation'):
        stamp_of_serialized(b'\x07\x07' + bytes(10))
    bad = bytearray(serialize_message(state_to_odometry(1.0, [0, 0, 30, 0, 0, 17])))
    bad[8:12] = (2_000_000_000).to_bytes(4, 'little')             # nanosec >= 1e9
    with pytest.raises(MessageError, match='nanosec'):
        stamp_of_serialized(bytes(bad))


def test_references_above_the_size_limits_are_refused_with_a_reason():
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from robust_traj_ros.nodes.controller import convert_reference
    from robust_traj_ros.ros.conversions import MAX_REFERENCE_BYTES, MAX_REFERENCE_POINTS
    plan, _, err = convert_reference(b'\x00\x01\x00\x00' + bytes(MAX_REFERENCE_BYTES))
    assert plan is None and 'exceed the limit' in str(err)
    msg = JointTrajectory()
    msg.header.frame_id = topics.MANOEUVRE_FRAME
    msg.joint_names = ['x/x', 'u/C_L', 'p0/CD0', 'meta/case', 'meta/method', 'p_lb/CD0',
                       'p_ub/CD0']
    msg.points = [JointTrajectoryPoint() for _ in range(MAX_REFERENCE_POINTS + 1)]
    with pytest.raises(MessageError, match=f'exceed the limit of {MAX_REFERENCE_POINTS}'):
        trajectory_to_plan(msg)


@pytest.mark.parametrize('course, north, east, h_off', [(0.0, 0.0, 0.0, 0.0),
                                                        (90.0, 10.0, -5.0, 2.0),
                                                        (-135.0, 3.0, 4.0, -7.5),
                                                        (200.0, 0.0, 0.0, 30.0)])
def test_the_manoeuvre_frame_in_enu_map_agrees_with_the_mavlink_ned_mapping(course, north,
                                                                           east, h_off):
    """A point of the manoeuvre frame, taken to local NED by the bridge's own mapping
    (mavlink/mapping.py) and from NED to ENU by hand (x_e = y_n, y_e = x_n, z_e = -z_n),
    lands where the published transform map -> manoeuvre puts it."""
    from robust_traj_ros.mavlink.mapping import FrameConfig, state_to_ned
    from robust_traj_ros.ros.conversions import manoeuvre_in_map, manoeuvre_transform
    (tx, ty, tz), yaw = manoeuvre_in_map(course, north, east, h_off)
    msg = manoeuvre_transform(5.0, course, north, east, h_off)
    assert (msg.header.frame_id, msg.child_frame_id) == ('map', 'manoeuvre')
    q = msg.transform.rotation
    assert math.isclose(2 * math.atan2(q.z, q.w) % (2 * math.pi), yaw % (2 * math.pi),
                        abs_tol=1e-12) and abs(q.x) + abs(q.y) < 1e-15
    frame = FrameConfig(course, north, east, h_off)
    for p in ([0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [3.0, -4.0, 25.0]):
        pos_ned = state_to_ned([p[0], p[1], p[2], 0.0, 0.0, 17.0], frame)[0]
        enu = np.array([pos_ned[1], pos_ned[0], -pos_ned[2]])
        c, s = math.cos(yaw), math.sin(yaw)
        mine = np.array([c * p[0] - s * p[1] + tx, s * p[0] + c * p[1] + ty, p[2] + tz])
        assert np.allclose(mine, enu, atol=1e-9), (p, mine, enu)


def test_only_a_zero_stamp_is_unset():
    """A zero stamp is replaced by the receipt time; a stamp before the epoch is not unset
    (it was taken for "now", so the controller flew feedback on it): it stays as old as it
    says, and the freshness checks see it."""
    from robust_traj_ros.ros.conversions import stamp_or_receipt
    assert stamp_or_receipt(0.0, 12.5) == 12.5
    assert stamp_or_receipt(-1e6 + 12.0, 12.5) == -1e6 + 12.0
    assert stamp_or_receipt(12.4, 12.5) == 12.4
    assert stamp_or_receipt(0.0, None) == 0.0


def test_a_state_of_another_child_frame_is_refused():
    """The state is the vehicle's (child frame ``base_link``); an odometry of another body
    (child ``wrong_child``, or none) is refused like one in another frame (it was used)."""
    x = np.array([0.0, 0.0, 30.0, 0.0, 0.0, 17.0])
    for child in ('wrong_child', ''):
        msg = state_to_odometry(1.0, x)
        msg.child_frame_id = child
        with pytest.raises(MessageError, match=r"state: child_frame_id is '.*', expected "
                                               r"'base_link'"):
            odometry_to_state(msg)
        assert odometry_to_state(msg, child_frame_id=None)[0] == 1.0
