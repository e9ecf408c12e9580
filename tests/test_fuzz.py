"""Property-based fuzzing of every input (hypothesis, derandomized, no example database).

Each target gets garbage (random sizes, NaN/inf, huge values, empty arrays, time going
backwards, random text) and must either give a valid result or raise its documented error,
never another exception:

* ros/conversions.py: every ``*_to_*`` function -> valid result or ``MessageError``;
* TrackingController.step -> every valid output finite, within bounds and rate limits;
* DragEstimator.update -> never raises; estimate within [cd0_min, cd0_max] (|values|
  <= 1e30; larger finite values are rejected as implausible);
* config files: malformed YAML text and mutated valid configs -> ``ConfigError`` naming a
  field; ControllerNode with a bad ``config_file`` fails cleanly (subprocess); random
  ``solver`` sections -> accepted only with options IPOPT documents, else ``ConfigError``
  naming ``solver.<key>``;
* plan files with mutated metadata and arrays -> a checked plan or ``PlanFileError``;
* MAVLink receive path (helper E's MavlinkLink, if present): random / mutated datagrams ->
  no crash, nothing accepted that fails validation, parser buffer bounded.

``EXAMPLES`` (below) is the number of examples per target (docs/reliability.md).
"""

import copy
import json
import math
import re
import socket
from pathlib import Path

import numpy as np
import pytest
import yaml

hyp = pytest.importorskip('hypothesis')
from hypothesis import HealthCheck, given, settings, strategies as st
from ros_harness import free_port

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.control.tracking import TrackingController
from robust_traj_ros.core.estimation.drag_estimator import DragEstimator, estimator_config
from robust_traj_ros.core.problem import load_problem, problem_from_dict

conv = pytest.importorskip('robust_traj_ros.ros.conversions')
MessageError = conv.MessageError

EXAMPLES = {'time': 300, 'odometry': 300, 'joint_state': 300, 'reference': 150,
            'quaternion': 200, 'step': 150, 'estimator': 200, 'yaml_text': 150,
            'config_mutation': 200, 'mavlink': 100, 'plan_file': 150, 'solver_options': 150}


def fuzz(target):
    return settings(max_examples=EXAMPLES[target], derandomize=True, database=None,
                    deadline=None, suppress_health_check=list(HealthCheck))


# ---------------------------------------------------------------- strategies
wild_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 1e-308, 2.0**31, -2.0**31 - 1, 4.3e9, math.nan,
                     math.inf, -math.inf]),
    st.floats(-100, 100))
vector = st.lists(wild_float, min_size=0, max_size=9)
names = st.lists(st.text(max_size=6), max_size=6)


# ===================================================================== time
@fuzz('time')
@given(wild_float)
def test_fuzz_time_conversions(t):
    for fn in (conv.to_time_msg, conv.to_duration_msg):
        try:
            msg = fn(t)
        except MessageError:
            continue
        back = conv.from_time_msg(msg) if fn is conv.to_time_msg else conv.from_duration_msg(msg)
        assert math.isfinite(back) and abs(back - t) <= 1e-9 * max(1.0, abs(t))


@fuzz('time')
@given(st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))
def test_fuzz_from_time_msg(sec, nsec):
    from builtin_interfaces.msg import Duration, Time
    for cls, fn in ((Time, conv.from_time_msg), (Duration, conv.from_duration_msg)):
        try:
            v = fn(cls(sec=sec, nanosec=nsec))
        except MessageError:
            assert nsec >= 10**9
            continue
        assert math.isfinite(v)


# ================================================================= odometry
@fuzz('odometry')
@given(wild_float, vector, st.one_of(st.none(), wild_float))
def test_fuzz_state_to_odometry(t, x, mu):
    try:
        msg = conv.state_to_odometry(t, x, mu=mu)
    except MessageError:
        return
    tt, xx = conv.odometry_to_state(msg)
    assert np.all(np.isfinite(xx)) and xx.shape == (6,)


@fuzz('odometry')
@given(st.integers(0, 2**31 - 1), st.integers(0, 2**32 - 1), st.lists(wild_float, min_size=8,
       max_size=8), st.sampled_from(['map', '', 'odom', 'x' * 200]))
def test_fuzz_odometry_to_state(sec, nsec, v, frame):
    from nav_msgs.msg import Odometry
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    msg.header.frame_id = frame
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z, q.w, q.x, q.y, q.z, msg.twist.twist.linear.x = v
    try:
        t, x = conv.odometry_to_state(msg)
    except MessageError:
        return
    assert math.isfinite(t) and x.shape == (6,) and np.all(np.isfinite(x))
    conv.odometry_bank_angle(msg)


@fuzz('quaternion')
@given(st.lists(wild_float, min_size=4, max_size=4))
def test_fuzz_quaternion_to_euler(v):
    from geometry_msgs.msg import Quaternion
    try:
        r = conv.quaternion_to_euler(Quaternion(w=v[0], x=v[1], y=v[2], z=v[3]))
    except MessageError:
        return
    assert all(math.isfinite(a) for a in r)


# ============================================================== joint state
@fuzz('joint_state')
@given(wild_float, names, vector, vector)
def test_fuzz_joint_states(t, nm, u, var):
    from sensor_msgs.msg import JointState
    for make in (lambda: conv.controls_to_joint_state(t, u, nm),
                 lambda: conv.estimate_to_joint_state(t, u, var, nm)):
        try:
            make()
        except MessageError:
            pass
    msg = JointState()
    msg.header.stamp.sec = 5
    msg.name = list(nm)
    msg.position = [float(v) for v in u]
    want = ['C_L', 'mu', 'delta_T']
    for read in (lambda: conv.joint_state_to_controls(msg, want),
                 lambda: conv.joint_state_to_controls(msg, nm),
                 lambda: conv.joint_state_to_estimate(msg, ['CD0']),
                 lambda: conv.joint_state_to_estimate(msg, [n for n in nm if n][:1] or ['p'])):
        try:
            out = read()
        except MessageError:
            continue
        for a in out[1:]:
            assert np.all(np.isfinite(a))


# ================================================================ reference
@pytest.fixture(scope='module')
def ref_msg():
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from plan_cache import get_plan
    plan = get_plan(3, nodes=8)
    return plan, conv.plan_to_trajectory(plan, 2.0)


MUTATIONS = ('drop_point', 'nan', 'huge', 'time_back', 'dup_time', 'drop_name', 'rename',
             'short_positions', 'meta_case', 'meta_method', 'p_interval', 'empty', 'frame',
             'velocities_empty', 'extra_column')


@fuzz('reference')
@given(st.lists(st.tuples(st.sampled_from(MUTATIONS), st.integers(0, 10**6), wild_float),
                min_size=1, max_size=4))
def test_fuzz_trajectory_to_plan(ref_msg, muts):
    _, base = ref_msg
    msg = copy.deepcopy(base)
    pts = list(msg.points)
    for kind, i, v in muts:
        if not pts and kind != 'empty':
            break
        k = i % max(1, len(pts))
        j = i % len(msg.joint_names) if msg.joint_names else 0
        if kind == 'drop_point':
            pts.pop(k)
        elif kind in ('nan', 'huge'):
            pos = list(pts[k].positions)
            if pos:
                pos[j % len(pos)] = math.nan if kind == 'nan' else (
                    v if math.isfinite(v) else 1e308)
                pts[k].positions = pos
        elif kind == 'time_back':
            pts[k].time_from_start.sec = max(-2**31, pts[k].time_from_start.sec - 1 - i % 5)
        elif kind == 'dup_time' and k > 0:
            pts[k].time_from_start = copy.deepcopy(pts[k - 1].time_from_start)
        elif kind == 'drop_name' and msg.joint_names:
            n = list(msg.joint_names)
            n.pop(j)
            msg.joint_names = n
        elif kind == 'rename' and msg.joint_names:
            n = list(msg.joint_names)
            n[j] = ['x/zz', 'meta/other', 'S/x', '', 'K/C_L/zz', 'u/C_L', 'p0/CD0'][i % 7]
            msg.joint_names = n
        elif kind == 'short_positions':
            pts[k].positions = list(pts[k].positions)[: i % 5]
        elif kind in ('meta_case', 'meta_method'):
            name = 'meta/case' if kind == 'meta_case' else 'meta/method'
            if name in msg.joint_names:
                jj = list(msg.joint_names).index(name)
                for p in pts:
                    pos = list(p.positions)
                    if jj < len(pos):
                        pos[jj] = float(i % 7) - 1.5 * (i % 2)
                        p.positions = pos
        elif kind == 'p_interval' and 'p_lb/CD0' in msg.joint_names:
            jj = list(msg.joint_names).index('p_lb/CD0')
            for p in pts:
                pos = list(p.positions)
                if jj < len(pos):
                    pos[jj] = 0.05
                    p.positions = pos
        elif kind == 'empty':
            pts = []
        elif kind == 'frame':
            msg.header.frame_id = 'odom'
        elif kind == 'velocities_empty':
            pts[k].velocities = []
        elif kind == 'extra_column':
            msg.joint_names = list(msg.joint_names) + ['x/extra']
    msg.points = pts
    try:
        plan, stamp = conv.trajectory_to_plan(msg)
    except MessageError:
        return
    plan.check()
    assert math.isfinite(stamp)
    assert np.all(np.isfinite(plan.x)) and np.all(np.diff(plan.t) > 0)


# =========================================================== controller step
@pytest.fixture(scope='module')
def model_and_plan(ref_msg):
    return load_problem().model, ref_msg[0]


garbage = st.one_of(st.none(), vector, st.text(max_size=3), st.just([[1.0, 2.0]]),
                    st.lists(wild_float, min_size=6, max_size=6),
                    st.lists(st.floats(-1e3, 1e3), min_size=6, max_size=6),
                    st.lists(st.floats(0.0, 0.05), min_size=1, max_size=1))
stamp = st.one_of(st.none(), wild_float, st.text(max_size=2))


@fuzz('step')
@given(st.lists(st.tuples(st.floats(-0.5, 0.5), garbage, stamp, garbage, stamp, garbage),
                min_size=1, max_size=40),
       st.sampled_from(['open_loop', 'feedback', 'predicted']), st.booleans())
def test_fuzz_controller_step(model_and_plan, ticks, mode, late_plan):
    model, plan = model_and_plan
    ctl = TrackingController(model, mode=mode, lead=0.01, estimate_weighting='shrink')
    if not late_plan:
        ctl.set_reference(plan, 0.0)
    t, prev = 0.0, None
    for i, (dt, x, xs, p, ps, var) in enumerate(ticks):
        if late_plan and i == len(ticks) // 2:
            ctl.set_reference(plan, 0.0)
        t = t + dt * 20.0                       # clock may go backwards
        out = ctl.step(t, state=x, state_stamp=xs, estimate=p, estimate_stamp=ps,
                       estimate_variance=var)
        assert isinstance(out.mode_string, str)
        if not out.valid:
            assert out.u is None
            continue
        u = out.u
        assert np.all(np.isfinite(u))
        assert np.all(u >= model.u_lb) and np.all(u <= model.u_ub)
        if prev is not None:
            pt, pu = prev
            if t > pt:
                du = u - pu
                assert np.all(du <= model.rate_ub * (t - pt) + 1e-9)
                assert np.all(du >= model.rate_lb * (t - pt) - 1e-9)
            else:
                assert np.array_equal(u, pu)
        if out.p_used is not None:
            assert np.all(out.p_used >= plan.p_lb) and np.all(out.p_used <= plan.p_ub)
        prev = (t, u.copy())
    for bad in (math.nan, math.inf, None, 'x'):
        with pytest.raises(ValueError):
            ctl.step(bad)


# ================================================================ estimator
@pytest.fixture(scope='module')
def ekf_config():
    return estimator_config(load_problem().model)


# |values| <= 1e30: no float ** 2 in the filter can overflow; above, see the test below
bounded = st.one_of(st.floats(-1e30, 1e30), st.sampled_from([math.nan, math.inf, -math.inf]),
                    st.floats(-100, 100))


@fuzz('estimator')
@given(st.lists(st.tuples(st.floats(-0.05, 0.2), bounded, bounded, bounded, bounded,
                          st.one_of(st.none(), bounded)), min_size=1, max_size=60),
       st.booleans())
def test_fuzz_estimator_update(ekf_config, samples, plausible):
    ekf = DragEstimator(ekf_config)
    c = ekf_config
    t = 0.0
    for i, (dt, h, V, CL, dT, gamma) in enumerate(samples):
        t += dt
        if plausible:      # mostly valid flight data with a garbage field now and then
            h2, V2, CL2, dT2 = 30 + i * 0.5, 16.0, 0.5, 0.7
            h, V, CL, dT = ((h, V2, CL2, dT2), (h2, V, CL2, dT2), (h2, V2, CL, dT2),
                            (h2, V2, CL2, dT))[i % 4]
        r = ekf.update(t, h, V, CL, dT, gamma)
        assert c.cd0_min <= r.cd0 <= c.cd0_max, r
        assert math.isfinite(r.variance) and r.variance >= 0, r
        assert c.cd0_min <= ekf.cd0 <= c.cd0_max


@pytest.mark.parametrize('V,C_L', [(16.0, 1e80), (1e160, 0.5)])
def test_estimator_huge_finite_input_does_not_raise(ekf_config, V, C_L):
    """Finite but absurd inputs used to raise OverflowError inside the filter's squares."""
    ekf = DragEstimator(ekf_config)
    cd0 = ekf.cd0
    for t in (0.0, 0.02):
        r = ekf.update(t, 30.0, V, C_L, 0.7)
        assert not r.learned and 'implausible' in r.reason
    assert ekf.cd0 == cd0 and ekf.stats['rejected_nan'] == 2


# =================================================================== config
_SRC = load_problem().source
SHIPPED = yaml.safe_load(Path(_SRC).read_text()) if _SRC else None
FIELD = re.compile(r'^[A-Za-z_][\w.\[\]]*(\.[\w\[\]]+)*:|^[^:]+: ')


def _paths(d, prefix=()):
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out.append(prefix + (k,))
            out += _paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.append(prefix + (i,))
            out += _paths(v, prefix + (i,))
    return out


PATHS = _paths(SHIPPED) if SHIPPED else [()]
REPLACEMENTS = [None, math.nan, math.inf, -1e9, 1e12, 'text', [], {}, True, -1, 0, [1, 2, 3],
                {'unexpected': 1}, '1e3', 0.5]


@fuzz('config_mutation')
@given(st.lists(st.tuples(st.sampled_from(PATHS), st.sampled_from(['delete', 'replace']),
                          st.sampled_from(range(len(REPLACEMENTS)))), min_size=1, max_size=3))
def test_fuzz_config_mutations(muts):
    raw = copy.deepcopy(SHIPPED)
    touched = []
    for path, op, r in muts:
        parent = raw
        try:
            for key in path[:-1]:
                parent = parent[key]
            if op == 'delete':
                del parent[path[-1]]
            else:
                parent[path[-1]] = copy.deepcopy(REPLACEMENTS[r])
        except (KeyError, IndexError, TypeError):
            continue
        touched.append(path)
    try:
        problem_from_dict(raw)
    except ConfigError as e:
        msg = str(e)
        assert msg and FIELD.match(msg), msg
        # it names a field: one of the mutated keys (or a section above it) appears
        words = {str(k) for p in touched for k in p if not isinstance(k, int)}
        assert touched and any(w in msg for w in words), msg


@fuzz('yaml_text')
@given(st.one_of(st.text(max_size=200),
                 st.binary(max_size=200).map(lambda b: b.decode('latin-1')),
                 st.integers(0, 10**6).map(lambda i: yaml.safe_dump(SHIPPED)[: i % 4000]),
                 st.sampled_from(['', '---', '[1, 2', '{a: 1', ': :', 'a: !!python/object '
                                  'os.system', '\t\tx: 1', 'null', '- 1\n- 2', '*a', '&a [*a]'])))
def test_fuzz_yaml_text(tmp_path_factory, text):
    p = tmp_path_factory.mktemp('cfg', numbered=True) / 'c.yaml'
    p.write_bytes(text.encode('utf-8', errors='surrogatepass'))
    try:
        load_problem(p)
    except ConfigError as e:
        assert str(e)


def body_controller_bad_configs(paths):
    """ControllerNode with each bad config_file: ControllerConfigError, nothing else."""
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.controller import ControllerConfigError, ControllerNode
    rclpy.init()
    out = {}
    try:
        for p in paths:
            try:
                n = ControllerNode(parameter_overrides=[Parameter('config_file', value=p)])
                n.destroy_node()
                out[p] = 'constructed'
            except ControllerConfigError as e:
                out[p] = 'ControllerConfigError: ' + str(e)
            except Exception as e:  # noqa: BLE001
                out[p] = f'OTHER {type(e).__name__}: {e}'
    finally:
        rclpy.try_shutdown()
    return out


@pytest.mark.ros
def test_controller_node_bad_config_file_fails_cleanly(tmp_path):
    pytest.importorskip('rclpy')
    from ros_harness import run_ros
    cases = {'missing': str(tmp_path / 'nope.yaml'), 'empty': '', 'bad_yaml': '{a: [1',
             'nan': None, 'not_mapping': '- 1\n- 2\n', 'unknown_key': None}
    paths = []
    for name, text in cases.items():
        p = tmp_path / f'{name}.yaml'
        if name == 'missing':
            paths.append(str(p))
            continue
        if name == 'nan':
            raw = copy.deepcopy(SHIPPED)
            raw['constants']['m'] = float('nan')
            text = yaml.safe_dump(raw)
        if name == 'unknown_key':
            raw = copy.deepcopy(SHIPPED)
            raw['surprise'] = 1
            text = yaml.safe_dump(raw)
        p.write_text(text)
        paths.append(str(p))
    r = run_ros('test_fuzz:body_controller_bad_configs', {'paths': paths}, timeout=60)
    for p in paths:
        assert r[p].startswith('ControllerConfigError: controller: invalid configuration'), r[p]
    assert 'constants.m' in r[paths[3]] and 'surprise' in r[paths[5]]


# ================================================================== MAVLink
@pytest.fixture(scope='module')
def mav_pair():
    pytest.importorskip('pymavlink')
    link = pytest.importorskip('robust_traj_ros.mavlink.link')
    port = free_port()
    rx = link.MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)])
    tx = link.MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield link, rx, tx, raw, ('127.0.0.1', port)
    raw.close()
    rx.close()
    tx.close()


@fuzz('mavlink')
@given(st.lists(st.one_of(st.binary(max_size=300),
                          st.tuples(st.integers(0, 3), st.integers(0, 10**6),
                                    st.binary(max_size=4),
                                    wild_float)), min_size=1, max_size=8))
def test_fuzz_mavlink_receive(mav_pair, datagrams):
    import time
    link, rx, tx, raw, addr = mav_pair
    good = [tx.mav.attitude_encode(10, 0.1, 0.2, 0.3, 0, 0, 0).pack(tx.mav),
            tx.mav.heartbeat_encode(1, 12, 1, 0, 4).pack(tx.mav)]
    while rx.poll(0.005):                              # leftovers of the previous example
        pass
    base = rx.counters['datagrams']
    sent = 0
    for d in datagrams:
        if isinstance(d, tuple):     # mutate a valid packet: flip, cut, splice, NaN field
            which, i, b, v = d
            pkt = bytearray(good[which % 2])
            if which == 0:
                pkt[i % len(pkt)] ^= 1 + (i >> 8) % 255
            elif which == 1:
                pkt = pkt[: i % len(pkt)]
            elif which == 2:
                pkt[i % len(pkt): i % len(pkt)] = b
            else:
                if math.isfinite(v) and abs(v) > 3e38:
                    v = math.copysign(math.inf, v)     # float32 field: NaN/inf on the wire
                pkt = bytearray(tx.mav.attitude_encode(10, v, 0.2, 0.3, 0, 0, 0).pack(tx.mav))
            d = bytes(pkt)
        if not d:
            continue
        raw.sendto(d, addr)
        sent += 1
    got = []
    end = time.monotonic() + 1.0
    while rx.counters['datagrams'] < base + sent and time.monotonic() < end:
        got += rx.poll(0.01)
    got += rx.poll(0.0)
    assert rx.counters['datagrams'] >= base + sent    # every datagram was read and judged
    for m in got:
        assert m.get_type() != 'BAD_DATA' and not m.get_type().startswith('UNKNOWN')
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
        assert not link.non_finite_fields(m)
    assert rx.mav.buf_len() == 0              # UDP: no partial packet carried over


@pytest.fixture(scope='module')
def mav_signed():
    pytest.importorskip('pymavlink')
    link = pytest.importorskip('robust_traj_ros.mavlink.link')
    port = free_port()
    key = bytes(range(32))
    rx = link.MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)],
                          signing_key=key)
    tx = link.MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)                # does not sign
    wrong = link.MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1, signing_key=bytes(32))
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield rx, tx, wrong, raw, ('127.0.0.1', port)
    for c in (rx, tx, wrong):
        c.close()
    raw.close()


@fuzz('mavlink')
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 10**6), st.booleans()), min_size=1,
                max_size=6))
def test_fuzz_mavlink_signing_refuses_unsigned(mav_signed, packets):
    """With a key configured nothing unsigned or signed with another key is accepted,
    mutated or not."""
    import time
    rx, tx, wrong, raw, addr = mav_signed
    while rx.poll(0.005):
        pass
    base, sent = rx.counters['datagrams'], 0
    for use_wrong, i, mutate in packets:
        src = wrong if use_wrong else tx
        pkt = bytearray(src.mav.attitude_encode(i % 1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(src.mav))
        if mutate:
            pkt[i % len(pkt)] ^= 1 + i % 255
        raw.sendto(bytes(pkt), addr)
        sent += 1
    got = []
    end = time.monotonic() + 1.0
    while rx.counters['datagrams'] < base + sent and time.monotonic() < end:
        got += rx.poll(0.01)
    got += rx.poll(0.0)
    assert got == []


def test_no_signing_key_in_log_calls():
    """Static check of helper E's bridge and link: no logging/print call formats the key."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / 'robust_traj_ros'
    files = [root / 'nodes' / 'mavlink_bridge.py', *sorted((root / 'mavlink').glob('*.py'))]
    files = [f for f in files if f.exists()]
    if not files:
        pytest.skip('no MAVLink bridge in this tree')
    pat = re.compile(r'(get_logger\(\)\.\w+|print|warnings\.warn|logging\.\w+)\(.*'
                     r'(\{key\b|\{signing_key|key!r|signing_key!r|\bkey\)|secret)')
    hits = [f'{f.name}:{i}: {ln.strip()}' for f in files
            for i, ln in enumerate(f.read_text().splitlines(), 1) if pat.search(ln)]
    assert not hits, hits


# ================================================================ plan files
_JSON_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10, 10**6), st.floats(allow_nan=False,
                                                                           allow_infinity=False),
              st.text(max_size=8), st.sampled_from(['three', 'trapezoidal', 'hermite-simpson',
                                                    'Solve_Succeeded', 'x', 'CD0'])),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=4),
    max_leaves=8)
_META_KEYS = ['format', 'case', 'method', 'state_names', 'control_names', 'parameter_names',
              'cost', 'stats', 'config', 'versions']
_PLAN_ARRAYS = ['t', 'x', 'u', 'xdot', 'S', 'Sdot', 'K', 'p0', 'p_lb', 'p_ub']


@pytest.fixture(scope='module')
def plan_npz(tmp_path_factory):
    from plan_cache import get_plan
    p = tmp_path_factory.mktemp('plan') / 'p.npz'
    get_plan(3).save(p)
    with np.load(p) as d:
        return {k: d[k] for k in d.files}


@fuzz('plan_file')
@given(st.lists(st.tuples(st.sampled_from(['meta_set', 'meta_del', 'meta_sub', 'array_scale',
                                           'array_del', 'array_cut', 'array_nan', 'swap_p']),
                          st.sampled_from(_META_KEYS + ['status', 'iterations']),
                          st.sampled_from(_PLAN_ARRAYS), _JSON_VALUES),
                min_size=1, max_size=4))
def test_fuzz_plan_file(tmp_path_factory, plan_npz, muts):
    """Mutated plan files (metadata entries replaced by random JSON or deleted, stats entries
    changed, arrays cut, scaled, NaN'd or dropped, the interval ends swapped): Plan.load
    gives a plan that passes Plan.check() with p_lb <= p0 <= p_ub, or PlanFileError."""
    from robust_traj_ros.core.ocp.plan import Plan, PlanFileError
    contents = {k: v.copy() for k, v in plan_npz.items()}
    meta = json.loads(str(contents['meta']))
    for op, key, arr, value in muts:
        if op == 'meta_set':
            meta[key] = value
        elif op == 'meta_del':
            meta.pop(key, None)
        elif op == 'meta_sub' and isinstance(meta.get('stats'), dict):
            meta['stats'][key] = value
        elif op == 'array_scale' and arr in contents:
            contents[arr] = contents[arr] * -3.0
        elif op == 'array_del':
            contents.pop(arr, None)
        elif op == 'array_cut' and arr in contents and contents[arr].ndim:
            contents[arr] = contents[arr][: max(0, len(contents[arr]) - 2)]
        elif op == 'array_nan' and arr in contents and contents[arr].size:
            contents[arr] = contents[arr].astype(float)
            contents[arr].flat[0] = math.nan
        elif op == 'swap_p' and 'p_lb' in contents and 'p_ub' in contents:
            contents['p_lb'], contents['p_ub'] = contents['p_ub'], contents['p_lb']
    contents['meta'] = np.array(json.dumps(meta))
    p = tmp_path_factory.mktemp('pf', numbered=True) / 'p.npz'
    with open(p, 'wb') as fh:
        np.savez(fh, **contents)
    try:
        plan = Plan.load(p)
    except PlanFileError as e:
        assert str(p) in str(e)
        return
    plan.check()
    assert np.all(plan.p_lb <= plan.p0) and np.all(plan.p0 <= plan.p_ub)
    assert plan.case in (0, 1, 2, 3) and np.all(np.diff(plan.t) > 0)


# ============================================================ solver options
def _ipopt_documented_options() -> set:
    """The names of IPOPT's options as IPOPT documents them (print_options_documentation,
    with the advanced ones), parsed from its own output: the oracle the check is tested
    against (the check itself creates a solver)."""
    import contextlib
    import io
    import os
    import tempfile

    import casadi as ca

    from robust_traj_ros.core.ocp.options import flush_c_stdio
    x = ca.SX.sym('x')
    flush_c_stdio()
    py = io.StringIO()
    with tempfile.TemporaryFile() as tmp:
        saved = os.dup(1)
        os.dup2(tmp.fileno(), 1)
        try:
            with contextlib.redirect_stdout(py):
                s = ca.nlpsol('doc', 'ipopt', {'x': x, 'f': x * x},
                              {'ipopt.print_options_documentation': 'yes',
                               'ipopt.print_advanced_options': 'yes', 'ipopt.max_iter': 0,
                               'ipopt.print_level': 5, 'ipopt.sb': 'yes',
                               'print_time': False})
                s(x0=1)
        finally:
            flush_c_stdio()
            os.dup2(saved, 1)
            os.close(saved)
        tmp.seek(0)
        text = py.getvalue() + tmp.read().decode(errors='replace')
    names = set(re.findall(r'^([a-z][a-z0-9_]+)\s{2,}', text, re.M))
    return names | {'sb'}     # (the banner switch is registered but undocumented)


_DOCUMENTED = None
_OPTION_NAMES = ['max_iter', 'tol', 'acceptable_tol', 'mu_init', 'mumps_mem_percent',
                 'print_level', 'linear_solver', 'hessian_approximation', 'mu_strategy',
                 'warm_start_init_point', 'nosuch_option', 'maxiter', 'Tol', 'ipopt.tol',
                 'ipopt.nosuch', 'case0.mu_init', 'case3.tol', 'case4.tol', 'case1.nosuch',
                 'case.tol', 'expand', 'foo.bar', 'constr_viol_tol']
_OPTION_VALUES = [0, 1, -1, 5, 3000, 1e-8, -1e-8, 0.5, 1e30, 'yes', 'no', 'mumps', 'nosuch',
                  'adaptive', 'limited-memory', 'exact', '1e-8', True]


@fuzz('solver_options')
@given(st.dictionaries(st.sampled_from(_OPTION_NAMES), st.sampled_from(_OPTION_VALUES),
                       min_size=1, max_size=4))
def test_fuzz_solver_options(options):
    """Random ``solver`` sections: accepted only if every name is one IPOPT documents (or
    case0..3 of one), else ConfigError naming ``solver.<that key>``."""
    global _DOCUMENTED
    if _DOCUMENTED is None:
        _DOCUMENTED = _ipopt_documented_options()
    raw = copy.deepcopy(SHIPPED)
    raw['solver'] = dict(options)
    try:
        problem_from_dict(raw)
    except ConfigError as e:
        msg = str(e)
        assert msg.startswith('solver.'), msg
        assert any(msg.startswith(f'solver.{k}:') for k in options), msg
        return
    for key in options:
        head, _, rest = key.partition('.')
        name = rest if re.fullmatch(r'case[0-3]', head) or head == 'ipopt' else key
        assert name in _DOCUMENTED, key
