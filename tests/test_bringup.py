"""The in-process bringup (robust_traj_ros.apps.bringup) as a composition: one problem
parsed once for every node, the true parameters checked by the simulator alone, and a
monitor that ignores malformed messages. The flights themselves are in test_nodes_loop.py.
Every body runs in its own subprocess (tests/ros_harness.py).
"""

import math

import pytest
from ros_harness import run_ros

pytestmark = pytest.mark.ros
pytest.importorskip('rclpy')


def body_parsed_once():
    import robust_traj_ros.core.problem as problem_module
    from robust_traj_ros.apps.bringup import Bringup
    calls = []
    real = problem_module.problem_from_dict

    def counting(raw, source=None):
        calls.append(source)
        return real(raw, source=source)

    problem_module.problem_from_dict = counting
    with Bringup(case=0, planner_params={'nodes': 10}) as b:
        same = [n.problem is b.problem for n in (b.sim, b.planner, b.estimator, b.controller)]
        config_files = [n.get_parameter('config_file').value
                        for n in (b.sim, b.planner, b.estimator, b.controller)]
    return {'parses': len(calls), 'same': same, 'config_files': config_files}


def test_the_problem_is_parsed_once_and_shared():
    r = run_ros('test_bringup:body_parsed_once', timeout=120)
    assert r['parses'] == 1
    assert r['same'] == [True] * 4
    assert r['config_files'] == [''] * 4          # (as given: the shipped problem)


def body_true_parameters():
    from robust_traj_ros.apps.bringup import Bringup
    out = {}
    for name, kw in (('unknown', {'true_parameters': {'k': 0.1}}),
                     ('zero', {'true_parameters': {'CD0': 0.0}}),
                     ('high', {'true_parameters': {'CD0': 0.3}})):
        try:
            Bringup(case=0, planner_params={'nodes': 10}, **kw).close()
            out[name] = None
        except ValueError as e:
            out[name] = [type(e).__name__, str(e)]
    return out


def test_true_parameters_are_checked_by_the_simulator():
    r = run_ros('test_bringup:body_true_parameters', timeout=120)
    assert "['k'] are not uncertain parameters" in r['unknown'][1]
    assert r['zero'][0] == 'SimConfigError'
    assert 'true_cd0: 0.0 is outside the physical range (0, 0.2]' in r['zero'][1]
    assert r['high'][0] == 'SimConfigError' and '(0, 0.2]' in r['high'][1]


def body_monitor_ignores_malformed_messages():
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from robust_traj_ros.ros import conversions, topics
    from robust_traj_ros.ros.monitor import FlightLog, FlightMonitor

    rclpy.init()
    log = FlightLog()
    mon = FlightMonitor(log, ['C_L', 'mu', 'delta_T'], ['CD0'])
    drv = rclpy.create_node('driver')
    ex = SingleThreadedExecutor()
    for n in (mon, drv):
        ex.add_node(n)
    pc = drv.create_publisher(JointState, topics.CONTROLS_TOPIC, topics.CONTROLS_QOS)
    pe = drv.create_publisher(JointState, topics.ESTIMATE_TOPIC, topics.ESTIMATE_QOS)
    pm = drv.create_publisher(String, topics.CONTROLLER_MODE_TOPIC, topics.CONTROLLER_MODE_QOS)
    pd = drv.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, topics.DIAGNOSTICS_QOS)
    bad_u = JointState(name=['C_L', 'mu'], position=[0.5, 0.0])            # a name missing
    nan_u = conversions.controls_to_joint_state(1.0, [0.5, 0.0, 0.4], ['C_L', 'mu', 'delta_T'])
    nan_u.position[1] = math.nan
    bad_e = JointState(name=['CD0'], position=[0.015])                     # no variance
    bad_d = DiagnosticArray(status=[DiagnosticStatus(name='x')])
    bad_d.header.stamp.nanosec = 2_000_000_000                             # not a time
    good_u = conversions.controls_to_joint_state(1.02, [0.5, 0.0, 0.4], ['C_L', 'mu', 'delta_T'])
    for pub, msg in ((pc, bad_u), (pc, nan_u), (pe, bad_e), (pd, bad_d), (pc, good_u),
                     (pm, String(data='hold: test'))):
        pub.publish(msg)
    import time
    end = time.monotonic() + 5.0
    while time.monotonic() < end and (len(log.controls) < 1 or len(log.modes) < 1
                                      or sum(mon.ignored.values()) < 4):
        ex.spin_once(timeout_sec=0.05)       # a raising callback would raise here
    out = {'ignored': mon.ignored, 'controls': len(log.controls), 'modes': len(log.modes),
           'estimates': len(log.estimates)}
    for n in (mon, drv):
        n.destroy_node()
    rclpy.try_shutdown()
    return out


def test_the_monitor_ignores_malformed_messages():
    r = run_ros('test_bringup:body_monitor_ignores_malformed_messages', timeout=60)
    assert r['ignored'] == {'controls': 2, 'estimate': 1, 'mode': 0, 'diagnostics': 1}, r
    assert r['controls'] == 1 and r['modes'] == 1 and r['estimates'] == 0


# --------------------------------------------------- isolation, namespaces, bad messages
def _flight(**kw):
    from robust_traj_ros.apps.bringup import Bringup
    with Bringup(case=3, planner_params={'nodes': 20}, **kw) as b:
        b.wait_for_plan()
        b.fly()
        s = b.summary()
    return _comparable(s)


def _comparable(s):
    return {k: v for k, v in s.items() if not k.startswith('wall_time') and
            k not in ('ros_domain_id', 'figures', 'recording')}


def body_bad_estimate_during_flight():
    """A JointState with an unknown name on the estimate topic during the flight (from a
    node of the flight's own context: nothing outside the process can reach it)."""
    from sensor_msgs.msg import JointState

    from robust_traj_ros.apps.bringup import Bringup
    from robust_traj_ros.ros import topics
    with Bringup(case=3, true_parameters={'CD0': 0.0195}, planner_params={'nodes': 20}) as b:
        b.wait_for_plan()
        from rclpy.node import Node
        intruder = b._add(Node('intruder', context=b.context))
        pub = intruder.create_publisher(JointState, topics.ESTIMATE_TOPIC, topics.ESTIMATE_QOS)
        end = b.start_time + b.plan.tf + 1.0
        k = 0
        while b.sim.vehicle.t < end - 1e-9:
            if k in (50, 150, 300):
                pub.publish(JointState(name=['zzz'], position=[0.0]))
                b.executor.drain()      # taken now, before the next estimate replaces it
            b.step()
            k += 1
        s = b.summary()
        return {'ignored': b.monitor.ignored, 'invalid': b.controller.invalid,
                'flight_time_s': s['flight_time_s'], 'tf': s['tf'],
                'x_dev': s['x_dev_max_m'], 'sim_failure': s['sim_failure']}


def test_a_bad_estimate_message_does_not_end_the_flight():
    r = run_ros('test_bringup:body_bad_estimate_during_flight', timeout=180)
    # every bad message reached the flight's readers and was ignored and counted
    assert r['ignored']['estimate'] == 3 and r['invalid']['estimate'] == 3, r
    assert r['flight_time_s'] >= r['tf'] + 0.9 and r['sim_failure'] is None
    assert r['x_dev'] < 1.0


def body_prestart_tick():
    """The same flight twice: as it comes, and with one extra controller tick once the
    plan is there but before the plan's start (the controller then sends its pre-start
    hold u(0), which happens by itself when the plan arrives before the first timer tick
    at one period before the start)."""
    from robust_traj_ros.apps.bringup import Bringup
    out = {}
    for extra in (False, True):
        with Bringup(case=3, true_parameters={'CD0': 0.0195}, planner_params={'nodes': 20}) as b:
            b.wait_for_plan()
            if extra:
                b.controller._tick()            # at t0 - one period: the pre-start hold
                b.executor.drain()
            released = not b.sim.held()
            b.fly()
            s = b.summary()
            out[str(extra)] = {'x_dev': s['x_dev_max_m'], 'final': s['final_error'],
                               'released_before_start': released,
                               'modes': [e['mode'] for e in s['watchdog_events']],
                               'x': [list(map(float, x)) for x in b.log.x_true[::25]]}
    return out


def test_a_prestart_command_does_not_start_the_flight_early():
    """The vehicle leaves the rail at the plan's start, not on the first command: a
    pre-start hold command (the controller's tick one period before the start, when the
    plan was already there) leaves the flight bit for bit as it is without it."""
    r = run_ros('test_bringup:body_prestart_tick', timeout=180)
    a, b = r['False'], r['True']
    assert any(m.startswith('hold: before the plan start') for m in b['modes']), b['modes']
    assert not a['released_before_start'] and not b['released_before_start']
    assert b['x'] == a['x'] and b['x_dev'] == a['x_dev'] and b['final'] == a['final']


def body_loaded_plan_start(tmp):
    """Three short flights of one plan file (published at once by the planner): the
    controller's modes, its commands and the applied controls of each."""
    import os

    import numpy as np

    from robust_traj_ros.apps.bringup import Bringup
    from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
    from robust_traj_ros.core.problem import load_problem
    pb = load_problem()
    plan = RobustOCP(pb.model, pb.flight_ocp.with_(nodes=12), 3).solve()
    plan.config = pb.raw
    path = os.path.join(tmp, 'plan.npz')
    plan.save(path)
    out = []
    for _ in range(3):
        with Bringup(case=3, true_parameters={'CD0': 0.0195},
                     planner_params={'plan_file': path}) as b:
            b.wait_for_plan()
            b.fly(until=0.3)
            log = b.log
            out.append({'modes': [[round(t - b.start_time, 6), m] for t, m in log.modes],
                        'controls': [[t, list(map(float, u))] for t, u in log.controls],
                        'u_applied': np.asarray(log.u_applied).tolist()})
    return out


def test_a_loaded_plan_starts_the_same_flight_every_time(tmp_path):
    """A plan file reaches the controller at once. The controller's first tick, at the
    clock's start, comes before it every time (the bringup starts the planner after that
    tick): each flight begins with waiting_for_reference one period before the plan's
    start, and the three flights' modes, commands and applied controls are the same.
    (With the planner started first, the plan came before or after that tick, as DDS
    discovery ordered them: the mode history and the first command differed from run to
    run.)"""
    runs = run_ros('test_bringup:body_loaded_plan_start', {'tmp': str(tmp_path)}, timeout=180)
    for r in runs:
        assert r['modes'][0][1].startswith('waiting_for_reference'), r['modes']
        assert r['modes'][0][0] == -0.02, r['modes']
    assert runs[1] == runs[0] and runs[2] == runs[0]


def _record_bringups(bringup_cls) -> list:
    """Every Bringup constructed from now on, appended to the returned list as its
    constructor starts (so a constructor that raises leaves it there to inspect)."""
    made = []
    real_init = bringup_cls.__init__

    def init(self, *a, **kw):
        made.append(self)
        real_init(self, *a, **kw)
    bringup_cls.__init__ = init
    return made


def body_controller_never_ticks():
    """A controller whose timer never runs (its tick replaced by a no-op): the bringup
    gives up after FIRST_TICK_TIMEOUT_S with a BringupError, before any planner exists,
    and closes what it had created."""
    import time

    from robust_traj_ros.apps.bringup import Bringup, BringupError
    from robust_traj_ros.nodes.controller import ControllerNode
    ControllerNode._tick = lambda self: None
    Bringup.FIRST_TICK_TIMEOUT_S = 1.0
    made = _record_bringups(Bringup)
    t0 = time.monotonic()
    try:
        Bringup(case=3, planner_params={'nodes': 10})
        return {'raised': None}
    except BringupError as e:
        b = made[0]
        return {'raised': str(e), 'after_s': time.monotonic() - t0,
                'planner': hasattr(b, 'planner'), 'nodes_left': len(b.nodes),
                'context_ok': b.context.ok()}


def test_a_controller_that_never_ticks_ends_the_bringup_with_a_clear_error():
    r = run_ros('test_bringup:body_controller_never_ticks', timeout=120)
    assert r['raised'] == "controller: no control tick within 1 s of the clock's start", r
    assert 1.0 <= r['after_s'] < 30.0, r
    assert not r['planner'] and r['nodes_left'] == 0 and not r['context_ok'], r


def body_controller_refuses_configure():
    """A controller whose configure fails: the bringup raises the node's reason and closes
    what it had created."""
    from robust_traj_ros.apps.bringup import Bringup, BringupError
    from robust_traj_ros.nodes.controller import ControllerNode

    def refuse(self):
        raise ValueError('no tracking controller')
    ControllerNode._configure = refuse
    made = _record_bringups(Bringup)
    try:
        Bringup(case=3, planner_params={'nodes': 10})
        return {'raised': None}
    except BringupError as e:
        b = made[0]
        return {'raised': str(e), 'planner': hasattr(b, 'planner'),
                'nodes_left': len(b.nodes), 'context_ok': b.context.ok()}


def test_a_controller_that_refuses_to_configure_ends_the_bringup_with_its_reason():
    """The reason is the node's own, once (the runner's autostart, as the node executables
    give it; the bringup's copy of it named the node twice: 'controller: controller: ...')."""
    r = run_ros('test_bringup:body_controller_refuses_configure', timeout=120)
    assert r['raised'] == ('autostart: controller: configure failed: no tracking '
                           'controller'), r
    assert not r['planner'] and r['nodes_left'] == 0 and not r['context_ok'], r


def body_two_namespaced_loops():
    """Two loops (CD0 at both ends of P) in /uav1 and /uav2 of one context and one executor,
    stepped alternately, against each flown alone."""
    from robust_traj_ros.apps.bringup import Bringup
    solo = {cd0: _flight(true_parameters={'CD0': cd0}) for cd0 in (0.0105, 0.0195)}
    a = Bringup(case=3, planner_params={'nodes': 20}, true_parameters={'CD0': 0.0105},
                namespace='/uav1')
    b = Bringup(case=3, planner_params={'nodes': 20}, true_parameters={'CD0': 0.0195},
                namespace='/uav2', context=a.context, executor=a.executor)
    try:
        names = sorted(n.get_fully_qualified_name() for n in a.nodes + b.nodes)
        topics = sorted(t for t, _ in a.sim.get_topic_names_and_types())
        a.wait_for_plan()
        b.wait_for_plan()
        for x in (a, b):
            x._log_truth(x.sim.u_cmd)
        end = [x.start_time + x.plan.tf + 1.0 for x in (a, b)]
        while a.sim.vehicle.t < end[0] - 1e-9 or b.sim.vehicle.t < end[1] - 1e-9:
            for x, e in ((a, end[0]), (b, end[1])):
                if x.sim.vehicle.t < e - 1e-9:
                    x.step()
        together = {0.0105: _comparable(a.summary()), 0.0195: _comparable(b.summary())}
        # /diagnostics is global; each loop's monitor keeps its own namespace's statuses
        diag = {ns: sorted({d[1].split(':')[0] for d in x.log.diagnostics})
                for ns, x in (('/uav1', a), ('/uav2', b))}
    finally:
        b.close()
        a.close()
    return {'names': names, 'topics': topics, 'diag': diag,
            'same': {str(k): together[k] == solo[k] for k in solo},
            'solo_cd0': {str(k): v['cd0_estimate'] for k, v in solo.items()},
            'together_cd0': {str(k): v['cd0_estimate'] for k, v in together.items()},
            'diff': {str(k): [kk for kk in solo[k] if solo[k][kk] != together[k].get(kk)]
                     for k in solo}}


def test_two_loops_in_two_namespaces_fly_as_each_alone():
    r = run_ros('test_bringup:body_two_namespaced_loops', timeout=400)
    assert '/uav1/controller' in r['names'] and '/uav2/controller' in r['names']
    assert '/uav1/uav/state' in r['topics'] and '/uav2/uav/state' in r['topics']
    assert '/uav1/clock' in r['topics'] and '/uav2/clock' in r['topics']
    assert '/uav/state' not in r['topics'] and '/clock' not in r['topics']
    assert '/diagnostics' in r['topics'] and '/uav1/diagnostics' not in r['topics']
    for ns, nodes in r['diag'].items():
        assert nodes and all(n.startswith(ns + '/') for n in nodes), r['diag']
        assert f'{ns}/controller' in nodes and f'{ns}/planner' in nodes
    assert r['same'] == {'0.0105': True, '0.0195': True}, r['diff']      # bit for bit
    assert r['solo_cd0']['0.0105'] != r['solo_cd0']['0.0195']


def body_record_dir_checks(tmp):
    import os

    from robust_traj_ros.apps.bringup import Bringup
    out = {}
    existing = os.path.join(tmp, 'bag')
    os.makedirs(existing)
    open(os.path.join(existing, 'metadata.yaml'), 'w').write('old\n')
    try:
        Bringup(case=0, record_dir=existing).close()
        out['existing'] = None
    except ValueError as e:
        out['existing'] = str(e)
    with Bringup(case=0, record_dir=existing, overwrite=True, planner_params={'nodes': 10}):
        pass
    out['overwritten'] = sorted(os.listdir(existing))      # (metadata.yaml: at close)
    out['old_gone'] = open(os.path.join(existing, 'metadata.yaml')).read() != 'old\n'
    other = os.path.join(tmp, 'notabag')
    os.makedirs(other)
    open(os.path.join(other, 'thesis.tex'), 'w').write('keep me\n')
    try:
        Bringup(case=0, record_dir=other, overwrite=True).close()
        out['other'] = None
    except ValueError as e:
        out['other'] = str(e)
    out['other_kept'] = os.path.exists(os.path.join(other, 'thesis.tex'))
    return out


def test_an_existing_bag_directory_is_refused_unless_overwrite(tmp_path):
    r = run_ros('test_bringup:body_record_dir_checks', {'tmp': str(tmp_path)}, timeout=120)
    assert 'exists' in r['existing'] and '--overwrite' in r['existing']
    assert 'metadata.yaml' in r['overwritten'] and any(f.endswith('.mcap')
                                                       for f in r['overwritten'])
    assert r['old_gone']
    assert 'holds more than a bag' in r['other'] and r['other_kept']


# ------------------------------------------------------------ parallel fly processes
def _fly_cmd(config, out_dir, cd0):
    import sys
    return [sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--config', config,
            '--true-cd0', str(cd0), '--json', '--out-dir', out_dir]


def test_parallel_flights_equal_solo_flights_and_an_out_dir_in_use_is_refused(tmp_path):
    """Two ``fly`` processes at once, both started with the same ROS_DOMAIN_ID in their
    environment (as a user's shell would give them), give the results of solo runs bit for
    bit (each takes a domain of its own, discovery off); a third run into an --out-dir that
    a running flight holds is refused with status 2 before any work."""
    import json
    import os
    import subprocess
    import time

    import yaml
    from ros_harness import REPO_DIR
    raw = yaml.safe_load((REPO_DIR / 'config' / 'uav_climb.yaml').read_text())
    raw['ocp']['nodes'] = 20                              # a short solve
    cfg = tmp_path / 'small.yaml'
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    env = dict(os.environ, ROS_DOMAIN_ID='7', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')

    def run(cd0, out):
        return subprocess.Popen(_fly_cmd(str(cfg), str(tmp_path / out), cd0), cwd=REPO_DIR,
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)

    def result(p):
        o, e = p.communicate(timeout=400)
        assert p.returncode == 0, e[-2000:]
        return _comparable(json.loads(o))

    solo = {cd0: result(run(cd0, f'solo_{cd0}')) for cd0 in (0.0105, 0.0195)}
    pa, pb = run(0.0105, 'par_a'), run(0.0195, 'par_b')
    # while a is running: a third flight into a's --out-dir is refused at once
    end = time.monotonic() + 120
    lock = tmp_path / 'par_a' / '.robust_traj.lock'
    while time.monotonic() < end and not (lock.exists() and lock.read_text().strip()):
        time.sleep(0.1)
    third = subprocess.run(_fly_cmd(str(cfg), str(tmp_path / 'par_a'), 0.015), cwd=REPO_DIR,
                           env=env, capture_output=True, text=True, timeout=120)
    parallel = {0.0105: result(pa), 0.0195: result(pb)}
    assert third.returncode == 2 and 'in use by another run' in third.stderr, third.stderr
    for cd0 in solo:
        diff = [k for k in solo[cd0] if solo[cd0][k] != parallel[cd0].get(k)]
        assert not diff, (cd0, diff)
        assert parallel[cd0]['foreign_nodes'] == []


def body_foreign_node_is_reported(domain):
    """A discoverable flight on a domain where another process's node runs reports it."""
    import subprocess
    import sys

    from robust_traj_ros.apps.bringup import Bringup
    code = ('import rclpy, time; rclpy.init(); n = rclpy.create_node("stranger"); '
            'print("up", flush=True); time.sleep(60)')
    env = dict(__import__('os').environ, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    p = subprocess.Popen([sys.executable, '-c', code], env=env, stdout=subprocess.PIPE,
                         text=True)
    try:
        p.stdout.readline()
        out = {}
        for discovery in ('localhost', 'off'):
            with Bringup(case=0, planner_params={'nodes': 10}, domain_id=domain,
                         discovery=discovery) as b:
                b.spin_wall(8.0, lambda: bool(b.check_foreign_nodes()))
                out[discovery] = b.check_foreign_nodes()
        return out
    finally:
        p.kill()
        p.wait()


def test_a_flight_that_sees_a_foreign_node_says_so():
    from ros_harness import domain_lock
    lock = domain_lock()
    try:
        r = run_ros('test_bringup:body_foreign_node_is_reported', {'domain': lock.domain},
                    timeout=180)
    finally:
        lock.release()
    assert '/stranger' in r['localhost'], r
    assert r['off'] == []                      # discovery off: nothing outside can be seen


def test_loop_rates_make_every_control_period_whole_physics_steps():
    from robust_traj_ros.apps.bringup import loop_rates
    assert loop_rates(50) == (50, 500.0)                  # the shipped loop: 10 RK4 steps
    assert loop_rates(300) == (300, 600.0)
    assert loop_rates(1000) == (1000, 1000.0)
    assert loop_rates(7.0) == (7, 504.0)
    assert loop_rates(50, 1000.0) == (50, 1000.0)
    for bad in (33.3, 0.5, 2000, math.nan):
        with pytest.raises(ValueError, match=r'flight.rate_hz: the lockstep loop flies a '
                                             r'whole number of Hz in \[1, 1000\]'):
            loop_rates(bad, None, 'flight.rate_hz')
    with pytest.raises(ValueError, match=r'physics_rate_hz: must be a whole multiple of the '
                                         r'control rate \(control_rate_hz = 300 Hz\)'):
        loop_rates(300, 500.0)


def body_rates():
    from robust_traj_ros.apps.bringup import Bringup
    with Bringup(case=0, planner_params={'nodes': 10}, control_rate_hz=300) as b:
        return {'period': b.period, 'steps': b.sim.publish_every, 'dt': b.sim.dt}


def test_a_control_rate_that_does_not_divide_500_hz_keeps_the_simulator_on_the_clock():
    """300 Hz: the physics runs at 600 Hz, two steps per control period. (At 500 Hz a
    period was rounded to two steps of 2 ms, and the simulated aircraft ran 20 % ahead
    of the clock.)"""
    r = run_ros('test_bringup:body_rates', timeout=120)
    assert r['steps'] * r['dt'] == pytest.approx(r['period'], rel=1e-12)
    assert r['steps'] == 2
