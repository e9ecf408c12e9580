"""``controller`` node: a managed (lifecycle) ROS shell over the tracking controller
(:class:`~robust_traj_ros.core.control.tracking.TrackingController`).

Lifecycle (``rclpy.lifecycle``; ``ros2 lifecycle set /controller configure`` etc., or the
launch files and the bringup, which drive it):

* constructed = **unconfigured**: the parameters are declared (their defaults come from the
  problem file, read here); nothing is subscribed or published;
* **configure**: load the problem (again: a cleanup + configure picks up an edited file; a
  file that no longer loads or whose model no longer fits the declared parameters fails
  the transition, the node stays unconfigured and logs why), build the tracking controller,
  subscribe the reference (the latched plan arrives now), the state and the estimate;
* **activate**: command: the control timer starts and the controls are published;
* **deactivate**: stop commanding: the timer stops, no more controls (the vehicle side's
  input watchdog acts); the mode says ``inactive``. The rate limiter keeps the last command
  sent: the first command after the next activation is rate-limited against it for the
  time between the two (a vehicle that held it sees no step beyond the rate limits), and
  the mode is published again;
* **cleanup** drops the controller and the subscriptions, **shutdown** ends it;
* an exception in a transition callback is logged with its traceback (and kept as
  ``configure_error``); **on_error** then does what cleanup does, and the node is
  unconfigured (:func:`~robust_traj_ros.nodes.runner.on_error`); if that teardown raises
  too, the node is finalized and its process ends (status 1: a failure).

With ``autostart`` the node configures and activates itself at start (no lifecycle manager);
a configure failure then stops the node (status 1).

Subscribes (names and QoS from :mod:`robust_traj_ros.ros.topics`, relative to the
namespace):

* ``robust_traj/reference`` (JointTrajectory, transient local: a controller started after
  the planner still gets the current plan). Taken serialized; it is converted into a plan
  and the tracking controller's tables off the control thread (a worker thread; the new
  plan replaces the old one between two ticks), so the control tick keeps its period while
  a large plan arrives. A reference of
  more than ``MAX_REFERENCE_BYTES`` serialized or ``MAX_REFERENCE_POINTS`` points
  (:mod:`robust_traj_ros.ros.conversions`) is rejected with a reason, unconverted.
* ``uav/state`` (Odometry, QoS ``state_qos``), ``robust_traj/parameter_estimate``
  (JointState).

Publishes, from a fixed-rate timer on the node clock (with ``use_sim_time``
it ticks on ``/clock``), while active:

* ``robust_traj/controls`` (JointState [C_L, mu, delta_T], the applied,
  saturated and rate-limited controls; nothing while waiting for a reference),
* ``robust_traj/controller_mode`` (String ``mode: reason``, transient local,
  published when it changes),
* ``diagnostics`` (once per second of node time and on every mode change; configured
  but inactive, once per second WARN ``inactive: not commanding ...``, as the bridge).

Parameters (the table :func:`parameters`; ``ros2 param describe /controller <name>`` shows
the ranges):

* ``config_file`` (string, read-only; default ''): problem YAML file, a path or a shipped
  config's name ('' = the shipped uav_climb.yaml)
* ``autostart`` (bool, read-only; default false): configure and activate at start,
  without a lifecycle manager (ros2 lifecycle, a launch file or the bringup drive the
  transitions otherwise)
* ``rate_hz`` (integer; default 50; [1, 1000]): control rate [Hz]; a live change
  re-creates the timer
* ``mode`` (string; default 'predicted'; open_loop | feedback | predicted): control law
* ``state_timeout_s`` (double; default 0.25; [0.001, 60]): a state older than this is
  stale (feedback falls back to predicted) [s]
* ``estimate_timeout_s`` (double; default 2; [0.001, 3600]): an estimate older than this
  is stale (the last valid one is kept, and the mode says so) [s]
* ``use_fixed_parameter`` (bool; default false): predicted law with fixed_parameter
  instead of the estimate
* ``fixed_parameter`` (double[]; default p0; 1 finite value(s) for ['CD0'] within P: CD0
  in [0.0105, 0.0195]): fixed parameter value(s) for ['CD0'], within P
* ``hold_compensation`` (bool; default flight.hold_compensation of the problem): take
  the reference and the update at the middle of the hold interval (lead = 0.5 /
  rate_hz): a sample-and-hold command then acts centred on the plan
* ``estimate_weighting`` (string; default flight.estimate_weighting of the problem; none
  | shrink): none: use the estimate as it is; shrink: weight it by its confidence
  (docs/method.md 8.6; no usable variance: p0)
* ``state_qos`` (string, read-only; default 'reliable'; reliable | sensor_data): QoS
  profile of the subscribed state: reliable (the simulated loop) or sensor_data (best
  effort, depth 5: a radio link); the same value for every node of a loop

Invalid values are rejected at start (the constructor raises
:class:`ControllerConfigError`, ``main`` logs it and exits with status 1) and
when set live (``SetParametersResult(successful=False, reason=...)`` naming the
allowed range or values; :mod:`robust_traj_ros.ros.params`). Invalid messages are
counted and logged (throttled), never raised: an invalid reference keeps the current one,
an invalid state or estimate counts as invalid input for the watchdogs.

Times: everything is on the node clock (sim time with ``use_sim_time``). The
reference's ``header.stamp`` is when the plan's t = 0 occurs; the ages of
states and estimates are measured from their ``header.stamp`` (a zero stamp
is replaced by the receipt time).
"""

from __future__ import annotations

import math
import sys
import threading
from typing import Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.exceptions import ParameterException
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.control.tracking import PlanMismatchError, TrackingController
from robust_traj_ros.core.problem import Problem, load_problem
from robust_traj_ros.nodes.runner import (
    autostart,
    destroy_entities,
    finished,
    logged_transition,
    on_error,
    run_node,
)
from robust_traj_ros.ros import topics
from robust_traj_ros.ros.conversions import (
    MAX_REFERENCE_BYTES,
    MessageError,
    controls_to_joint_state,
    from_time_msg,
    joint_state_to_estimate,
    odometry_to_state,
    stamp_or_receipt,
    trajectory_to_plan,
)
from robust_traj_ros.ros.params import (
    AUTOSTART,
    CONFIG_FILE,
    Param,
    declare_config_file,
    declare_parameters,
    state_qos_param,
)
from robust_traj_ros.ros.throttle import KeyedThrottle

NODE_NAME = 'controller'
ESTIMATE_WEIGHTINGS = ('none', 'shrink')
#: The mode string while the node is not active (configured, not commanding).
INACTIVE_MODE = 'inactive: not commanding (lifecycle state inactive)'
_LOG_THROTTLE_S = 2.0


class ControllerConfigError(ConfigError):
    """The controller's parameters or config file are invalid at start."""


def _fixed_parameter_constraint(m) -> str:
    return (f'{m.np} finite value(s) for {m.parameter_names} within P: ' + ', '.join(
        f'{n} in [{lo:g}, {hi:g}]' for n, lo, hi in zip(m.parameter_names, m.p_lb, m.p_ub)))


def parameters(problem: Problem) -> tuple[Param, ...]:
    """The controller's parameter table (see :mod:`robust_traj_ros.ros.params`)."""
    m = problem.model

    def fixed_ok(v) -> Optional[str]:
        vals = list(v) if v is not None else []
        ok = len(vals) == m.np and all(math.isfinite(x) and lo <= x <= hi
                                       for x, lo, hi in zip(vals, m.p_lb, m.p_ub))
        return None if ok else f'expected {_fixed_parameter_constraint(m)}, got {vals}'

    return (
        CONFIG_FILE,
        AUTOSTART,
        Param('rate_hz', 50, 'control rate [Hz]; a live change re-creates the timer',
              range=(1, 1000)),
        Param('mode', topics.MODE_PREDICTED, 'control law', choices=topics.LAW_MODES),
        Param('state_timeout_s', 0.25, 'a state older than this is stale (feedback falls '
              'back to predicted) [s]', range=(0.001, 60.0)),
        Param('estimate_timeout_s', 2.0, 'an estimate older than this is stale (the last '
              'valid one is kept, and the mode says so) [s]', range=(0.001, 3600.0)),
        Param('use_fixed_parameter', False, 'predicted law with fixed_parameter instead of '
              'the estimate'),
        Param('fixed_parameter', [float(v) for v in m.p0],
              f'fixed parameter value(s) for {m.parameter_names}, within P', check=fixed_ok,
              constraint=_fixed_parameter_constraint(m), doc_default='p0'),
        Param('hold_compensation', bool(problem.flight.hold_compensation),
              'take the reference and the update at the middle of the hold interval (lead = '
              '0.5 / rate_hz): a sample-and-hold command then acts centred on the plan',
              doc_default='flight.hold_compensation of the problem'),
        Param('estimate_weighting', problem.flight.estimate_weighting,
              'none: use the estimate as it is; shrink: weight it by its confidence '
              '(docs/method.md 8.6; no usable variance: p0)', choices=ESTIMATE_WEIGHTINGS,
              doc_default='flight.estimate_weighting of the problem'),
        state_qos_param('subscribed'),
    )


class _PlanConverter:
    """Runs ``prepare(data)`` for serialized references on a thread of its own and hands
    each result to ``done(result)`` (on that thread); the newest pending message replaces
    an older one. Once :meth:`stop` has returned, ``done`` is never called again, even by a
    conversion that outlasts the join (a huge plan): its result is dropped."""

    def __init__(self, prepare, done):
        self._prepare, self._done = prepare, done
        self._cv = threading.Condition()
        self._pending: Optional[bytes] = None
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name='reference-converter',
                                        daemon=True)
        self._thread.start()

    def submit(self, data: bytes) -> None:
        with self._cv:
            self._pending = data
            self._cv.notify()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                data, self._pending = self._pending, None
            result = self._prepare(data)
            with self._cv:              # stop() waits for a hand-over under way, none after
                if self._stop:
                    return
                self._done(result)

    def stop(self, timeout: float = 2.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=timeout)


def convert_reference(data: bytes):
    """``(plan, t0, None)`` of a serialized reference, or ``(None, None, error)``."""
    try:
        if len(data) > MAX_REFERENCE_BYTES:
            raise MessageError(f'reference: {len(data)} bytes serialized exceed the limit of '
                               f'{MAX_REFERENCE_BYTES}')
        plan, t0 = trajectory_to_plan(deserialize_message(bytes(data), JointTrajectory))
        return plan, t0, None
    except MessageError as e:
        return None, None, e
    except Exception as e:  # noqa: BLE001 - a malformed message must never crash the node
        return None, None, RuntimeError(f'unexpected error: {e!r}')


class ControllerNode(LifecycleNode):
    """The ``controller`` node (see the module docstring). ``problem``: the parsed problem
    (a bringup that composes nodes parses it once; configure then uses it as it is); None:
    load ``config_file``. ``lockstep``: convert references on the executor thread, in the
    callback that receives them (a lockstep owner needs the plan installed when the drain
    that delivered it ends; simulated time does not run meanwhile)."""

    def __init__(self, problem: Optional[Problem] = None, lockstep: bool = False, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self._given_problem = problem
        self.lockstep = bool(lockstep)
        self.core: Optional[TrackingController] = None
        self._timer = None
        self._entities: list = []
        self._converter: Optional[_PlanConverter] = None
        self._converted = None
        self._plan_gc = None
        self._lock = threading.Lock()
        self.invalid = {'reference': 0, 'state': 0, 'estimate': 0}
        self._log_throttle = KeyedThrottle(_LOG_THROTTLE_S)
        self.ticks = 0
        self.references = 0
        self.active = False
        self._announce = False          # publish the mode at the next tick, changed or not
        self._last_output = None
        try:
            cfg = declare_config_file(self)
            self.problem = problem if problem is not None else load_problem(cfg or None)
            self.model = self.problem.model
            p, self._params = declare_parameters(self, parameters(self.problem))
        except (ConfigError, ParameterException, ValueError) as e:
            self.destroy_node()
            raise ControllerConfigError(f'controller: invalid configuration: {e}') from e
        self._rate, self._hold = int(p['rate_hz']), bool(p['hold_compensation'])
        self.add_post_set_parameters_callback(self._apply_parameters)
        autostart(self, p['autostart'], ControllerConfigError)

    # ------------------------------------------------------------ lifecycle
    @logged_transition
    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as e:  # noqa: BLE001 - a failed configure is reported, not raised
            self.configure_error = f'controller: configure failed: {e}'
            self.get_logger().error(self.configure_error)
            self._teardown()
            return TransitionCallbackReturn.FAILURE
        self.configure_error = None
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        if self._given_problem is None:
            cfg = self.get_parameter(CONFIG_FILE.name).value
            pb = load_problem(cfg or None)
            m0, m = self.problem.model, pb.model
            if (m.state_names, m.control_names, m.parameter_names) != \
                    (m0.state_names, m0.control_names, m0.parameter_names):
                raise ConfigError(f'config_file: the model of {pb.source} (states '
                                  f'{m.state_names}, controls {m.control_names}, parameters '
                                  f'{m.parameter_names}) is not the one the parameters were '
                                  'declared for at start; restart the node')
            self.problem, self.model = pb, m
        p = self._params.current()
        m = self.model
        self._rate, self._hold = int(p['rate_hz']), bool(p['hold_compensation'])
        self._fixed = [float(v) for v in p['fixed_parameter']]
        self._use_fixed = bool(p['use_fixed_parameter'])
        self.core = TrackingController(m, mode=p['mode'], state_timeout=p['state_timeout_s'],
                                       estimate_timeout=p['estimate_timeout_s'],
                                       p_fixed=self._fixed if self._use_fixed else None,
                                       lead=self._lead(),
                                       estimate_weighting=p['estimate_weighting'])
        self._state: Optional[np.ndarray] = None
        self._state_stamp: Optional[float] = None
        self._estimate: Optional[np.ndarray] = None
        self._estimate_var: Optional[np.ndarray] = None
        self._estimate_stamp: Optional[float] = None
        self._not_estimated: list[str] = []       # parameters the estimates leave out
        self._last_output = None
        self._last_diag = -math.inf

        self.pub_controls = self.create_lifecycle_publisher(JointState, topics.CONTROLS_TOPIC,
                                                            topics.CONTROLS_QOS)
        self.pub_mode = self.create_publisher(String, topics.CONTROLLER_MODE_TOPIC,
                                              topics.CONTROLLER_MODE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC,
                                              topics.DIAGNOSTICS_QOS)
        if not self.lockstep:
            self._plan_gc = self.create_guard_condition(self._install_converted)
            self._converter = _PlanConverter(self._prepare, self._on_converted)
        subs = [
            self.create_subscription(JointTrajectory, topics.REFERENCE_TOPIC,
                                     self._on_reference, topics.REFERENCE_QOS, raw=True),
            self.create_subscription(Odometry, topics.STATE_TOPIC, self._on_state,
                                     topics.state_qos(p['state_qos'])),
            self.create_subscription(JointState, topics.ESTIMATE_TOPIC, self._on_estimate,
                                     topics.ESTIMATE_QOS)]
        # inactive (configured, not commanding): the status once a second all the same, WARN
        # as the bridge's, so that a monitor sees the node and why it sends nothing
        idle = self.create_timer(1.0, self._publish_inactive_diagnostics)
        self._entities = [self.pub_controls, self.pub_mode, self.pub_diag, idle] + subs
        self.get_logger().info(
            f'controller configured: {self._rate} Hz, mode {p["mode"]}, model {m.name!r} from '
            f'{self.problem.source}; waiting for {topics.REFERENCE_TOPIC}')

    @logged_transition
    def on_activate(self, state) -> TransitionCallbackReturn:
        self._timer = self.create_timer(1.0 / self._rate, self._tick)
        self.active = True
        self._announce = True           # the mode topic says inactive (or nothing yet)
        self.get_logger().info('controller active: commanding')
        return super().on_activate(state)

    @logged_transition
    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._stop_timer()
        self.active = False
        self.pub_mode.publish(String(data=INACTIVE_MODE))
        # no core.reset(): the first command after an activation is rate-limited against the
        # last one sent, which a vehicle that holds its last input still applies
        self.get_logger().info('controller inactive: not commanding')
        return super().on_deactivate(state)

    @logged_transition
    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    @logged_transition
    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._teardown()
        finished(self)                 # the node's process ends (nodes/runner.py)
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        # a transition callback raised (logged by logged_transition): undo the configure
        return on_error(self, self._teardown)

    def _stop_timer(self) -> None:
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    def _teardown(self) -> None:
        self._stop_timer()
        self.active = False
        if self._converter is not None:
            self._converter.stop()
            self._converter = None
        with self._lock:                # a conversion handed over but not installed: dropped
            self._converted = None
        if self._plan_gc is not None:
            self.destroy_guard_condition(self._plan_gc)
            self._plan_gc = None
        destroy_entities(self, self._entities)
        self._entities = []
        self.core = None

    def destroy_node(self):
        if self._converter is not None:
            self._converter.stop()
            self._converter = None
        return super().destroy_node()

    def _lead(self) -> float:
        return 0.5 / self._rate if self._hold else 0.0

    # ---------------------------------------------------------- parameters
    def _apply_parameters(self, params) -> None:
        if self.core is None:        # unconfigured: configure reads the values
            return
        for p in params:
            if p.name == 'mode':
                self.core.set_mode(p.value)
            elif p.name == 'state_timeout_s':
                self.core.set_timeouts(state_timeout=p.value)
            elif p.name == 'estimate_timeout_s':
                self.core.set_timeouts(estimate_timeout=p.value)
            elif p.name == 'use_fixed_parameter':
                self._use_fixed = bool(p.value)
            elif p.name == 'fixed_parameter':
                self._fixed = [float(v) for v in p.value]
            elif p.name == 'rate_hz':
                self._rate = int(p.value)
                if self._timer is not None:
                    self.destroy_timer(self._timer)
                    self._timer = self.create_timer(1.0 / p.value, self._tick)
                self.core.set_lead(self._lead())
            elif p.name == 'hold_compensation':
                self._hold = bool(p.value)
                self.core.set_lead(self._lead())
            elif p.name == 'estimate_weighting':
                self.core.set_estimate_weighting(p.value)
            else:
                continue
            self.get_logger().info(f'parameter {p.name} set to {p.value!r}')
        self.core.set_fixed_parameter(self._fixed if self._use_fixed else None)

    # ------------------------------------------------------------ messages
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _rejected(self, what: str, err: Exception) -> None:
        self.invalid[what] += 1
        if self._log_throttle.allow(what):        # per kind: one kind does not hide another
            self.get_logger().warning(
                f'invalid {what} message #{self.invalid[what]} ignored: {err}')

    def _stamp(self, header) -> float:
        """The message stamp, or the receipt time if the stamp is unset (0)."""
        return stamp_or_receipt(from_time_msg(header.stamp), self._now())

    def _on_reference(self, data: bytes) -> None:
        if self._converter is None:                 # lockstep: convert and install here
            self._install(self._prepare(data))
        else:
            self._converter.submit(data)

    def _prepare(self, data: bytes):
        """``(prepared reference, plan, t0, None)`` or ``(None, None, None, error)``: the
        conversion and the tracking controller's tables, the O(N) work of a new plan
        (:meth:`TrackingController.prepare_reference` reads the model only)."""
        plan, t0, err = convert_reference(data)
        core = self.core
        if err is None and core is None:
            err = RuntimeError('not configured')
        if err is not None:
            return None, None, None, err
        try:
            return core.prepare_reference(plan, t0), plan, t0, None
        except PlanMismatchError as e:
            return None, None, None, e
        except Exception as e:  # noqa: BLE001 - a malformed message must never crash the node
            return None, None, None, RuntimeError(f'unexpected error: {e!r}')

    def _on_converted(self, result) -> None:
        """(converter thread) hand the result to the executor thread."""
        with self._lock:
            self._converted = result
        gc = self._plan_gc
        if gc is not None:
            gc.trigger()

    def _install_converted(self) -> None:
        with self._lock:
            result, self._converted = self._converted, None
        if result is not None:
            self._install(result)

    def _install(self, result) -> None:
        """Make a :meth:`_prepare` result the reference (O(1): between two ticks)."""
        prepared, plan, t0, err = result
        if self.core is None:
            return
        if err is None:
            try:
                self.core.install_reference(prepared)
            except PlanMismatchError as e:
                err = e
        if err is not None:
            self._rejected('reference', err)
            return
        self.references += 1
        self.get_logger().info(
            f'reference #{self.references}: case {plan.case}, {plan.method}, N = {plan.N}, '
            f'tf = {plan.tf:.3f} s, starts at t0 = {t0:.3f} s (now {self._now():.3f} s)')

    def _on_state(self, msg: Odometry) -> None:
        try:
            _, x = odometry_to_state(msg)
            stamp = self._stamp(msg.header)
        except Exception as e:  # noqa: BLE001 - MessageError, or anything a bad message causes
            self._rejected('state', e)
            # an invalid latest state counts as invalid input for the watchdog
            x, stamp = np.full(self.model.nx, np.nan), self._now()
        self._state, self._state_stamp = x, stamp

    def _on_estimate(self, msg: JointState) -> None:
        try:
            _, p, var = joint_state_to_estimate(msg, self.model.parameter_names, partial=True)
            stamp = self._stamp(msg.header)
            absent = np.isnan(p)
            if absent.any():        # not estimated (an estimator of a subset): held at p0
                p0 = self.core.plan.p0 if self.core.plan is not None else self.model.p0
                p, var = np.where(absent, p0, p), np.where(absent, 0.0, var)
                names = [n for n, a in zip(self.model.parameter_names, absent) if a]
                if names != self._not_estimated:
                    self._not_estimated = names
                    self.get_logger().info(f"the estimate carries no {', '.join(names)}: "
                                           f"held at p0 in (13)")
        except Exception as e:  # noqa: BLE001 - MessageError, or anything a bad message causes
            self._rejected('estimate', e)
            p, var, stamp = np.full(self.model.np, np.nan), None, self._now()
        self._estimate, self._estimate_var, self._estimate_stamp = p, var, stamp

    # ---------------------------------------------------------------- tick
    def _tick(self) -> None:
        if self.core is None or not self.active:
            return
        now = self._now()
        try:
            out = self.core.step(now, self._state, self._state_stamp, self._estimate,
                                 self._estimate_stamp, self._estimate_var)
        except Exception as e:  # noqa: BLE001 - a bug must not take the node down mid-flight
            self.get_logger().error(f'control step failed: {e!r}',
                                    throttle_duration_sec=_LOG_THROTTLE_S)
            return
        self.ticks += 1
        self._last_output = out
        if out.valid:
            self.pub_controls.publish(
                controls_to_joint_state(now, out.u, self.model.control_names))
        announce, self._announce = out.mode_changed or self._announce, False
        if announce:
            self.pub_mode.publish(String(data=out.mode_string))
            self.get_logger().info(f'mode -> {out.mode_string}')
        if announce or now - self._last_diag >= 1.0 or now < self._last_diag:
            self._publish_diagnostics(now, out)

    def _publish_inactive_diagnostics(self) -> None:
        if self.active:
            return                          # (the ticks publish the status)
        self._send_status(DiagnosticStatus.WARN, INACTIVE_MODE,
                          {'mode': 'inactive', 'ticks': self.ticks,
                           'references': self.references})

    def _publish_diagnostics(self, now: float, out) -> None:
        self._last_diag = now
        nominal = out.valid and out.mode in topics.LAW_MODES and len(out.reasons) == 1 and \
            out.reasons[0].startswith(('nominal', 'update', 'fixed parameter'))
        plan = self.core.plan
        values = {
            'mode': out.mode, 'requested_mode': self.core.mode, 'reasons': '; '.join(out.reasons),
            'ticks': self.ticks, 'references': self.references,
            'invalid_reference_messages': self.invalid['reference'],
            'invalid_state_messages': self.invalid['state'],
            'invalid_estimate_messages': self.invalid['estimate'],
        }
        if plan is not None:
            values.update({'plan_case': plan.case, 'plan_method': plan.method,
                           'plan_tf': f'{plan.tf:.6g}', 't0': f'{self.core.t0:.9g}'})
            if out.tau is not None:             # (None on an output without a plan time)
                values['tau'] = f'{out.tau:.6g}'
        if out.valid:
            values['u'] = str(np.round(out.u, 6).tolist())
            values['saturated'] = str(out.saturated.tolist())
            values['rate_limited'] = str(out.rate_limited.tolist())
        if out.p_used is not None:
            values['p_used'] = str(out.p_used.tolist())
        self._send_status(DiagnosticStatus.OK if nominal else DiagnosticStatus.WARN,
                          out.mode_string, values)

    def _send_status(self, level, message: str, values: dict) -> None:
        """The node's one diagnostics status (``<node>: tracking``), stamped now."""
        st = DiagnosticStatus(level=level, message=message,
                              name=f'{self.get_fully_qualified_name()}: tracking',
                              hardware_id='robust_traj_ros')
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[st])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)


def main(args=None) -> int:
    """Entry point ``controller_node``; takes ``--ros-args`` (-p, --params-file)."""
    return run_node(ControllerNode, NODE_NAME, args=args)


if __name__ == '__main__':
    sys.exit(main())
