"""The nodes' parameter tables and the one helper that declares them (robust_traj_ros.ros.params).

The tables against the nodes' docstrings (no ROS graph), the helper's checks on a node of
its own, and every node against its table (what it declares: names, defaults, read-only,
ranges). ROS bodies run in their own subprocess (tests/ros_harness.py).
"""

import importlib
import math

import pytest
from ros_harness import free_port, run_ros

pytest.importorskip('rclpy')

from robust_traj_ros.ros.params import Param, doc_list, yaml_defaults  # noqa: E402

NODES = ('controller', 'planner', 'drag_estimator', 'sim_uav', 'mavlink_bridge')
#: what rclpy declares on every node
RCLPY_PARAMETERS = {'use_sim_time', 'start_type_description_service'}


def _norm(text: str) -> str:
    return ' '.join(text.split())


@pytest.mark.parametrize('name', NODES)
def test_docstring_lists_the_parameter_table(name, problem):
    mod = importlib.import_module(f'robust_traj_ros.nodes.{name}')
    want = doc_list(mod.parameters(problem))
    assert _norm(want) in _norm(mod.__doc__), (
        f'the docstring of nodes/{name}.py does not list its parameter table; the list '
        f'generated from the table is:\n{want}')


def test_a_param_says_what_is_allowed():
    rate = Param('rate_hz', 50, 'rate', range=(1, 1000))
    mode = Param('mode', 'a', 'mode', choices=('a', 'b'))
    cd0 = Param('true_cd0', 0.015, 'truth', range=(0.0, 0.2), open_low=True,
                range_label='physical range')
    arr = Param('v', [0.0], 'values', check=lambda v: None if len(v) == 2 else 'need 2')
    assert rate.problem(5) is None and mode.problem('b') is None and cd0.problem(0.2) is None
    assert mode.problem('c') == "mode: 'c' is not one of ['a', 'b']"
    assert cd0.problem(0.0) == 'true_cd0: 0.0 is outside the physical range (0, 0.2]'
    assert cd0.problem(math.nan) == 'true_cd0: nan is not in the physical range (0, 0.2]'
    assert Param('t', 1.0, 't').problem(math.inf) == 't: inf is not finite'
    assert arr.problem([1.0]) == 'v: need 2'
    d = rate.descriptor(50)
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (1, 1000)
    d = cd0.descriptor(0.015)
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == \
        (0.0, 0.2)
    assert d.additional_constraints == 'physical range (0, 0.2]'
    assert mode.descriptor('a').additional_constraints == 'one of a, b'
    assert cd0.allowed() == 'physical range (0, 0.2]' and rate.allowed() == 'in [1, 1000]'


def test_a_params_file_comes_from_the_table():
    table = (Param('a', 2, 'a'), Param('b', lambda v: 3.0 * v['a'], 'b, from a'))
    assert yaml_defaults('n', table) == {'n': {'ros__parameters': {'a': 2, 'b': 6.0}}}


# ------------------------------------------------------------------ the helper on a node
def body_helper():
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.core.checks import ConfigError
    from robust_traj_ros.ros.params import declare_parameters

    table = (Param('rate', 50, 'rate', range=(1, 100)),
             Param('mode', 'a', 'mode', choices=('a', 'b')),
             Param('truth', 0.5, 'truth', range=(0.0, 1.0), open_low=True,
                   range_label='physical range'),
             Param('x', lambda v: 2 * v['rate'], 'x, default twice the rate', range=(0, 1000)),
             Param('ro', 1.0, 'read-only', read_only=True))

    def cross(v):
        return None if v['x'] >= v['rate'] else f"x ({v['x']}) must be >= rate ({v['rate']})"

    rclpy.init()
    out = {'start': {}, 'live': {}}
    for name, value in (('rate', 0), ('mode', 'c'), ('truth', 0.0), ('x', 10), ('rate', 2.5),
                        ('truth', math.nan)):
        node = rclpy.create_node('helper', parameter_overrides=[Parameter(name, value=value)])
        try:
            declare_parameters(node, table, cross)
            out['start'][f'{name}={value}'] = None
        except ConfigError as e:
            out['start'][f'{name}={value}'] = str(e)
        node.destroy_node()
    node = rclpy.create_node('helper', parameter_overrides=[Parameter('rate', value=20)])
    values, _ = declare_parameters(node, table, cross)
    out['values'] = values
    for name, value in (('rate', 101), ('mode', 'c'), ('truth', 0.0), ('x', 10), ('ro', 2.0),
                        ('rate', 30), ('x', 30)):
        r = node.set_parameters([Parameter(name, value=value)])[0]
        out['live'][f'{name}={value}'] = [r.successful, r.reason]
    d = node.describe_parameter('truth')
    out['describe'] = [d.floating_point_range[0].from_value, d.floating_point_range[0].to_value,
                       d.additional_constraints, d.read_only, node.describe_parameter('ro')
                       .read_only]
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_helper_validates_at_start_and_live():
    r = run_ros('test_params:body_helper', timeout=60)
    s = r['start']
    assert s['rate=0'].startswith('rate: ') and 'Min: 1, Max: 100' in s['rate=0'] \
        and '(allowed: in [1, 100])' in s['rate=0']
    assert s['mode=c'] == "mode: 'c' is not one of ['a', 'b']"
    assert s['truth=0.0'] == 'truth: 0.0 is outside the physical range (0, 1]'
    assert s['truth=nan'].startswith('truth: ') and '(0, 1]' in s['truth=nan']
    assert s['x=10'] == 'x (10) must be >= rate (50)'              # the cross check
    assert "expecting type 'INTEGER'" in s['rate=2.5'] and s['rate=2.5'].startswith('rate: ')
    assert r['values'] == {'rate': 20, 'mode': 'a', 'truth': 0.5, 'x': 40, 'ro': 1.0}
    live = r['live']
    assert live['rate=101'][0] is False and 'Min: 1, Max: 100' in live['rate=101'][1]
    assert live['mode=c'] == [False, "mode: 'c' is not one of ['a', 'b']"]
    assert live['truth=0.0'] == [False, 'truth: 0.0 is outside the physical range (0, 1]']
    assert live['x=10'] == [False, 'x (10) must be >= rate (20)']
    assert live['ro=2.0'][0] is False and 'read-only' in live['ro=2.0'][1]
    assert live['rate=30'] == [True, ''] and live['x=30'] == [True, '']
    assert r['describe'] == [0.0, 1.0, 'physical range (0, 1]', False, True]


# ------------------------------------------------------------ every node is its table
def body_nodes_declare_their_tables(port):
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.nodes.drag_estimator import DragEstimatorNode
    from robust_traj_ros.nodes.mavlink_bridge import MavlinkBridgeNode
    from robust_traj_ros.nodes.planner import PlannerNode
    from robust_traj_ros.nodes.sim_uav import SimUavNode

    pb = load_problem()
    rclpy.init()
    made = {
        'controller': (ControllerNode, {}, {}),
        'drag_estimator': (DragEstimatorNode, {}, {}),
        'sim_uav': (SimUavNode, {}, {'lockstep': True}),
        'mavlink_bridge': (MavlinkBridgeNode, {'connection': f'udpin:127.0.0.1:{port}'}, {}),
        'planner': (PlannerNode, {'case': 0, 'nodes': 10}, {}),
    }
    out = {}
    for name, (cls, over, kw) in made.items():
        mod = importlib.import_module(f'robust_traj_ros.nodes.{name}')
        table = mod.parameters(pb)
        defaults = yaml_defaults(name, table)[name]['ros__parameters']
        node = cls(parameter_overrides=[Parameter(k, value=v) for k, v in over.items()], **kw)
        bad = []
        declared = set(node.list_parameters([], 0).names) - RCLPY_PARAMETERS
        if declared != set(defaults):
            bad.append(f'declared {sorted(declared ^ set(defaults))} differ from the table')
        for p in table:
            value = node.get_parameter(p.name).value
            want = over.get(p.name, defaults[p.name])
            if (list(value) if isinstance(value, (list, tuple)) or hasattr(value, 'tolist')
                    else value) != want:
                bad.append(f'{p.name}: {value!r} != {want!r}')
            d = node.describe_parameter(p.name)
            if d.read_only != p.read_only:
                bad.append(f'{p.name}: read_only {d.read_only}')
            rng = d.integer_range or d.floating_point_range
            got = None if not rng else [rng[0].from_value, rng[0].to_value]
            if got != (None if p.range is None else list(p.range)):
                bad.append(f'{p.name}: range {got} != {p.range}')
        out[name] = bad
        node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_every_node_declares_exactly_its_table():
    r = run_ros('test_params:body_nodes_declare_their_tables', {'port': free_port()},
                timeout=120)
    assert r == {n: [] for n in NODES}, r


# ---------------------------------------------------------------- the params files
@pytest.mark.parametrize('name', NODES)
def test_the_params_file_is_the_table(name):
    """config/params/<node>.yaml holds every parameter of the node's table with its default
    (and is what the generator writes: run ``python -m robust_traj_ros.nodes.params_files``
    after changing a table); those whose default comes from the problem file commented out
    with the shipped problem's value, so that another config_file gives its own defaults."""
    import yaml

    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.nodes.params_files import DEFAULT_DIR, render
    from robust_traj_ros.ros.params import params_file_key
    path = DEFAULT_DIR / f'{name}.yaml'
    assert path.read_text() == render(name), f'{path} is stale: regenerate it'
    mod = importlib.import_module(f'robust_traj_ros.nodes.{name}')
    table = mod.parameters(load_problem())
    want = yaml_defaults(name, table)[name]['ros__parameters']
    from_problem = {p.name for p in table if p.doc_default is not None}
    text = path.read_text()
    got = yaml.safe_load(text)[params_file_key(name)]['ros__parameters']
    assert got == {k: v for k, v in want.items() if k not in from_problem}
    commented = yaml.safe_load('\n'.join(ln.replace('    # ', '', 1) for ln in text.splitlines()
                                         if any(ln.startswith(f'    # {k}: ')
                                                for k in from_problem)))
    assert (commented or {}) == {k: want[k] for k in from_problem}
    lines = text.splitlines()
    for p in table:                                 # every parameter has its comment
        k = next(i for i, ln in enumerate(lines)
                 if ln.startswith((f'    {p.name}: ', f'    # {p.name}: ')))
        assert lines[k - 1].lstrip().startswith('#'), (p.name, lines[k - 1])


def body_start_with_params_file(name, params_file, port):
    """``main()`` of a node with ``--params-file``: it starts, declares the file's values,
    and ends on an external shutdown (status 0)."""
    import threading
    import time

    import rclpy
    import rclpy.executors
    mod = importlib.import_module(f'robust_traj_ros.nodes.{name}')
    args = [f'{name}_node', '--ros-args', '--params-file', params_file]
    if name == 'mavlink_bridge':
        args += ['-p', f'connection:=udpin:127.0.0.1:{port}', '-p', 'autostart:=true']
    if name == 'controller':
        args += ['-p', 'autostart:=true']
    if name == 'planner':
        args += ['-p', 'case:=0', '-p', 'nodes:=10']
    seen = {}
    real = rclpy.executors.SingleThreadedExecutor.add_node

    def add_node(self, node):
        seen['node'] = node
        return real(self, node)

    rclpy.executors.SingleThreadedExecutor.add_node = add_node
    result = {}

    def stop_later():
        end = time.monotonic() + 60
        while 'node' not in seen and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(1.0)
        node = seen.get('node')
        if node is not None:
            result['values'] = {n: node.get_parameter(n).value for n in
                                ('config_file', 'state_qos') if node.has_parameter(n)}
            result['n_parameters'] = len(node.list_parameters([], 0).names)
            state = getattr(node, '_state_machine', None)
            result['lifecycle'] = None if state is None else state.current_state[1]
        rclpy.try_shutdown()

    th = threading.Thread(target=stop_later, daemon=True)
    th.start()
    rc = mod.main(args=args)
    th.join(5)
    return dict(result, rc=rc)


@pytest.mark.parametrize('name', NODES)
def test_each_node_starts_with_its_params_file(name):
    from robust_traj_ros.nodes.params_files import DEFAULT_DIR
    if name == 'mavlink_bridge':
        pytest.importorskip('pymavlink')
    r = run_ros('test_params:body_start_with_params_file',
                {'name': name, 'params_file': str(DEFAULT_DIR / f'{name}.yaml'),
                 'port': free_port()}, timeout=120)
    assert r['rc'] == 0, r
    assert r['values'] == {'config_file': '', 'state_qos': 'reliable'} or \
        r['values'] == {'config_file': ''}, r
    assert r['n_parameters'] >= 3
    if name in ('controller', 'mavlink_bridge'):
        assert r['lifecycle'] == 'active'


# ------------------------------------------- the planner's and the simulator's checks
def _problem_with(changes):
    """The shipped problem with ``changes`` ({section: {key: value}}) applied to its file."""
    import yaml

    from robust_traj_ros.core.problem import find_config, problem_from_dict
    raw = yaml.safe_load(find_config('uav_climb.yaml').read_text())
    for section, values in changes.items():
        raw.setdefault(section, {}).update(values)
    return problem_from_dict(raw)


def _defaults(mod, problem):
    return yaml_defaults('n', mod.parameters(problem))['n']['ros__parameters']


def test_the_planner_cross_check_builds_the_ocp_settings():
    """A parameter set whose OCP settings the solve would refuse is refused by the planner's
    check (at start and live), naming the parameter: nodes below ocp.gain_hold,
    final_time_upper below the formulation's update_delay (article: ocp.update_delay)."""
    from robust_traj_ros.nodes import planner
    pb = _problem_with({'ocp': {'gain_hold': 20, 'update_delay': 5.0}})
    vals = _defaults(planner, pb)
    assert planner.check_values(pb, vals) is None
    why = planner.check_values(pb, dict(vals, nodes=10))
    assert why.startswith('nodes: 10 ') and 'ocp.gain_hold 20' in why, why
    assert planner.check_values(pb, dict(vals, nodes=20)) is None
    why = planner.check_values(pb, dict(vals, formulation='article', final_time_upper=3.0))
    assert why.startswith('final_time_upper: 3.0 ') and 'ocp.update_delay' in why, why
    assert planner.check_values(pb, dict(vals, formulation='article',
                                         final_time_upper=6.0)) is None
    why = planner.check_values(pb, dict(vals, final_time_upper=1.2))       # flight: 1.5 s
    assert why.startswith('final_time_upper: 1.2 ') and 'flight.update_delay' in why, why
    # whatever the request, what the check accepts the worker's settings accept
    for v in (vals, dict(vals, nodes=20, formulation='article', final_time_upper=6.0)):
        st = planner.solve_settings(pb, planner.request_of(v), v['sensitivity_state'])
        assert (st.nodes, st.tf_upper) == (v['nodes'], v['final_time_upper'])


def test_the_planner_takes_nodes_and_max_iter_of_the_config_as_they_are():
    """``nodes`` and ``max_iter`` default to the config's ocp.nodes and solver.max_iter as
    they are (no clamping); a config value outside the parameter's range is refused naming
    the config's field, unless the parameter is given."""
    from robust_traj_ros.nodes import planner
    for nodes, max_iter in ((10, 200000), (2000, 2**31 - 1), (100, 1)):
        pb = _problem_with({'ocp': {'nodes': nodes}, 'solver': {'max_iter': max_iter}})
        table = {p.name: p for p in planner.parameters(pb)}
        d = _defaults(planner, pb)
        assert (d['nodes'], d['max_iter']) == (nodes, max_iter)
        for name in ('nodes', 'max_iter'):
            lo, hi = table[name].range
            assert lo <= d[name] <= hi, (name, d[name], table[name].range)
        assert planner.check_problem_defaults(pb) is None
    # (a solver.max_iter beyond 2^31 - 1 is refused when the problem loads:
    # test_ocp.py::test_an_integer_option_beyond_ipopts_range_is_refused_by_name)
    for section, key, value in (('ocp', 'nodes', 5), ('ocp', 'nodes', 5000),
                                ('solver', 'max_iter', 0)):
        pb = _problem_with({section: {key: value}})
        name = 'nodes' if key == 'nodes' else 'max_iter'
        assert _defaults(planner, pb)[name] == value              # not clamped
        why = planner.check_problem_defaults(pb)
        assert why is not None and why.startswith(f'{section}.{key}: {value} of the problem '
                                                  f'is outside the planner'), why
        assert f'of {name}' in why and f'set the parameter {name}' in why, why
        assert planner.check_problem_defaults(pb, {name}) is None


def test_the_sim_checks_the_initial_state_against_the_state_bounds(problem):
    from robust_traj_ros.nodes import sim_uav
    p = {q.name: q for q in sim_uav.parameters(problem)}['initial_state']
    x0 = _defaults(sim_uav, problem)['initial_state']
    assert p.problem(x0) is None
    assert p.problem([0.0, 0.0, 30.0, 0.0, 0.0, 25.0]) == (
        "initial_state: V = 25 m/s is outside the state's bounds [0, 20] m/s of the problem")
    why = p.problem([0.0, 0.0, -1.0, 0.0, 0.0, 17.0])
    assert why.startswith('initial_state: h = -1 m ') and '[0, inf]' in why, why
    why = p.problem([0.0, 0.0, 30.0, 2.0, 0.0, 17.0])
    assert why.startswith('initial_state: chi = 2 rad ') and '[-1.0472, 1.0472]' in why, why


def test_the_sim_seed_range_is_the_command_lines(problem):
    from robust_traj_ros.apps import common
    from robust_traj_ros.nodes import sim_uav
    seed = {q.name: q for q in sim_uav.parameters(problem)}['seed']
    assert seed.range == (0, common.MAX_SEED) == (0, 2**32 - 1)


def test_the_bridge_clock_offset_is_above_zero(problem):
    """ROS time 0 means 'no clock': an offset of 0 would stamp the vehicle's boot 0 (it was
    allowed, against the description's '> 0')."""
    from robust_traj_ros.nodes import mavlink_bridge
    off = {q.name: q for q in mavlink_bridge.parameters(problem)}['clock_offset_s']
    assert off.problem(0.0) == 'clock_offset_s: 0.0 is outside the allowed range (0, 1e+09]'
    assert off.problem(1e-3) is None and off.problem(1.0) is None


def body_planner_refusals():
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.core.checks import ConfigError
    from robust_traj_ros.nodes.planner import PlannerNode

    rclpy.init()
    out = {'start': {}, 'live': {}}
    pb = _problem_with({'ocp': {'gain_hold': 20, 'update_delay': 5.0}})
    for key, over in (('nodes=10', {'nodes': 10}),
                      ('article,3', {'formulation': 'article', 'final_time_upper': 3.0})):
        try:
            PlannerNode(problem=pb, parameter_overrides=[
                Parameter(k, value=v) for k, v in dict(over, case=0).items()]).destroy_node()
            out['start'][key] = None
        except ConfigError as e:
            out['start'][key] = str(e)
    node = PlannerNode(problem=pb, parameter_overrides=[Parameter('case', value=0),
                                                        Parameter('nodes', value=20)])
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    end = time.monotonic() + 60
    while (node.busy or node.plan is None) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    for key, params in (('nodes=10', {'nodes': 10}),
                        ('article,3', {'formulation': 'article', 'final_time_upper': 3.0})):
        r = node.set_parameters_atomically([Parameter(k, value=v) for k, v in params.items()])
        out['live'][key] = [r.successful, r.reason]
    out['after'] = {'solves': node.solves, 'failures': node.failures, 'busy': node.busy,
                    'nodes': node.get_parameter('nodes').value}
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_the_planner_refuses_invalid_ocp_settings_at_start_and_live():
    """At start the planner refuses to start (naming the parameter), live the change is
    refused: before, both were accepted and the solve failed in the worker."""
    r = run_ros('test_params:body_planner_refusals', timeout=120)
    s = r['start']
    assert s['nodes=10'] is not None and 'nodes: 10 is below ocp.gain_hold 20' in s['nodes=10']
    assert s['article,3'] is not None and 'final_time_upper: 3.0 is below the article' in \
        s['article,3'] and 'ocp.update_delay' in s['article,3']
    live = r['live']
    assert live['nodes=10'][0] is False and live['nodes=10'][1].startswith('nodes: 10 '), r
    assert live['article,3'][0] is False and \
        live['article,3'][1].startswith('final_time_upper: 3.0 '), r
    assert r['after'] == {'solves': 1, 'failures': 0, 'busy': False, 'nodes': 20}, r


def _start_each(starts: dict, read) -> dict:
    """In one rclpy context: each ``starts[key]()`` creates a node; ``read(node)`` what it
    started with, or the ConfigError's text if it refused to start."""
    import rclpy

    from robust_traj_ros.core.checks import ConfigError
    rclpy.init()
    out = {}
    for key, start in starts.items():
        try:
            node = start()
            out[key] = read(node)
            node.destroy_node()
        except ConfigError as e:
            out[key] = str(e)
    rclpy.try_shutdown()
    return out


def body_planner_config_defaults():
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode

    def start(changes, over):
        return lambda: PlannerNode(problem=_problem_with(changes), parameter_overrides=[
            Parameter(k, value=v) for k, v in dict(over, case=0).items()])

    return _start_each(
        {'max_iter=200000': start({'solver': {'max_iter': 200000}}, {'nodes': 10}),
         'nodes=5': start({'ocp': {'nodes': 5}}, {}),
         'nodes=5,given': start({'ocp': {'nodes': 5}}, {'nodes': 10})},
        lambda node: [node.get_parameter('nodes').value, node.get_parameter('max_iter').value])


def test_the_planner_starts_with_the_config_values_or_names_the_config_field():
    """solver.max_iter 200000 is a valid problem file: the planner starts with it (before, it
    refused to start, naming its own max_iter parameter). ocp.nodes 5, below the range of
    ``nodes``, is refused naming ocp.nodes (before, silently raised to 10), unless
    ``nodes`` is given."""
    r = run_ros('test_params:body_planner_config_defaults', timeout=60)
    assert r['max_iter=200000'] == [10, 200000], r
    assert r['nodes=5'] == ('planner: invalid configuration: ocp.nodes: 5 of the problem is '
                            "outside the planner's range [10, 2000] of nodes (the parameter it "
                            'is the default of); set the parameter nodes within it or change '
                            'ocp.nodes'), r
    assert r['nodes=5,given'] == [10, 3000], r


def body_planner_start_times():
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode

    def start(st):
        return lambda: PlannerNode(parameter_overrides=[
            Parameter('case', value=0), Parameter('nodes', value=10),
            Parameter('start_time', value=st)])

    return _start_each({'ns': start(1.8e18), 'latest': start(2147483647.0)},
                       lambda node: node.get_parameter('start_time').value)


def test_the_planner_refuses_a_start_time_no_ros_time_can_hold():
    """A ``start_time`` above the latest ROS time (int32 seconds), e.g. a time in
    nanoseconds, is refused at start naming the parameter and the bound. Before, the node
    started, solved, and raised out of its executor when it stamped the reference."""
    r = run_ros('test_params:body_planner_start_times', timeout=60)
    assert r['ns'] == ('planner: invalid configuration: start_time: 1.8e+18 is above '
                       '2147483647, the latest ROS time [s] (builtin_interfaces/Time has '
                       'int32 seconds; a time in seconds, not nanoseconds)'), r
    assert r['latest'] == 2147483647.0, r


def body_sim_start(overrides):
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.sim_uav import SimUavNode

    def start(over):
        return lambda: SimUavNode(lockstep=True, parameter_overrides=[
            Parameter(k, value=v) for k, v in over.items()])

    return _start_each({key: start(over) for key, over in overrides.items()},
                       lambda node: {'seed': node.get_parameter('seed').value,
                                     'trim': [float(u) for u in node.trim]})


def test_the_sim_refuses_an_initial_state_without_trim_and_takes_every_seed():
    x0 = [0.0, 0.0, 30.0, 0.0, 0.0]
    r = run_ros('test_params:body_sim_start', {'overrides': {
        'seed': {'seed': 3000000000}, 'seed_max': {'seed': 2**32 - 1},
        'V=0': {'initial_state': x0 + [0.0]}, 'V=25': {'initial_state': x0 + [25.0]},
        'h=-1': {'initial_state': [0.0, 0.0, -1.0, 0.0, 0.0, 17.0]}}}, timeout=60)
    assert isinstance(r['seed'], dict) and r['seed']['seed'] == 3000000000, r
    assert isinstance(r['seed_max'], dict) and r['seed_max']['seed'] == 2**32 - 1, r
    assert r['V=0'].startswith('sim_uav: invalid configuration: initial_state: no trim '), r
    assert 'initial_state: V = 25 m/s is outside' in r['V=25'] and '[0, 20]' in r['V=25'], r
    assert 'initial_state: h = -1 m is outside' in r['h=-1'], r


def test_the_sim_keeps_every_true_constant_within_its_physical_range():
    """With m and Tmax uncertain (uav_climb_np3.yaml), true_m -6 or 0 and true_tmax -70
    flew: a negative mass, a negative thrust (true_m 0 was refused as 'no trim control
    at the initial_state'). Each true constant is now refused outside the constant's range,
    as the problem file refuses it."""
    from robust_traj_ros.core.problem import find_config
    cfg = str(find_config('uav_climb_np3.yaml'))
    r = run_ros('test_params:body_sim_start', {'overrides': {
        key: {'config_file': cfg, name: value} for key, name, value in (
            ('m=-6', 'true_m', -6.0), ('m=0', 'true_m', 0.0), ('Tmax=-70', 'true_tmax', -70.0),
            ('m=6.3', 'true_m', 6.3), ('Tmax=80', 'true_tmax', 80.0))}}, timeout=60)
    for key, name in (('m=-6', 'true_m'), ('m=0', 'true_m'), ('Tmax=-70', 'true_tmax')):
        assert isinstance(r[key], str) and r[key].startswith(
            f'sim_uav: invalid configuration: {name}: '), r
        assert 'physical range (0, 1e+09]' in r[key], r
    assert isinstance(r['m=6.3'], dict) and isinstance(r['Tmax=80'], dict), r


def body_sim_speed_factor_live():
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.sim_uav import SimUavNode

    rclpy.init()
    node = SimUavNode(parameter_overrides=[Parameter('speed_factor', value=0.01)])
    periods = [node._wall_timer.timer_period_ns]
    for speed in (100.0, 1.0):
        assert node.set_parameters([Parameter('speed_factor', value=speed)])[0].successful
        periods.append(node._wall_timer.timer_period_ns)
    timers = len(list(node.timers))
    node.destroy_node()
    rclpy.try_shutdown()
    return {'periods_ms': [p / 1e6 for p in periods], 'timers': timers}


def test_the_standalone_sim_ticks_at_its_speed_after_a_live_change():
    """speed_factor 0.01 -> 100 -> 1 set live: the wall timer's period follows (one 20 ms
    state period of simulated time per tick, within [2, 50] ms of wall time). It kept the
    start-up period, so at 100x each 50 ms tick advanced 5 s of simulated time in one burst
    of 250 states."""
    r = run_ros('test_params:body_sim_speed_factor_live', timeout=60)
    assert r['periods_ms'] == pytest.approx([50.0, 2.0, 20.0]) and r['timers'] == 1, r


def body_params_file_with_another_problem():
    import rclpy

    from robust_traj_ros.core.problem import find_config
    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.nodes.params_files import DEFAULT_DIR
    from robust_traj_ros.nodes.planner import PlannerNode
    out = {}
    for node_cls, name, config, keys in (
            (ControllerNode, 'controller', 'uav_climb_np3.yaml', ('fixed_parameter',)),
            (PlannerNode, 'planner', 'article.yaml', ('final_time_upper', 'sensitivity_weight'))):
        rclpy.init(args=['--ros-args', '--params-file', str(DEFAULT_DIR / f'{name}.yaml'),
                         '-p', f'config_file:={find_config(config)}', '-p', 'case:=0',
                         '-p', 'nodes:=10', '-p', 'formulation:=article'])
        try:
            node = node_cls()
        except Exception as e:  # noqa: BLE001 - the finding
            out[name] = f'{type(e).__name__}: {e}'
        else:
            out[name] = {k: node.get_parameter(k).value for k in keys}
            node.destroy_node()
        rclpy.try_shutdown()
    return out


def test_a_params_file_leaves_the_problem_defaults_to_the_config_file():
    """The launch files give every node its params file, then ``config_file``. With the
    problem defaults fixed in the files, the controller refused the np = 3 problem (p0 of
    one value) and the planner solved the article with the shipped flight's tf bound and
    weight; now each takes its problem file's defaults."""
    r = run_ros('test_params:body_params_file_with_another_problem', timeout=90)
    assert isinstance(r['controller'], dict), r
    assert list(r['controller']['fixed_parameter']) == [6.0, 70.632, 0.015], r
    assert r['planner'] == {'final_time_upper': 10.0, 'sensitivity_weight': 0.002}, r


def body_sim_use_sim_time_live():
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.sim_uav import SimUavNode

    out = _start_each({'start': lambda: SimUavNode(lockstep=True, parameter_overrides=[
        Parameter('use_sim_time', value=True)])}, lambda node: 'started')
    rclpy.init()
    node = SimUavNode(lockstep=True)
    r = node.set_parameters([Parameter('use_sim_time', value=True)])[0]
    out['live'] = [r.successful, r.reason]
    out['after'] = [node.get_parameter('use_sim_time').value, node.get_clock().ros_time_is_active]
    r = node.set_parameters([Parameter('use_sim_time', value=False)])[0]
    out['false'] = r.successful
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def test_the_sim_refuses_use_sim_time_at_start_and_live():
    """The simulator is the clock: use_sim_time true is refused at start and, with the same
    reason, when set live (it was accepted live, and the standalone sim stopped: its timer
    then ran on a /clock only it publishes). use_sim_time false stays accepted."""
    r = run_ros('test_params:body_sim_use_sim_time_live', timeout=60)
    reason = ('use_sim_time: the simulator is the clock source; it must run with '
              'use_sim_time false')
    assert r['start'] == f'sim_uav: invalid configuration: {reason}', r
    assert r['live'] == [False, reason], r
    assert r['after'] == [False, False] and r['false'], r
