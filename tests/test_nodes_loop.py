"""The whole loop through the ROS nodes: planner, drag estimator, controller, sim UAV.

Every ROS body runs in its own subprocess via :mod:`ros_harness` (own ROS_DOMAIN_ID,
localhost discovery, SIGKILL on timeout). The flights use the in-process lockstep bringup
(:mod:`robust_traj_ros.apps.bringup`: deterministic, ~2 s of wall time for a 10 s flight); one
test runs every node as its own process over DDS.

Reference numbers (shipped problem, 50 Hz control with mid-hold reference, noise-free;
the planner uses the config's ``flight`` formulation; the tests solve on N = 50, the
numbers in brackets are N = 100):

* case 0, open loop, core ``simulate()``: max |x - x_nom| = 3.12 m (CD0 = 0.0105) and
  2.84 m (0.0195);
* case 3, predicted, estimator in the loop: 0.11 m and 0.12 m [0.13, 0.10]; terminal
  errors |h| <= 0.1 m, |V| <= 0.1 m/s, gamma +-0.04 rad (the plan's own S_gamma(tf):
  the flight formulation penalizes S_h(tf) only); without estimator (p0): 3.0 / 2.7 m;
* case 2, feedback, flight formulation (updates bounded like case 3's): 0.13 / 0.15 m;
* the article's case 2 (no update constraints) [N = 100] at 0.0105: 7.6 m, worse than open
  loop (final h -3.8 m, V +2.4 m/s): the nominal C_L falls at its rate limit (-0.1/s) for
  t ~ 0.5-3.5 s, so the lower C_L the feedback asks for (up to 0.05 below the applied
  value) cannot be applied by the rate-limited actuator; h overshoots ~4 m and V drops
  ~2 m/s mid-flight, and the late correction overshoots the other way. Bounded, not
  unstable; the core simulation with the same actuator model (rate limit, 20 ms hold)
  gives the same to 1e-4 m, and without the rate limit the same plan deviates 0.05 m (the
  saturated bank angle is harmless). (On N = 50 that plan is worse: 88 m, a -66 deg
  dive at tf, 16 m even without the rate limit; not tested.)
"""

import functools
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from ros_harness import run_ros

pytestmark = pytest.mark.ros
pytest.importorskip('rclpy')

CD0_ENDS = (0.0105, 0.0195)
TIMEOUT = 240.0   # hard SIGKILL bound per test body; generous for a loaded 2-core CI machine
TEST_NODES = 50
# terminal tolerances (flown - target at tf), case 3 and bounded case 2, flight formulation;
# observed |h| <= 0.15 m, |V| <= 0.11 m/s, |chi| <= 0.03 rad, |gamma| <= 0.04 rad (the
# flight formulation penalizes S_h(tf), not S_gamma(tf))
H_TOL, V_TOL, CHI_TOL, GAMMA_TOL = 0.5, 0.3, 0.05, 0.06          # m, m/s, rad, rad


@functools.lru_cache(maxsize=None)
def open_loop_case0_deviation():
    """max |x - x_nom| of case 0, open loop, core simulate(), at both ends of P."""
    from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.core.sim.simulate import deviation_from_plan, parameter_grid, simulate

    pb = load_problem()
    plan = RobustOCP(pb.model, pb.ocp, 0).solve()
    sim = simulate(plan, pb.model, parameter_grid(pb.model, CD0_ENDS))
    d = deviation_from_plan(plan, sim)['max'][:, pb.model.state_names.index('x')]
    return dict(zip(CD0_ENDS, (float(v) for v in d)))


# ================================================================ child bodies
def _fly(**kw):
    """One lockstep flight; the planner on N = 50 unless given (N = 100 costs ~9 s/solve)."""
    from robust_traj_ros.apps.bringup import Bringup
    until = kw.pop('until', None)
    if 'true_cd0' in kw:
        kw['true_parameters'] = {'CD0': kw.pop('true_cd0')}
    kw['planner_params'] = dict({'nodes': TEST_NODES}, **kw.get('planner_params', {}))
    with Bringup(**kw) as b:
        b.wait_for_plan()
        b.fly(until=until)
        s = b.summary()
        s['controls'] = [[t - b.start_time] + [float(v) for v in u] for t, u in b.log.controls]
        s['_bringup'] = b
    return s


def body_case3_flights(record_dir):
    """Case 3 / predicted with the estimator at both ends of P (the first one recorded),
    and once without estimator (the controller flies on p0)."""
    out = {'recorded_at_s': time.time()}
    for i, cd0 in enumerate(CD0_ENDS):
        s = _fly(case=3, true_cd0=cd0, record_dir=record_dir if i == 0 else None)
        s.pop('_bringup')
        s.pop('controls')
        out[str(cd0)] = s
    s = _fly(case=3, true_cd0=CD0_ENDS[0], use_estimator=False)
    s.pop('_bringup')
    s.pop('controls')
    out['no_estimator'] = s
    # lockstep is deterministic: the same flight again, bit for bit
    s = _fly(case=3, true_cd0=CD0_ENDS[1])
    s.pop('_bringup')
    s.pop('controls')
    out['repeat'] = s
    if record_dir is None:
        return out
    # raw CDR of the recording deserializes into the rclpy message classes
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from robust_traj_ros.ros.recording import recorded_topics
    classes = {'/' + name.lstrip('/'): cls for name, cls, _ in recorded_topics()}
    path = [os.path.join(record_dir, f) for f in os.listdir(record_dir) if f.endswith('.mcap')][0]
    counts = {}
    with open(path, 'rb') as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            deserialize_message(message.data, classes[channel.topic])
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    out['recording_rclpy_counts'] = counts
    return out


def body_case2_and_lockstep_vs_core():
    """Case 2 / feedback at both ends and case 3 with the true CD0 fixed in the controller,
    each compared with the core simulation of the planner's own plan under the same
    actuator model (saturation, rate limit, 20 ms zero-order hold)."""
    from robust_traj_ros.core.sim.simulate import Actuators, deviation_from_plan, simulate
    out = {}
    runs = [('case2_' + str(c), dict(case=2, true_cd0=c)) for c in CD0_ENDS]
    # the article's case 2 (no update constraints) on the shipped grid N = 100
    runs.append(('case2_article_0.0105', dict(case=2, true_cd0=0.0105, planner_params={
        'formulation': 'article', 'nodes': 100})))
    runs.append(('case3_fixed_0.0195', dict(case=3, true_cd0=0.0195, controller_params={
        'use_fixed_parameter': True, 'fixed_parameter': [0.0195]})))
    for key, kw in runs:
        s = _fly(**kw)
        b = s.pop('_bringup')
        controls = np.array(s.pop('controls'))
        plan, m = b.planner_plan, b.model
        # the same hold compensation as the controller node (reference taken mid-hold) and
        # the same RK4 step as the sim node (500 Hz): case 2 saturates, and a saturating
        # feedback loop amplifies the difference between two integration steps
        sim = simulate(plan, m, [[kw['true_cd0']]], law=b.mode,
                       actuators=Actuators(rate_limit=True, hold_period=b.period), dt=0.002,
                       lead=b.controller.core.lead)
        s['lead'] = b.controller.core.lead
        dev = deviation_from_plan(plan, sim)
        tau = np.asarray(b.log.t) - b.start_time
        X = np.asarray(b.log.x_true)
        inside = tau <= plan.tf + 1e-9
        Xc = np.array([np.interp(tau[inside], sim.t, sim.x[0, :, i]) for i in range(m.nx)]).T
        s['core_x_dev_max_m'] = float(dev['max'][0, 0])
        s['core_final'] = dev['final'][0].tolist()
        s['max_diff_to_core'] = np.abs(X[inside] - Xc).max(axis=0).tolist()
        # how much lower than the applied (rate-limited) C_L the law asked for: the law's
        # command recomputed from the state the controller saw (noise-free, the state of
        # the same instant in lockstep)
        from robust_traj_ros.core.control.law import command
        t_log = np.asarray(b.log.t)
        withheld = 0.0
        for row in controls:
            if row[0] > plan.tf:
                continue
            k = int(np.argmin(np.abs(t_log - (row[0] + b.start_time))))
            u_law = command(plan, b.mode, row[0], x=X[k], p_est=[kw['true_cd0']])
            withheld = max(withheld, row[1] - u_law[0])
        s['cl_withheld'] = float(withheld)
        s['u_min'] = controls[:, 1:].min(axis=0).tolist()
        s['u_max'] = controls[:, 1:].max(axis=0).tolist()
        out[key] = s
    return out


def body_planner_robust_after_case0():
    """Case 3 solved at start, and case 3 solved after a case-0 solve (the planner warm-starts
    from its last plan): the same plan, because a robust case starts from the robust cases'
    start (start.mu_init), not from case 0's own plan (case0.mu_init), which on this grid
    is another optimum."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode

    rclpy.init()
    out = {}
    for first in (3, 0):
        node = PlannerNode(parameter_overrides=[Parameter('case', value=first),
                                                Parameter('nodes', value=30)])
        ex = SingleThreadedExecutor()
        ex.add_node(node)

        def wait(n):
            end = time.monotonic() + 120
            while (node.busy or node.solves < n) and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
        wait(1)
        out[f'first_{first}_tf'] = node.plan.tf
        if first == 0:
            node.set_parameters([Parameter('case', value=3)])
            wait(2)
        out[f'after_{first}'] = [node.plan.case, node.plan.tf,
                                 np.asarray(node.plan.K).tolist()]
        ex.remove_node(node)
        node.destroy_node()
    rclpy.shutdown()
    return out


def body_planner_failure():
    """A failing re-solve keeps the last good plan; diagnostics carry IPOPT's status."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.nodes.planner import PlannerNode
    from robust_traj_ros.ros import conversions, topics as tp

    rclpy.init()
    ex = SingleThreadedExecutor()
    planner = PlannerNode(parameter_overrides=[Parameter('case', value=3),
                                               Parameter('nodes', value=30)])
    ears = rclpy.create_node('ears')
    for n in (planner, ears):
        ex.add_node(n)
    refs, diags = [], []
    ears.create_subscription(JointTrajectory, tp.REFERENCE_TOPIC, refs.append, tp.REFERENCE_QOS)
    ears.create_subscription(DiagnosticArray, tp.DIAGNOSTICS_TOPIC,
                             lambda m: diags.extend(m.status), tp.DIAGNOSTICS_QOS)
    client = ears.create_client(Trigger, '/planner/replan')   # (~/replan of the planner)

    def spin_until(cond, timeout=60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not cond():
            ex.spin_once(timeout_sec=0.05)
        return cond()

    def level(st):
        return st.level[0] if isinstance(st.level, bytes) else int(st.level)

    out = {}
    assert spin_until(lambda: len(refs) == 1)
    first_plan, first_stamp = conversions.trajectory_to_plan(refs[0])
    out['first_tf'] = first_plan.tf
    out['first_stamp'] = first_stamp

    # 1) a re-solve limited to one IPOPT iteration fails
    res = planner.set_parameters([Parameter('max_iter', value=1)])[0]
    out['set_max_iter_ok'] = res.successful
    assert spin_until(lambda: planner.solves == 2)
    spin_until(lambda: any(level(s) == 2 for s in diags), 60.0)
    err = [s for s in diags if level(s) == 2]
    out['error_diag'] = {kv.key: kv.value for kv in err[-1].values} if err else None
    out['error_message'] = err[-1].message if err else None
    out['refs_after_failure'] = len(refs)
    out['planner_plan_tf_after_failure'] = planner.plan.tf
    # a late joiner still gets the last good plan (transient local)
    late = []
    late_node = rclpy.create_node('late_joiner')
    ex.add_node(late_node)
    late_node.create_subscription(JointTrajectory, tp.REFERENCE_TOPIC, late.append,
                                  tp.REFERENCE_QOS)
    spin_until(lambda: len(late) > 0, 60.0)
    if late:
        p, st = conversions.trajectory_to_plan(late[0])
        out['late_tf'], out['late_stamp'] = p.tf, st

    # 2) infeasible final-time bound: tf <= 5 s (the minimum time is ~8.9 s)
    planner.set_parameters([Parameter('max_iter', value=3000)])
    assert spin_until(lambda: planner.solves == 3)
    assert spin_until(lambda: len(refs) == 2, 60.0)        # the recovered plan
    n_ok = len(refs)
    res = planner.set_parameters([Parameter('final_time_upper', value=5.0)])[0]
    out['set_tf_upper_ok'] = res.successful
    assert spin_until(lambda: planner.solves == 4, 60.0)
    out['infeasible_status'] = planner.last_status
    out['refs_after_infeasible'] = len(refs) - n_ok

    # 3) replan service: 'replan started', then 'busy' while it runs
    planner.set_parameters([Parameter('final_time_upper', value=10.0)])
    assert spin_until(lambda: planner.solves == 5 and not planner.busy)
    assert client.wait_for_service(timeout_sec=5.0)
    answers = []
    for _ in range(2):
        fut = client.call_async(Trigger.Request())
        spin_until(fut.done, 10.0)
        answers.append([fut.result().success, fut.result().message])
    out['replan_answers'] = answers
    assert spin_until(lambda: planner.solves == 6 and not planner.busy)
    spin_until(lambda: len(refs) == 4, 10.0)
    spin_until(lambda: False, 0.3)                           # let the last diagnostics in
    out['final_refs'] = len(refs)
    stamps = [conversions.trajectory_to_plan(r)[1] for r in refs]
    out['stamps'] = stamps
    out['ok_diag'] = {kv.key: kv.value for kv in diags[-1].values}
    out['ok_level'] = level(diags[-1])
    return out


def body_planner_invalid_params():
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode

    rclpy.init()
    out = {'startup': {}, 'live': {}}
    for name, value in (('case', 7), ('nodes', 5), ('method', 'euler'), ('gain_lower', 0.3),
                        ('sensitivity_weight', -1.0), ('final_time_upper', 0.5),
                        ('config_file', '/nonexistent.yaml')):
        try:
            node = PlannerNode(parameter_overrides=[Parameter(name, value=value)])
        except Exception as e:  # noqa: BLE001 - the type and text are the result
            out['startup'][name] = [type(e).__name__, str(e)]
        else:
            out['startup'][name] = None
            node.destroy_node()
    node = PlannerNode(parameter_overrides=[Parameter('nodes', value=20),
                                            Parameter('case', value=0)])
    for name, value in (('case', 4), ('nodes', 3000), ('method', 'rk4'), ('gain_upper', -0.1),
                        ('sensitivity_weight', float('nan')), ('max_iter', 0),
                        ('start_time', 3.0), ('case', 'two')):
        r = node.set_parameters([Parameter(name, value=value)])[0]
        out['live'][name + '=' + str(value)] = [r.successful, r.reason]
    r = node.set_parameters([Parameter('gain_lower', value=-0.2)])[0]
    out['live_valid'] = [r.successful, r.reason]
    node.destroy_node()
    return out


def body_multiprocess(duration=4.0, speed=2.0, namespace='uav7'):
    """The nodes of ``launch/sim.launch.py``, each its own process over DDS (loopback), as
    ``ros2 launch robust_traj_ros sim.launch.py namespace:=uav7 true_cd0:=0.0195`` starts them
    (tests/launch_emulation.py: the launch file's table, params files, namespace, /clock
    remapped into it, the controller configured and activated through its lifecycle
    services); the sim at ``speed`` x real time.

    2x, not more: on a loaded 2-core machine at 5x the control delivery jitter (tens of ms
    of wall time = 0.1-0.3 s simulated) occasionally corrupts the estimator's pairing of
    states and controls and the tracking with it; at 2x the largest control gap seen was
    0.08 s simulated.
    """
    import launch_emulation
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.ros import conversions, topics as tp

    cmds = launch_emulation.node_commands(
        launch_emulation.load('sim.launch.py'),
        {'namespace': namespace, 'true_cd0': '0.0195', 'speed': str(speed), 'case': '3'},
        extra={'planner': {'nodes': 40, 'min_subscribers': 3}})
    by_name = {spec.name: argv for spec, argv in cmds}

    def launch(name):
        return subprocess.Popen(by_name[name], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)

    # the sim holds the initial state until the plan's t = 0, which the planner puts 2 s
    # (simulated, 1 s wall) after its first publication, made once the sim, the
    # controller and the observer subscribe the reference (discovery of a newly started
    # process takes a variable time; without this the controller may get the plan late)
    procs = [launch('sim_uav'), launch('drag_estimator'), launch('controller')]
    out = {'commands': {k: v[2:] for k, v in by_name.items()}}
    try:
        rclpy.init()
        node = rclpy.create_node('observer', namespace=f'/{namespace}',
                                 cli_args=['--ros-args', '-r', tp.CLOCK_REMAP],
                                 parameter_overrides=[Parameter('use_sim_time', value=True)])
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        states, controls, modes, refs, estimates = [], [], [], [], []
        node.create_subscription(Odometry, tp.STATE_TOPIC,
                                 lambda m: states.append(conversions.odometry_to_state(m)),
                                 tp.STATE_QOS)
        node.create_subscription(JointState, tp.CONTROLS_TOPIC, lambda m: controls.append(
            conversions.joint_state_to_controls(m, ['C_L', 'mu', 'delta_T'])), tp.CONTROLS_QOS)
        node.create_subscription(JointState, tp.ESTIMATE_TOPIC, lambda m: estimates.append(
            conversions.joint_state_to_estimate(m, ['CD0'])), tp.ESTIMATE_QOS)
        node.create_subscription(String, tp.CONTROLLER_MODE_TOPIC, lambda m: modes.append(m.data),
                                 tp.CONTROLLER_MODE_QOS)
        node.create_subscription(JointTrajectory, tp.REFERENCE_TOPIC, refs.append,
                                 tp.REFERENCE_QOS)
        # start the planner once the others are up (a node's start-up takes seconds of CPU
        # on a loaded 2-core machine; the flight should not begin without the estimator)
        end = time.monotonic() + 60.0
        need = {'sim_uav', 'drag_estimator', 'controller'}
        while time.monotonic() < end and not need <= set(node.get_node_names()):
            ex.spin_once(timeout_sec=0.1)
        out['startup_wall_s'] = 60.0 - (end - time.monotonic())
        out['lifecycle'] = launch_emulation.drive_lifecycle(node, ex, f'/{namespace}/controller')
        out['namespaces'] = sorted({ns for _, ns in node.get_node_names_and_namespaces()})
        procs.append(launch('planner'))
        t0 = None
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
            if refs and t0 is None:
                plan, t0 = conversions.trajectory_to_plan(refs[-1])
            if t0 is not None and states and states[-1][0] > t0 + duration:
                break
            if any(p.poll() is not None for p in procs):
                break
        out['exit_codes'] = [p.poll() for p in procs]
        out['nodes_seen'] = sorted(node.get_node_names())
        out['got_reference'] = t0 is not None
        out['n_states'] = len(states)
        out['n_controls'] = len(controls)
        out['n_estimates'] = len(estimates)
        out['modes'] = modes
        out['t0'] = t0
        out['state_time_range'] = [states[0][0], states[-1][0]] if states else None
        out['control_time_range'] = [controls[0][0], controls[-1][0]] if controls else None
        if t0 is not None and controls and states:
            out['first_state_after_t0'] = states[0][0] - t0
            flown = [(t, x) for t, x in states if t0 <= t <= t0 + duration]
            ts = np.array([t for t, _ in flown]) - t0
            X = np.array([x for _, x in flown])
            Xn = plan.state(ts)
            names = plan.state_names
            out['max_dev'] = {n: float(np.abs(X[:, i] - Xn[:, i]).max())
                              for i, n in enumerate(names)}
            out['sim_time_span'] = float(states[-1][0] - states[0][0])
            U = np.array([u for _, u in controls])
            out['u_min'] = U.min(axis=0).tolist()
            out['u_max'] = U.max(axis=0).tolist()
            out['last_estimate'] = float(estimates[-1][1][0]) if estimates else None
            cu = [(t - t0, (u - plan.control(t - t0)).round(3).tolist()) for t, u in controls
                  if 0 <= t - t0 <= duration]
            out['control_minus_nominal'] = cu[::20]
            out['state_dev'] = [(round(t - t0, 2), (x - plan.state(t - t0)).round(2).tolist())
                                for t, x in flown[::20]]
            ct = np.array([t for t, _ in controls])
            out['max_control_gap'] = float(np.diff(ct).max()) if len(ct) > 1 else None
            gaps = np.diff(ct)
            out['control_gaps_over_0.1'] = [(round(float(a - t0), 3), round(float(g), 3))
                                            for a, g in zip(ct[:-1], gaps) if g > 0.1]
            out['estimates_sampled'] = [[round(t - t0, 2), float(p[0])]
                                        for t, p, _ in estimates[::25]]
    finally:
        for p in procs:              # SIGKILL: Fast DDS teardown may livelock (see harness)
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
        for p in procs:
            p.wait(timeout=10)
        out['stderr_tails'] = [p.stderr.read()[-600:] for p in procs]
    return out


# ====================================================================== tests
def _have_mcap() -> bool:
    import importlib.util
    return all(importlib.util.find_spec(m) is not None for m in ('mcap', 'mcap_ros2'))


@pytest.fixture(scope='module')
def case3_flights(tmp_path_factory):
    # without the recording packages the flights still run; the recording test fails
    rec = tmp_path_factory.mktemp('bag') / 'flight' if _have_mcap() else None
    res = run_ros('test_nodes_loop:body_case3_flights',
                  {'record_dir': None if rec is None else str(rec)}, timeout=TIMEOUT)
    res['record_dir'] = None if rec is None else str(rec)
    return res


@pytest.mark.parametrize('cd0', CD0_ENDS)
def test_case3_predicted_with_estimator(case3_flights, cd0):
    s = case3_flights[str(cd0)]
    ol = open_loop_case0_deviation()[cd0]
    assert s['sim_failure'] is None
    assert s['mode'] == 'predicted' and s['case'] == 3
    # the estimator learns the truth within 2 %
    assert abs(s['cd0_estimate'] - cd0) < 0.02 * cd0
    # deviation far below case 0's open-loop deviation at the same CD0 (observed 0.11-0.12 m
    # against 2.8-3.1 m)
    assert s['x_dev_max_m'] < 0.1 * ol, (s['x_dev_max_m'], ol)
    _check_terminal(s['final_error'])
    assert s['controls_within_bounds'] and max(s['controls_rate_excess'].values()) < 1e-9
    modes = [e['mode'] for e in s['watchdog_events']]
    assert 'predicted: update (13) with the parameter estimate' in modes
    assert modes[-1].startswith('hold: plan finished')
    assert s['estimator_updates'] >= 10


def test_lockstep_flight_is_deterministic(case3_flights):
    a, b = case3_flights[str(CD0_ENDS[1])], case3_flights['repeat']
    for key in ('x_dev_max_m', 'final_state', 'cd0_estimate', 'max_abs_deviation',
                'watchdog_events'):
        assert a[key] == b[key], key


def test_estimator_feeding_the_controller_reduces_deviation(case3_flights):
    with_est = case3_flights[str(CD0_ENDS[0])]
    without = case3_flights['no_estimator']
    assert without['cd0_estimate'] is None
    assert any('no estimate received: using p0' in e['mode'] for e in without['watchdog_events'])
    # on p0 the predicted law is the nominal one: about the open-loop deviation
    assert without['x_dev_max_m'] > 0.6 * open_loop_case0_deviation()[CD0_ENDS[0]]
    assert with_est['x_dev_max_m'] < 0.1 * without['x_dev_max_m']


def test_recorded_mcap_reads_back(case3_flights):
    import yaml

    from robust_traj_ros.ros.conversions import trajectory_to_plan

    assert _have_mcap(), ('recording needs the PyPI packages mcap and mcap-ros2-support '
                          '(setup.py extras)')
    rec = case3_flights['record_dir']
    expected = {'/clock', '/robust_traj/reference', '/robust_traj/reference_path', '/uav/state',
                '/robust_traj/controls', '/robust_traj/controller_mode',
                '/robust_traj/parameter_estimate', '/diagnostics'}
    from robust_traj_ros.ros.recording import read_mcap
    data = read_mcap(rec)                  # decoded with the schemas stored in the file
    assert set(data) == expected
    assert all(len(v) > 0 for v in data.values())
    assert len(data['/uav/state']) > 400 and len(data['/robust_traj/controls']) > 400
    # the reference decodes into the plan that was flown
    plan, stamp = trajectory_to_plan(data['/robust_traj/reference'][0][1])
    assert plan.case == 3 and abs(plan.tf - case3_flights[str(CD0_ENDS[0])]['tf']) < 1e-9
    # the raw CDR deserializes into the rclpy classes too
    assert set(case3_flights['recording_rclpy_counts']) == expected
    # rosbag2 metadata next to the file
    meta = yaml.safe_load(open(os.path.join(rec, 'metadata.yaml')))['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'mcap' and meta['version'] == 9
    assert os.path.exists(os.path.join(rec, meta['relative_file_paths'][0]))
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == {k: len(v) for k, v in data.items()}
    assert meta['message_count'] == sum(counts.values())
    assert all(t['topic_metadata']['type_description_hash'].startswith('RIHS01_')
               for t in meta['topics_with_message_count'])
    # version 9 as Jazzy writes it: QoS policies by name, a list in metadata.yaml
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles'][0]
           for t in meta['topics_with_message_count']}
    assert qos['/robust_traj/reference']['durability'] == 'transient_local'
    assert qos['/uav/state']['reliability'] == 'reliable' and \
        qos['/uav/state']['history'] == 'keep_last'
    # the bag's times are dates: the wall time of the flight, not 1970
    start_s = meta['starting_time']['nanoseconds_since_epoch'] * 1e-9
    assert abs(start_s - case3_flights['recorded_at_s']) < 600.0
    assert int(meta['custom_data']['time_offset_ns']) > 1.6e18


def test_recording_reads_back_with_rosbags(case3_flights):
    """An independent reader: rosbags (not mcap's own) opens the directory through its
    metadata.yaml, checks the version, and deserializes every message with its Jazzy
    typestore."""
    pytest.importorskip('rosbags')
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    rec = case3_flights['record_dir']
    counts, first = {}, None
    with Reader(rec) as reader:
        for conn, ts, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            first = ts if first is None else min(first, ts)
            if conn.topic == '/uav/state':
                assert msg.header.frame_id == 'manoeuvre' and msg.child_frame_id == 'base_link'
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
        total = reader.message_count
        start_ns = reader.start_time
    assert sum(counts.values()) == total and len(counts) == 8
    assert counts == case3_flights['recording_rclpy_counts']
    assert qos['/robust_traj/reference'].durability.name == 'TRANSIENT_LOCAL'
    assert abs(first * 1e-9 - case3_flights['recorded_at_s']) < 600.0
    assert abs(start_ns - first) < 1e9             # (its metadata's start, version 9)


@pytest.fixture(scope='module')
def case2_runs():
    return run_ros('test_nodes_loop:body_case2_and_lockstep_vs_core', timeout=TIMEOUT)


def test_lockstep_loop_equals_core_simulation(case2_runs):
    """With the true CD0 fixed in the controller, the ROS loop is the core simulation of
    the same plan with the same actuator model (rate limit, 20 ms hold): to 1 mm."""
    s = case2_runs['case3_fixed_0.0195']
    assert max(s['max_diff_to_core'][:3]) < 1e-3           # x, y, h [m]
    assert max(s['max_diff_to_core'][3:5]) < 1e-4          # chi, gamma [rad]
    assert s['max_diff_to_core'][5] < 1e-4                 # V [m/s]
    assert abs(s['x_dev_max_m'] - s['core_x_dev_max_m']) < 1e-3
    assert s['x_dev_max_m'] < 0.3


def _check_commands(s):
    assert s['controls_within_bounds'] and max(s['controls_rate_excess'].values()) < 1e-9
    assert all(lo >= b - 1e-12 for lo, b in zip(s['u_min'], (0.0, -math.pi / 6, 0.0)))
    assert all(hi <= b + 1e-12 for hi, b in zip(s['u_max'], (1.0, math.pi / 6, 1.0)))


def _check_terminal(fe):
    assert abs(fe['h']) < H_TOL and abs(fe['V']) < V_TOL, fe
    assert abs(fe['chi']) < CHI_TOL and abs(fe['gamma']) < GAMMA_TOL, fe


@pytest.mark.parametrize('cd0', CD0_ENDS)
def test_case2_feedback(case2_runs, cd0):
    """Case 2 as flown (flight formulation: its updates bounded like case 3's)."""
    s = case2_runs['case2_' + str(cd0)]
    assert s['mode'] == 'feedback' and s['sim_failure'] is None
    _check_commands(s)
    # the ROS loop does what the core simulation with the same actuators does
    assert abs(s['x_dev_max_m'] - s['core_x_dev_max_m']) < 0.01
    assert max(s['max_diff_to_core'][:3]) < 0.01
    assert s['x_dev_max_m'] < 0.1 * open_loop_case0_deviation()[cd0]    # observed 0.13-0.15 m
    assert s['cl_withheld'] < 0.02
    _check_terminal(s['final_error'])


def test_article_case2_with_rate_limited_actuators(case2_runs):
    """The article's case 2 (no update constraints, N = 100) at CD0 = 0.0105, observed: the
    nominal C_L falls at its -0.1/s rate limit, the lower C_L the feedback asks for is
    withheld by the rate limiter, the flight ends worse than open loop -- but bounded, not
    unstable, and exactly what the core simulation with the same actuators does."""
    s = case2_runs['case2_article_0.0105']
    ol = open_loop_case0_deviation()[0.0105]
    assert s['mode'] == 'feedback' and s['sim_failure'] is None
    _check_commands(s)
    assert abs(s['x_dev_max_m'] - s['core_x_dev_max_m']) < 0.01
    assert max(s['max_diff_to_core'][:3]) < 0.01
    assert s['cl_withheld'] > 0.03                      # observed 0.05
    assert ol < s['x_dev_max_m'] < 15.0                 # observed 7.6 m
    fe = s['final_error']
    assert abs(fe['h']) < 8.0 and abs(fe['V']) < 4.0    # observed -3.8 m, +2.4 m/s


def test_a_robust_case_after_case_0_starts_from_the_start():
    r = run_ros('test_nodes_loop:body_planner_robust_after_case0', timeout=TIMEOUT)
    assert r['first_0_tf'] < r['first_3_tf'] - 0.05      # case 0's own plan: another optimum
    assert r['after_0'][0] == r['after_3'][0] == 3
    assert r['after_0'][1] == r['after_3'][1]
    np.testing.assert_array_equal(r['after_0'][2], r['after_3'][2])


def test_planner_failure_keeps_last_plan():
    r = run_ros('test_nodes_loop:body_planner_failure', timeout=TIMEOUT)
    assert r['set_max_iter_ok']
    assert r['error_diag']['status'] == 'Maximum_Iterations_Exceeded'
    assert r['error_diag']['iterations'] == '1'
    assert r['error_diag']['reference'] == 'last good plan kept'
    assert 'Maximum_Iterations_Exceeded' in r['error_message']
    assert r['refs_after_failure'] == 1                      # nothing new published
    assert r['planner_plan_tf_after_failure'] == pytest.approx(r['first_tf'])
    assert r['late_tf'] == pytest.approx(r['first_tf'])      # still latched
    assert r['late_stamp'] == pytest.approx(r['first_stamp'])
    assert r['set_tf_upper_ok']
    assert r['infeasible_status'] not in ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
    assert r['refs_after_infeasible'] == 0
    assert r['replan_answers'][0] == [True, 'replan started']
    assert r['replan_answers'][1][0] is False and r['replan_answers'][1][1].startswith('busy')
    # every published reference keeps the original start time
    assert r['final_refs'] == 4          # start, recovery, after tf bound reset, replan
    assert all(st == pytest.approx(r['first_stamp']) for st in r['stamps'])
    # OK, or WARN when the plan's certificate failed (N = 30: case 3's S is O(h^2) off)
    assert r['ok_level'] == (0 if r['ok_diag']['certificate'].startswith('ok') else 1)
    assert 'tf' in r['ok_diag'] and 'solve_time_s' in r['ok_diag']


def test_planner_rejects_invalid_parameters():
    r = run_ros('test_nodes_loop:body_planner_invalid_params', timeout=TIMEOUT)
    for name, err in r['startup'].items():
        assert err is not None, f'{name}: an invalid start-up value was accepted'
    assert 'method' in r['startup']['method'][1]
    assert 'gain_lower' in r['startup']['gain_lower'][1]
    for key, (ok, reason) in r['live'].items():
        assert not ok and reason, key
    assert 'out of range' in r['live']['case=4'][1]
    assert "'rk4' is not one of" in r['live']['method=rk4'][1]
    assert 'read-only' in r['live']['start_time=3.0'][1]
    assert r['live_valid'][0]


@pytest.mark.realtime
def test_nodes_as_separate_processes():
    r = run_ros('test_nodes_loop:body_multiprocess', {'duration': 4.0}, timeout=TIMEOUT)
    if not (r['got_reference'] and r['max_control_gap'] < 0.25
            and any(m.startswith('hold: before the plan start') for m in r['modes'])):
        # DDS discovery between freshly started processes on a loaded 2-core machine can
        # miss the plan's start, or a process can stall for a few hundred ms; such a run
        # says nothing about the loop: repeat it once (the assertions apply to the repeat)
        r = run_ros('test_nodes_loop:body_multiprocess', {'duration': 4.0}, timeout=TIMEOUT)
    assert r['got_reference'], r['stderr_tails']
    assert all(c is None for c in r['exit_codes']), r['stderr_tails']   # all still running
    assert r['lifecycle'] == [True, True]            # configure, activate (as the launch file)
    assert r['namespaces'] == ['/uav7']              # the whole loop moved by one namespace
    assert r['n_states'] > 100 and r['n_controls'] > 100 and r['n_estimates'] > 50
    assert any(m.startswith('predicted') for m in r['modes'])
    # the controller had the plan before its start (min_subscribers + start_delay)
    assert any(m.startswith('hold: before the plan start') for m in r['modes'])
    assert r['max_control_gap'] < 0.25                # s simulated (nominal 0.02)
    # the vehicle is released at the plan's t = 0 (no state published before)
    assert -1e-6 <= r['first_state_after_t0'] < 0.1
    # learned, though less precisely than in lockstep: the sim applies a control when it
    # arrives, a few ms of wall time (x5) after its stamp, which the energy balance sees
    assert r['last_estimate'] == pytest.approx(0.0195, rel=0.2)
    # the controller tracks over the first seconds (h, V, chi, gamma)
    d = r['max_dev']
    # (observed h 0.6-1.02 m: wall-time jitter on 2 cores; in lockstep 0.1 m, tested above)
    assert d['h'] < 1.5 and d['V'] < 0.75 and d['chi'] < 0.05 and d['gamma'] < 0.05, d
    assert d['x'] < 2.0, d
    assert r['u_min'][0] >= 0 and r['u_max'][0] <= 1 and r['u_max'][2] <= 1


# ------------------------------------------------- estimator and sim node checks
def body_estimator_rejects_bad_inputs():
    """NaN and out-of-order states/controls are rejected and counted; diagnostics report."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from robust_traj_ros.nodes.drag_estimator import DragEstimatorNode
    from robust_traj_ros.ros import conversions, topics as tp

    rclpy.init()
    ex = SingleThreadedExecutor()
    est = DragEstimatorNode()
    drv = rclpy.create_node('driver')
    for n in (est, drv):
        ex.add_node(n)
    ps = drv.create_publisher(Odometry, tp.STATE_TOPIC, tp.STATE_QOS)
    pc = drv.create_publisher(JointState, tp.CONTROLS_TOPIC, tp.CONTROLS_QOS)
    estimates, diags = [], []
    drv.create_subscription(JointState, tp.ESTIMATE_TOPIC, estimates.append, tp.ESTIMATE_QOS)
    drv.create_subscription(DiagnosticArray, tp.DIAGNOSTICS_TOPIC,
                            lambda m: diags.extend(m.status), tp.DIAGNOSTICS_QOS)

    def spin(seconds=0.05):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)

    x = [0.0, 0.0, 30.0, 0.0, 0.0, 17.0]
    u = [0.475, 0.0, 0.0342]
    for k in range(5):                              # good samples at 50 Hz
        t = 1.0 + 0.02 * k
        pc.publish(conversions.controls_to_joint_state(t, u, ['C_L', 'mu', 'delta_T']))
        ps.publish(conversions.state_to_odometry(t, x))
        spin()
    bad = conversions.state_to_odometry(1.1, x)
    bad.pose.pose.position.z = float('nan')         # NaN altitude
    ps.publish(bad)
    ps.publish(conversions.state_to_odometry(1.02, x))     # out of order
    ps.publish(conversions.state_to_odometry(1.08, x))     # a repeat: not newer
    badu = conversions.controls_to_joint_state(1.1, u, ['C_L', 'mu', 'delta_T'])
    badu.position[2] = float('nan')
    pc.publish(badu)
    pc.publish(conversions.controls_to_joint_state(1.0, u, ['C_L', 'mu', 'delta_T']))
    spin(1.3)                                       # the 1 Hz diagnostics (wall clock here)
    c = dict(est.counters)
    st = diags[-1] if diags else None
    return {'counters': c, 'n_estimates': len(estimates),
            'estimate_names': list(estimates[0].name) if estimates else None,
            'diag': None if st is None else {kv.key: kv.value for kv in st.values},
            'diag_message': None if st is None else st.message}


def body_estimator_motionless_vehicle():
    """A motionless vehicle (constant h and V) fed flight controls for 10 s, through the
    node's input callbacks; then one diagnostics message."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus

    from robust_traj_ros.nodes.drag_estimator import DragEstimatorNode
    from robust_traj_ros.ros import conversions

    rclpy.init()
    est = DragEstimatorNode()
    published = []
    est._pub.publish = lambda m: published.append(m.position[0])
    diags = []
    est._diag_pub.publish = lambda m: diags.extend(m.status)
    x = [0.0, 0.0, 60.0, 0.0, 0.0, 17.0]
    u = [0.5, 0.0, 0.8]
    for k in range(501):
        t = 1.0 + 0.02 * k
        est._on_controls(conversions.controls_to_joint_state(t, u, ['C_L', 'mu', 'delta_T']))
        est._on_state(conversions.state_to_odometry(t, x))
    est._publish_diagnostics()
    st = diags[-1]
    out = {'published': published, 'cd0_initial': est.config.cd0_initial,
           'cd0_max': est.config.cd0_max, 'counters': dict(est.counters),
           'stats': dict(est.estimator.stats), 'warn': st.level == DiagnosticStatus.WARN,
           'message': st.message, 'values': {kv.key: kv.value for kv in st.values}}
    est.destroy_node()
    rclpy.try_shutdown()
    return out


def test_estimator_node_gate_keeps_a_motionless_vehicle_off_the_clamp():
    """The node's filter refuses the energy data of a vehicle that does not move (without
    the innovation gate it published cd0_max from its first update on); the refusals are counted,
    logged and reported in the diagnostics (WARN, with the run of refusals)."""
    r = run_ros('test_nodes_loop:body_estimator_motionless_vehicle', timeout=TIMEOUT)
    assert len(r['published']) == 500
    assert set(r['published']) == {r['cd0_initial']} and r['cd0_initial'] < r['cd0_max']
    assert r['stats']['gate_rejected'] == 19 and r['stats']['updates'] == 0
    assert r['counters']['rejected_by_filter'] == 19
    assert r['warn'] and r['message'].startswith('innovation gate: the last 19 measurement')
    assert 'variance widened' in r['message']
    assert r['values']['gate_rejections'] == '19'
    assert float(r['values']['innovation_sigma']) > 30
    assert r['values']['filter_gate_widened'] == '1'


def body_sim_invalid_params():
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.sim_uav import SimUavNode

    rclpy.init()
    out = {}
    for name, value in (('true_cd0', 0.0), ('true_cd0', 0.3), ('rate_hz', 5.0),
                        ('publish_rate_hz', 1000.0), ('noise_std', [0.1, 0.2]),
                        ('hold_until', 'forever'), ('use_sim_time', True)):
        try:
            node = SimUavNode(lockstep=True, parameter_overrides=[Parameter(name, value=value)])
        except Exception as e:  # noqa: BLE001 - the type and text are the result
            out[f'{name}={value}'] = [type(e).__name__, str(e)]
        else:
            out[f'{name}={value}'] = None
            node.destroy_node()
    node = SimUavNode(lockstep=True)
    out['live_zero'] = [r.successful for r in node.set_parameters(
        [Parameter('true_cd0', value=0.0)])] + [node.set_parameters(
            [Parameter('true_cd0', value=0.0)])[0].reason]
    out['live_ok'] = node.set_parameters([Parameter('true_cd0', value=0.012)])[0].successful
    out['p_true'] = float(node.vehicle.p_true[0])
    t = node.advance(0.1)
    out['t_after_advance'] = t
    out['states_published'] = node.states_published
    node.destroy_node()
    return out


def body_fly_cli(out_dir):
    cmd = [sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--case', '0', '--true-cd0',
           '0.0195', '--json', '--out-dir', out_dir]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=80)
    bad = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--true-cd0',
                          '0.5'], capture_output=True, text=True, timeout=60)
    return {'rc': p.returncode, 'stdout': p.stdout, 'stderr_tail': p.stderr[-1500:],
            'bad_rc': bad.returncode, 'bad_stderr': bad.stderr[-500:]}


def test_estimator_rejects_nan_and_out_of_order_inputs():
    r = run_ros('test_nodes_loop:body_estimator_rejects_bad_inputs', timeout=TIMEOUT)
    c = r['counters']
    assert c['states'] == 5 and c['controls'] == 5
    assert c['rejected_invalid_state'] == 1
    assert c['rejected_out_of_order_state'] == 2
    assert c['rejected_invalid_controls'] == 1
    assert c['rejected_out_of_order_controls'] == 1
    assert r['n_estimates'] == 4                    # the last good sample is still pending
    assert r['estimate_names'] == ['CD0', 'CD0.variance']
    assert r['diag']['rejected_invalid_state'] == '1'
    assert r['diag']['rejected_out_of_order_state'] == '2'
    assert 'no EKF update yet' in r['diag_message']


def test_sim_uav_validates_parameters():
    r = run_ros('test_nodes_loop:body_sim_invalid_params', timeout=TIMEOUT)
    for key in ('true_cd0=0.0', 'true_cd0=0.3', 'rate_hz=5.0', 'publish_rate_hz=1000.0',
                'noise_std=[0.1, 0.2]', 'hold_until=forever', 'use_sim_time=True'):
        assert r[key] is not None, f'{key} was accepted'
    assert 'physical range' in r['true_cd0=0.0'][1]
    assert 'use_sim_time' in r['use_sim_time=True'][1]
    assert r['live_zero'][0] is False and 'physical range' in r['live_zero'][1]
    assert r['live_ok'] and r['p_true'] == 0.012
    assert r['t_after_advance'] == pytest.approx(1.1)
    assert r['states_published'] == 1 + 5           # initial + one per 20 ms


def body_sim_clock_per_instant():
    import time as _time

    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.sim_uav import SimUavNode

    rclpy.init()
    out = {}
    for mode, over in (('lockstep', []), ('coarse', [Parameter('rate_hz', value=10.0),
                                                     Parameter('publish_rate_hz', value=10.0)])):
        node = SimUavNode(lockstep=mode == 'lockstep', parameter_overrides=over)
        clocks = [node.t]                       # the start-up message
        publish = node._clock_pub.publish
        node._clock_pub.publish = lambda msg, publish=publish: (
            clocks.append(msg.clock.sec + 1e-9 * msg.clock.nanosec), publish(msg))
        if mode == 'lockstep':
            for duration in (0.0, 0.4 * node.dt, 0.02, 0.0, 0.3 * node.dt, 0.02):
                node.advance(duration)
        else:        # standalone: wall ticks of 0.4 and 1 physics step, alternately
            for lag in (0.4, 1.0, 0.4, 1.0):
                node._wall0 = _time.monotonic() - lag * node.dt - (node.t - node._sim0)
                node._on_wall_timer()
            node.destroy_timer(node._wall_timer)
        out[mode] = clocks
        node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_sim_uav_publishes_one_clock_message_per_instant():
    """A duration that rounds to no physics step (advance(0), a wall tick shorter than half
    a step: speed_factor 0.01 at 500 Hz, or rate_hz 10 at speed 1) published the unchanged
    time again, so half the /clock messages of such a run were duplicates."""
    r = run_ros('test_nodes_loop:body_sim_clock_per_instant', timeout=TIMEOUT)
    assert r['lockstep'] == pytest.approx([1.0, 1.02, 1.04]), r
    assert r['coarse'] == pytest.approx([1.0, 1.1, 1.2]), r


def body_sim_released_stays_released():
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.nodes.sim_uav import SimUavNode
    from robust_traj_ros.ros import conversions

    def reference(t0):
        msg = JointTrajectory()
        msg.header.stamp = conversions.to_time_msg(t0)
        return serialize_message(msg)

    rclpy.init()
    node = SimUavNode(lockstep=True, parameter_overrides=[
        Parameter('hold_until', value='reference_start')])
    node._on_reference(reference(1.1))          # the plan starts at t = 1.1 s
    node.advance(0.3)
    x, states = float(node.vehicle.x[0]), node.states_published
    node._on_reference(reference(2.0))          # a restarted planner's later start
    node.advance(0.2)
    out = {'held': node.held(), 'dx': float(node.vehicle.x[0]) - x,
           'states': node.states_published - states, 'release_time': node.release_time}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_sim_uav_off_the_rail_stays_off_the_rail():
    """hold_until reference_start: a reference with a later start (a restarted planner)
    put the flying vehicle back on the launch rail, frozen in the air with no state
    published until that time."""
    r = run_ros('test_nodes_loop:body_sim_released_stays_released', timeout=TIMEOUT)
    assert r['held'] is False and r['release_time'] == pytest.approx(1.1), r
    assert r['dx'] == pytest.approx(0.2 * 17.0, rel=0.05) and r['states'] == 10, r


def body_sim_slip_keeps_real_time():
    import time as _time

    import rclpy

    from robust_traj_ros.nodes.sim_uav import SimUavNode

    rclpy.init()
    node = SimUavNode()                         # standalone, speed 1
    node.destroy_timer(node._wall_timer)        # ticks by hand
    node._wall0 -= 5.0                          # 5 s behind: a starved CPU
    t0 = node.t
    node._on_wall_timer()
    burst = node.t - t0
    _time.sleep(0.1)
    node._on_wall_timer()
    out = {'burst': burst, 'after': node.t - t0 - burst}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_sim_uav_slips_behind_time_and_goes_on_in_real_time():
    """A standalone sim 5 s behind the wall clock advances at most 0.25 s in one tick and
    drops the rest; anchored before that burst, it then stood still for 0.25 s of wall time
    (the burst counted twice), so the next tick 0.1 s later advanced nothing."""
    r = run_ros('test_nodes_loop:body_sim_slip_keeps_real_time', timeout=TIMEOUT)
    assert r['burst'] == pytest.approx(0.25), r
    assert 0.09 <= r['after'] <= 0.25, r


def test_fly_cli_json(tmp_path):
    r = run_ros('test_nodes_loop:body_fly_cli', {'out_dir': str(tmp_path / 'fig')},
                timeout=TIMEOUT)
    assert r['rc'] == 0, r['stderr_tail']
    import json
    s = json.loads(r['stdout'])                     # exactly one JSON object on stdout
    assert s['case'] == 0 and s['mode'] == 'open_loop' and s['cd0_true'] == 0.0195
    assert s['cd0_estimate'] == pytest.approx(0.0195, rel=0.05)
    # case 0 flown open loop in the ROS loop: ~ the core simulation's 2.8 m
    assert 2.0 < s['x_dev_max_m'] < 4.0
    assert set(s['final_error']) == {'h', 'chi', 'gamma', 'V'}
    assert sorted(os.path.basename(f) for f in s['figures']) == [
        'controls.png', 'deviation.png', 'estimate.png', 'states.png', 'track.png']
    assert all(os.path.getsize(f) > 10000 for f in s['figures'])
    assert r['bad_rc'] == 2 and '(0, 0.2]' in r['bad_stderr']
