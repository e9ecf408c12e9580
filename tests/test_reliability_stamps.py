"""One future-stamped message must not poison a node for the rest of the run.

For every topic that a node orders by stamp -- the controller's estimate, the drag
estimator's states and its controls -- a message stamped far in the future (now + 1e6 s)
is refused, and the valid messages after it are used as if it had never come:

* ROS-free, on the core objects: :class:`TrackingController` (its reason text says it
  keeps the last valid estimate, and it does), :class:`DragEstimator` (``update(now=...)``;
  a time base already in the future is dropped);
* through the nodes (``tests/ros_harness.py``, one subprocess per run): the controller
  node with a future estimate, the drag estimator node with a future state and with a
  future control, each compared with the same run without the bad message.
"""

import math

import numpy as np
import pytest
from plan_cache import get_plan, problem
from ros_harness import run_ros

from robust_traj_ros.core.control.tracking import FUTURE_TOLERANCE_S, TrackingController
from robust_traj_ros.core.estimation.drag_estimator import DragEstimator, estimator_config

FAR = 1e6
T0 = 1.0


# ------------------------------------------------------------------- ROS-free: controller
def test_controller_refuses_a_future_estimate_and_keeps_using_the_valid_ones():
    plan = get_plan(3)
    m = problem().model
    c = TrackingController(m, mode='predicted')
    c.set_reference(plan, T0)
    valid = [0.0121, 0.0133, 0.0144, 0.0168, 0.0181]
    used, reasons = [], []
    t = T0
    for k, p in enumerate(valid):
        t += 0.02
        out = c.step(t, estimate=[p], estimate_stamp=t)
        used.append(float(out.p_used[0]))
        t += 0.02
        if k == 1:         # an estimate stamped now + 1e6 s, between two valid ones
            out = c.step(t, estimate=[0.019], estimate_stamp=t + FAR)
            used.append(float(out.p_used[0]))
            reasons.append(out.reasons)
    # each valid estimate is used from its tick on; the future one never
    assert used == [valid[0], valid[1], valid[1], valid[2], valid[3], valid[4]]
    text = ' '.join(reasons[0])
    assert f'estimate stamped in the future (more than {FUTURE_TOLERANCE_S:g} s ahead): ' \
           'keeping the last valid one' in text
    assert c.last_estimate.tolist() == [valid[-1]]


def test_controller_without_any_valid_estimate_uses_p0_for_a_future_one():
    plan = get_plan(3)
    c = TrackingController(problem().model, mode='predicted')
    c.set_reference(plan, T0)
    out = c.step(T0 + 0.02, estimate=[0.019], estimate_stamp=T0 + FAR)
    assert out.p_used.tolist() == plan.p0.tolist()
    assert any('stamped in the future' in r and r.endswith('using p0') for r in out.reasons)
    # within the tolerance (a clock a little behind the sender's): accepted
    out = c.step(T0 + 0.04, estimate=[0.019], estimate_stamp=T0 + 0.04 + 0.1)
    assert out.p_used.tolist() == [0.019]


def test_controller_accepts_estimates_again_after_a_clock_reset():
    plan = get_plan(3)
    c = TrackingController(problem().model, mode='predicted')
    c.set_reference(plan, T0)
    c.step(T0 + 5.0, estimate=[0.017], estimate_stamp=T0 + 5.0)
    # the clock starts again from T0 (a new run on the same controller, without reset())
    out = c.step(T0 + 0.02, estimate=[0.012], estimate_stamp=T0 + 0.02)
    assert out.p_used.tolist() == [0.012]


# --------------------------------------------------------------- ROS-free: the estimator
def _climb(n=300, dt=0.02):
    """Samples (t, h, V, C_L, delta_T) of a plausible climb: the plan's nominal
    trajectory and controls at p0."""
    plan = get_plan(3)
    m = problem().model
    ts = np.arange(n) * dt
    tau = np.minimum(ts, plan.tf)
    x, u = plan.state(tau), plan.control(tau)
    ih, iV = m.state_names.index('h'), m.state_names.index('V')
    iC, iT = m.control_names.index('C_L'), m.control_names.index('delta_T')
    return [(float(t), float(xx[ih]), float(xx[iV]), float(uu[iC]), float(uu[iT]))
            for t, xx, uu in zip(ts, x, u)]


def _estimator():
    return DragEstimator(estimator_config(problem().model))


def test_estimator_refuses_a_future_sample_and_learns_on():
    samples = _climb()
    clean, poisoned = _estimator(), _estimator()
    for k, (t, h, V, CL, dT) in enumerate(samples):
        clean.update(t, h, V, CL, dT, now=t)
        if k == 100:
            r = poisoned.update(t + FAR, h, V, CL, dT, now=t)
            assert r.reason.startswith('rejected: time') and not r.learned
        poisoned.update(t, h, V, CL, dT, now=t)
    assert poisoned.stats['rejected_future'] == 1
    assert poisoned.stats['rejected_out_of_order'] == 0
    assert poisoned.stats['updates'] == clean.stats['updates'] > 0
    assert poisoned.cd0 == clean.cd0 and poisoned.variance == clean.variance


def test_estimator_drops_a_time_base_in_the_future():
    samples = _climb()
    est = _estimator()
    t, h, V, CL, dT = samples[0]
    est.update(t + FAR, h, V, CL, dT)          # without a clock: it becomes the time base
    for t, h, V, CL, dT in samples[1:]:
        est.update(t, h, V, CL, dT, now=t)     # with the clock: the base is dropped, once
    assert est.stats['time_base_resets'] == 1
    assert est.stats['rejected_out_of_order'] == 0 and est.stats['updates'] > 0
    lo, hi = problem().model.p_lb[0], problem().model.p_ub[0]
    assert lo <= est.cd0 <= hi


# ------------------------------------------------------------------ through the nodes
def body_estimator(poison: str):
    """The drag estimator node on sim time, fed the nominal climb at 50 Hz (state and
    control of each instant), with one message of kind ``poison`` ('state', 'controls' or
    '') stamped now + 1e6 s at t = 2 s; 'before_epoch': a state and a control stamped -5 s
    first (header.stamp.sec = -5); 'zero_stamps': every message stamped 0 (unset);
    'state_loss': no states from t = 1 s to 8 s, the controls go on. Returns what it
    published, its counters and the most controls it kept at once."""
    import time

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from robust_traj_ros.nodes.drag_estimator import DragEstimatorNode
    from robust_traj_ros.ros import topics as tp
    from robust_traj_ros.ros.conversions import (
        controls_to_joint_state,
        state_to_odometry,
        to_time_msg,
    )
    plan = get_plan(3)
    rclpy.init()
    ex = SingleThreadedExecutor()
    drv = rclpy.create_node('driver')
    node = DragEstimatorNode(parameter_overrides=[Parameter('use_sim_time', value=True)])
    ex.add_node(drv)
    ex.add_node(node)
    pub_clock = drv.create_publisher(Clock, tp.CLOCK_TOPIC, tp.CLOCK_QOS)
    pub_state = drv.create_publisher(Odometry, tp.STATE_TOPIC, tp.STATE_QOS)
    pub_ctl = drv.create_publisher(JointState, tp.CONTROLS_TOPIC, tp.CONTROLS_QOS)
    got = []
    drv.create_subscription(JointState, tp.ESTIMATE_TOPIC,
                            lambda m: got.append((m.header.stamp.sec + m.header.stamp.nanosec
                                                  * 1e-9, m.position[0])), tp.ESTIMATE_QOS)
    end = time.monotonic() + 5
    while time.monotonic() < end and not (drv.count_subscribers(tp.STATE_TOPIC) and
                                           drv.count_publishers(tp.ESTIMATE_TOPIC)):
        ex.spin_once(timeout_sec=0.01)
    names = plan.control_names
    kept = 0
    for k in range(int(round(plan.tf / 0.02))):
        t = T0 + 0.02 * k
        pub_clock.publish(Clock(clock=to_time_msg(t)))
        for _ in range(3):
            ex.spin_once(timeout_sec=0.002)
        n = len(got)
        if k == 50 and poison == 'state':
            pub_state.publish(state_to_odometry(t + FAR, plan.state(0.02 * k)))
        if k == 50 and poison == 'controls':
            pub_ctl.publish(controls_to_joint_state(t + FAR, plan.control(0.02 * k), names))
        if k == 0 and poison == 'before_epoch':
            old_ctl = controls_to_joint_state(t, plan.control(0.0), names)
            old_state = state_to_odometry(t, plan.state(0.0))
            old_ctl.header.stamp.sec = old_state.header.stamp.sec = -5
            pub_ctl.publish(old_ctl)
            pub_state.publish(old_state)
        stamp = 0.0 if poison == 'zero_stamps' else t      # 0: unset, the receipt time
        pub_ctl.publish(controls_to_joint_state(stamp, plan.control(0.02 * k), names))
        lost = poison == 'state_loss' and 50 <= k < 400
        if not lost:
            pub_state.publish(state_to_odometry(stamp, plan.state(0.02 * k)))
        w = time.monotonic() + 2.0
        while k > 0 and len(got) <= n and time.monotonic() < w and not lost:
            ex.spin_once(timeout_sec=0.01)
        if lost:
            for _ in range(3):
                ex.spin_once(timeout_sec=0.002)
        kept = max(kept, len(node._controls))
    for _ in range(10):
        ex.spin_once(timeout_sec=0.01)
    out = {'estimates': got, 'counters': dict(node.counters),
           'stats': dict(node.estimator.stats), 'controls_kept': kept}
    from std_srvs.srv import Trigger
    reason = node.last_result.reason if node.last_result else None
    n, variance = len(got), node.history[-1][2]
    node._on_reset(Trigger.Request(), Trigger.Response())       # ~/reset
    out['last_reason'] = (reason, node.last_result.reason if node.last_result else None)
    for _ in range(20):
        ex.spin_once(timeout_sec=0.01)
    cfg = node.estimator.config
    out['after_reset'] = {'received': len(got) - n, 'published': list(node.history[-1][1:]),
                          'prior': [cfg.cd0_initial, cfg.cd0_sigma0 ** 2],
                          'variance_before': variance}
    node.destroy_node()
    drv.destroy_node()
    rclpy.try_shutdown()
    return out


@pytest.fixture(scope='module')
def estimator_clean():
    return run_ros('test_reliability_stamps:body_estimator', {'poison': ''}, timeout=90)


@pytest.mark.ros
@pytest.mark.parametrize('poison', ['state', 'controls'])
def test_estimator_node_refuses_a_future_message(poison, estimator_clean):
    r = run_ros('test_reliability_stamps:body_estimator', {'poison': poison}, timeout=90)
    clean = estimator_clean['estimates']
    assert len(clean) > 400
    kind = 'rejected_future_state' if poison == 'state' else 'rejected_future_controls'
    assert r['counters'].get(kind) == 1
    assert not any(k.startswith('rejected_out_of_order') for k in r['counters'])
    # it keeps publishing, and publishes what it would have without the bad message
    assert r['estimates'] == clean
    lo, hi = problem().model.p_lb[0], problem().model.p_ub[0]
    assert all(lo <= e <= hi for _, e in r['estimates'])


def body_controller():
    """The controller node on sim time with the case-3 plan; estimates 0.0121, then one
    stamped now + 1e6 s (value 0.019), then 0.0144: the p it flies on after each."""
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.ros import topics as tp
    from robust_traj_ros.ros.conversions import (
        estimate_to_joint_state,
        plan_to_trajectory,
        to_time_msg,
    )
    plan = get_plan(3)
    rclpy.init()
    ex = SingleThreadedExecutor()
    drv = rclpy.create_node('driver')
    node = ControllerNode(parameter_overrides=[Parameter('use_sim_time', value=True),
                                               Parameter('mode', value='predicted'),
                                               Parameter('autostart', value=True)])
    ex.add_node(drv)
    ex.add_node(node)
    pub_clock = drv.create_publisher(Clock, tp.CLOCK_TOPIC, tp.CLOCK_QOS)
    pub_ref = drv.create_publisher(JointTrajectory, tp.REFERENCE_TOPIC, tp.REFERENCE_QOS)
    pub_est = drv.create_publisher(JointState, tp.ESTIMATE_TOPIC, tp.ESTIMATE_QOS)
    pub_ref.publish(plan_to_trajectory(plan, T0))
    end = time.monotonic() + 5
    while time.monotonic() < end and node.references == 0:
        ex.spin_once(timeout_sec=0.01)
    used, modes = [], []
    t = T0
    for value, ahead in ((0.0121, 0.0), (0.019, FAR), (0.0144, 0.0)):
        for _ in range(5):                       # five ticks with this latest estimate
            t = round(t + 0.02, 9)
            if _ == 0:
                pub_est.publish(estimate_to_joint_state(t + ahead, [value], [1e-8], ['CD0']))
                w = time.monotonic() + 2
                while time.monotonic() < w and not (
                        node._estimate is not None and float(node._estimate[0]) == value):
                    ex.spin_once(timeout_sec=0.01)
            ticks = node.ticks
            pub_clock.publish(Clock(clock=to_time_msg(t)))
            w = time.monotonic() + 2
            while time.monotonic() < w and node.ticks == ticks:
                ex.spin_once(timeout_sec=0.01)
        out = node._last_output
        used.append(float(out.p_used[0]))
        modes.append(out.mode_string)
    node.destroy_node()
    drv.destroy_node()
    rclpy.try_shutdown()
    return {'used': used, 'modes': modes}


@pytest.mark.ros
def test_controller_node_refuses_a_future_estimate():
    r = run_ros('test_reliability_stamps:body_controller', timeout=60)
    assert r['used'] == [0.0121, 0.0121, 0.0144]
    assert 'estimate stamped in the future' in r['modes'][1]
    assert 'keeping the last valid one' in r['modes'][1]
    assert 'future' not in r['modes'][2]
    assert not math.isnan(r['used'][2])


@pytest.mark.ros
def test_estimator_node_refuses_stamps_before_the_epoch(estimator_clean):
    """A state and a control stamped -5 s as the first messages: refused and counted, and
    the run is the one without them. (Taken, the state was paired with the control and its
    estimate published stamped -5 s, which a ROS time cannot be: MessageError out of the
    callback, and the node's process ended.)"""
    r = run_ros('test_reliability_stamps:body_estimator', {'poison': 'before_epoch'},
                timeout=90)
    assert r['counters'].get('rejected_before_epoch_state') == 1
    assert r['counters'].get('rejected_before_epoch_controls') == 1
    assert r['estimates'] == estimator_clean['estimates']


@pytest.mark.ros
def test_estimator_node_takes_unset_stamps_as_the_receipt_time(estimator_clean):
    """Messages stamped 0 are taken at the node's clock when they arrive, as the controller
    takes them, and the filter learns from them as from stamped ones. (Taken raw, every
    message after the first was refused as out of order and the filter never learned.)
    Two messages received at one clock reading get one stamp, and the second is refused:
    at most the first instant's, whose messages may arrive after the next clock."""
    r = run_ros('test_reliability_stamps:body_estimator', {'poison': 'zero_stamps'}, timeout=90)
    clean = estimator_clean
    refused = sum(v for k, v in r['counters'].items() if k.startswith('rejected'))
    assert refused <= 2, r['counters']
    assert r['stats']['updates'] == clean['stats']['updates'] > 0
    assert len(r['estimates']) >= len(clean['estimates']) - 1
    lo, hi = problem().model.p_lb[0], problem().model.p_ub[0]
    assert all(lo <= e <= hi for _, e in r['estimates'])
    assert abs(r['estimates'][-1][1] - clean['estimates'][-1][1]) < 0.1 * (hi - lo)


@pytest.mark.ros
def test_estimator_node_reset_forgets_the_last_sample_reason(estimator_clean):
    """After ~/reset the diagnostics' last_reason is that of a sample after the reset
    ('none' until one comes), not the reason of a sample the reset discarded."""
    before, after = estimator_clean['last_reason']
    assert before is not None and after is None
    # and the latched estimate is the prior at once, not the one the reset discarded
    r = estimator_clean['after_reset']
    assert r['received'] == 1 and r['published'] == pytest.approx(r['prior'], rel=1e-12)
    assert r['variance_before'] < 0.5 * r['prior'][1]


@pytest.mark.ros
def test_estimator_node_keeps_a_bounded_control_history_during_a_state_loss(estimator_clean):
    """7 s of controls without a state at 50 Hz: the node keeps the controls of the last
    CONTROL_HISTORY_S (5 s) and the one in effect at its start, not all 350, and learns
    again when the states come back."""
    from robust_traj_ros.nodes.drag_estimator import CONTROL_HISTORY_S
    r = run_ros('test_reliability_stamps:body_estimator', {'poison': 'state_loss'}, timeout=90)
    assert estimator_clean['controls_kept'] <= 3
    assert r['controls_kept'] <= CONTROL_HISTORY_S / 0.02 + 2 < 350
    assert r['stats']['updates'] > 0 and not any(k.startswith('rejected') for k in r['counters'])
    before = [t for t, _ in r['estimates'] if t < T0 + 1.0]
    after = [t for t, _ in r['estimates'] if t > T0 + 8.0]
    assert before and after
