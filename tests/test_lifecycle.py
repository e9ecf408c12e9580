"""The managed (lifecycle) nodes, the control tick while a large plan arrives, and the end of a
node process on SIGINT / SIGTERM.

* controller: unconfigured -> configure (subscribes, gets the latched plan, commands
  nothing) -> activate (commands) -> deactivate (stops) -> activate -> deactivate ->
  cleanup; the same transitions through the ``change_state`` service that
  ``ros2 lifecycle set`` calls; a configure that fails (the problem file no longer loads)
  leaves the node unconfigured with the reason, and succeeds once the file is fixed;
* mavlink_bridge against a fake vehicle: unconfigured (no socket), configured (telemetry
  relayed, no setpoint), active (setpoints), deactivated (none), a pilot's mode change
  (the bridge deactivates itself), activate engages again; a configure without its signing
  key fails;
* a transition callback that raises (ERROR, on_error): either managed node is unconfigured
  with nothing left of its configure (no subscription, publisher, timer, link), the reason
  kept, and configures and activates again;
* a 20 000-point reference arriving while the controller ticks at 50 Hz (wall clock): the
  worst gap between ticks stays far below the conversion time of that plan;
* SIGINT and SIGTERM to every node executable: exit within 1 s with 130 / 143, no traceback;
  a teardown that hangs is cut short after ``runner.TEARDOWN_S`` with the same status, a
  line saying so and every thread's stack (or, stuck holding the GIL, by faulthandler);
  the planner destroyed in the middle of a solve stops the solve instead of waiting for it,
  and a solve parameter changed during a solve stops it and solves anew;
* the planner on simulated time before the first /clock: nothing stamped 0.

Every ROS body runs in its own subprocess (tests/ros_harness.py).
"""

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from plan_cache import get_plan
from ros_harness import REPO_DIR, domain_lock, free_port, run_ros

pytestmark = pytest.mark.ros
pytest.importorskip('rclpy')

TIMEOUT = 120.0


def _state(node) -> str:
    return node._state_machine.current_state[1]


class _Spin:
    def __init__(self, *nodes):
        from rclpy.executors import SingleThreadedExecutor
        self.ex = SingleThreadedExecutor()
        for n in nodes:
            self.ex.add_node(n)

    def until(self, pred, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.01)
        return pred()


# ================================================================= controller
def body_controller(plan_file, config_file):
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.lifecycle import TransitionCallbackReturn as R
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.core.ocp.plan import Plan
    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.ros import conversions, topics as tp

    rclpy.init()
    drv = rclpy.create_node('driver')
    pub_ref = drv.create_publisher(JointTrajectory, tp.REFERENCE_TOPIC, tp.REFERENCE_QOS)
    pub_clock = drv.create_publisher(Clock, tp.CLOCK_TOPIC, tp.CLOCK_QOS)
    controls, modes = [], []
    drv.create_subscription(JointState, tp.CONTROLS_TOPIC, controls.append, tp.CONTROLS_QOS)
    drv.create_subscription(String, tp.CONTROLLER_MODE_TOPIC, lambda m: modes.append(m.data),
                            tp.CONTROLLER_MODE_QOS)
    pub_ref.publish(conversions.plan_to_trajectory(Plan.load(plan_file), 1.0))
    node = ControllerNode(parameter_overrides=[Parameter('use_sim_time', value=True),
                                               Parameter('config_file', value=config_file)])
    sp = _Spin(drv, node)
    t = [1.0]

    def run(seconds):
        """Advance the sim clock 20 ms a step for ``seconds``; return the controls sent."""
        n0 = len(controls)
        for _ in range(int(round(seconds / 0.02))):
            t[0] = round(t[0] + 0.02, 9)
            pub_clock.publish(Clock(clock=conversions.to_time_msg(t[0])))
            sp.until(lambda: False, 0.03)
        return len(controls) - n0

    out = {'constructed': _state(node),
           'subscribers_unconfigured': pub_ref.get_subscription_count()}
    run(0.2)
    out['controls_unconfigured'] = len(controls)
    out['configure'] = node.trigger_configure() == R.SUCCESS
    out['configured'] = _state(node)
    sp.until(lambda: node.references > 0, 10.0)
    out['references_when_inactive'] = node.references
    out['controls_inactive'] = run(0.3)
    out['activate'] = node.trigger_activate() == R.SUCCESS
    out['controls_active'] = run(0.5)
    out['deactivate'] = node.trigger_deactivate() == R.SUCCESS
    sp.until(lambda: modes and modes[-1].startswith('inactive'), 3.0)
    out['mode_inactive'] = modes[-1] if modes else None
    out['controls_after_deactivate'] = run(0.3)
    # the transitions ros2 lifecycle asks for, through the node's services
    cli = drv.create_client(ChangeState, '/controller/change_state')
    get = drv.create_client(GetState, '/controller/get_state')
    cli.wait_for_service(timeout_sec=5.0)

    def change(tid):
        fut = cli.call_async(ChangeState.Request(transition=Transition(id=tid)))
        sp.until(fut.done, 5.0)
        return bool(fut.done() and fut.result().success)

    out['service_activate'] = change(Transition.TRANSITION_ACTIVATE)
    out['controls_reactivated'] = run(0.3)
    fut = get.call_async(GetState.Request())
    sp.until(fut.done, 5.0)
    out['service_state'] = fut.result().current_state.label if fut.done() else None
    out['service_deactivate'] = change(Transition.TRANSITION_DEACTIVATE)
    out['cleanup'] = node.trigger_cleanup() == R.SUCCESS
    out['cleaned'] = _state(node)
    sp.until(lambda: pub_ref.get_subscription_count() == 0, 3.0)
    out['subscribers_after_cleanup'] = pub_ref.get_subscription_count()
    # a configure that fails: the problem file no longer loads
    good = open(config_file).read()
    with open(config_file, 'w') as fh:
        fh.write('constants: [not, a, mapping\n')
    out['configure_broken'] = str(node.trigger_configure())
    out['after_failure'] = _state(node)
    out['failure_reason'] = node.configure_error
    with open(config_file, 'w') as fh:
        fh.write(good)
    out['configure_fixed'] = node.trigger_configure() == R.SUCCESS
    out['fixed'] = _state(node)
    out['shutdown'] = node.trigger_shutdown() == R.SUCCESS
    out['final'] = _state(node)
    node.destroy_node()
    drv.destroy_node()
    rclpy.try_shutdown()
    return out


@pytest.fixture(scope='module')
def plan_file(tmp_path_factory):
    path = tmp_path_factory.mktemp('plans') / 'case3.npz'
    get_plan(3).save(path)
    return str(path)


def test_controller_transitions_and_a_failing_configure(plan_file, tmp_path):
    cfg = tmp_path / 'problem.yaml'
    cfg.write_text((REPO_DIR / 'config' / 'uav_climb.yaml').read_text())
    r = run_ros('test_lifecycle:body_controller', {'plan_file': plan_file,
                                                   'config_file': str(cfg)}, timeout=TIMEOUT)
    assert r['constructed'] == 'unconfigured' and r['subscribers_unconfigured'] == 0
    assert r['controls_unconfigured'] == 0
    assert r['configure'] and r['configured'] == 'inactive'
    assert r['references_when_inactive'] == 1          # the latched plan, while inactive
    assert r['controls_inactive'] == 0                 # configured: commands nothing
    assert r['activate'] and r['controls_active'] >= 15
    assert r['deactivate'] and r['controls_after_deactivate'] == 0
    assert r['mode_inactive'].startswith('inactive: not commanding')
    assert r['service_activate'] and r['controls_reactivated'] >= 8
    assert r['service_state'] == 'active' and r['service_deactivate']
    assert r['cleanup'] and r['cleaned'] == 'unconfigured'
    assert r['subscribers_after_cleanup'] == 0
    assert r['configure_broken'].endswith('FAILURE') and r['after_failure'] == 'unconfigured'
    assert 'configure failed' in r['failure_reason'] and 'problem.yaml' in r['failure_reason']
    assert r['configure_fixed'] and r['fixed'] == 'inactive'
    assert r['shutdown'] and r['final'] == 'finalized'


# ==================================================================== bridge
def body_bridge(port, key_file):
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.lifecycle import TransitionCallbackReturn as R
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from robust_traj_ros.mavlink.link import MavlinkLink, mavlink
    from robust_traj_ros.mavlink.offboard import custom_mode_for
    from robust_traj_ros.nodes.mavlink_bridge import MavlinkBridgeNode
    from robust_traj_ros.ros import conversions, topics as tp

    ml = mavlink()
    rclpy.init()
    obs = rclpy.create_node('observer')
    states, links = [], []
    obs.create_subscription(Odometry, tp.STATE_TOPIC, states.append, tp.STATE_QOS)
    obs.create_subscription(String, '/mavlink_bridge/link_state', lambda m: links.append(m.data),
                            tp.LINK_STATE_QOS)
    from sensor_msgs.msg import JointState
    pub_u = obs.create_publisher(JointState, tp.CONTROLS_TOPIC, tp.CONTROLS_QOS)
    bridge = MavlinkBridgeNode(parameter_overrides=[
        Parameter('connection', value=f'udpin:127.0.0.1:{port}')])
    sp = _Spin(obs, bridge)
    out = {'constructed': _state(bridge)}
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(('127.0.0.1', port))
        out['port_free_unconfigured'] = True
    except OSError:
        out['port_free_unconfigured'] = False
    s.close()
    out['configure'] = bridge.trigger_configure() == R.SUCCESS
    veh = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    got, stop = [], threading.Event()
    mode = {'name': 'OFFBOARD'}

    def vehicle():
        k = 0
        while not stop.is_set():
            tb = 20 * k
            if k % 10 == 0:
                veh.send(veh.mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_PX4,
                                                  129, custom_mode_for('px4', mode['name']), 4))
            veh.send(veh.mav.attitude_encode(tb, 0.0, 0.03, 0.0, 0, 0, 0))
            veh.send(veh.mav.local_position_ned_encode(tb, 0.34 * k, 0.0, -30.0, 17.0, 0.0, 0.0))
            got.extend(m for m in veh.poll(0.0) if m.get_type() == 'SET_ATTITUDE_TARGET')
            k += 1
            time.sleep(0.02)

    th = threading.Thread(target=vehicle, daemon=True)
    th.start()

    def feed(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pub_u.publish(conversions.controls_to_joint_state(
                obs.get_clock().now().nanoseconds * 1e-9, [0.475, 0.0, 0.04],
                ['C_L', 'mu', 'delta_T']))
            sp.until(lambda: False, 0.02)

    feed(1.5)
    out['states_inactive'] = len(states)
    out['setpoints_inactive'] = len(got)
    out['link_inactive'] = links[-1] if links else None
    out['activate'] = bridge.trigger_activate() == R.SUCCESS
    feed(1.5)
    out['setpoints_active'] = len(got)
    out['link_active'] = links[-1] if links else None
    out['deactivate'] = bridge.trigger_deactivate() == R.SUCCESS
    feed(0.3)
    n = len(got)
    feed(1.0)
    out['setpoints_after_deactivate'] = len(got) - n
    out['reactivate'] = bridge.trigger_activate() == R.SUCCESS
    feed(1.0)
    out['reactivated_state'] = _state(bridge)
    mode['name'] = 'POSCTL'                        # a pilot takes over
    sp.until(lambda: _state(bridge) == 'inactive', 5.0)
    feed(0.3)
    out['after_yield'] = _state(bridge)
    out['link_after_yield'] = links[-1] if links else None
    n = len(got)
    feed(1.0)
    out['setpoints_after_yield'] = len(got) - n
    mode['name'] = 'OFFBOARD'
    out['engage_again'] = bridge.trigger_activate() == R.SUCCESS
    feed(1.5)
    out['setpoints_engaged_again'] = len(got) - n
    out['cleanup'] = bridge.trigger_deactivate() == R.SUCCESS and \
        bridge.trigger_cleanup() == R.SUCCESS
    out['cleaned'] = _state(bridge)
    stop.set()
    th.join(2)
    bridge.destroy_node()
    # a configure that fails: the signing key file is missing
    b2 = MavlinkBridgeNode(parameter_overrides=[
        Parameter('connection', value=f'udpin:127.0.0.1:{port}'),
        Parameter('signing_key_file', value=key_file)])
    out['configure_no_key'] = str(b2.trigger_configure())
    out['no_key_state'] = _state(b2)
    out['no_key_reason'] = b2.configure_error
    b2.destroy_node()
    obs.destroy_node()
    rclpy.try_shutdown()
    return out


def test_bridge_transitions_yield_and_a_failing_configure(tmp_path):
    pytest.importorskip('pymavlink')
    r = run_ros('test_lifecycle:body_bridge', {'port': free_port(),
                                               'key_file': str(tmp_path / 'missing.key')},
                timeout=TIMEOUT)
    assert r['constructed'] == 'unconfigured' and r['port_free_unconfigured']
    assert r['configure'] and r['states_inactive'] > 20       # telemetry relayed
    assert r['setpoints_inactive'] == 0                        # nothing commanded
    assert r['link_inactive'].startswith('inactive: not commanding')
    assert r['activate'] and r['setpoints_active'] > 20
    assert r['link_active'].startswith('active')
    assert r['deactivate'] and r['setpoints_after_deactivate'] == 0
    assert r['reactivate'] and r['reactivated_state'] == 'active'
    # the pilot's mode change: the bridge deactivates itself, activate engages again
    assert r['after_yield'] == 'inactive' and 'yielded' in r['link_after_yield'], r
    assert r['setpoints_after_yield'] == 0
    assert r['engage_again'] and r['setpoints_engaged_again'] > 15
    assert r['cleanup'] and r['cleaned'] == 'unconfigured'
    assert r['configure_no_key'].endswith('FAILURE') and r['no_key_state'] == 'unconfigured'
    assert 'missing.key' in r['no_key_reason']


# ============================================ a transition callback that raises
def body_transition_raises(port):
    import socket

    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn as R
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.nodes.mavlink_bridge import MavlinkBridgeNode

    def entities(node):
        return (len(list(node.subscriptions)), len(list(node.publishers)),
                len(list(node.timers)))

    def port_free():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(('127.0.0.1', port))
            return True
        except OSError:
            return False
        finally:
            s.close()

    def fail(*args, **kwargs):
        raise OSError('link down')

    rclpy.init()
    out = {}
    ctl = ControllerNode()
    out['c_unconfigured'] = entities(ctl)
    out['c_configure'] = ctl.trigger_configure() == R.SUCCESS
    out['c_configured'] = entities(ctl)
    ctl.create_timer = fail                        # the activation's timer cannot be made
    out['c_activate'] = str(ctl.trigger_activate())
    del ctl.create_timer
    out['c_after_error'] = _state(ctl)
    out['c_after_error_entities'] = entities(ctl)
    out['c_reason'] = ctl.configure_error
    out['c_reconfigure'] = ctl.trigger_configure() == R.SUCCESS
    out['c_reconfigured'] = entities(ctl)
    out['c_reactivate'] = ctl.trigger_activate() == R.SUCCESS and _state(ctl) == 'active'
    ctl.destroy_node()

    br = MavlinkBridgeNode(parameter_overrides=[
        Parameter('connection', value=f'udpin:127.0.0.1:{port}')])
    out['b_unconfigured'] = entities(br)
    out['b_configure'] = br.trigger_configure() == R.SUCCESS
    out['b_configured'] = entities(br)
    out['b_port_held'] = not port_free()
    br.session.supervisor.engage = fail            # the activation's first command fails
    out['b_activate'] = str(br.trigger_activate())
    out['b_after_error'] = _state(br)
    out['b_after_error_entities'] = entities(br)
    out['b_session'] = br.session is not None
    out['b_port_free'] = port_free()               # the link is closed
    out['b_reason'] = br.configure_error
    out['b_reconfigure'] = br.trigger_configure() == R.SUCCESS
    out['b_reconfigured'] = entities(br)
    out['b_reactivate'] = br.trigger_activate() == R.SUCCESS and _state(br) == 'active'
    br.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_transition_that_raises_leaves_the_node_unconfigured_and_torn_down():
    """rclpy turns an exception in a transition callback into ERROR and runs on_error, whose
    default returns the node to unconfigured as it is: the controller kept its
    subscriptions and publishers (a configure again doubled them) and the bridge its link,
    its timers and an active session, commanding while unconfigured."""
    pytest.importorskip('pymavlink')
    r = run_ros('test_lifecycle:body_transition_raises', {'port': free_port()},
                timeout=TIMEOUT)
    assert r['c_configure'] and r['c_activate'].endswith('ERROR'), r
    assert r['c_after_error'] == 'unconfigured'
    assert r['c_after_error_entities'] == r['c_unconfigured'], r
    assert r['c_reason'] == 'controller: activate raised OSError: link down'
    assert r['c_reconfigure'] and r['c_reconfigured'] == r['c_configured'], r
    assert r['c_reactivate']
    assert r['b_configure'] and r['b_port_held'] and r['b_activate'].endswith('ERROR'), r
    assert r['b_after_error'] == 'unconfigured'
    assert r['b_after_error_entities'] == r['b_unconfigured'], r
    assert not r['b_session'] and r['b_port_free'], r
    assert r['b_reason'] == 'mavlink_bridge: activate raised OSError: link down'
    assert r['b_reconfigure'] and r['b_reconfigured'] == r['b_configured'], r
    assert r['b_reactivate']


def body_teardown_raises_in_error_processing():
    import threading

    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn as R

    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.nodes.runner import run_node

    def fail(*args, **kwargs):
        raise OSError('link down')

    out = {'bounded': False}

    def make_node():
        node = ControllerNode()
        assert node.trigger_configure() == R.SUCCESS
        node.create_timer = fail                   # the activation raises ...
        node._teardown = fail                      # ... and so does its error processing
        out['activate'] = str(node.trigger_activate())
        out['state'] = _state(node)
        return node

    def bound():                                   # a process that would otherwise stay up
        out['bounded'] = True
        rclpy.try_shutdown()

    guard = threading.Timer(20.0, bound)
    guard.daemon = True
    guard.start()
    out['status'] = run_node(make_node, 'controller', args=[])
    guard.cancel()
    return out


def test_a_teardown_that_raises_in_error_processing_ends_the_node_process():
    """The teardown of on_error raises: rcl finalizes the node, and the process ends (with
    status 1: a failure, not a requested shutdown) after a fatal line saying so, instead
    of spinning a finalized node that does nothing."""
    r = run_ros('test_lifecycle:body_teardown_raises_in_error_processing', timeout=TIMEOUT)
    assert r['activate'].endswith('ERROR') and r['state'] == 'finalized', r
    assert not r['bounded'] and r['status'] == 1, r
    fatal = [ln for ln in r.stderr_tail.splitlines() if '[FATAL]' in ln]
    assert len(fatal) == 1, r
    assert 'the teardown raised OSError: link down' in fatal[0], r
    assert 'the node is finalized and its process ends' in fatal[0], r


# ======================================================= a large reference
def _resampled(plan, n):
    """``plan`` on ``n`` nodes (linear interpolation of every node table)."""
    import copy
    t = np.linspace(plan.t[0], plan.t[-1], n)
    big = copy.deepcopy(plan)

    def interp(a):
        flat = a.reshape(len(plan.t), -1)
        return np.stack([np.interp(t, plan.t, flat[:, j]) for j in range(flat.shape[1])],
                        axis=1).reshape((n,) + a.shape[1:])

    for key in ('x', 'u', 'xdot', 'S', 'Sdot', 'K'):
        if getattr(plan, key) is not None:
            setattr(big, key, interp(getattr(plan, key)))
    big.t = t
    return big


def body_large_reference(plan_file, n):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.core.ocp.plan import Plan
    from robust_traj_ros.nodes.controller import ControllerNode, convert_reference
    from robust_traj_ros.ros import conversions, topics as tp

    big = _resampled(Plan.load(plan_file), n)
    data = serialize_message(conversions.plan_to_trajectory(big, 1.0))
    w0 = time.monotonic()
    plan, _, err = convert_reference(data)          # what the tick used to wait for
    conversion_s = time.monotonic() - w0
    assert err is None and plan.N == n - 1, err
    rclpy.init()
    node = ControllerNode(parameter_overrides=[Parameter('autostart', value=True),
                                               Parameter('rate_hz', value=50)])
    ticks = []
    real = node.core.step

    def step(*a, **kw):
        ticks.append(time.monotonic())
        return real(*a, **kw)

    node.core.step = step
    drv = rclpy.create_node('driver')
    pub = drv.create_publisher(JointTrajectory, tp.REFERENCE_TOPIC, tp.REFERENCE_QOS)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    stop = threading.Event()
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.05)
                                          for _ in iter(stop.is_set, True)], daemon=True)
    th.start()
    time.sleep(1.0)
    t_pub = time.monotonic()
    pub.publish(data)                               # serialized: nothing to convert here
    end = t_pub + 60.0
    while node.references == 0 and time.monotonic() < end:
        time.sleep(0.01)
    t_installed = time.monotonic()
    time.sleep(0.5)
    stop.set()
    th.join(5)
    window = [t for t in ticks if t_pub - 0.1 <= t <= t_installed + 0.3]
    gaps = np.diff(window)
    out = {'n_points': n, 'bytes': len(data), 'conversion_s': conversion_s,
           'installed': node.references == 1, 'install_s': t_installed - t_pub,
           'worst_gap_s': float(gaps.max()) if len(gaps) else None,
           'ticks_in_window': len(window),
           'median_gap_s': float(np.median(gaps)) if len(gaps) else None}
    drv.destroy_node()
    node.destroy_node()
    rclpy.try_shutdown()
    return out


@pytest.mark.realtime
def test_the_control_tick_keeps_its_period_while_a_large_plan_arrives(plan_file):
    """A 20 000-point reference (13 MB) used to stop the ticks for the time of its
    conversion (deserialization, plan, tables: 1.0-1.4 s measured on the loaded 2-core
    machine, longer than the bridge's 0.5 s input timeout). Converted off the control
    thread, the worst gap measured 0.15-0.22 s (what remains are C calls that hold the GIL:
    rclpy's deserialization of the message, numpy's tolist of the tables)."""
    r = run_ros('test_lifecycle:body_large_reference', {'plan_file': plan_file, 'n': 20000},
                timeout=TIMEOUT)
    assert r['installed'], r
    assert r['ticks_in_window'] >= 5, r
    # relative to the same machine's conversion time, so that a loaded machine is judged
    # against itself; and below the bridge's control_timeout_s (0.5 s) in any case
    assert r['worst_gap_s'] < 0.5 * r['conversion_s'] + 0.05, r
    assert r['worst_gap_s'] < 0.5, r


# ================================================================== signals
NODE_EXECUTABLES = {
    'controller': ['-p', 'autostart:=true'],
    'drag_estimator': [],
    'sim_uav': [],
    'planner': ['-p', 'case:=0', '-p', 'nodes:=10'],
    'mavlink_bridge': ['-p', 'autostart:=true'],
}


class _NodeProcess:
    """One node executable in its own process group, on a domain of its own."""

    #: a line each node logs once it runs (the planner: once its first plan is solved)
    READY = ('configured', 'ready', 'sim UAV', 'solving', 'solved', 'plan published')

    def __init__(self, module, extra):
        self.module = module
        self.lock = domain_lock()
        env = dict(os.environ, ROS_DOMAIN_ID=str(self.lock.domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
        args = [sys.executable, '-m', f'robust_traj_ros.nodes.{module}', '--ros-args'] + extra
        if module == 'mavlink_bridge':
            args += ['-p', f'connection:=udpin:127.0.0.1:{free_port()}']
        self.p = subprocess.Popen(args, cwd=str(REPO_DIR), env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines = []
        self.t_start = time.monotonic()
        self.reader = threading.Thread(
            target=lambda: self.lines.extend(iter(self.p.stdout.readline, '')), daemon=True)
        self.reader.start()

    def ready(self) -> bool:
        if self.module == 'drag_estimator':           # (it logs nothing at start)
            return time.monotonic() - self.t_start > 8.0
        return any(w in ln for ln in list(self.lines) for w in self.READY)

    def close(self):
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait()
        self.lock.release()


@pytest.mark.parametrize('sig, want', [(signal.SIGINT, 130), (signal.SIGTERM, 143)],
                         ids=['SIGINT', 'SIGTERM'])
def test_a_signal_ends_every_node_within_a_second_without_a_traceback(sig, want):
    pytest.importorskip('pymavlink')
    procs = [_NodeProcess(m, extra) for m, extra in sorted(NODE_EXECUTABLES.items())]
    try:
        end = time.monotonic() + 90.0
        while time.monotonic() < end and not all(pr.ready() or pr.p.poll() is not None
                                                 for pr in procs):
            time.sleep(0.1)
        for pr in procs:                              # a node that never said it runs
            assert pr.ready(), (pr.module, ''.join(pr.lines)[-2000:])
        time.sleep(1.0)                               # spinning now
        for pr in procs:
            assert pr.p.poll() is None, (pr.module, ''.join(pr.lines)[-2000:])
        for pr in procs:
            t0 = time.monotonic()
            pr.p.send_signal(sig)
            try:
                rc = pr.p.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                rc = None
            dt = time.monotonic() - t0
            pr.reader.join(timeout=2.0)
            text = ''.join(pr.lines)
            assert rc == want, (pr.module, rc, text[-2000:])
            assert 'Traceback' not in text, (pr.module, text[-3000:])
            assert dt < 1.0, (pr.module, dt)
    finally:
        for pr in procs:
            pr.close()


@pytest.mark.parametrize('module', ['controller', 'planner', 'drag_estimator'])
def test_a_signal_while_a_node_imports_ends_it_without_a_traceback(module):
    """SIGINT 0.15 s after the start, while the node's module still imports rclpy, CasADi
    and scipy (before ``run_node`` takes the signals): status 130 and one line, no
    ``KeyboardInterrupt`` traceback (there was one)."""
    lock = domain_lock()
    try:
        env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain), PYTHONUNBUFFERED='1',
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        p = subprocess.Popen([sys.executable, '-m', f'robust_traj_ros.nodes.{module}'],
                             cwd=str(REPO_DIR), env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
        time.sleep(0.15)
        p.send_signal(signal.SIGINT)
        try:
            out, _ = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        assert p.returncode == 130, (p.returncode, out[-2000:])
        assert 'Traceback' not in out, out[-2000:]
    finally:
        lock.release()


LIFECYCLE_SHUTDOWN_CLIENT = """
import sys
import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
rclpy.init()
n = rclpy.create_node('lifecycle_client')
cli = n.create_client(ChangeState, f'/{sys.argv[1]}/change_state')
assert cli.wait_for_service(timeout_sec=30), 'no change_state service'
f = cli.call_async(ChangeState.Request(
    transition=Transition(id=Transition.TRANSITION_ACTIVE_SHUTDOWN)))
rclpy.spin_until_future_complete(n, f, timeout_sec=10)
print('answered', f.result() is not None and f.result().success)
n.destroy_node()
rclpy.try_shutdown()
"""


@pytest.mark.parametrize('module', ['controller', 'mavlink_bridge'])
def test_a_lifecycle_shutdown_ends_the_node_process_with_0(module):
    """``ros2 lifecycle set /<node> shutdown`` on an active managed node: the transition is
    answered (success), and the process ends with status 0 (it used to stay up, finalized,
    until killed)."""
    pytest.importorskip('pymavlink')
    pr = _NodeProcess(module, NODE_EXECUTABLES[module])
    try:
        end = time.monotonic() + 60.0
        while time.monotonic() < end and not (pr.ready() or pr.p.poll() is not None):
            time.sleep(0.1)
        assert pr.ready(), ''.join(pr.lines)[-2000:]
        env = dict(os.environ, ROS_DOMAIN_ID=str(pr.lock.domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        c = subprocess.run([sys.executable, '-c', LIFECYCLE_SHUTDOWN_CLIENT, module],
                           cwd=str(REPO_DIR), env=env, capture_output=True, text=True,
                           timeout=60)
        assert 'answered True' in c.stdout, c.stdout + c.stderr[-2000:]
        rc = pr.p.wait(timeout=10.0)
        pr.reader.join(timeout=2.0)
        text = ''.join(pr.lines)
        assert rc == 0, (rc, text[-2000:])
        assert 'Traceback' not in text, text[-3000:]
    finally:
        pr.close()


# a node whose teardown hangs: with the GIL released (a sleep, like a wait inside DDS) or held
# (a C call through ctypes.PyDLL, which keeps the GIL)
HANGING_NODE = """
import ctypes, sys, time
import rclpy.node
from robust_traj_ros.nodes.runner import run_node

class Hanging(rclpy.node.Node):
    def __init__(self):
        super().__init__('hanging')
        self.get_logger().info('spinning')

    def destroy_node(self):
        if sys.argv[1] == 'gil':
            ctypes.PyDLL(None).sleep(60)
        else:
            time.sleep(60)
        return super().destroy_node()

sys.exit(run_node(Hanging, 'hanging'))
"""


@pytest.mark.parametrize('hold_gil', [False, True], ids=['released', 'gil-held'])
def test_a_teardown_that_hangs_is_cut_short(hold_gil):
    from robust_traj_ros.nodes.runner import LAST_RESORT_S, TEARDOWN_S
    lock = domain_lock()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain), PYTHONUNBUFFERED='1',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    p = subprocess.Popen([sys.executable, '-c', HANGING_NODE, 'gil' if hold_gil else 'sleep'],
                         cwd=str(REPO_DIR), env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, '')),
                              daemon=True)
    reader.start()
    try:
        end = time.monotonic() + 60.0
        while time.monotonic() < end and not any('spinning' in ln for ln in lines):
            assert p.poll() is None, ''.join(lines)
            time.sleep(0.05)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=LAST_RESORT_S + 20.0)
        dt = time.monotonic() - t0
        reader.join(timeout=2.0)
        text = ''.join(lines)
        if hold_gil:           # faulthandler's thread: its dump, status 1
            assert rc == 1 and 'Timeout (0:00:0' in text, (rc, text[-3000:])
            assert LAST_RESORT_S - 0.5 < dt < LAST_RESORT_S + 10.0, dt
        else:
            assert rc == 143, (rc, text[-3000:])
            assert (f'[FATAL] [hanging]: teardown did not finish {TEARDOWN_S:g} s after '
                    f'SIGTERM; exiting with status 143') in text, text[-3000:]
            assert TEARDOWN_S - 0.5 < dt < TEARDOWN_S + 10.0, dt
        assert 'in destroy_node' in text, text[-3000:]     # where it hung, named
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        lock.release()


def _watch_ipopt():
    """Wrap the OCP's IPOPT call: the event is set when a case-3 call starts, the list gets
    [case, status] of every call as it ends."""
    from robust_traj_ros.core.ocp import robust_ocp

    entered, calls = threading.Event(), []
    real = robust_ocp.run_ipopt

    def run_ipopt(solver, args, lock, case):
        if int(case) == 3:
            entered.set()
        try:
            sol = real(solver, args, lock, case)
            calls.append([int(case), sol.stats.status])
            return sol
        except Exception as e:
            calls.append([int(case), getattr(e, 'status', repr(e))])
            raise

    robust_ocp.run_ipopt = run_ipopt
    return entered, calls


def body_planner_destroyed_in_a_solve():
    import rclpy

    from robust_traj_ros.core.ocp.solve import SUCCESS
    from robust_traj_ros.nodes.planner import PlannerNode

    entered, calls = _watch_ipopt()
    rclpy.init()
    node = PlannerNode()                            # the flown case 3, N = 100: solves at once
    assert entered.wait(120.0), 'the case-3 solve never started'
    time.sleep(0.3)                                 # inside IPOPT's iterations
    t0 = time.monotonic()
    node.destroy_node()
    dt = time.monotonic() - t0
    rclpy.try_shutdown()
    return {'destroy_s': dt, 'worker_alive': node._worker.is_alive(),
            'failed': [c for c in calls if c[1] not in SUCCESS], 'plan': node.plan is not None}


def test_a_planner_destroyed_in_a_solve_stops_it():
    """The planner's end in the middle of a solve: destroy_node (what SIGINT / SIGTERM and
    a launch's shutdown lead to) stops the running IPOPT solve at its next iteration
    (core/ocp/solve.py ``stoppable``) instead of waiting up to 30 s for it to finish."""
    r = run_ros('test_lifecycle:body_planner_destroyed_in_a_solve', timeout=TIMEOUT)
    assert r['failed'] == [[3, 'User_Requested_Stop']], r
    assert not r['worker_alive'] and not r['plan'], r
    assert r['destroy_s'] < 0.5, r


def body_planner_superseded_in_a_solve():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode

    entered, calls = _watch_ipopt()
    rclpy.init()
    node = PlannerNode()                  # the flown case 3, N = 100, solving at once
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    end = time.monotonic() + 120.0
    while not entered.is_set() and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    assert entered.is_set(), 'the case-3 solve never started'
    time.sleep(0.3)                       # inside IPOPT's iterations
    n_before = len(calls)
    res = node.set_parameters([Parameter('nodes', value=40)])
    assert res[0].successful, res[0].reason
    while (node.busy or node.plan is None) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    out = {'N': None if node.plan is None else node.plan.N, 'solves': node.solves,
           'failures': node.failures, 'published': node.plans_published,
           'stopped': calls[n_before:n_before + 1], 'busy': node.busy}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_solve_parameter_changed_during_a_solve_stops_it_and_solves_anew():
    """``nodes`` set while the first solve (N = 100) is in IPOPT: that solve stops at its
    next iteration (it solves for a parameter that no longer holds), is not counted as a
    failure, and the N = 40 plan is the one published. Before, the N = 100 solve ran to its
    end and was published first."""
    r = run_ros('test_lifecycle:body_planner_superseded_in_a_solve', timeout=TIMEOUT)
    assert r['stopped'] == [[3, 'User_Requested_Stop']], r
    assert r['N'] == 40 and r['solves'] == 1 and r['failures'] == 0, r
    assert r['published'] == 1 and not r['busy'], r


def _case0_planner():
    """``(node, executor)``: a case-0 planner (N = 10, wall clock) on its own executor."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode

    rclpy.init()
    node = PlannerNode(parameter_overrides=[Parameter('case', value=0),
                                            Parameter('nodes', value=10)])
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    return node, ex


def body_planner_superseded_after_its_solve():
    import rclpy
    from rclpy.parameter import Parameter

    node, ex = _case0_planner()
    end = time.monotonic() + 60.0
    while not node._results and time.monotonic() < end:     # solved, not yet handled
        time.sleep(0.01)
    assert node._results, 'the first solve never finished'
    res = node.set_parameters([Parameter('nodes', value=12)])
    assert res[0].successful, res[0].reason
    while (node.busy or node.plan is None) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    out = {'N': None if node.plan is None else node.plan.N, 'solves': node.solves,
           'published': node.plans_published, 'busy': node.busy}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_solve_parameter_changed_after_a_solve_finished_is_not_published_stale():
    """``nodes`` set after the N = 10 solve has finished but before the executor handled its
    result: that plan solved for a parameter that no longer holds, so it is not published;
    the N = 12 plan is the only one (the stale plan was published first)."""
    r = run_ros('test_lifecycle:body_planner_superseded_after_its_solve', timeout=TIMEOUT)
    assert r['N'] == 12 and r['solves'] == 1 and r['published'] == 1 and not r['busy'], r


def body_planner_solve_raises():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.core.checks import ConfigError
    from robust_traj_ros.nodes.planner import PlannerNode

    rclpy.init()
    node = PlannerNode(parameter_overrides=[Parameter('case', value=0),
                                            Parameter('nodes', value=10)])
    diags = []
    real = node._publish_diag

    def publish_diag(level, message, req, values):
        diags.append([int.from_bytes(level, 'little') if isinstance(level, bytes) else
                      int(level), message, {str(k): str(v) for k, v in values}])
        return real(level, message, req, values)

    node._publish_diag = publish_diag
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    end = time.monotonic() + 60
    while (node.busy or node.plan is None) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)

    def broken(req):
        raise ConfigError('ocp.gain_hold: 20 is outside the allowed range [1, 10]')

    node._ocp = broken                    # a failure outside IPOPT (building the OCP)
    assert node.request_solve('test')
    while (node.busy or node.solves < 2) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    out = {'solves': node.solves, 'failures': node.failures, 'status': node.last_status,
           'error': getattr(node.last_error, 'error', None),
           'diag': [d for d in diags if d[0] == 2]}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_planner_solve_that_raises_is_not_reported_as_an_ipopt_status():
    """A solve that fails outside IPOPT (an exception while building the OCP) is reported
    with its error, not as an IPOPT status; the last good plan stays."""
    r = run_ros('test_lifecycle:body_planner_solve_raises', timeout=TIMEOUT)
    assert (r['solves'], r['failures'], r['status']) == (2, 1, 'exception'), r
    err = 'ConfigError: ocp.gain_hold: 20 is outside the allowed range [1, 10]'
    assert r['error'] == err, r
    (level, message, values), = r['diag']
    assert message == f'solve failed: {err}' and 'IPOPT' not in message, r
    assert values['error'] == err and values['status'] == 'exception', r
    assert values['reference'] == 'last good plan kept' and 'iterations' not in values, r


def _planner_on_sim_time(**parameters):
    """A case-0 planner (N = 10; ``parameters``: more of its parameters) on simulated time
    and an 'ears' node recording its diagnostics ([stamp, message]) and references (stamps),
    with a /clock publisher, on one executor: ``(node, ears, ex, diags, refs, clock)``."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.nodes.planner import PlannerNode
    from robust_traj_ros.ros import conversions, topics

    rclpy.init()
    node = PlannerNode(parameter_overrides=[Parameter('use_sim_time', value=True),
                                            Parameter('case', value=0),
                                            Parameter('nodes', value=10)] +
                      [Parameter(k, value=v) for k, v in parameters.items()])
    ears = rclpy.create_node('ears')
    diags, refs = [], []
    ears.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, lambda m: diags.append(
        [conversions.from_time_msg(m.header.stamp), m.status[0].message]),
        topics.DIAGNOSTICS_QOS)
    ears.create_subscription(JointTrajectory, topics.REFERENCE_TOPIC, lambda m: refs.append(
        conversions.from_time_msg(m.header.stamp)), topics.REFERENCE_QOS)
    clock = ears.create_publisher(Clock, '/clock', 10)
    ex = SingleThreadedExecutor()
    for n in (node, ears):
        ex.add_node(n)
    return node, ears, ex, diags, refs, clock


def body_planner_stamps_on_simulated_time():
    import rclpy
    from rosgraph_msgs.msg import Clock

    from robust_traj_ros.ros import conversions

    node, ears, ex, diags, refs, clock = _planner_on_sim_time()
    end = time.monotonic() + 60.0
    while (node.busy or node.plan is None) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    quiet = time.monotonic() + 1.0                     # discovery and delivery
    while time.monotonic() < quiet:
        ex.spin_once(timeout_sec=0.05)
    out = {'solved': node.plan is not None, 'before_clock': list(diags) + list(refs)}
    msg = Clock(clock=conversions.to_time_msg(5.0))
    while not (refs and diags) and time.monotonic() < end:
        clock.publish(msg)
        ex.spin_once(timeout_sec=0.05)
    for _ in range(10):
        ex.spin_once(timeout_sec=0.05)
    out.update(diags=diags, refs=refs)
    node.destroy_node()
    ears.destroy_node()
    rclpy.try_shutdown()
    return out


def test_the_planner_stamps_on_the_simulated_clock_only():
    """With ``use_sim_time`` and no /clock yet, the planner publishes nothing stamped 0: its
    diagnostics wait for the clock as the reference does, the latest status only (here the
    plan's: the 'solving' status it superseded is not published stale), stamped with the
    clock's first reading. Before, 'solving case 0 (start)' was published at stamp 0."""
    r = run_ros('test_lifecycle:body_planner_stamps_on_simulated_time', timeout=TIMEOUT)
    assert r['solved'] and r['before_clock'] == [], r
    assert r['refs'] == [5.0], r
    assert [d[0] for d in r['diags']] == [5.0], r
    assert r['diags'][0][1].startswith('plan published (case 0)'), r


def body_planner_unpublishable_plan():
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode
    from robust_traj_ros.ros import conversions, topics

    rclpy.init()
    # t = 0 of the plan 7 s before the latest ROS time: its path's last poses cannot be stamped
    node = PlannerNode(parameter_overrides=[
        Parameter('case', value=0), Parameter('nodes', value=10),
        Parameter('start_time', value=float(conversions.TIME_MAX_S - 7))])
    ears = rclpy.create_node('ears')
    diags = []
    ears.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC,
                             lambda m: diags.append(m.status[0]), topics.DIAGNOSTICS_QOS)
    ex = SingleThreadedExecutor()
    for n in (node, ears):
        ex.add_node(n)
    end = time.monotonic() + 60.0
    while node.solves == 0 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    quiet = time.monotonic() + 1.0
    while time.monotonic() < quiet:
        ex.spin_once(timeout_sec=0.05)
    last = diags[-1] if diags else None
    out = {'solves': node.solves, 'failures': node.failures, 'status': node.last_status,
           'plan': node.plan is not None, 'published': node.plans_published,
           'level': int.from_bytes(last.level, 'little') if last else None,
           'message': last.message if last else None,
           'values': {kv.key: kv.value for kv in last.values} if last else {}}
    node.destroy_node()
    ears.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_plan_no_message_can_carry_is_a_failure_and_the_node_lives():
    """A plan whose path cannot be stamped (t = 0 7 s before the latest ROS time, tf ~9 s)
    is not published and not kept: diagnostics ERROR naming why, counted as a failure, the
    node spinning on. Before, the conversion's error came out of the executor and ended
    the node."""
    r = run_ros('test_lifecycle:body_planner_unpublishable_plan', timeout=TIMEOUT)
    assert r['solves'] == 1 and r['failures'] == 1 and r['published'] == 0, r
    assert r['status'] == 'unpublishable' and not r['plan'], r
    assert r['level'] == 2 and r['message'].startswith('plan not published: '), r
    assert 'int32' in r['message'] and r['values']['reference'] == 'none', r


def body_planner_repeats_its_status():
    import rclpy
    from rosgraph_msgs.msg import Clock

    from robust_traj_ros.ros import conversions

    node, ears, ex, diags, _, clock = _planner_on_sim_time()
    end = time.monotonic() + 60.0
    t, again = 1.0, 0.0
    # (the clock every 0.2 s, not in a busy loop: a loop that holds the interpreter lock
    # starves the solver thread, whose first log line looks up its caller's source file)
    while not any(m.startswith('plan published') for _, m in diags) and \
            time.monotonic() < end:
        if time.monotonic() >= again:
            clock.publish(Clock(clock=conversions.to_time_msg(t)))
            again = time.monotonic() + 0.2
        ex.spin_once(timeout_sec=0.05)
    first = len(diags)                      # the plan's status is diags[first - 1]
    for k in range(1, 36):                  # 3.5 s of simulated time after the plan
        clock.publish(Clock(clock=conversions.to_time_msg(t + 0.1 * k)))
        for _ in range(3):
            ex.spin_once(timeout_sec=0.01)
    out = {'first': first, 'diags': diags}
    node.destroy_node()
    ears.destroy_node()
    rclpy.try_shutdown()
    return out


def test_the_planner_repeats_its_latest_status_every_second():
    """Between events the planner publishes its latest status again once a second of its
    clock (a diagnostic aggregator marks a node stale that stays silent); before, only a
    solve's start and end were published."""
    r = run_ros('test_lifecycle:body_planner_repeats_its_status', timeout=TIMEOUT)
    after = r['diags'][r['first']:]
    assert 3 <= len(after) <= 4, r
    assert all(m.startswith('plan published (case 0)') for _, m in after), r
    stamps = [t for t, _ in r['diags'][r['first'] - 1:]]       # from the plan's status on
    assert all(b - a >= 1.0 - 1e-6 for a, b in zip(stamps, stamps[1:])), r


def body_planner_same_value_set():
    import rclpy
    from rclpy.parameter import Parameter

    node, ex = _case0_planner()

    def settle():
        end = time.monotonic() + 60.0
        while (node.busy or node.plan is None) and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        for _ in range(5):
            ex.spin_once(timeout_sec=0.01)
    settle()
    out = {'after_start': node.solves}
    same = node.set_parameters([Parameter('nodes', value=10), Parameter('case', value=0)])
    out['same_ok'] = all(r.successful for r in same)
    out['busy_after_same'] = node.busy
    settle()
    out['after_same'] = node.solves
    node.set_parameters([Parameter('nodes', value=12)])
    settle()
    out['after_change'] = node.solves
    out['nodes_of_plan'] = node.plan.N
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_solve_parameter_set_to_its_value_solves_nothing_anew():
    """Setting a solve parameter to the value the latest solve was made for neither stops
    that solve nor starts another (before, every set re-solved); a real change does."""
    r = run_ros('test_lifecycle:body_planner_same_value_set', timeout=TIMEOUT)
    assert r['after_start'] == 1 and r['same_ok'] and not r['busy_after_same'], r
    assert r['after_same'] == 1, r
    assert r['after_change'] == 2 and r['nodes_of_plan'] == 12, r


def body_planner_waits_for_subscribers():
    import rclpy
    from rosgraph_msgs.msg import Clock
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.ros import conversions, topics

    # 'ears' subscribes to the reference: 1 of the 2 subscribers the first publication waits for
    node, ears, ex, diags, refs, clock = _planner_on_sim_time(min_subscribers=2)
    end = time.monotonic() + 60.0
    t, again = 1.0, 0.0

    def spin(until, seconds=60.0):
        """Spin, the clock published every 0.2 s of wall time (0.5 s of simulated time),
        until ``until()`` or ``seconds``."""
        nonlocal t, again
        stop = min(end, time.monotonic() + seconds)
        while not until() and time.monotonic() < stop:
            if time.monotonic() >= again:
                t = round(t + 0.5, 9)
                clock.publish(Clock(clock=conversions.to_time_msg(t)))
                again = time.monotonic() + 0.2
            ex.spin_once(timeout_sec=0.05)

    spin(lambda: node.plan is not None and not node.busy)
    spin(lambda: False, 2.5)               # the waiting status, repeated every second
    out = {'solved': node.plan is not None, 'refs_waiting': list(refs),
           'waiting': [m for _, m in diags]}
    extra = ears.create_subscription(JointTrajectory, topics.REFERENCE_TOPIC,
                                     lambda m: None, topics.REFERENCE_QOS)
    spin(lambda: refs and diags and diags[-1][1].startswith('plan published'), 10.0)
    out.update(refs=refs, after=[m for _, m in diags[len(out['waiting']):]])
    ears.destroy_subscription(extra)
    node.destroy_node()
    ears.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_plan_waiting_for_its_subscribers_says_so():
    """A plan solved while the reference has fewer than ``min_subscribers`` subscribers:
    the status (diagnostics, and its repetitions every second) says what it waits for, not
    'solving' (which it said until the plan was published, the solve long finished); once
    the subscribers are there the plan is published and the status says so."""
    r = run_ros('test_lifecycle:body_planner_waits_for_subscribers', timeout=TIMEOUT)
    assert r['solved'] and r['refs_waiting'] == [], r
    waiting = 'plan ready; waiting for 2 subscriber(s) of robust_traj/reference (have 1)'
    assert r['waiting'][0].startswith('solving case 0'), r
    assert r['waiting'][-3:] == [waiting] * 3, r          # the repetitions say it too
    assert len(r['refs']) == 1, r
    assert r['after'][-1].startswith('plan published (case 0)'), r


def body_planner_superseded_solve_fails():
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.core.checks import ConfigError

    node, ex = _case0_planner()
    diags = []
    real_diag = node._publish_diag

    def publish_diag(level, message, req, values):
        diags.append([int.from_bytes(level, 'little') if isinstance(level, bytes) else
                      int(level), message])
        return real_diag(level, message, req, values)

    node._publish_diag = publish_diag
    end = time.monotonic() + 60.0
    while (node.busy or node.plan is None) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    assert node.plan is not None, 'the first solve never finished'
    entered, release = threading.Event(), threading.Event()
    real_ocp = node._ocp

    def failing_once(req):
        """The first call: waits until released, then fails on its own (a build error,
        not the stop the newer request asked for); the later ones build as usual."""
        node._ocp = real_ocp
        entered.set()
        release.wait(30.0)
        raise ConfigError('ocp.gain_hold: 20 is outside the allowed range [1, 10]')

    node._ocp = failing_once
    assert node.request_solve('test')
    assert entered.wait(30.0), 'the second solve never started'
    res = node.set_parameters([Parameter('nodes', value=12)])   # supersedes it
    assert res[0].successful, res[0].reason
    release.set()
    while (node.busy or node.plan.N != 12) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    for _ in range(5):
        ex.spin_once(timeout_sec=0.01)
    out = {'N': node.plan.N, 'solves': node.solves, 'failures': node.failures,
           'status': node.last_status, 'published': node.plans_published,
           'errors': [m for level, m in diags if level == 2], 'busy': node.busy}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_a_superseded_solve_that_fails_on_its_own_is_not_counted():
    """A solve superseded by a newer request (a parameter change) that then fails by itself
    (here: raises while building its NLP) solved for parameters that no longer hold: its
    outcome is discarded like that of a superseded solve that stopped or succeeded, neither
    counted as a failure nor reported (before, it was: failures 1, an ERROR status, 'last
    good plan kept'). The newer request's plan is published."""
    r = run_ros('test_lifecycle:body_planner_superseded_solve_fails', timeout=TIMEOUT)
    assert r['N'] == 12 and not r['busy'], r
    assert r['solves'] == 2 and r['failures'] == 0 and r['errors'] == [], r
    assert r['published'] == 2 and r['status'] != 'exception', r
