"""Drag estimator node: the CD0 EKF of :mod:`~robust_traj_ros.core.estimation.drag_estimator`
on ROS topics.

``DragEstimatorNode`` ('drag_estimator') subscribes the UAV state (``uav/state``,
``nav_msgs/Odometry``) and the applied controls (``robust_traj/controls``,
``sensor_msgs/JointState``) and publishes the estimate and its variance on
``robust_traj/parameter_estimate`` (``sensor_msgs/JointState``, names ``[CD0,
CD0.variance]``), stamped with the time of the state sample it includes.

Pairing states with controls. :meth:`DragEstimator.update` wants, with every state
sample at t_s, the controls applied *from t_s on*. The controller publishes a control
stamped with the time it is computed for, and the state and control of one instant can
arrive in either order, so a state sample is processed only once that is decided: when
the next state sample or a control stamped later than t_s has arrived. It is paired with
the latest control stamped at or before t_s (+1 us). This costs one sample of latency (20
ms at 50 Hz) and removes a one-period control lag that would bias CD0 by several percent
whenever the thrust lever ramps (0.002 of delta_T per 20 ms is ~0.14 N, 7 % of the drag).
Unset (zero) stamps are taken as the receipt time on the node's clock, as the controller
takes them. While no state arrives, the controls of the last ``CONTROL_HISTORY_S`` (5 s)
are kept, no more.

Input checks: messages that fail conversion (NaN, missing names, wrong frame), those
stamped before the epoch (a negative stamp: ``rejected_before_epoch_state``,
``rejected_before_epoch_controls``) and state samples or controls not newer than the
previous one are rejected and counted; so are
those stamped more than ``future_tolerance`` (0.25 s) ahead of the node's clock, which
therefore never become the stamp later messages must follow (while the clock reads 0,
before a simulated clock has started, the check waits for it: what is then found queued
ahead of the clock is dropped and counted as ``dropped_future``); warnings are throttled.
``diagnostics`` (1 Hz of the node's clock) reports the estimate, its standard deviation,
the latest normalized innovation (``innovation_sigma``), the current run of gate refusals
(``gate_rejections``) and every counter: WARN while the innovation gate refuses the
measurements, before the first EKF update and while the estimate lies outside the design
interval P of the plan, OK otherwise.

Innovation gate. A block measurement whose innovation is more than ``innovation_gate``
standard deviations of its predicted spread (5 by default: the shipped flights, with
noise, at both ends of P and on the JSBSim aircraft, stay below 4.3) is not fused: the
estimate is kept, the sample is logged and counted as ``rejected_by_filter``, and the
filter's ``gate_rejected`` counts it. Energy data that no CD0 explains (a vehicle that does
not move fed flight controls, a frozen state feed, a thrust model far off) therefore leave
the estimate where it was instead of driving it to the clamp. After
``gate_rejection_limit`` refusals in a row the variance is widened to the clamp range, so
that a CD0 that really changed is learned again while data that fit no CD0 stay refused
(:mod:`~robust_traj_ros.core.estimation.drag_estimator`, Innovation gate).

Parameters (the table :func:`parameters`: the filter settings of
:class:`~robust_traj_ros.core.estimation.drag_estimator.EstimatorConfig`, all read-only,
defaults from the problem file). The prior's 1-sigma band covers P; the clamp range
[0.0015, 0.0285] for the shipped problem is wide enough that an estimate outside P is
reported as such rather than hidden by the clamp, narrow enough to keep a filter fed bad
data bounded (the controller clamps what it uses to P anyway):

* ``config_file`` (string, read-only; default ''): problem YAML file, a path or a shipped
  config's name ('' = the shipped uav_climb.yaml)
* ``cd0_initial`` (double, read-only; default p0; [0, 1e+06]): prior mean of CD0
* ``cd0_sigma0`` (double, read-only; default half width of P; (0, 1e+06]): prior
  standard deviation of CD0
* ``cd0_min`` (double, read-only; default P widened by its width, >= 0; [0, 1e+06]):
  clamp range lower end
* ``cd0_max`` (double, read-only; default P widened by its width; [0, 1e+06]): clamp
  range upper end
* ``v_floor`` (double, read-only; default 8; (0, 1e+06]): no learning below this
  airspeed [m/s]
* ``max_dt`` (double, read-only; default 0.1; (0, 1e+06]): a longer gap between samples
  restarts the energy differencing [s]
* ``window`` (double, read-only; default 0.5; (0, 1e+06]): energy averaging block length
  [s] (DEFAULT_WINDOW_S)
* ``sigma_h`` (double, read-only; default 0.05; [0, 1e+06]): altitude measurement noise
  std [m]
* ``sigma_V`` (double, read-only; default 0.05; [0, 1e+06]): airspeed measurement noise
  std [m/s]
* ``process_noise_std`` (double, read-only; default 1e-05; [0, 1e+06]): random-walk std
  of CD0 [1/sqrt(s)]
* ``rate_model_sigma`` (double, read-only; default 0.05; [0, 1e+06]): white model error
  of dE/dt [m^2/s^3]
* ``innovation_gate`` (double, read-only; default 5; (0, 1e+06]): a block measurement
  whose innovation exceeds this many standard deviations is not fused
* ``gate_rejection_limit`` (integer, read-only; default 5; [1, 1000000]): this many
  consecutive measurements refused by the innovation gate widen the variance to the
  clamp range
* ``state_qos`` (string, read-only; default 'reliable'; reliable | sensor_data): QoS
  profile of the subscribed state: reliable (the simulated loop) or sensor_data (best
  effort, depth 5: a radio link); the same value for every node of a loop

A ``~/reset`` service (``std_srvs/Trigger``) restarts the filter from the prior and
publishes the prior's estimate at once (stamped now: the topic is latched, so no subscriber
keeps the estimate the reset discarded).
"""

from __future__ import annotations

import collections
import math
from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.estimation.drag_estimator import (
    ESTIMATED,
    GATE_REJECTION_LIMIT_MAX,
    DragEstimator,
    EstimatorConfig,
    estimator_config,
)
from robust_traj_ros.core.problem import Problem, load_problem
from robust_traj_ros.nodes.runner import run_node
from robust_traj_ros.ros import conversions, topics
from robust_traj_ros.ros.conversions import MessageError
from robust_traj_ros.ros.params import (
    CONFIG_FILE,
    Param,
    declare_config_file,
    declare_parameters,
    state_qos_param,
)
from robust_traj_ros.ros.throttle import KeyedThrottle

PARAMETER = ESTIMATED
#: Energy averaging block (EstimatorConfig's own default is 1 s). In the loop the first EKF
#: update comes after two blocks; until then the predicted law flies on p0. Measured with
#: the article's case 3 (no update delay): 1 s blocks -> 1.8-2.8 m of x deviation at the
#: ends of P, 0.5 s -> 0.9-1.1 m (0.9-1.2 m with 0.05 m / 0.05 m/s noise on h and V),
#: 0.25 s not better on average with noise. The same value as
#: :func:`robust_traj_ros.core.estimation.drag_estimator.estimator_config` (the plans of the
#: ``flight`` formulation keep the gains zero for the first ``update_delay`` = 1.5 s).
DEFAULT_WINDOW_S = 0.5
#: the controls kept while no state arrives (a state loss) [s]: those of this long before
#: the newest, and the one in effect at its start; a state stamped before them is counted
#: ``waiting_for_controls`` and not learned from
CONTROL_HISTORY_S = 5.0
_TIME_TOL = 1e-6
_LOG_THROTTLE_S = 5.0


class EstimatorConfigError(ConfigError):
    """Invalid estimator parameters at start-up."""


def default_estimator_config(problem, **overrides) -> EstimatorConfig:
    """The :class:`EstimatorConfig` of a loaded problem (see the module docstring)."""
    m = problem.model
    if PARAMETER not in m.parameter_names:
        raise EstimatorConfigError(f"the problem has no uncertain parameter {PARAMETER!r} "
                                   f"(uncertain: {m.parameter_names})")
    return estimator_config(m, **dict({"window": DEFAULT_WINDOW_S}, **overrides))


#: name -> (description, what the default is); every one a read-only double in [0, 1e6],
#: those of _POSITIVE in (0, 1e6] (the filter's own checks: EstimatorConfig)
_FILTER_PARAMETERS = {
    "cd0_initial": ("prior mean of CD0", "p0"),
    "cd0_sigma0": ("prior standard deviation of CD0", "half width of P"),
    "cd0_min": ("clamp range lower end", "P widened by its width, >= 0"),
    "cd0_max": ("clamp range upper end", "P widened by its width"),
    "v_floor": ("no learning below this airspeed [m/s]", None),
    "max_dt": ("a longer gap between samples restarts the energy differencing [s]", None),
    "window": ("energy averaging block length [s] (DEFAULT_WINDOW_S)", None),
    "sigma_h": ("altitude measurement noise std [m]", None),
    "sigma_V": ("airspeed measurement noise std [m/s]", None),
    "process_noise_std": ("random-walk std of CD0 [1/sqrt(s)]", None),
    "rate_model_sigma": ("white model error of dE/dt [m^2/s^3]", None),
    "innovation_gate": ("a block measurement whose innovation exceeds this many standard "
                        "deviations is not fused", None),
}


_POSITIVE = frozenset({"cd0_sigma0", "v_floor", "max_dt", "window", "innovation_gate"})
#: the one integer setting of the filter
_GATE_LIMIT = "gate_rejection_limit"


def parameters(problem: Problem) -> tuple[Param, ...]:
    """The estimator's parameter table (see :mod:`robust_traj_ros.ros.params`): the filter
    settings of :class:`EstimatorConfig`, defaults from the problem."""
    base = default_estimator_config(problem)
    return (CONFIG_FILE,) + tuple(
        Param(name, float(getattr(base, name)), text, range=(0.0, 1e6), read_only=True,
              open_low=name in _POSITIVE, doc_default=what)
        for name, (text, what) in _FILTER_PARAMETERS.items()) + (
        Param(_GATE_LIMIT, int(getattr(base, _GATE_LIMIT)), "this many consecutive "
              "measurements refused by the innovation gate widen the variance to the clamp "
              "range", range=(1, GATE_REJECTION_LIMIT_MAX), read_only=True),
        state_qos_param("subscribed"),)


class DragEstimatorNode(Node):
    """CD0 estimator (see module docstring). ``problem``: the parsed problem (a bringup
    that composes nodes parses it once); None: load ``config_file``."""

    def __init__(self, problem: Optional[Problem] = None, **kwargs):
        super().__init__("drag_estimator", **kwargs)
        try:
            cfg = declare_config_file(self)
            self.problem = problem if problem is not None else load_problem(cfg or None)
            p, _ = declare_parameters(self, parameters(self.problem))
            self.config = default_estimator_config(
                self.problem, **{n: p[n] for n in (*_FILTER_PARAMETERS, _GATE_LIMIT)})
        except ValueError as e:        # ConfigError, or the filter's own checks
            self.destroy_node()
            raise EstimatorConfigError(f"drag_estimator: invalid configuration: {e}") from e
        self.param_index = self.problem.model.parameter_names.index(PARAMETER)
        q = self.problem.model.parameters[self.param_index]
        self.p_interval = (q.lower, q.upper)
        self.estimator = DragEstimator(self.config)
        self.control_names = self.problem.model.control_names
        self._ci = {n: self.control_names.index(n) for n in ("C_L", "delta_T")}
        si = self.problem.model.state_names
        self._si = {n: si.index(n) for n in ("h", "gamma", "V")}
        self.counters = collections.Counter()
        self._log_throttle = KeyedThrottle(_LOG_THROTTLE_S)
        self._controls: collections.deque = collections.deque()   # (t, u), increasing t
        self._pending: collections.deque = collections.deque()    # (t, x), increasing t
        self._last_state_t: Optional[float] = None
        self._last_control_t: Optional[float] = None
        self.last_result = None
        #: (t, cd0, variance) of every publication (bounded)
        self.history: collections.deque = collections.deque(maxlen=100000)

        self._pub = self.create_publisher(JointState, topics.ESTIMATE_TOPIC, topics.ESTIMATE_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC,
                                               topics.DIAGNOSTICS_QOS)
        self.create_subscription(Odometry, topics.STATE_TOPIC, self._on_state,
                                 topics.state_qos(p["state_qos"]))
        self.create_subscription(JointState, topics.CONTROLS_TOPIC, self._on_controls,
                                 topics.CONTROLS_QOS)
        self.create_service(Trigger, topics.RESET_SERVICE, self._on_reset)
        self.create_timer(1.0, self._publish_diagnostics)

    # --------------------------------------------------------------- inputs
    def _reject(self, kind: str, text: str) -> None:
        self.counters[kind] += 1
        if self._log_throttle.allow(kind):        # per kind: one kind does not hide another
            self.get_logger().warning(f"{text} ({kind}: {self.counters[kind]} so far)")

    def _now(self) -> Optional[float]:
        """The node's clock [s], or None while it reads 0 (no simulated clock yet)."""
        t = self.get_clock().now().nanoseconds * 1e-9
        return t if t > 0 else None

    def _before_epoch(self, what: str, t: float) -> bool:
        """Refuse (count and log) a message stamped before the epoch: older than any clock
        reading, and not a stamp the estimate it would be published with can carry."""
        if t >= 0.0:
            return False
        self._reject(f"rejected_before_epoch_{what}",
                     f"{what} rejected: stamp {t:.6f} s is before the epoch")
        return True

    def _future(self, t: float, now: Optional[float]) -> bool:
        """Is stamp ``t`` too far ahead of the clock (first dropping what is queued from a
        stamp that the clock shows to be in the future)?"""
        if now is None:
            return False
        limit = now + self.config.future_tolerance
        if self._last_state_t is not None and self._last_state_t > limit:
            n = len(self._pending)
            self._pending = collections.deque(p for p in self._pending if p[0] <= limit)
            self.counters["dropped_future"] += n - len(self._pending) or 1
            self._last_state_t = self._pending[-1][0] if self._pending else None
        if self._last_control_t is not None and self._last_control_t > limit:
            n = len(self._controls)
            self._controls = collections.deque(c for c in self._controls if c[0] <= limit)
            self.counters["dropped_future"] += n - len(self._controls) or 1
            self._last_control_t = self._controls[-1][0] if self._controls else None
        return t > limit

    def _on_controls(self, msg: JointState) -> None:
        try:
            t, u = conversions.joint_state_to_controls(msg, self.control_names)
        except MessageError as e:
            self._reject("rejected_invalid_controls", f"controls rejected: {e}")
            return
        now = self._now()
        t = conversions.stamp_or_receipt(t, now)
        if self._before_epoch("controls", t):
            return
        if self._future(t, now):
            self._reject("rejected_future_controls",
                         f"controls rejected: stamp {t:.6f} s is more than "
                         f"{self.config.future_tolerance:g} s ahead of the clock")
            return
        if self._last_control_t is not None and t <= self._last_control_t:
            self._reject("rejected_out_of_order_controls",
                         f"controls rejected: stamp {t:.6f} s not after "
                         f"{self._last_control_t:.6f} s")
            return
        self._last_control_t = t
        self._controls.append((t, u))
        self.counters["controls"] += 1
        self._process(decided_before=t - _TIME_TOL)
        # bounded while the states are missing (they drop the controls they no longer
        # need in _process): every pending state is now at or after t - _TIME_TOL
        horizon = t - CONTROL_HISTORY_S
        while len(self._controls) > 1 and self._controls[1][0] <= horizon:
            self._controls.popleft()

    def _on_state(self, msg: Odometry) -> None:
        try:
            t, x = conversions.odometry_to_state(msg)
        except MessageError as e:
            self._reject("rejected_invalid_state", f"state rejected: {e}")
            return
        now = self._now()
        t = conversions.stamp_or_receipt(t, now)
        if self._before_epoch("state", t):
            return
        if self._future(t, now):
            self._reject("rejected_future_state",
                         f"state rejected: stamp {t:.6f} s is more than "
                         f"{self.config.future_tolerance:g} s ahead of the clock")
            return
        if self._last_state_t is not None and t <= self._last_state_t:
            self._reject("rejected_out_of_order_state",
                         f"state rejected: stamp {t:.6f} s not after {self._last_state_t:.6f} s")
            return
        self._last_state_t = t
        self.counters["states"] += 1
        self._pending.append((t, x))
        self._process(decided_before=t - _TIME_TOL)

    def _control_at(self, t: float):
        """Latest control stamped at or before t (+tolerance), or None."""
        best = None
        for tc, u in self._controls:
            if tc <= t + _TIME_TOL:
                best = u
            else:
                break
        return best

    def _process(self, decided_before: float) -> None:
        """Process the pending state samples older than ``decided_before``."""
        while self._pending and self._pending[0][0] < decided_before:
            t, x = self._pending.popleft()
            u = self._control_at(t)
            if u is None:
                self.counters["waiting_for_controls"] += 1
                self._publish(t)     # the prior: the estimator is alive
                continue
            self.last_result = self.estimator.update(
                t, x[self._si["h"]], x[self._si["V"]], u[self._ci["C_L"]],
                u[self._ci["delta_T"]], gamma=x[self._si["gamma"]], now=self._now())
            if self.last_result.reason.startswith("rejected"):
                self._reject("rejected_by_filter", f"sample rejected: {self.last_result.reason}")
            self._publish(t)
            # drop controls no longer needed (keep the one in effect at t)
            while len(self._controls) > 1 and self._controls[1][0] <= t + _TIME_TOL:
                self._controls.popleft()

    def _publish(self, t: float) -> None:
        cd0, var = self.estimator.cd0, self.estimator.variance
        self.history.append((t, cd0, var))
        self._pub.publish(conversions.estimate_to_joint_state(t, [cd0], [var], [PARAMETER]))
        self.counters["published"] += 1

    def _on_reset(self, request, response):
        self.estimator.reset()
        self._pending.clear()
        self._controls.clear()
        self._last_state_t = self._last_control_t = None
        self.last_result = None               # diagnostics: no sample since the reset
        # the prior at once: the estimate topic is latched, and a late joiner (or the
        # controller until the next sample) would take the estimate the reset discarded
        self._publish(self._now())
        response.success = True
        response.message = f"estimator reset to CD0 = {self.estimator.cd0:.6g}"
        self.get_logger().info(response.message)
        return response

    # ---------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        est = self.estimator
        stats = dict(est.stats)
        lo, hi = self.p_interval
        if est.gate_rejections:
            level, text = DiagnosticStatus.WARN, (
                f"innovation gate: the last {est.gate_rejections} measurement(s) refused "
                f"({est.last_innovation:.3g} sigma > {self.config.innovation_gate:g}): the "
                "energy data fit no CD0 near the estimate; estimate kept"
                + (", variance widened" if est.gate_rejections >= self.config.gate_rejection_limit
                   else ""))
        elif stats.get("updates", 0) == 0:
            level, text = DiagnosticStatus.WARN, "no EKF update yet (no informative data)"
        elif not (lo <= est.cd0 <= hi):
            level, text = DiagnosticStatus.WARN, (f"estimate {est.cd0:.5g} outside the design "
                                                  f"interval P = [{lo}, {hi}]")
        else:
            level = DiagnosticStatus.OK
            text = f"CD0 = {est.cd0:.5g} +- {math.sqrt(est.variance):.2g}"
        st = DiagnosticStatus(level=level, name=f"{self.get_fully_qualified_name()}: CD0 EKF",
                              message=text,
                              hardware_id="robust_traj_ros")
        values = {"cd0": f"{est.cd0:.9g}", "sigma": f"{math.sqrt(est.variance):.3g}",
                  "last_reason": self.last_result.reason if self.last_result else "none",
                  "gate_rejections": str(est.gate_rejections),
                  "innovation_sigma": ("none" if est.last_innovation is None
                                       else f"{est.last_innovation:.3g}")}
        values.update({f"filter_{k}": v for k, v in stats.items()})
        values.update(dict(self.counters))
        st.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[st])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)


def main(args=None) -> int:
    """Entry point ``drag_estimator_node``; takes ``--ros-args`` (-p, --params-file)."""
    return run_node(DragEstimatorNode, "drag_estimator", args=args)


if __name__ == "__main__":
    raise SystemExit(main())
