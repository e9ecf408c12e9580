"""What a flight summary needs from the topics: :class:`FlightMonitor` fills a :class:`FlightLog`.

The monitor subscribes the controls, the parameter estimate, the controller mode and the
diagnostics (names and QoS from :mod:`robust_traj_ros.ros.topics`) and appends what it
reads, with the time stamps of the messages, to the log. It only watches: a message it
cannot read is counted in :attr:`FlightMonitor.ignored` and logged (throttled), never
raised, so a malformed message cannot end a flight (the nodes validate what they use).
``/diagnostics`` is global: of its statuses the monitor keeps those of its own loop, the
ones whose name (``<fully qualified node name>: <what>``) names a node of its namespace
(:func:`in_namespace`).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from robust_traj_ros.ros import conversions, topics
from robust_traj_ros.ros.throttle import KeyedThrottle

__all__ = ["FlightLog", "FlightMonitor", "in_namespace"]


def in_namespace(status_name: str, namespace: str) -> bool:
    """Is the diagnostic status ``status_name`` (``/uav1/controller: watchdog``) of a node in
    ``namespace`` (``/uav1``; ``/`` the root)? A name that is no node's (another package's
    ``battery: voltage``) counts as the root namespace's."""
    node = status_name.split(":", 1)[0].strip()
    ns = (node.rsplit("/", 1)[0] or "/") if node.startswith("/") else "/"
    return ns == (namespace.rstrip("/") or "/")

_LOG_THROTTLE_S = 5.0


@dataclass
class FlightLog:
    """Time series of one flight (absolute times on the monitor's clock, seconds)."""

    t: list = field(default_factory=list)           # after each advance
    x_true: list = field(default_factory=list)      # true state at t
    u_applied: list = field(default_factory=list)   # control held over the step ending at t
    controls: list = field(default_factory=list)    # (t, u) published by the controller
    estimates: list = field(default_factory=list)   # (t, p, var) published by the estimator
    modes: list = field(default_factory=list)       # (t_received, mode string)
    diagnostics: list = field(default_factory=list)  # (t, name, level, message, values dict)


class FlightMonitor(Node):
    """The ``flight_monitor`` node (see the module docstring); ``control_names`` and
    ``parameter_names`` are the model's."""

    def __init__(self, log: FlightLog, control_names, parameter_names, **kw):
        super().__init__("flight_monitor", **kw)
        self.log = log
        self.control_names = list(control_names)
        self.parameter_names = list(parameter_names)
        self.ignored = {"controls": 0, "estimate": 0, "mode": 0, "diagnostics": 0}
        self._log_throttle = KeyedThrottle(_LOG_THROTTLE_S)
        self.create_subscription(JointState, topics.CONTROLS_TOPIC, self._on_controls,
                                 topics.CONTROLS_QOS)
        self.create_subscription(JointState, topics.ESTIMATE_TOPIC, self._on_estimate,
                                 topics.ESTIMATE_QOS)
        self.create_subscription(String, topics.CONTROLLER_MODE_TOPIC, self._on_mode,
                                 topics.CONTROLLER_MODE_QOS)
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, self._on_diag,
                                 topics.DIAGNOSTICS_QOS)

    @contextlib.contextmanager
    def _guard(self, what: str):
        try:
            yield
        except Exception as e:  # noqa: BLE001 - a malformed message must not end the flight
            self.ignored[what] += 1
            if self._log_throttle.allow(what):    # per kind: one kind does not hide another
                self.get_logger().warning(f"{what} message ignored: {e!r}")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_controls(self, msg):
        with self._guard("controls"):
            self.log.controls.append(conversions.joint_state_to_controls(msg, self.control_names))

    def _on_estimate(self, msg):
        with self._guard("estimate"):
            self.log.estimates.append(       # (NaN: a parameter the estimator leaves out)
                conversions.joint_state_to_estimate(msg, self.parameter_names, partial=True))

    def _on_mode(self, msg):
        with self._guard("mode"):
            self.log.modes.append((self._now(), str(msg.data)))

    def _on_diag(self, msg):
        with self._guard("diagnostics"):
            t = conversions.from_time_msg(msg.header.stamp)
            ns = self.get_namespace()
            self.log.diagnostics.extend(
                (t, st.name, int.from_bytes(st.level, "little") if isinstance(st.level, bytes)
                 else int(st.level), st.message, {kv.key: kv.value for kv in st.values})
                for st in msg.status if in_namespace(st.name, ns))
