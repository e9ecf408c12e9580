"""The launch files (launch/sim.launch.py, launch/sitl.launch.py).

``launch`` / ``launch_ros`` are not on PyPI, so here the files are checked as data and run
against stand-ins: they parse; every executable they start is a console script of setup.py;
every parameter they set exists in that node's table and every launch argument they read is
declared; the params file of every node exists; the managed nodes are the lifecycle nodes;
``generate_launch_description`` builds, with stand-in launch modules that record what it
asks for, one node per table row with its params file first, the namespace, the clock
remapping, and a configure event plus an activate handler per managed node. Where
``launch_ros`` imports, the description is also built and run for real
(``test_sim_launch_runs``). The launch table flown as processes is
tests/test_nodes_loop.py::test_nodes_as_separate_processes.
"""

import ast
import importlib
import sys
import types

import pytest
from launch_emulation import LAUNCH_DIR, PARAMS_DIR, entry_points, load

LAUNCH_FILES = ('sim.launch.py', 'sitl.launch.py')
MANAGED = {'controller', 'mavlink_bridge'}


@pytest.mark.parametrize('name', LAUNCH_FILES)
def test_the_launch_file_parses_and_names_what_exists(name, problem):
    ast.parse((LAUNCH_DIR / name).read_text())
    mod = load(name)
    eps = entry_points()
    declared = {a.name for a in mod.ARGUMENTS}
    assert len(declared) == len(mod.ARGUMENTS), 'an argument declared twice'
    used = {'namespace', 'log_level', 'activate'}           # (read by launch/_loop.py)
    for spec in mod.NODES:
        assert spec.executable in eps, f'{spec.executable} is not a console script'
        module = importlib.import_module(eps[spec.executable])
        table = {p.name for p in module.parameters(problem)} | {'use_sim_time'}
        for p in list(spec.parameters) + list(spec.from_arguments):
            assert p in table, f'{name}: {spec.name} has no parameter {p!r}'
        kinds = {p.name: type(p.resolve_default({})) if not callable(p.default) else None
                 for p in module.parameters(problem)}
        for p, a in spec.from_arguments.items():
            assert a in declared, f'{name}: launch argument {a!r} not declared'
            used.add(a)
            # passed as its parameter's type (launch_ros would read speed:=2 as an integer)
            want = kinds.get(p)
            if want is not None:
                assert mod._loop.argument_type(a) is want, (name, p, a, want)
        assert (PARAMS_DIR / spec.params_file).is_file()
        assert spec.managed == (spec.name in MANAGED)
        cls = [v for v in vars(module).values() if isinstance(v, type) and
               getattr(v, '__module__', None) == module.__name__ and
               hasattr(v, 'trigger_configure')]
        assert bool(cls) == spec.managed, f'{spec.name}: managed {spec.managed}'
    for proc in mod.PROCESSES:
        assert proc.executable in eps and proc.condition in declared
        used.add(proc.condition)
        used.update(part[1:-1] for a in proc.arguments for part in mod._loop.placeholders(a)
                    if part.startswith('{'))
        # a process that reads the problem file reads the loop's (the nodes' config_file)
        if proc.arguments[0] in ('sitl', 'fly', 'stress'):
            assert '--config={config}' in proc.arguments, (name, proc.arguments)
    assert used == declared, f'{name}: declared but unused: {sorted(declared - used)}'


class _Recorder:
    """A stand-in for a launch class: records its arguments."""

    made: list = []

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs
        _Recorder.made.append(self)


def _stand_ins():
    names = {
        'launch': ['LaunchDescription'],
        'launch.actions': ['DeclareLaunchArgument', 'EmitEvent', 'ExecuteProcess',
                           'RegisterEventHandler'],
        'launch.conditions': ['IfCondition'],
        'launch.events': ['matches_action'],
        'launch.substitutions': ['LaunchConfiguration'],
        'launch_ros.actions': ['LifecycleNode', 'Node'],
        'launch_ros.event_handlers': ['OnStateTransition'],
        'launch_ros.events.lifecycle': ['ChangeState'],
        'launch_ros.parameter_descriptions': ['ParameterValue'],
    }
    mods = {}
    for modname, classes in names.items():
        m = types.ModuleType(modname)
        for c in classes:
            setattr(m, c, type(c, (_Recorder,), {}))
        mods[modname] = m
    mods['launch_ros'] = types.ModuleType('launch_ros')
    mods['launch_ros.events'] = types.ModuleType('launch_ros.events')
    return mods


@pytest.mark.parametrize('name', LAUNCH_FILES)
def test_generate_launch_description_with_stand_ins(name, monkeypatch):
    pytest.importorskip('lifecycle_msgs')
    for modname, m in _stand_ins().items():
        monkeypatch.setitem(sys.modules, modname, m)
    _Recorder.made = []
    mod = load(name)
    ld = mod.generate_launch_description()
    assert type(ld).__name__ == 'LaunchDescription'
    made = {}
    for r in _Recorder.made:
        made.setdefault(type(r).__name__, []).append(r)
    nodes = made.get('Node', []) + made.get('LifecycleNode', [])
    assert sorted(n.kwargs['name'] for n in nodes) == sorted(s.name for s in mod.NODES)
    assert sorted(n.kwargs['name'] for n in made['LifecycleNode']) == \
        sorted(s.name for s in mod.NODES if s.managed)
    for n in nodes:
        k = n.kwargs
        assert k['package'] == 'robust_traj_ros'
        params_file, overrides = k['parameters']
        assert params_file.endswith(f"config/params/{k['name']}.yaml")
        assert ('/clock', 'clock') in k['remappings']
        assert type(k['namespace']).__name__ == 'LaunchConfiguration'
        for value in overrides.values():        # every launch argument typed (ARGUMENT_TYPES)
            if type(value).__name__ == 'ParameterValue':
                assert type(value.args[0]).__name__ == 'LaunchConfiguration'
                assert value.kwargs['value_type'] in (float, int, bool, str)
    managed = len(made['LifecycleNode'])
    assert len(made['EmitEvent']) == 2 * managed          # configure now, activate later
    assert len(made['RegisterEventHandler']) == managed
    assert all(h.kwargs['goal_state'] == 'inactive' for h in made['OnStateTransition'])
    assert len(made['DeclareLaunchArgument']) == len(mod.ARGUMENTS)
    assert len(made.get('ExecuteProcess', [])) == len(mod.PROCESSES)
    for proc, ep in zip(mod.PROCESSES, made.get('ExecuteProcess', [])):
        cmd = ep.kwargs['cmd']                 # each argument one token, placeholders filled
        assert len(cmd) == 1 + len(proc.arguments)
        for arg, parts in zip(proc.arguments, cmd[1:]):
            assert ''.join(p if isinstance(p, str) else '{%s}' % p.args[0]
                           for p in parts) == arg


def test_sim_launch_runs():
    """Where launch_ros is installed (a ROS 2 Jazzy install): the sim loop is launched for
    real; the controller reaches the active state."""
    pytest.importorskip('launch_ros')
    import os
    import subprocess
    import time
    ros2 = 'ros2'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    p = subprocess.Popen([ros2, 'launch', str(LAUNCH_DIR / 'sim.launch.py'), 'case:=0'],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 120
        lines = []
        while time.monotonic() < end:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
            if 'controller active: commanding' in line:
                break
        assert any('controller active: commanding' in ln for ln in lines), ''.join(lines)
    finally:
        p.terminate()
        p.wait(timeout=30)
