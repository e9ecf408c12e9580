"""Planner node: solves the robust OCP and publishes the plan (``docs/ros_interfaces.md``).

``PlannerNode`` ('planner') loads a problem file, solves the chosen case at start, and
re-solves on ``~/replan`` (``std_srvs/Trigger``; ``/planner/replan`` without a namespace)
and on every change of a solve parameter. Solves run on a worker thread, warm-started from
the last good plan, so the executor keeps spinning (the service answers at once: 'replan
started' or 'busy'); each is logged when it starts (``solving case N (reason)``). A solve
parameter changed during a solve stops that solve at its next IPOPT iteration (logged as
superseded) and solves anew; the superseded solve's outcome (a plan, the stop, or a failure
of its own before it could stop) is discarded: neither published nor counted. Destroying
the node (a signal, a launch's shutdown) stops a solve too.

Publications

* ``robust_traj/reference`` (``trajectory_msgs/JointTrajectory``, latched): the plan;
  ``header.stamp`` is the time of t = 0 of the plan. It is fixed at the first publication
  (parameter ``start_time``; < 0 means "now" at that moment plus ``start_delay``, default
  0; with ``min_subscribers`` > 0 the first publication waits until that many subscribers
  of the reference are matched) and kept by every re-plan, so
  the controller's plan clock never jumps: a re-plan replaces the reference of the same
  flight.
* ``robust_traj/reference_path`` (``nav_msgs/Path``, latched): the nominal (x, y, h) poses.
* ``diagnostics``: level OK with tf, cost, solve time, iterations and the plan's
  certificate (``certificate``: ok or FAIL with the largest relative sensitivity error,
  ``certificate_worst``, ``certificate_tolerance``) after a successful solve, WARN with
  the same values when the certificate failed (the plan's sensitivities are not those of
  the flown system, core/ocp/certificate.py), ERROR with IPOPT's status and iteration
  count after a failed solve (after a solve that raised outside IPOPT, e.g. while
  building the NLP: status ``exception`` and the error), OK "solving" while a solve
  runs, and OK "plan ready; waiting for N subscriber(s) of robust_traj/reference (have K)"
  (keys ``subscribers``, ``min_subscribers``) while a plan waits for ``min_subscribers``
  (again when K changes). Stamped with the node's clock: with ``use_sim_time`` before
  the first /clock nothing is stamped 0; the latest status is held and published, stamped,
  at the clock's first reading (the reference waits for the clock the same way). The
  latest status is published again every second of the node's clock without a newer one,
  as the other nodes publish theirs (a diagnostic aggregator would mark a silent planner
  stale).

A change of a solve parameter (``case``, ``nodes``, ``method``, ``sensitivity_weight``,
``gain_lower``, ``gain_upper``, ``final_time_upper``, ``max_iter``, ``formulation``)
re-solves; a set to the values of the latest solve requested (running or done) does not
(it neither stops that solve nor starts another; ``~/replan`` solves again).
``sensitivity_weight`` is w of cost (1) for (``sensitivity_state``, the first uncertain
parameter): the article weights S_x only, so one scalar tunes its
robustness/time trade-off; the rest of the weight matrix stays as in the config.
``formulation`` ``flight`` (default) is the config's ``ocp`` with its ``flight`` options,
the plans meant to be flown by a sampled, rate-limited loop with the estimator in it;
``article`` is the ``ocp`` section alone.

Parameters (the table :func:`parameters`):

* ``config_file`` (string, read-only; default ''): problem YAML file, a path or a shipped
  config's name ('' = the shipped uav_climb.yaml)
* ``sensitivity_state`` (string, read-only; default 'x'; x | y | h | chi | gamma | V):
  state i of the weight w_i0 set by sensitivity_weight
* ``formulation`` (string; default 'flight'; flight | article): flight: the config's ocp
  + flight options (plans for a sampled, rate-limited loop with the estimator in it);
  article: ocp alone
* ``case`` (integer; default 3; [0, 3]): OCP case of spec Table 3: 0 min tf, 1 open-loop
  sensitivity, 2 closed-loop (feedback), 3 predicted feedback
* ``nodes`` (integer; default ocp.nodes of the problem; [10, 2000]): number N of
  collocation intervals (>= ocp.gain_hold of the problem)
* ``method`` (string; default ocp.method of the problem; trapezoidal | hermite-simpson):
  transcription
* ``sensitivity_weight`` (double; default the config's weight of that pair; [0, 1e+12]):
  w_i0 of cost (1) for (state sensitivity_state, parameter CD0); the other weights come
  from the config
* ``gain_lower`` (double; default ocp.gain_bounds of the problem; [-1e+06, 0]):
  element-wise lower gain bound K_lb of (11)/(30)
* ``gain_upper`` (double; default ocp.gain_bounds of the problem; [0, 1e+06]):
  element-wise upper gain bound K_ub of (11)/(30)
* ``final_time_upper`` (double; default the formulation's: flight.final_time_upper
  (flight) or final_time.upper (article) of the problem (range from its lower bound);
  [1, 1e+09]): upper bound of the free final time tf [s]
* ``max_iter`` (integer; default solver.max_iter of the problem or 3000; [1,
  2147483647]): IPOPT iteration limit
* ``start_time`` (double, read-only; default -1; <= 2147483647): time [s, ROS clock] of
  t = 0 of the plan; < 0: the time of the first publication + start_delay. Re-plans keep
  it.
* ``min_subscribers`` (integer, read-only; default 0; [0, 1000]): the first publication
  waits until this many subscribers of the reference are matched (then t = 0 is
  stamped), so that a plan that starts soon after its publication is not missed by a
  late-discovered controller
* ``start_delay`` (double, read-only; default 0; [0, 3600]): with start_time < 0: t = 0
  of the plan is this long after the first publication [s], so that subscribers have the
  plan before it starts
* ``plan_file`` (string, read-only; default ''): a plan file of robust-traj solve --out
  to publish at start instead of solving ('' = solve); checked against the problem
  (names, sizes, bounds, dynamics, version) and the case parameter; re-plans solve,
  warm-started from it

A failed solve publishes nothing on the reference: the last good plan stays latched
(transient local) and in use. So does a plan that no reference message can carry (a stamp
of its path past the latest ROS time, 2^31 - 1 s): diagnostics ERROR ``plan not
published: <why>`` with status ``unpublishable``, counted as a failure.

Parameters are checked by the table (ranges, choices) and by :func:`check_values` (cross
checks: gain_lower <= gain_upper, final_time_upper >= the formulation's update_delay,
nodes >= ocp.gain_hold, and the OCP settings of the request built as a solve builds them)
both at start (the node refuses to start) and live (the ``SetParametersResult`` carries
the reason, naming the parameter). The defaults of ``nodes`` and ``max_iter`` are the
problem's ocp.nodes and solver.max_iter as they are, never clamped: a problem value
outside the parameter's range is refused at start naming the problem's field
(:func:`check_problem_defaults`), unless the parameter is given.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass
from typing import Optional

import numpy as np
import rclpy
import rclpy.exceptions
import rclpy.executors
import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Path as PathMsg
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.ocp import certificate
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.plan_file import load_plan_for
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, start_settings
from robust_traj_ros.core.ocp.settings import METHODS, OCPSettings
from robust_traj_ros.core.ocp.solve import STOPPED, SolveError, stoppable
from robust_traj_ros.core.problem import Problem, load_problem
from robust_traj_ros.nodes.runner import run_node
from robust_traj_ros.ros import conversions, topics
from robust_traj_ros.ros.params import (
    CONFIG_FILE,
    Param,
    declare_config_file,
    declare_parameters,
)

#: Parameters whose change triggers a re-solve.
SOLVE_PARAMETERS = ("case", "nodes", "method", "sensitivity_weight", "gain_lower",
                    "gain_upper", "final_time_upper", "max_iter", "formulation")
#: ``flight``: the config's ``ocp`` plus its ``flight`` options (the plans that fly:
#: bounded case 2 updates, gain-rate limit, update delay, terminal weights);
#: ``article``: the ``ocp`` section alone (the article's formulation).
FORMULATIONS = ("flight", "article")
#: the range of ``nodes`` (the NLP's size and IPOPT's memory grow linearly with N, its time
#: faster); a problem whose ocp.nodes lies outside it is refused at start, naming ocp.nodes,
#: unless ``nodes`` is given
NODES_RANGE = (10, 2000)
#: the range of ``max_iter``: at least one iteration, at most IPOPT's int; a problem whose
#: solver.max_iter lies outside it is refused at start, naming solver.max_iter, unless
#: ``max_iter`` is given
MAX_ITER_RANGE = (1, 2**31 - 1)
#: the field of the problem's OCP settings a ConfigError names -> the planner parameter
#: that set it (the refusal of a parameter set names the parameter)
_SETTING_PARAMETER = {
    "ocp.nodes": "nodes", "ocp.gain_hold": "nodes", "ocp.method": "method",
    "ocp.gain_bounds.lower": "gain_lower", "ocp.gain_bounds.upper": "gain_upper",
    "final_time.upper": "final_time_upper", "final_time.guess": "final_time_upper",
    "ocp.update_delay": "final_time_upper", "ocp.sensitivity_weights": "sensitivity_weight",
}
#: ``SolveError.status`` of a solve that raised outside IPOPT (building the NLP, a setting)
EXCEPTION_STATUS = "exception"
#: the latest status is published again after this long without a newer one [s, node clock]
DIAGNOSTICS_PERIOD_S = 1.0


class PlannerConfigError(ConfigError):
    """Invalid planner parameters at start-up."""


class SolveException(SolveError):
    """A solve that raised outside IPOPT (building the NLP, an invalid setting): status
    :data:`EXCEPTION_STATUS`, ``error`` the exception's type and text."""

    def __init__(self, error: BaseException, solve_time_s: float):
        self.error = f"{type(error).__name__}: {error}"
        super().__init__(self.error, EXCEPTION_STATUS, -1, solve_time_s)


@dataclass(frozen=True)
class SolveRequest:
    case: int
    nodes: int
    method: str
    sensitivity_weight: float
    gain_lower: float
    gain_upper: float
    final_time_upper: float
    max_iter: int
    formulation: str = "flight"
    reason: str = ""

    def key(self) -> tuple:
        return (self.case, self.nodes, self.method, self.sensitivity_weight, self.gain_lower,
                self.gain_upper, self.final_time_upper, self.max_iter, self.formulation)


def parameters(problem: Problem) -> tuple[Param, ...]:
    """The planner's parameter table (see :mod:`robust_traj_ros.ros.params`)."""
    m, o = problem.model, problem.ocp
    w = _base_weights(problem)
    states = tuple(m.state_names)

    def weight(values) -> float:
        return float(w[states.index(values["sensitivity_state"]), 0])

    return (
        CONFIG_FILE,
        Param("sensitivity_state", "x" if "x" in states else states[0],
              "state i of the weight w_i0 set by sensitivity_weight", choices=states,
              read_only=True),
        Param("formulation", "flight", "flight: the config's ocp + flight options (plans for a "
              "sampled, rate-limited loop with the estimator in it); article: ocp alone",
              choices=FORMULATIONS),
        Param("case", 3, "OCP case of spec Table 3: 0 min tf, 1 open-loop sensitivity, "
              "2 closed-loop (feedback), 3 predicted feedback", range=(0, 3)),
        Param("nodes", int(o.nodes), "number N of collocation intervals (>= ocp.gain_hold of "
              "the problem)", range=NODES_RANGE, doc_default="ocp.nodes of the problem"),
        Param("method", o.method, "transcription", choices=METHODS,
              doc_default="ocp.method of the problem"),
        Param("sensitivity_weight", weight, f"w_i0 of cost (1) for (state sensitivity_state, "
              f"parameter {m.parameter_names[0]}); the other weights come from the config",
              range=(0.0, 1e12), doc_default="the config's weight of that pair"),
        Param("gain_lower", float(o.gain_lower), "element-wise lower gain bound K_lb of "
              "(11)/(30)", range=(-1e6, 0.0), doc_default="ocp.gain_bounds of the problem"),
        Param("gain_upper", float(o.gain_upper), "element-wise upper gain bound K_ub of "
              "(11)/(30)", range=(0.0, 1e6), doc_default="ocp.gain_bounds of the problem"),
        Param("final_time_upper", lambda v: float(
            problem.flight_ocp.tf_upper if v["formulation"] == "flight" else o.tf_upper),
              "upper bound of the free final time tf [s]", range=(float(o.tf_lower), 1e9),
              doc_default="the formulation's: flight.final_time_upper (flight) or "
                          "final_time.upper (article) of the problem (range from its lower "
                          "bound)"),
        Param("max_iter", _config_max_iter(problem), "IPOPT iteration limit",
              range=MAX_ITER_RANGE, doc_default="solver.max_iter of the problem or 3000"),
        Param("start_time", -1.0, "time [s, ROS clock] of t = 0 of the plan; < 0: the time of "
              "the first publication + start_delay. Re-plans keep it.", read_only=True,
              check=_start_time_ok, constraint=f"<= {conversions.TIME_MAX_S:.0f}"),
        Param("min_subscribers", 0, "the first publication waits until this many subscribers "
              "of the reference are matched (then t = 0 is stamped), so that a plan that "
              "starts soon after its publication is not missed by a late-discovered "
              "controller", range=(0, 1000), read_only=True),
        Param("start_delay", 0.0, "with start_time < 0: t = 0 of the plan is this long after "
              "the first publication [s], so that subscribers have the plan before it starts",
              range=(0.0, 3600.0), read_only=True),
        Param("plan_file", "", "a plan file of robust-traj solve --out to publish at start "
              "instead of solving ('' = solve); checked against the problem (names, sizes, "
              "bounds, dynamics, version) and the case parameter; re-plans solve, warm-started "
              "from it", read_only=True),
    )


def _start_time_ok(value: float) -> Optional[str]:
    """Why ``start_time`` cannot stamp the reference (a ROS time has int32 seconds)."""
    if value > conversions.TIME_MAX_S:
        return (f"{value:g} is above {conversions.TIME_MAX_S:.0f}, the latest ROS time [s] "
                f"(builtin_interfaces/Time has int32 seconds; a time in seconds, not "
                f"nanoseconds)")
    return None


def _base_weights(problem: Problem) -> np.ndarray:
    m, o = problem.model, problem.ocp
    return np.zeros((m.nx, m.np)) if o.weights is None else np.asarray(o.weights, float)


def _config_max_iter(problem: Problem) -> int:
    """solver.max_iter of the problem (3000 if absent), as it is (never clamped)."""
    return int(problem.ocp.solver.get("max_iter", 3000))


def check_problem_defaults(problem: Problem, given=()) -> Optional[str]:
    """Why the problem's values that are the defaults of ``nodes`` and ``max_iter``
    (ocp.nodes, solver.max_iter) cannot be those parameters' values (outside
    :data:`NODES_RANGE` / :data:`MAX_ITER_RANGE`), naming the problem's field; None if they
    can. A parameter in ``given`` (set by the user) does not take its default and is not
    checked here (its own value is checked by its range)."""
    for name, field, value, (lo, hi) in (
            ("nodes", "ocp.nodes", int(problem.ocp.nodes), NODES_RANGE),
            ("max_iter", "solver.max_iter", _config_max_iter(problem), MAX_ITER_RANGE)):
        if name not in given and not lo <= value <= hi:
            return (f"{field}: {value} of the problem is outside the planner's range "
                    f"[{lo}, {hi}] of {name} (the parameter it is the default of); set the "
                    f"parameter {name} within it or change {field}")
    return None


def request_of(vals: dict, reason: str = "") -> SolveRequest:
    """The solve request of parameter values (``vals``: at least :data:`SOLVE_PARAMETERS`)."""
    return SolveRequest(int(vals["case"]), int(vals["nodes"]), str(vals["method"]),
                        float(vals["sensitivity_weight"]), float(vals["gain_lower"]),
                        float(vals["gain_upper"]), float(vals["final_time_upper"]),
                        int(vals["max_iter"]), str(vals["formulation"]), reason)


def solve_settings(problem: Problem, req: SolveRequest, sensitivity_state: str
                   ) -> OCPSettings:
    """The OCP settings of a solve request: the formulation's settings of the problem with
    the request's values (``sensitivity_weight`` is w of (``sensitivity_state``, the first
    uncertain parameter)). ConfigError (naming the settings' field) if they are invalid."""
    w = _base_weights(problem).copy()
    w[problem.model.state_names.index(sensitivity_state), 0] = req.sensitivity_weight
    solver = dict(problem.ocp.solver)
    solver["max_iter"] = req.max_iter
    tf_guess = problem.ocp.tf_guess
    if tf_guess is not None:
        tf_guess = min(max(tf_guess, problem.ocp.tf_lower), req.final_time_upper)
    base = problem.flight_ocp if req.formulation == "flight" else problem.ocp
    return base.with_(nodes=req.nodes, method=req.method, weights=w,
                      gain_lower=req.gain_lower, gain_upper=req.gain_upper,
                      tf_upper=req.final_time_upper, tf_guess=tf_guess, solver=solver)


def check_values(problem: Problem, vals: dict) -> Optional[str]:
    """The planner's cross checks of a parameter set (``vals``: every parameter of the table,
    a proposed change applied): None if valid, else the reason, naming the parameter. The
    request's OCP settings are built, so a set that the solve would refuse is refused
    here."""
    if vals["gain_lower"] > vals["gain_upper"]:
        return (f"gain_lower ({vals['gain_lower']}) must be <= gain_upper "
                f"({vals['gain_upper']})")
    flight = vals["formulation"] == "flight"
    base = problem.flight_ocp if flight else problem.ocp
    field = "flight.update_delay" if flight else "ocp.update_delay"
    if vals["final_time_upper"] < base.update_delay:
        return (f"final_time_upper: {vals['final_time_upper']} is below the "
                f"{vals['formulation']} formulation's update_delay {base.update_delay} s "
                f"({field} of the problem)")
    if vals["nodes"] < base.gain_hold:
        return (f"nodes: {vals['nodes']} is below ocp.gain_hold {base.gain_hold} of the "
                f"problem (one gain is held over gain_hold intervals: nodes must be >= "
                f"{base.gain_hold})")
    try:
        solve_settings(problem, request_of(vals), str(vals["sensitivity_state"]))
    except ConfigError as e:
        text = str(e)
        name = _SETTING_PARAMETER.get(text.split(":", 1)[0])
        if name is None:
            return f"the solve parameters do not fit the problem: {text}"
        return f"{name}: {vals[name]!r} does not fit the problem: {text}"
    return None


class PlannerNode(Node):
    """Robust OCP planner (see module docstring)."""

    def __init__(self, problem: Optional[Problem] = None, **kwargs):
        kwargs.setdefault("automatically_declare_parameters_from_overrides", False)
        super().__init__("planner", **kwargs)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop_solve = threading.Event()      # the running solve's: set, it ends
        self._pending: Optional[SolveRequest] = None
        self._in_flight = 0       # solves taken by the worker whose result is not handled
        self._shutdown = False
        #: (request, plan | SolveError, wall s, superseded by) of each finished solve, in
        #: order, for the executor (a solve can finish before the last one is handled)
        self._results: list = []
        self.plan: Optional[Plan] = None   # last good plan (published)
        self._published: Optional[Plan] = None   # the plan the reference carries now
        self.start_time: Optional[float] = None    # [s] ROS time of t = 0 of the plan
        self.solves = 0
        self.failures = 0
        self.plans_published = 0
        self.last_status: Optional[str] = None
        self.last_error: Optional[SolveError] = None
        self._ocp_cache: dict = {}

        try:
            self.problem = self._declare_parameters(problem)
            loaded = self._load_plan_file()
        except ConfigError as e:
            self.destroy_node()
            raise PlannerConfigError(f"planner: invalid configuration: {e}") from e
        #: the solve parameters of the latest solve requested (running, queued or done)
        self._requested_key: Optional[tuple] = None
        self.add_post_set_parameters_callback(self._after_set_parameters)

        self._ref_pub = self.create_publisher(JointTrajectory, topics.REFERENCE_TOPIC,
                                              topics.REFERENCE_QOS)
        self._path_pub = self.create_publisher(PathMsg, topics.REFERENCE_PATH_TOPIC,
                                               topics.REFERENCE_PATH_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC,
                                               topics.DIAGNOSTICS_QOS)
        self._srv = self.create_service(Trigger, topics.REPLAN_SERVICE, self._on_replan)
        self._done_gc = self.create_guard_condition(self._on_solve_done)
        # Publications deferred until a clock is available (use_sim_time before /clock: the
        # reference's t = 0 and the diagnostics' stamps are times of that clock) or until the
        # reference has min_subscribers: retried on a steady (wall) timer, which runs whether
        # or not simulated time moves. Before the clock, the latest diagnostics are held.
        self._deferred_timer = None
        self._deferred_why: Optional[str] = None       # what the plan waits for (logged once)
        self._held_diag: Optional[DiagnosticArray] = None
        self._waiting_have: Optional[int] = None     # the subscribers the status last said
        if self._now_available() is None:
            self._defer(None)
        # the latest status again every second of the node's clock without a newer one, as
        # the other nodes publish theirs (a diagnostic aggregator marks a silent one stale)
        self._last_diag: Optional[DiagnosticArray] = None
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._repeat_diag)
        self._worker = threading.Thread(target=self._worker_loop, name="planner-solver",
                                        daemon=True)
        self._worker.start()
        if loaded is None:
            self.request_solve("start")
        else:
            self.plan = loaded
            self.last_status = "loaded"
            self.get_logger().info(
                f"case {loaded.case} plan loaded from {self.get_parameter('plan_file').value}:"
                f" tf = {loaded.tf:.4f} s, cost = {loaded.cost['total']:.6g} (not solved)")
            self._publish_plan()

    # ------------------------------------------------------------ parameters
    def _declare_parameters(self, problem: Optional[Problem]) -> Problem:
        cfg = declare_config_file(self)
        pb = problem if problem is not None else load_problem(cfg or None)
        self.problem = pb
        # the parameters given (overrides, -p, --params-file), which do not take a default:
        # rclpy keeps them in Node._parameter_overrides, which has no public accessor before
        # a declaration (without it every parameter counts as not given, and a problem value
        # outside the planner's range is refused even when the parameter is set)
        why = check_problem_defaults(pb, set(getattr(self, "_parameter_overrides", {})))
        if why:
            raise ConfigError(why)
        declare_parameters(self, parameters(pb), self._validate)
        return pb

    def _load_plan_file(self) -> Optional[Plan]:
        """The plan of ``plan_file`` (None if ''), checked against the problem and the
        ``case`` parameter; ConfigError if it does not fit."""
        path = str(self.get_parameter("plan_file").value)
        if not path:
            return None
        plan = load_plan_for(path, self.problem.model, self.problem.raw)
        case = int(self.get_parameter("case").value)
        if plan.case != case:
            raise ConfigError(f"plan_file: {path} holds a plan of case {plan.case}, the "
                              f"case parameter is {case}")
        return plan

    def _values(self, overrides: Optional[dict] = None) -> dict:
        vals = {n: self.get_parameter(n).value for n in SOLVE_PARAMETERS}
        vals.update(overrides or {})
        return vals

    def _validate(self, vals: dict) -> Optional[str]:
        """Cross checks beyond the table's ranges and choices (:func:`check_values`); None
        if valid, else the reason."""
        return check_values(self.problem, vals)

    def _after_set_parameters(self, params) -> None:
        changed = [p.name for p in params if p.name in SOLVE_PARAMETERS]
        if not changed:
            return
        if self.solve_request().key() == self._requested_key:
            # set to the values of the solve running or done: nothing to solve anew (a
            # running solve is not stopped; ~/replan solves again)
            self.get_logger().info(f"{', '.join(changed)} set to the value solved for: no "
                                   "new solve")
            return
        self.request_solve("parameter change: " + ", ".join(changed), force=True)

    def solve_request(self, reason: str = "") -> SolveRequest:
        return request_of(self._values(), reason)

    # ----------------------------------------------------------------- solve
    @property
    def busy(self) -> bool:
        with self._lock:
            return self._in_flight > 0 or self._pending is not None

    def request_solve(self, reason: str, force: bool = False) -> bool:
        """Queue a solve with the current parameters. Without ``force`` a busy planner
        refuses (returns False); with it the request replaces any queued one, and a
        running solve, which solves for parameters that no longer hold, is stopped at
        its next IPOPT iteration: the new one starts at once."""
        req = self.solve_request(reason)
        with self._lock:
            if (self._in_flight > 0 or self._pending is not None) and not force:
                return False
            self._pending = req
            self._requested_key = req.key()
            if self._in_flight > 0 and not self._stop_solve.is_set():
                # (also when that solve has just finished and its result waits for the
                # executor: it is then not published, :meth:`_handle_result`)
                self._stop_solve.reason = reason      # the request that stopped it
                self._stop_solve.set()
            self._wake.notify_all()
        return True

    def _on_replan(self, request, response):
        if self.request_solve("replan service"):
            response.success = True
            response.message = "replan started"
        else:
            response.success = False
            response.message = "busy: a solve is running"
        return response

    def _settings(self, req: SolveRequest) -> OCPSettings:
        return solve_settings(self.problem, req,
                              str(self.get_parameter("sensitivity_state").value))

    def _ocp(self, req: SolveRequest) -> RobustOCP:
        key = req.key()
        ocp = self._ocp_cache.get(key)
        if ocp is None:
            ocp = RobustOCP(self.problem.model, self._settings(req), Case(req.case))
            self._ocp_cache = {key: ocp}      # keep one (each holds a compiled NLP)
        return ocp

    def _worker_loop(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and not self._shutdown:
                    self._wake.wait()
                if self._shutdown:
                    return
                req, self._pending = self._pending, None
                self._in_flight += 1
                self._stop_solve = stop = threading.Event()
                guess = self.plan
            self.get_logger().info(f"solving case {req.case} ({req.reason})")
            self._publish_diag_solving(req)
            t0 = time.perf_counter()
            try:
                with stoppable(stop):
                    ocp = self._ocp(req)
                    if (guess is not None and guess.case == 0 and ocp.case != 0
                            and start_settings(ocp.settings) is not ocp.settings):
                        guess = None      # the robust cases' start, not case 0's own plan
                    plan = ocp.solve(guess=guess)
                outcome = plan
            except SolveError as e:
                outcome = e
            except Exception as e:  # noqa: BLE001 - reported, the node keeps running
                outcome = SolveException(e, time.perf_counter() - t0)
                self.get_logger().error("solver raised:\n" + traceback.format_exc())
            with self._lock:
                self._results.append((req, outcome, time.perf_counter() - t0, stop))
            try:
                self._done_gc.trigger()
            except Exception:  # noqa: BLE001 - node destroyed during a solve
                return

    def _on_solve_done(self) -> None:
        with self._lock:
            results, self._results = self._results, []
        for res in results:
            self._handle_result(*res)

    def _handle_result(self, req, outcome, wall: float, stop: threading.Event) -> None:
        # superseded by a request made while it ran, or after it finished but before this
        # result was handled: solved for parameters that no longer hold
        superseded = getattr(stop, "reason", None) if stop.is_set() else None
        if superseded is not None:
            # solved for parameters that no longer hold: the next solve's plan is the one,
            # and this one's outcome (a plan, a stop or a failure of its own) is discarded:
            # neither published nor counted
            if not isinstance(outcome, SolveError):
                what = "finished before it could stop; not published"
            elif outcome.status == STOPPED:
                what = "stopped"
            else:
                what = (f"failed ({getattr(outcome, 'error', None) or outcome.status}); "
                        "not counted")
            self.get_logger().info(f"case {req.case} solve ({req.reason}) {what} after "
                                   f"{wall:.2f} s: superseded ({superseded})")
            with self._lock:
                self._in_flight -= 1
            return
        self.solves += 1
        if isinstance(outcome, SolveError):
            self.failures += 1
            self.last_status = outcome.status
            self.last_error = outcome
            kept = "last good plan kept" if self.plan is not None else "none"
            tail = ("; keeping the last good plan" + ("" if self.plan is not None
                                                      else " (none yet)"))
            if isinstance(outcome, SolveException):      # not IPOPT's: its error as it is
                self.get_logger().error(
                    f"case {req.case} solve failed ({req.reason}): {outcome.error}, "
                    f"{wall:.2f} s{tail}")
                self._publish_diag(DiagnosticStatus.ERROR, f"solve failed: {outcome.error}",
                                   req, [("status", outcome.status), ("error", outcome.error),
                                         ("solve_time_s", f"{wall:.3f}"), ("reference", kept)])
            else:
                self.get_logger().error(
                    f"case {req.case} solve failed ({req.reason}): IPOPT status "
                    f"{outcome.status}, {outcome.iterations} iterations, {wall:.2f} s{tail}")
                self._publish_diag(DiagnosticStatus.ERROR, f"solve failed: {outcome.status}",
                                   req, [("status", outcome.status),
                                         ("iterations", outcome.iterations),
                                         ("solve_time_s", f"{wall:.3f}"), ("reference", kept)])
        else:
            plan = outcome
            self.plan = plan
            self.last_status = plan.stats.status
            self.last_error = None
            self.get_logger().info(
                f"case {req.case} solved ({req.reason}): tf = {plan.tf:.4f} s, cost = "
                f"{plan.cost['total']:.6g}, {plan.stats.iterations} iterations, "
                f"{wall:.2f} s ({plan.stats.status})")
            self._publish_plan()
        with self._lock:
            self._in_flight -= 1

    # --------------------------------------------------------------- publish
    def _now_available(self) -> Optional["rclpy.time.Time"]:
        now = self.get_clock().now()
        if now.nanoseconds == 0:      # use_sim_time and no /clock received yet
            return None
        return now

    def _publish_plan(self) -> None:
        if self.plan is None:
            return
        if self.start_time is None:
            need = int(self.get_parameter("min_subscribers").value)
            have = self._ref_pub.get_subscription_count()
            if have < need:
                self._wait_for_subscribers(need, have)
                return
            st = float(self.get_parameter("start_time").value)
            if st >= 0:
                self.start_time = st
            else:
                now = self._now_available()
                if now is None:
                    self._defer("plan ready; waiting for a clock to stamp it", "clock")
                    return
                self.start_time = now.nanoseconds * 1e-9 + float(
                    self.get_parameter("start_delay").value)
        stamp = self.start_time
        try:
            ref = conversions.plan_to_trajectory(self.plan, stamp)
            path = conversions.plan_to_path(self.plan, stamp)
        except conversions.MessageError as e:     # no message can carry it: not flown
            self._refuse_plan(e)
            return
        self._ref_pub.publish(ref)
        self._path_pub.publish(path)
        self._published = self.plan
        self.plans_published += 1
        p = self.plan
        cert = p.certificate
        level, message = DiagnosticStatus.OK, f"plan published (case {p.case})"
        if cert is not None and not cert["ok"]:
            level = DiagnosticStatus.WARN
            message += f"; certificate failed: {cert['message']}"
        cert_values = [] if cert is None else [
            ("certificate", certificate.summary(cert)),
            ("certificate_worst", f"{cert['worst']['state']}/{cert['worst']['parameter']}"),
            ("certificate_tolerance", f"{cert['tolerance']:g}")]
        self._publish_diag(level, message, None, cert_values + [
            ("status", p.stats.status), ("iterations", p.stats.iterations),
            ("tf", f"{p.tf:.6f}"), ("cost", f"{p.cost['total']:.9g}"),
            ("cost_mayer", f"{p.cost['mayer']:.9g}"),
            ("cost_sensitivity", f"{p.cost['sensitivity']:.9g}"),
            ("solve_time_s", f"{p.stats.solve_time_s:.3f}"), ("case", p.case),
            ("nodes", p.N), ("method", p.method),
            ("start_time", f"{self.start_time:.9f}")])

    def _wait_for_subscribers(self, need: int, have: int, retry: bool = False) -> None:
        """The plan waits for ``need`` subscribers of the reference (``have`` now): logged
        once, and the status says so (on a retry, :meth:`_retry_publish`, only when
        ``have`` changed: a re-plan's 'solving' stays the status while it runs)."""
        message = (f"plan ready; waiting for {need} subscriber(s) of "
                   f"{topics.REFERENCE_TOPIC} (have {have})")
        self._defer(message, "subscribers")
        if not retry or have != self._waiting_have:
            self._waiting_have = have
            p = self.plan
            self._publish_diag(DiagnosticStatus.OK, message, None, [
                ("status", p.stats.status), ("case", p.case), ("tf", f"{p.tf:.6f}"),
                ("subscribers", have), ("min_subscribers", need)])

    def _defer(self, message: Optional[str], why: Optional[str] = None) -> None:
        """Retry the deferred publications (:meth:`_retry_publish`) on a steady timer; log
        ``message`` once per thing the plan waits for (``why``)."""
        if why is not None and why != self._deferred_why:
            self._deferred_why = why
            self.get_logger().info(message)
        if self._deferred_timer is None:
            self._deferred_timer = self.create_timer(
                0.05, self._retry_publish, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _retry_publish(self) -> None:
        now = self._now_available()
        if now is None:
            return
        if self._deferred_why is not None:
            need = int(self.get_parameter("min_subscribers").value)
            have = self._ref_pub.get_subscription_count()
            if have >= need:
                self._deferred_why = None
                self._publish_plan()            # (its diagnostics supersede those held)
            elif self._deferred_why == "subscribers":
                self._wait_for_subscribers(need, have, retry=True)
        with self._lock:
            held, self._held_diag = self._held_diag, None
        if held is not None:                # stamped with the first reading of the clock
            self._send_diag(held, now)
        if self._deferred_why is None:
            self.destroy_timer(self._deferred_timer)
            self._deferred_timer = None

    def _refuse_plan(self, err: Exception) -> None:
        """A plan no reference message can carry (a stamp past the latest ROS time, a
        non-finite value): a failure like a failed solve, the last published plan kept."""
        case = self.plan.case
        self.failures += 1
        self.last_status, self.last_error = "unpublishable", err
        self.plan = self._published
        kept = "last good plan kept" if self.plan is not None else "none"
        self.get_logger().error(f"case {case} plan not published: {err}; " + (
            "keeping the last good plan" if self.plan is not None else "no plan published yet"))
        self._publish_diag(DiagnosticStatus.ERROR, f"plan not published: {err}", None,
                           [("status", "unpublishable"), ("error", str(err)),
                            ("reference", kept)])

    def _publish_diag_solving(self, req: SolveRequest) -> None:
        self._publish_diag(DiagnosticStatus.OK, f"solving case {req.case} ({req.reason})", req,
                           [])

    def _publish_diag(self, level, message: str, req: Optional[SolveRequest], values) -> None:
        st = DiagnosticStatus(level=level, name=f"{self.get_fully_qualified_name()}: robust OCP",
                              message=message, hardware_id="robust_traj_ros")
        base = [("solves", self.solves), ("failures", self.failures),
                ("plans_published", self.plans_published)]
        if req is not None:
            base += [("case", req.case), ("nodes", req.nodes), ("method", req.method),
                     ("reason", req.reason)]
        seen = set()
        for k, v in list(values) + base:
            if k in seen:
                continue
            seen.add(k)
            st.values.append(KeyValue(key=str(k), value=str(v)))
        msg = DiagnosticArray(status=[st])
        now = self._now_available()
        with self._lock:
            # no clock yet (use_sim_time before /clock): held, the latest only, until the
            # first reading of the clock stamps it (:meth:`_retry_publish`); a status
            # published later supersedes it
            self._held_diag = msg if now is None else None
        if now is None:
            return
        self._send_diag(msg, now)

    def _send_diag(self, msg: DiagnosticArray, now) -> None:
        """Publish ``msg`` stamped ``now``; it is the status :meth:`_repeat_diag` repeats."""
        msg.header.stamp = now.to_msg()
        with self._lock:
            self._last_diag = msg
        try:
            self._diag_pub.publish(msg)
        except Exception:  # noqa: BLE001 - during shutdown
            pass

    def _repeat_diag(self) -> None:
        now = self._now_available()
        with self._lock:
            msg = self._last_diag
        if now is None or msg is None or (now.nanoseconds * 1e-9 - conversions.from_time_msg(
                msg.header.stamp) < DIAGNOSTICS_PERIOD_S * (1 - 1e-9)):
            return
        self._send_diag(msg, now)

    def destroy_node(self):
        """End the worker: a solve in progress stops at its next IPOPT iteration
        (:func:`~robust_traj_ros.core.ocp.solve.stoppable`; an NLP still being built
        finishes its build first)."""
        with self._lock:
            self._shutdown = True
            self._wake.notify_all()
            self._stop_solve.set()
        worker = getattr(self, "_worker", None)     # absent if the parameters were refused
        if worker is not None:
            worker.join(timeout=30.0)
        return super().destroy_node()


def main(args=None) -> int:
    """Entry point ``planner_node``; takes ``--ros-args`` (-p, --params-file)."""
    return run_node(PlannerNode, "planner", args=args)


if __name__ == "__main__":
    raise SystemExit(main())
