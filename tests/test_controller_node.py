"""Tests of the controller node (robust_traj_ros.nodes.controller).

Every test body runs in its own subprocess via :mod:`ros_harness` (own
ROS_DOMAIN_ID, localhost discovery, hard SIGKILL timeout). Inside, one
SingleThreadedExecutor spins the ControllerNode (``use_sim_time``) and a
driver node that publishes ``/clock`` -- stepped manually, 20 ms a step --
the reference, states and estimates, and records what the controller
publishes. The bodies return plain data; the assertions are in the tests.
"""

import math
import time

import pytest
from plan_cache import get_plan, problem
from ros_harness import run_ros

pytestmark = pytest.mark.ros
pytest.importorskip('rclpy')

T0 = 1.0          # sim time [s] at which the plan starts
TIMEOUT = 40.0    # hard limit per subprocess


@pytest.fixture(scope='module')
def plan_file(tmp_path_factory):
    path = tmp_path_factory.mktemp('plans') / 'case3.npz'
    get_plan(3).save(path)
    return str(path)


# =============================================================== child rig
class Rig:
    """Controller + driver node on one SingleThreadedExecutor, sim time stepped by hand."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        from robust_traj_ros.ros import topics as tp

        rclpy.init()
        self.rclpy = rclpy
        self.ex = SingleThreadedExecutor()
        self.driver = rclpy.create_node('test_driver')
        self.ex.add_node(self.driver)
        d = self.driver
        self.pub_clock = d.create_publisher(Clock, tp.CLOCK_TOPIC, tp.CLOCK_QOS)
        self.pub_ref = d.create_publisher(JointTrajectory, tp.REFERENCE_TOPIC, tp.REFERENCE_QOS)
        self.pub_state = d.create_publisher(Odometry, tp.STATE_TOPIC, tp.STATE_QOS)
        self.pub_est = d.create_publisher(JointState, tp.ESTIMATE_TOPIC, tp.ESTIMATE_QOS)
        self.controls, self.modes, self.diags = [], [], []
        d.create_subscription(JointState, tp.CONTROLS_TOPIC,
                              lambda m: self.controls.append((self.t, list(m.name),
                                                              list(m.position))),
                              tp.CONTROLS_QOS)
        d.create_subscription(String, tp.CONTROLLER_MODE_TOPIC,
                              lambda m: self.modes.append((self.t, m.data)),
                              tp.CONTROLLER_MODE_QOS)
        d.create_subscription(DiagnosticArray, tp.DIAGNOSTICS_TOPIC,
                              lambda m: self.diags.extend(
                                  {kv.key: kv.value for kv in s.values} | {'_level': s.level[0]}
                                  for s in m.status),
                              tp.DIAGNOSTICS_QOS)
        self.t = 0.0
        self.node = None
        self._clock_msg = Clock

    def start_controller(self, **params):
        from rclpy.parameter import Parameter

        from robust_traj_ros.nodes.controller import ControllerNode
        params.setdefault('autostart', True)       # configure + activate (managed node)
        overrides = [Parameter('use_sim_time', value=True)] + [
            Parameter(k, value=v) for k, v in params.items()]
        self.node = ControllerNode(parameter_overrides=overrides)
        self.ex.add_node(self.node)
        return self.node

    def spin(self, n=3):
        for _ in range(n):
            self.ex.spin_once(timeout_sec=0.005)

    def wait_for(self, pred, timeout=5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.01)
        return pred()

    def publish_clock(self, t):
        from builtin_interfaces.msg import Time
        sec = int(math.floor(t))
        self.pub_clock.publish(self._clock_msg(clock=Time(sec=sec,
                                                          nanosec=int(round((t - sec) * 1e9)))))

    def advance(self, duration, each=None, dt=0.02):
        """Step sim time by dt until ``duration`` has passed; wait for the tick of each step."""
        for _ in range(int(round(duration / dt))):
            self.t = round(self.t + dt, 9)
            if each is not None:
                each(self.t)
            ticks = self.node.ticks if self.node else 0
            self.publish_clock(self.t)
            if self.node is not None:
                self.wait_for(lambda: self.node.ticks > ticks, timeout=2.0)
            self.spin(2)

    def close(self):
        if self.node is not None:
            self.node.destroy_node()
        self.driver.destroy_node()
        self.rclpy.try_shutdown()


def _mode_names(modes):
    return [m.split(': ')[0] for _, m in modes]


# ============================================================ child bodies
def body_no_reference():
    from trajectory_msgs.msg import JointTrajectory
    rig = Rig()
    node = rig.start_controller(rate_hz=50)
    rig.advance(0.2)
    rig.wait_for(lambda: rig.modes, 3.0)
    # an invalid reference (no columns) is counted and ignored, the node keeps running
    bad = JointTrajectory()
    bad.header.frame_id = 'manoeuvre'
    bad.joint_names = ['x/x', 'u/C_L']
    rig.pub_ref.publish(bad)
    rig.wait_for(lambda: node.invalid['reference'] > 0, 3.0)
    rig.advance(1.2)
    # the mode topic is latched: a late subscriber gets the current mode
    from std_msgs.msg import String

    from robust_traj_ros.ros import topics as tp
    late = []
    rig.driver.create_subscription(String, tp.CONTROLLER_MODE_TOPIC,
                                   lambda m: late.append(m.data), tp.CONTROLLER_MODE_QOS)
    rig.wait_for(lambda: late, 3.0)
    out = {'controls': len(rig.controls), 'modes': [m for _, m in rig.modes], 'late': late,
           'ticks': node.ticks, 'invalid_reference': node.invalid['reference'],
           'diag': rig.diags[-1] if rig.diags else None}
    rig.close()
    return out


def body_late_joiner(plan_file):
    from robust_traj_ros.core.ocp.plan import Plan
    from robust_traj_ros.ros.conversions import plan_to_trajectory
    rig = Rig()
    plan = Plan.load(plan_file)
    rig.pub_ref.publish(plan_to_trajectory(plan, T0))    # before the controller exists
    rig.spin(5)
    time.sleep(0.2)
    node = rig.start_controller(rate_hz=50, mode='predicted')
    got_ref = rig.wait_for(lambda: node.references > 0, 5.0)
    rig.t = T0 - 0.1
    rig.advance(0.5)
    rig.wait_for(lambda: len(rig.modes) >= 2, 3.0)
    out = {'got_reference': got_ref, 'references': node.references,
           'modes': [m for _, m in rig.modes], 'controls': rig.controls[:3],
           'n_controls': len(rig.controls), 'ticks': node.ticks,
           'plan_case': node.core.plan.case if node.core.plan else None,
           't0': node.core.t0}
    rig.close()
    return out


def body_invalid_parameters(plan_file):
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.controller import ControllerConfigError, ControllerNode, main
    out = {'start': {}, 'live': {}}
    rclpy.init()
    for name, value in [('rate_hz', 0), ('rate_hz', 5000), ('mode', 'pid'),
                        ('state_timeout_s', -1.0), ('fixed_parameter', [0.5]),
                        ('fixed_parameter', [0.015, 0.015]), ('rate_hz', 2.5),
                        ('config_file', '/nonexistent/problem.yaml')]:
        try:
            node = ControllerNode(parameter_overrides=[Parameter(name, value=value)])
            node.destroy_node()
            out['start'][f'{name}={value}'] = None
        except ControllerConfigError as e:
            out['start'][f'{name}={value}'] = str(e)
    node = ControllerNode(parameter_overrides=[Parameter('autostart', value=True)])
    for name, value in [('rate_hz', 0), ('rate_hz', 1001), ('mode', 'pid'),
                        ('state_timeout_s', 1e6), ('estimate_timeout_s', 0.0),
                        ('fixed_parameter', [0.03]), ('config_file', 'other.yaml'),
                        ('mode', 'feedback'), ('rate_hz', 100), ('state_timeout_s', 0.5),
                        ('use_fixed_parameter', True), ('fixed_parameter', [0.012])]:
        r = node.set_parameters([Parameter(name, value=value)])[0]
        out['live'][f'{name}={value}'] = [r.successful, r.reason]
    out['applied'] = {'mode': node.core.mode, 'state_timeout': node.core.state_timeout,
                      'p_fixed': node.core.p_fixed.tolist(),
                      'timer_period_ns': node._timer.timer_period_ns}
    # the same through the parameter service, as `ros2 param set` does it
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter_client import AsyncParameterClient
    client_node = rclpy.create_node('param_client')
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    ex.add_node(client_node)
    client = AsyncParameterClient(client_node, 'controller')
    ok = client.wait_for_services(timeout_sec=5.0)
    results = []
    if ok:
        fut = client.set_parameters([Parameter('mode', value='bang_bang'),
                                     Parameter('rate_hz', value=-3)])
        ex.spin_until_future_complete(fut, timeout_sec=5.0)
        if fut.done():
            results = [[r.successful, r.reason] for r in fut.result().results]
    out['service'] = {'available': ok, 'results': results}
    client_node.destroy_node()
    node.destroy_node()
    rclpy.try_shutdown()
    # main() logs the error and returns 1 instead of raising
    out['main_rc'] = main(args=['controller_node', '--ros-args', '-p', 'mode:=pid'])
    return out


def body_stale_state(plan_file):
    from robust_traj_ros.core.ocp.plan import Plan
    from robust_traj_ros.ros.conversions import (
        estimate_to_joint_state,
        plan_to_trajectory,
        state_to_odometry,
    )
    rig = Rig()
    plan = Plan.load(plan_file)
    node = rig.start_controller(rate_hz=50, mode='feedback', state_timeout_s=0.2,
                                estimate_timeout_s=30.0)
    rig.pub_ref.publish(plan_to_trajectory(plan, T0))
    rig.wait_for(lambda: node.references > 0, 5.0)
    rig.t = T0
    rig.pub_est.publish(estimate_to_joint_state(T0, [0.017], [1e-6], ['CD0']))

    def send_state(t):
        rig.pub_state.publish(state_to_odometry(t, plan.state(t - T0)))
        rig.spin(1)

    rig.advance(0.6, each=send_state)       # fresh states: feedback
    n_feedback = len(rig.controls)
    t_loss = rig.t
    rig.advance(0.6)                         # the states stop (GPS loss)
    diag_after = [d for d in rig.diags if d.get('mode') == 'predicted']
    # an invalid (NaN) state message: counted, still predicted, node alive
    bad = state_to_odometry(rig.t, plan.state(rig.t - T0))
    bad.pose.pose.position.x = float('nan')
    rig.pub_state.publish(bad)
    rig.wait_for(lambda: node.invalid['state'] > 0, 3.0)
    rig.advance(0.1)
    rig.advance(0.2, each=send_state)        # states again: back to feedback
    out = {'modes': rig.modes, 't_loss': t_loss, 'n_feedback_controls': n_feedback,
           'n_controls': len(rig.controls), 'ticks': node.ticks,
           'controls_after_loss': sum(1 for t, _, _ in rig.controls if t > t_loss + 0.25),
           'diag_predicted': diag_after[-1] if diag_after else None,
           'invalid_state': node.invalid['state'], 'last_mode': node._last_output.mode_string}
    rig.close()
    return out


def body_refusals_logged_per_kind():
    """A refusal of one kind right after one of another kind, in the controller and the
    estimator: each node logs both (its throttle is per kind, not per call site), and the
    second of one kind within the throttle period not."""
    from robust_traj_ros.nodes.drag_estimator import DragEstimatorNode
    rig = Rig()
    node = rig.start_controller()
    est = DragEstimatorNode()
    rig.ex.add_node(est)
    node._rejected('state', ValueError('NaN in x'))
    node._rejected('estimate', ValueError('stale'))
    node._rejected('state', ValueError('NaN in x again'))
    est._reject('rejected_future_state', 'state stamped 1 s in the future')
    est._reject('rejected_invalid_controls', 'controls rejected: NaN')
    est._reject('rejected_future_state', 'state stamped 2 s in the future')
    out = {'invalid': dict(node.invalid), 'counters': dict(est.counters)}
    est.destroy_node()
    rig.close()
    return out


def body_converter_outlasting_its_stop():
    """A conversion that outlasts ``stop()``'s join (a huge plan, cleanup meanwhile): its
    result must never be handed over, since the node it was for is gone or configured anew.
    Before, ``done`` ran whenever the conversion ended."""
    import threading

    from robust_traj_ros.nodes.controller import _PlanConverter
    release, started, handed = threading.Event(), threading.Event(), []

    def prepare(data):
        started.set()
        release.wait(10.0)
        return data

    conv = _PlanConverter(prepare, handed.append)
    conv.submit(b'first')
    started.wait(5.0)
    conv.stop(timeout=0.2)                 # gives up while prepare still runs
    release.set()
    conv._thread.join(5.0)
    done_after_stop = list(handed)
    live = _PlanConverter(lambda d: d, handed.append)   # a converter that is not stopped
    live.submit(b'second')
    for _ in range(100):
        if len(handed) > len(done_after_stop):
            break
        time.sleep(0.02)
    live.stop()
    return {'after_stop': [d.decode() for d in done_after_stop],
            'live': [d.decode() for d in handed[len(done_after_stop):]],
            'alive': conv._thread.is_alive()}


# ================================================================ tests
def test_a_conversion_outlasting_the_converters_stop_is_dropped():
    r = run_ros('test_controller_node:body_converter_outlasting_its_stop', timeout=TIMEOUT)
    assert r == {'after_stop': [], 'live': ['second'], 'alive': False}


def test_no_reference_no_controls_and_mode_says_why():
    r = run_ros('test_controller_node:body_no_reference', timeout=TIMEOUT)
    assert r['ticks'] >= 50
    assert r['controls'] == 0
    assert r['modes'] == ['waiting_for_reference: no reference received']
    assert r['late'] == r['modes']
    assert r['invalid_reference'] == 1
    assert r['diag']['mode'] == 'waiting_for_reference'
    assert r['diag']['invalid_reference_messages'] == '1'
    assert r['diag']['_level'] == 1                       # WARN


def test_late_joining_controller_gets_transient_local_reference(plan_file):
    r = run_ros('test_controller_node:body_late_joiner', {'plan_file': plan_file},
                timeout=TIMEOUT)
    assert r['got_reference'] and r['references'] == 1 and r['plan_case'] == 3
    assert r['t0'] == pytest.approx(T0)
    names = [m.split(': ')[0] for m in r['modes']]
    # before T0 it holds the initial control, then runs the predicted law
    assert names[-2:] == ['hold', 'predicted'], r['modes']
    assert 'before the plan start' in r['modes'][-2]
    assert r['modes'][-1] == 'predicted: no estimate received: using p0'
    assert r['n_controls'] >= 20
    t, name, position = r['controls'][0]
    assert name == ['C_L', 'mu', 'delta_T'] and len(position) == 3
    assert all(math.isfinite(v) for v in position)


def test_invalid_parameters_rejected_at_start_and_live(plan_file):
    r = run_ros('test_controller_node:body_invalid_parameters', {'plan_file': plan_file},
                timeout=TIMEOUT)
    s = r['start']
    assert 'Min: 1, Max: 1000' in s['rate_hz=0'] and 'rate_hz' in s['rate_hz=0']
    assert 'Min: 1, Max: 1000' in s['rate_hz=5000']
    assert "'pid' is not one of ['open_loop', 'feedback', 'predicted']" in s['mode=pid']
    assert 'Min: 0.001, Max: 60.0' in s['state_timeout_s=-1.0']
    assert 'CD0 in [0.0105, 0.0195]' in s['fixed_parameter=[0.5]']
    assert 'expected 1 finite value' in s['fixed_parameter=[0.015, 0.015]']
    assert "expecting type 'INTEGER'" in s['rate_hz=2.5']
    assert 'cannot read config file' in s['config_file=/nonexistent/problem.yaml']
    live = r['live']
    for key, match in [('rate_hz=0', 'Min: 1, Max: 1000'), ('rate_hz=1001', 'Min: 1, Max: 1000'),
                       ('mode=pid', "not one of ['open_loop', 'feedback', 'predicted']"),
                       ('state_timeout_s=1000000.0', 'Min: 0.001, Max: 60.0'),
                       ('estimate_timeout_s=0.0', 'Min: 0.001, Max: 3600.0'),
                       ('fixed_parameter=[0.03]', 'CD0 in [0.0105, 0.0195]'),
                       ('config_file=other.yaml', 'read-only')]:
        ok, reason = live[key]
        assert not ok and match in reason, (key, reason)
    for key in ('mode=feedback', 'rate_hz=100', 'state_timeout_s=0.5',
                'use_fixed_parameter=True', 'fixed_parameter=[0.012]'):
        assert live[key][0], (key, live[key])
    assert r['applied'] == {'mode': 'feedback', 'state_timeout': 0.5, 'p_fixed': [0.012],
                            'timer_period_ns': 10_000_000}
    assert r['service']['available']
    (ok1, reason1), (ok2, reason2) = r['service']['results']
    assert not ok1 and "'bang_bang' is not one of" in reason1
    assert not ok2 and 'Min: 1, Max: 1000' in reason2
    assert r['main_rc'] == 1


def test_stale_state_in_feedback_falls_back_to_predicted(plan_file):
    r = run_ros('test_controller_node:body_stale_state', {'plan_file': plan_file},
                timeout=TIMEOUT)
    modes = [m for _, m in r['modes']]
    names = _mode_names(r['modes'])
    assert names[0] == 'feedback'        # no tick before the first /clock step
    i = names.index('feedback')
    assert modes[i] == 'feedback: update (8) with the measured state'
    j = modes.index('predicted: state stale (older than 0.2 s): falling back to predicted '
                    'feedback (13)')
    assert j > i
    t_switch = r['modes'][j][0]
    assert r['t_loss'] + 0.15 < t_switch <= r['t_loss'] + 0.3      # timeout 0.2 s at 50 Hz
    assert r['n_feedback_controls'] >= 25 and r['controls_after_loss'] >= 15   # never stops
    d = r['diag_predicted']
    assert d['p_used'] == '[0.017]' and d['_level'] == 1              # the last estimate, WARN
    assert r['invalid_state'] == 1
    assert any(m.startswith('predicted: state invalid') for m in modes[j:])
    assert r['last_mode'] == 'feedback: update (8) with the measured state'


# ====================================================== the harness itself
def body_hang():
    time.sleep(120)


def body_raise():
    raise RuntimeError('boom from the child')


def body_env():
    import os
    return {'domain': os.environ['ROS_DOMAIN_ID'],
            'range': os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}


def body_process():
    import os

    import rclpy
    rclpy.init()
    try:
        rcl_domain = rclpy.get_default_context().get_domain_id()
    finally:
        rclpy.try_shutdown()
    return {'env': int(os.environ['ROS_DOMAIN_ID']), 'rcl': rcl_domain, 'pid': os.getpid(),
            'sid': os.getsid(0), 'pgid': os.getpgid(0)}


def body_fail_quietly():
    import sys
    print('the node could not bind its port', file=sys.stderr, flush=True)
    return {'rc': 1}


def test_harness_results_carry_the_childs_stderr():
    """A body that returns a failure instead of raising (a node's exit status): the result
    equals the plain dict, and its repr, what a failing assert prints, shows the child's
    stderr."""
    r = run_ros('test_controller_node:body_fail_quietly', timeout=20.0)
    assert r == {'rc': 1}
    assert 'the node could not bind its port' in repr(r)
    assert 'the node could not bind its port' in r.stderr_tail
    other = run_ros('test_controller_node:body_env', timeout=20.0)
    tail = other.stderr_tail.rstrip()
    assert repr(other).endswith(tail if tail else '(the child wrote nothing to stderr)')


def test_harness_children_are_processes_of_their_own_on_their_own_domain():
    """Forked from the zygote or a new interpreter (a child with an env of its own): each
    child has its own pid, session and process group, and rclpy, initialized in the child,
    runs on the ROS_DOMAIN_ID the harness gave the child."""
    runs = [run_ros('test_controller_node:body_process', timeout=20.0) for _ in range(2)]
    runs.append(run_ros('test_controller_node:body_process', timeout=20.0,
                        env={'ROBUST_TRAJ_TEST_MARK': '1'}))
    for r in runs:
        assert r['rcl'] == r['env'], r
        assert r['sid'] == r['pid'] == r['pgid'], r
    assert len({r['pid'] for r in runs}) == 3, runs


def test_harness_reports_child_failures_and_kills_hangs():
    start = time.monotonic()
    with pytest.raises(pytest.fail.Exception, match='timed out after 2 s'):
        run_ros('test_controller_node:body_hang', timeout=2.0)
    assert time.monotonic() - start < 10.0
    with pytest.raises(pytest.fail.Exception, match='boom from the child'):
        run_ros('test_controller_node:body_raise', timeout=20.0)
    a = run_ros('test_controller_node:body_env', timeout=20.0)
    b = run_ros('test_controller_node:body_env', timeout=20.0)
    assert a['range'] == 'LOCALHOST' and a['domain'] != b['domain']
    from robust_traj_ros.ros.isolation import DOMAIN_IDS
    assert int(a['domain']) in DOMAIN_IDS and int(b['domain']) in DOMAIN_IDS


def test_consecutive_children_never_share_a_domain_when_ids_between_are_held(monkeypatch):
    """Other runs hold the ids where the search starts: the first child gets the id after
    them; the next child, started after the first released its id, must not get that id
    again (a search that merely starts one further lands on it)."""
    import ros_harness

    from robust_traj_ros.ros.isolation import DOMAIN_IDS, DomainLock, NoFreeDomainError
    others = []
    for k in range(len(DOMAIN_IDS) - 4):    # two ids held here, three free after them
        try:
            for d in DOMAIN_IDS[k:k + 5]:
                others.append(DomainLock(ids=[d]))
        except NoFreeDomainError:
            pass
        for lock in others[2:]:
            lock.release()
        if len(others) == 5:
            others = others[:2]
            break
        for lock in others[:2]:
            lock.release()
        others = []
    assert others, 'no five free domain ids in a row'
    try:
        monkeypatch.setattr(ros_harness, '_next_start', k)
        first = ros_harness.domain_lock()
        first.release()
        second = ros_harness.domain_lock()
        second.release()
        assert first.domain == DOMAIN_IDS[k + 2] and second.domain != first.domain
    finally:
        for lock in others:
            lock.release()


def body_partial_estimate(plan_file):
    """The controller on config/uav_climb_np3.yaml (m, Tmax, CD0) with a plan of three
    parameters, fed the drag estimator's estimates, which carry CD0 alone."""
    from pathlib import Path

    import numpy as np
    from test_tracking import _plan_np3

    from robust_traj_ros.core.ocp.plan import Plan
    from robust_traj_ros.ros.conversions import estimate_to_joint_state, plan_to_trajectory
    config = Path(__file__).resolve().parents[1] / 'config' / 'uav_climb_np3.yaml'
    _, plan = _plan_np3(Plan.load(plan_file), np.random.default_rng(0))
    rig = Rig()
    node = rig.start_controller(rate_hz=50, mode='predicted', config_file=str(config),
                                estimate_timeout_s=30.0)
    rig.pub_ref.publish(plan_to_trajectory(plan, T0))
    rig.wait_for(lambda: node.references > 0, 5.0)
    rig.t = T0
    rig.pub_est.publish(estimate_to_joint_state(T0, [0.018], [1e-8], ['CD0']))
    rig.wait_for(lambda: node._estimate is not None, 3.0)
    rig.advance(0.2)
    out = {'p_used': node._last_output.p_used.tolist(), 'p0': plan.p0.tolist(),
           'mode': node._last_output.mode_string, 'invalid': node.invalid['estimate']}
    rig.close()
    return out


def test_an_estimate_of_some_parameters_holds_the_others_at_p0(plan_file):
    """np = 3 and an estimate of CD0 alone (what the drag estimator publishes): CD0 from the
    estimate, m and Tmax at p0, in (13); the message is not refused. (It was refused as
    invalid at every tick, and the controller flew on p0 for all three.)"""
    r = run_ros('test_controller_node:body_partial_estimate', {'plan_file': plan_file},
                timeout=TIMEOUT)
    assert r['invalid'] == 0
    assert r['p_used'] == r['p0'][:2] + [0.018]
    assert r['mode'] == 'predicted: update (13) with the parameter estimate'


def test_refusals_of_two_kinds_are_both_logged():
    r = run_ros('test_controller_node:body_refusals_logged_per_kind', timeout=TIMEOUT)
    assert r['invalid'] == {'reference': 0, 'state': 2, 'estimate': 1}
    log = r.stderr_tail
    assert 'invalid state message #1 ignored: NaN in x' in log, r
    assert 'invalid estimate message #1 ignored: stale' in log, r
    assert 'invalid state message #2' not in log, r          # the same kind: throttled
    assert 'state stamped 1 s in the future' in log, r
    assert 'controls rejected: NaN (rejected_invalid_controls: 1 so far)' in log, r
    assert 'state stamped 2 s in the future' not in log, r


def test_keyed_throttle_allows_each_key_once_per_period():
    from robust_traj_ros.ros.throttle import KeyedThrottle
    now = [0.0]
    th = KeyedThrottle(2.0, clock=lambda: now[0])
    assert th.allow('a') and th.allow('b') and not th.allow('a')
    now[0] = 1.9
    assert not th.allow('a') and not th.allow('b') and th.allow('c')
    assert th.allow('a', period_s=1.0)           # a shorter period for this message
    now[0] = 2.0
    assert th.allow('b') and not th.allow('a')   # 'a' logged again at 1.9
    now[0] = 3.9
    assert th.allow('a')



def body_reactivation(plan_file):
    """Predicted law on the estimate p_lb; deactivated for 0.1 s while the estimate moves
    to p_ub (a step of (13) far beyond a tick's rate limit), activated again."""
    from robust_traj_ros.core.ocp.plan import Plan
    from robust_traj_ros.ros.conversions import estimate_to_joint_state, plan_to_trajectory
    rig = Rig()
    plan = Plan.load(plan_file)
    node = rig.start_controller(rate_hz=50, mode='predicted', estimate_timeout_s=30.0)
    rig.pub_ref.publish(plan_to_trajectory(plan, T0))
    rig.wait_for(lambda: node.references > 0, 5.0)
    rig.t = T0 + 2.0
    rig.pub_est.publish(estimate_to_joint_state(rig.t, plan.p_lb, [1e-8], ['CD0']))
    rig.wait_for(lambda: node._estimate is not None, 3.0)
    rig.advance(0.2)
    before = node._last_output
    node.trigger_deactivate()
    rig.pub_est.publish(estimate_to_joint_state(rig.t, plan.p_ub, [1e-8], ['CD0']))
    rig.wait_for(lambda: node._estimate[0] == plan.p_ub[0], 3.0)
    rig.advance(0.1)
    n_modes = len(rig.modes)
    node.trigger_activate()
    ticks = node.ticks
    rig.advance(0.02)
    rig.wait_for(lambda: len(rig.modes) > n_modes, 3.0)
    after = node._last_output
    out = {'first_tick': node.ticks == ticks + 1, 't': [before.t, after.t],
           'u': [before.u.tolist(), after.u.tolist()], 'u_law': after.u_law.tolist(),
           'modes': [m for _, m in rig.modes[n_modes - 1:]]}
    rig.close()
    return out


def body_inactive_diagnostics():
    """Configured but not activated for 2.5 s of simulated time, then activated."""
    rig = Rig()
    node = rig.start_controller(autostart=False)
    node.trigger_configure()
    rig.node = None                      # (advance waits for ticks; an inactive node has none)
    rig.advance(2.5)
    inactive = [d for d in rig.diags if d.get('mode') == 'inactive']
    rig.node = node
    node.trigger_activate()
    rig.advance(0.1)
    n = len(rig.diags)
    rig.advance(2.0)
    out = {'inactive': inactive, 'controls_inactive': 0, 'after': rig.diags[n:]}
    rig.close()
    return out


def test_an_inactive_controller_says_so_once_a_second():
    """Configured and inactive, the controller publishes its status once a second (WARN,
    mode inactive), as the bridge does, and stops once active (its ticks publish then):
    before, an inactive controller published nothing, and a monitor kept its last status."""
    r = run_ros('test_controller_node:body_inactive_diagnostics', timeout=TIMEOUT)
    assert 2 <= len(r['inactive']) <= 3, r
    assert all(d['_level'] == 1 and d['ticks'] == '0' for d in r['inactive']), r
    assert r['after'] and not any(d.get('mode') == 'inactive' for d in r['after']), r


def test_the_first_command_after_a_reactivation_is_rate_limited(plan_file):
    """The vehicle holds the last command through a deactivation: the first command after
    the activation is rate-limited against it for the time between the two (the rate
    limiter was reset, so the command jumped by what the law asked for), and the mode
    topic, which said inactive, says the mode again."""
    import numpy as np
    m = problem().model
    r = run_ros('test_controller_node:body_reactivation', {'plan_file': plan_file},
                timeout=TIMEOUT)
    assert r['first_tick'], r
    (t0, t1), (u0, u1) = r['t'], r['u']
    du, dt = np.subtract(u1, u0), t1 - t0
    assert 0.1 <= dt <= 0.15, r
    assert np.any(np.abs(np.subtract(r['u_law'], u0)) > m.rate_ub * dt), r   # a real step
    assert np.all(du <= m.rate_ub * dt + 1e-12) and np.all(du >= m.rate_lb * dt - 1e-12), r
    assert r['modes'][0].startswith('inactive') and r['modes'][-1].startswith('predicted'), r
