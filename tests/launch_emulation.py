"""The launch files' node tables as processes, where ``launch`` / ``launch_ros`` are not
installed: every node started with the command line ``launch_ros`` gives it (``--ros-args``,
``__node``, ``__ns``, the remappings, the params file, then the overrides) and every managed
node taken through configure and activate with the lifecycle services, as the launch file's
event handlers do.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAUNCH_DIR = REPO / 'launch'
PARAMS_DIR = REPO / 'config' / 'params'


def load(name: str):
    """The launch file ``launch/<name>`` as a module (its tables; launch is imported only by
    ``generate_launch_description``)."""
    path = LAUNCH_DIR / name
    spec = importlib.util.spec_from_file_location(name.replace('.', '_'), path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def entry_points() -> dict:
    """executable -> module, from setup.py's ENTRY_POINTS (parsed, not executed)."""
    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == 'ENTRY_POINTS' for t in node.targets):
            out = {}
            for e in ast.literal_eval(node.value):
                name, target = (s.strip() for s in e.split('=', 1))
                out[name] = target.split(':', 1)[0]
            return out
    raise AssertionError('setup.py defines no ENTRY_POINTS')


def _value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, str) and v == '':
        return "''"
    return str(v)


def _typed(v: str, kind: type) -> str:
    """A launch argument's text as a ``-p`` value of the parameter type ``kind``."""
    if kind is float:
        return repr(float(v))
    if kind is int:
        return str(int(v))
    if kind is bool:
        return _value(str(v).strip().lower() in ('true', '1', 'yes'))
    return _value(v)


def node_commands(mod, arguments: dict, extra: dict | None = None) -> list:
    """``[(NodeSpec, argv)]`` of a launch module's nodes for the launch ``arguments`` (the
    defaults otherwise); ``extra``: node name -> {parameter: value} appended (a test's own
    overrides, e.g. a small grid)."""
    values = {a.name: a.default for a in mod.ARGUMENTS}
    unknown = set(arguments) - set(values)
    assert not unknown, f'not launch arguments of {mod.__name__}: {sorted(unknown)}'
    values.update(arguments)
    eps = entry_points()
    out = []
    for spec in mod.NODES:
        argv = [sys.executable, '-m', eps[spec.executable], '--ros-args',
                '-r', f'__node:={spec.name}']
        if values['namespace']:
            argv += ['-r', f"__ns:=/{values['namespace'].strip('/')}"]
        argv += ['--params-file', str(PARAMS_DIR / spec.params_file)]
        for a, b in (mod._loop.CLOCK_REMAPPING, *spec.remappings):
            argv += ['-r', f'{a}:={b}']
        for k, v in spec.parameters.items():
            argv += ['-p', f'{k}:={_value(v)}']
        for k, a in spec.from_arguments.items():          # as launch_ros's ParameterValue
            argv += ['-p', f'{k}:={_typed(values[a], mod._loop.argument_type(a))}']
        for k, v in (extra or {}).get(spec.name, {}).items():
            argv += ['-p', f'{k}:={_value(v)}']
        argv += ['--log-level', values['log_level']]
        out.append((spec, argv))
    return out


def drive_lifecycle(node, executor, fqn: str, timeout: float = 30.0) -> list:
    """configure, then activate the managed node ``fqn`` through its services (what the
    launch file's ChangeState events do); returns the results."""
    import time  # noqa: PLC0415

    from lifecycle_msgs.msg import Transition  # noqa: PLC0415
    from lifecycle_msgs.srv import ChangeState  # noqa: PLC0415
    cli = node.create_client(ChangeState, f'{fqn}/change_state')
    results = []
    end = time.monotonic() + timeout
    while not cli.service_is_ready() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
    for tid in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
        fut = cli.call_async(ChangeState.Request(transition=Transition(id=tid)))
        while not fut.done() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        results.append(bool(fut.done() and fut.result().success))
    node.destroy_client(cli)
    return results
