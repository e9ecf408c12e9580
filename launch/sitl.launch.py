"""The loop to a MAVLink autopilot (PX4 or ArduPilot, real or SITL): planner, drag estimator,
controller and the MAVLink bridge.

    ros2 launch robust_traj_ros sitl.launch.py connection:=udpin:127.0.0.1:14540 autopilot:=px4
    ros2 launch robust_traj_ros sitl.launch.py sim_vehicle:=true true_cd0:=0.0195

The bridge publishes the vehicle's time as ``/clock`` (remapped into the namespace), every
other node runs on it; the estimator learns from the controls the bridge actually sent
(``mavlink_bridge/applied_controls``). The bridge and the controller are managed nodes:
configured at start and activated once inactive (``activate:=false``: leave them inactive,
``ros2 lifecycle set /mavlink_bridge activate`` engages later; a pilot's mode change
deactivates the bridge). ``sim_vehicle:=true`` also starts ``robust-traj sitl``, the
simulated UAV as a MAVLink vehicle with ``true_cd0``, of the problem file the nodes read
(``config``). The state topic defaults to the
sensor-data QoS here (a radio link). Parameters: ``config/params/<node>.yaml``, then the
values below.
"""

import importlib.util
import os

_spec = importlib.util.spec_from_file_location(
    '_robust_traj_loop', os.path.join(os.path.dirname(os.path.abspath(__file__)), '_loop.py'))
_loop = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_loop)

ARGUMENTS = tuple(a if a.name != 'state_qos' else _loop.Argument(
    'state_qos', 'sensor_data', a.description) for a in _loop.COMMON_ARGUMENTS) + (
    _loop.Argument('connection', 'udpin:127.0.0.1:14540', 'pymavlink connection string of '
                   'the vehicle (PX4 SITL: udpin:127.0.0.1:14540; ArduPilot SITL: '
                   'udpin:127.0.0.1:14550; serial: /dev/ttyACM0,921600)'),
    _loop.Argument('autopilot', 'px4', 'px4 or ardupilot'),
    _loop.Argument('allow_mode_change', 'false', 'the bridge may request OFFBOARD / GUIDED'),
    _loop.Argument('mode', 'predicted', 'control law: open_loop, feedback or predicted'),
    _loop.Argument('sim_vehicle', 'false', 'also start robust-traj sitl (the simulated UAV '
                   'as a MAVLink vehicle, sending to 127.0.0.1:14540)'),
    _loop.Argument('true_cd0', '0.015', 'with sim_vehicle: true CD0 of the simulated UAV'),
)
_COMMON = {'config_file': 'config', 'state_qos': 'state_qos'}
NODES = (
    _loop.NodeSpec('mavlink_bridge_node', 'mavlink_bridge', managed=True,
                   parameters={'publish_clock': True},
                   from_arguments=dict(_COMMON, connection='connection', autopilot='autopilot',
                                       allow_mode_change='allow_mode_change')),
    _loop.NodeSpec('drag_estimator_node', 'drag_estimator', parameters={'use_sim_time': True},
                   from_arguments=dict(_COMMON),
                   remappings=(('robust_traj/controls', 'mavlink_bridge/applied_controls'),)),
    _loop.NodeSpec('controller_node', 'controller', managed=True,
                   parameters={'use_sim_time': True},
                   from_arguments=dict(_COMMON, mode='mode')),
    _loop.NodeSpec('planner_node', 'planner',
                   parameters={'use_sim_time': True, 'min_subscribers': 1,
                               'start_delay': 1.0},
                   from_arguments={'config_file': 'config', 'case': 'case'}),
)
PROCESSES = (
    _loop.ProcessSpec('robust-traj', ('sitl', '--config={config}', '--true-cd0', '{true_cd0}',
                                      '--autopilot', '{autopilot}'), condition='sim_vehicle'),
)


def generate_launch_description():
    return _loop.launch_description(ARGUMENTS, NODES, PROCESSES)
