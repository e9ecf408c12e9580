"""What the launch files of robust_traj_ros share: the loop as data, and its launch actions.

``sim.launch.py`` and ``sitl.launch.py`` describe their nodes as a table (:class:`NodeSpec`):
executable, node name, whether it is managed (lifecycle), its params file under
``config/params``, fixed parameter values and parameters taken from launch arguments, and
remappings. :func:`launch_description` turns a table into a ``LaunchDescription``: every node
in the ``namespace`` argument with ``/clock`` remapped into it, its params file first and the
overrides after it (each launch argument as the type of its parameter,
:data:`ARGUMENT_TYPES`), and for every managed node a ``configure`` at start and an
``activate`` when it reaches ``inactive`` (with the ``activate`` argument true).

Nothing here imports ``launch`` or ``launch_ros`` at module level: the tables can be read
and checked where those are not installed (``tests/test_launch.py``).
"""


import os
import re
from dataclasses import dataclass, field

PACKAGE = 'robust_traj_ros'


@dataclass(frozen=True)
class Argument:
    name: str
    default: str
    description: str


@dataclass(frozen=True)
class NodeSpec:
    """One node of a launch file. ``parameters``: fixed values; ``from_arguments``: parameter
    name -> launch argument name; ``remappings``: (from, to) pairs (relative names resolve in
    the namespace)."""

    executable: str
    name: str
    managed: bool = False
    parameters: dict = field(default_factory=dict)
    from_arguments: dict = field(default_factory=dict)
    remappings: tuple = ()

    @property
    def params_file(self) -> str:
        return f'{self.name}.yaml'


@dataclass(frozen=True)
class ProcessSpec:
    """A non-ROS process of the package (a console script in ``lib/robust_traj_ros``),
    started when the launch argument ``condition`` is true; ``{name}`` in an argument is
    replaced by the launch argument ``name`` (also within one: ``--config={config}``, which
    stays one argument when the value is empty)."""

    executable: str
    arguments: tuple
    condition: str


#: Arguments every launch file takes.
COMMON_ARGUMENTS = (
    Argument('namespace', '', "namespace of the whole loop ('' = none), e.g. uav1"),
    Argument('config', '', "problem file ('' = the shipped config/uav_climb.yaml)"),
    Argument('case', '3', 'OCP case 0-3 of the planner (method.md section 5)'),
    Argument('state_qos', 'reliable', 'QoS of the state topic: reliable or sensor_data'),
    Argument('activate', 'true', 'activate the managed nodes once configured (false: leave '
             'them inactive for `ros2 lifecycle set ... activate`)'),
    Argument('log_level', 'info', 'log level of every node'),
)
#: The type a launch argument's value is given to its parameter as (every other argument:
#: a string). launch_ros reads an argument as YAML, so ``speed:=2`` would reach the node as
#: an integer and ``true_cd0:=1e-2`` as a string, which the double parameters refuse.
ARGUMENT_TYPES = {'true_cd0': float, 'speed': float, 'case': int, 'allow_mode_change': bool}


def placeholders(argument: str) -> list:
    """A process argument split into text and ``{name}`` parts (see :class:`ProcessSpec`):
    ``'--config={config}'`` -> ``['--config=', '{config}']``."""
    return [part for part in re.split(r'(\{[A-Za-z_][A-Za-z0-9_]*\})', argument) if part]


def argument_type(name: str) -> type:
    """The type launch argument ``name`` is passed to a node's parameter as."""
    return ARGUMENT_TYPES.get(name, str)


#: Every node of a loop remaps the global clock into the loop's namespace (no-op without one).
CLOCK_REMAPPING = ('/clock', 'clock')


def share_dir() -> str:
    """The package's share directory (installed), or the repository (a source checkout)."""
    try:
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415
        return get_package_share_directory(PACKAGE)
    except Exception:  # noqa: BLE001 - not installed: the checkout this file is in
        return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def executable_path(name: str) -> str:
    """An executable of the package: ``<prefix>/lib/robust_traj_ros/<name>`` when installed,
    else the one on PATH (a source checkout's ``.venv``)."""
    import shutil  # noqa: PLC0415
    prefix = os.path.dirname(os.path.dirname(share_dir()))
    path = os.path.join(prefix, 'lib', PACKAGE, name)
    return path if os.path.isfile(path) else (shutil.which(name) or name)


def launch_description(arguments, nodes, processes=()):
    """The ``LaunchDescription`` of a table (see the module docstring)."""
    import lifecycle_msgs.msg  # noqa: PLC0415 (launch files import launch lazily)
    from launch.actions import (  # noqa: PLC0415
        DeclareLaunchArgument,
        EmitEvent,
        ExecuteProcess,
        RegisterEventHandler,
    )
    from launch.conditions import IfCondition  # noqa: PLC0415
    from launch.events import matches_action  # noqa: PLC0415
    from launch.substitutions import LaunchConfiguration  # noqa: PLC0415
    from launch_ros.actions import LifecycleNode, Node  # noqa: PLC0415
    from launch_ros.event_handlers import OnStateTransition  # noqa: PLC0415
    from launch_ros.events.lifecycle import ChangeState  # noqa: PLC0415
    from launch_ros.parameter_descriptions import ParameterValue  # noqa: PLC0415

    from launch import LaunchDescription  # noqa: PLC0415

    params_dir = os.path.join(share_dir(), 'config', 'params')
    entities = [DeclareLaunchArgument(a.name, default_value=a.default,
                                      description=a.description) for a in arguments]
    ns = LaunchConfiguration('namespace')
    for proc in processes:
        exe = executable_path(proc.executable)
        cmd = [exe] + [[LaunchConfiguration(part[1:-1]) if part.startswith('{') else part
                        for part in placeholders(a)] for a in proc.arguments]
        entities.append(ExecuteProcess(cmd=cmd, output='screen',
                                       condition=IfCondition(LaunchConfiguration(
                                           proc.condition))))
    for spec in nodes:
        overrides = dict(spec.parameters)
        overrides.update({p: ParameterValue(LaunchConfiguration(a), value_type=argument_type(a))
                          for p, a in spec.from_arguments.items()})
        kw = dict(package=PACKAGE, executable=spec.executable, name=spec.name, namespace=ns,
                  parameters=[os.path.join(params_dir, spec.params_file), overrides],
                  remappings=[CLOCK_REMAPPING, *spec.remappings], output='screen',
                  arguments=['--ros-args', '--log-level', LaunchConfiguration('log_level')])
        if not spec.managed:
            entities.append(Node(**kw))
            continue
        node = LifecycleNode(**kw)
        entities.append(node)
        entities.append(EmitEvent(event=ChangeState(
            lifecycle_node_matcher=matches_action(node),
            transition_id=lifecycle_msgs.msg.Transition.TRANSITION_CONFIGURE)))
        entities.append(RegisterEventHandler(OnStateTransition(
            target_lifecycle_node=node, goal_state='inactive',
            entities=[EmitEvent(event=ChangeState(
                lifecycle_node_matcher=matches_action(node),
                transition_id=lifecycle_msgs.msg.Transition.TRANSITION_ACTIVATE))]),
            condition=IfCondition(LaunchConfiguration('activate'))))
    return LaunchDescription(entities)
