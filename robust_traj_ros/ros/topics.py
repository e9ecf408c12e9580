"""Topic and service names, frames and QoS profiles of the ROS interface contract.

Single source of truth for ``docs/ros_interfaces.md``: every node imports its
names and QoS from here, so publisher and subscriber always agree.

Names are relative (resolved in the node's namespace: ``--ros-args -r __ns:=/uav1`` moves a
whole loop to ``/uav1/...``), except ``/clock`` (ROS's global clock; a namespaced simulated
loop remaps it with ``-r /clock:=clock``), ``/diagnostics`` (where ROS's diagnostic
aggregator and tools listen, as diagnostic_updater publishes; the status names carry the
fully qualified node name, so loops in several namespaces stay apart) and ``/tf_static``.
``~/`` names are private to the node (``/mavlink_bridge/link_state`` without a namespace).

==========================  ==============================  ================================
constant                    name                            QoS
==========================  ==============================  ================================
``REFERENCE_TOPIC``         ``robust_traj/reference``       ``REFERENCE_QOS`` (latched)
``REFERENCE_PATH_TOPIC``    ``robust_traj/reference_path``  ``REFERENCE_PATH_QOS`` (latched)
``STATE_TOPIC``             ``uav/state``                   ``state_qos(name)``: ``STATE_QOS``
                                                            (reliable) or sensor data
``CONTROLS_TOPIC``          ``robust_traj/controls``        ``CONTROLS_QOS``
``CONTROLLER_MODE_TOPIC``   ``robust_traj/controller_mode`` ``CONTROLLER_MODE_QOS`` (latched)
``ESTIMATE_TOPIC``          ``robust_traj/parameter_estimate`` ``ESTIMATE_QOS`` (latched)
``CLOCK_TOPIC``             ``/clock``                      ``CLOCK_QOS``
``DIAGNOSTICS_TOPIC``       ``/diagnostics``                ``DIAGNOSTICS_QOS``
``TF_STATIC_TOPIC``         ``/tf_static``                  ``TF_STATIC_QOS`` (latched)
``REPLAN_SERVICE``          ``~/replan`` (planner)          (service, ``std_srvs/Trigger``)
``RESET_SERVICE``           ``~/reset`` (drag_estimator)    (service, ``std_srvs/Trigger``)
``LINK_STATE_TOPIC``        ``~/link_state`` (bridge)       ``LINK_STATE_QOS`` (latched)
``APPLIED_CONTROLS_TOPIC``  ``~/applied_controls`` (bridge) ``APPLIED_CONTROLS_QOS``
==========================  ==============================  ================================

"Latched" = reliable + transient local + keep last 1: a subscriber that joins
late still receives the last message. A latched subscriber must also use
transient local durability (a volatile subscriber does not get old samples).

Frames (REP-103, REP-105): :data:`MANOEUVRE_FRAME` ``manoeuvre`` is the frame of the plan
and of the state (x along the manoeuvre's course, y to its left, z = h up: right-handed,
z up); :data:`BASE_FRAME` ``base_link`` the vehicle (the odometry's ``child_frame_id``);
:data:`MAP_FRAME` ``map`` the ENU world frame of REP-105, to which the MAVLink bridge
publishes the static transform (``docs/ros_interfaces.md``).
"""

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

# ------------------------------------------------------------------ names
REFERENCE_TOPIC = 'robust_traj/reference'
REFERENCE_PATH_TOPIC = 'robust_traj/reference_path'
STATE_TOPIC = 'uav/state'
CONTROLS_TOPIC = 'robust_traj/controls'
CONTROLLER_MODE_TOPIC = 'robust_traj/controller_mode'
ESTIMATE_TOPIC = 'robust_traj/parameter_estimate'
PARAMETER_ESTIMATE_TOPIC = ESTIMATE_TOPIC          # alias, the contract's wording
CLOCK_TOPIC = '/clock'
DIAGNOSTICS_TOPIC = '/diagnostics'
TF_STATIC_TOPIC = '/tf_static'
REPLAN_SERVICE = '~/replan'
RESET_SERVICE = '~/reset'
LINK_STATE_TOPIC = '~/link_state'
APPLIED_CONTROLS_TOPIC = '~/applied_controls'
#: The remapping that moves ``/clock`` into a node's namespace (a namespaced simulated loop).
CLOCK_REMAP = '/clock:=clock'

#: Frames (REP-103/105, see the module docstring).
MANOEUVRE_FRAME = 'manoeuvre'
BASE_FRAME = 'base_link'
MAP_FRAME = 'map'

#: JointState name suffix of a parameter estimate's variance: ``CD0.variance``.
VARIANCE_SUFFIX = '.variance'

# ------------------------------------------------------------------ modes
#: Values of ``robust_traj/controller_mode`` (before the ``': '`` and the reason);
#: defined by the ROS-free core so that both sides share one definition.
from robust_traj_ros.core.control.tracking import (  # noqa: E402,F401
    MODE_FEEDBACK,
    MODE_HOLD,
    MODE_OPEN_LOOP,
    MODE_PREDICTED,
    MODE_WAITING,
    MODES,
)

#: The control laws a user may request (parameter ``mode`` of the controller).
LAW_MODES = (MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED)
#: Separator between mode and reason in the mode string.
MODE_REASON_SEPARATOR = ': '


# ------------------------------------------------------------------ QoS
def _qos(depth: int, durability: DurabilityPolicy) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


#: The plan: reliable, transient local, depth 1 (late joiners get the current plan).
REFERENCE_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
#: The nominal path for RViz/Foxglove: as the reference.
REFERENCE_PATH_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
#: UAV state (nav_msgs/Odometry), the deterministic (lockstep, simulated) loop's default:
#: reliable, volatile, depth 10.
STATE_QOS = _qos(10, DurabilityPolicy.VOLATILE)
#: The choices of the nodes' ``state_qos`` parameter: ``reliable`` (:data:`STATE_QOS`) and
#: ``sensor_data`` (rclpy's ``qos_profile_sensor_data``: best effort, volatile, depth 5, for
#: a radio link, where a late state is worth less than the next one). A best-effort
#: subscriber receives from either publisher; a reliable subscriber receives nothing from a
#: best-effort publisher: set one value for the whole loop.
STATE_QOS_PROFILES = {'reliable': STATE_QOS, 'sensor_data': qos_profile_sensor_data}
STATE_QOS_CHOICES = tuple(STATE_QOS_PROFILES)


def state_qos(name: str) -> QoSProfile:
    """The state topic's QoS profile of a ``state_qos`` parameter value."""
    try:
        return STATE_QOS_PROFILES[name]
    except KeyError:
        raise ValueError(f'state_qos: {name!r} is not one of {list(STATE_QOS_CHOICES)}') \
            from None


#: Applied controls (sensor_msgs/JointState): reliable, volatile, depth 10.
CONTROLS_QOS = _qos(10, DurabilityPolicy.VOLATILE)
#: Controller mode (std_msgs/String, published on change): reliable, transient local, depth 1.
CONTROLLER_MODE_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
#: Parameter estimate (sensor_msgs/JointState): reliable, transient local, depth 1, so a
#: controller that (re)joins mid-flight flies on the current estimate from its first tick
#: instead of p0 (a restart used to jump by 17 rate-limit steps in C_L).
ESTIMATE_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
#: /clock publisher: reliable, volatile (compatible with rclpy's best-effort
#: /clock subscription of use_sim_time).
CLOCK_QOS = _qos(10, DurabilityPolicy.VOLATILE)
#: diagnostics: the ROS default (reliable, volatile, depth 10).
DIAGNOSTICS_QOS = _qos(10, DurabilityPolicy.VOLATILE)
#: The bridge's link state (std_msgs/String ``state: reason``, published on change):
#: reliable, transient local, depth 1.
LINK_STATE_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
#: The controls each setpoint the bridge sent encodes: as the controls.
APPLIED_CONTROLS_QOS = CONTROLS_QOS
#: /tf_static as tf2's static broadcaster offers it: reliable, transient local, depth 1.
TF_STATIC_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)

__all__ = [n for n in dir() if n.isupper()] + ['state_qos']
