"""The whole loop in one process: planner, estimator, controller and simulated UAV.

:class:`Bringup` composes the four nodes (plus a monitor that records what the flight needs
for its summary, and optionally an MCAP recorder) in one rclpy context on one
:class:`~robust_traj_ros.ros.lockstep.LockstepExecutor`. It parses the problem file once
and hands the parsed problem to every node. Everything except the simulator runs on
simulated time (``use_sim_time: true``); the simulator is the clock source.

Lockstep. The flight is a loop of

    sim.advance(one control period)  ->  executor.drain()

(run every ready callback until none is left), so each control period is: the simulator
publishes the clock and the state of time t_k; the nodes' clocks move to t_k; the
controller's timer fires and publishes the control for t_k from the state of t_k; the
estimator processes the state; the simulator receives the control and holds it over
[t_k, t_k+1). No wall-clock timing is involved: a flight runs as fast as the CPU allows
and is deterministic (except the planner's wall-clock solve time, which is not part of the
loop: the planner's first solve completes before the flight starts).

Start. The simulator is held at the problem's initial state until the reference's start
(``hold_until: reference_start``), and the planner's ``start_time`` is the first control
instant after the clock's start, so the flight starts from x(0) at the plan's t = 0 with
the plan's u(0): plan and flight start together, exactly. (Released by the first control
instead, ``hold_until: control``, the vehicle left the rail one period early whenever
the controller's first tick, one period before the start, already had the reference and
sent its pre-start hold u(0): that depended on how fast the plan arrived, and the flight
then ran 20 ms ahead of its plan, 0.78 m instead of 0.11 m of x deviation.) The managed controller
is configured and activated as soon as it is created (the bringup drives its lifecycle),
and deactivated at :meth:`Bringup.close`. The planner is created last, once the controller
has made its tick at the clock's start (``waiting_for_reference``): a plan loaded from a
file, published at once, then reaches the controller after that tick every time, as a
solved plan does, and the flight's record (modes, commands) is the same from run to run.

Isolation (:mod:`robust_traj_ros.ros.isolation`). A bringup initializes its own rclpy
context on a ROS domain id that no other run of this package holds (a lock file per id)
with automatic discovery off: the nodes of the flight talk to each other, nothing else on
the host sees them or reaches them, so parallel flights give the results of solo ones.
``discovery="localhost"`` makes the flight observable from the host (``ros2 topic echo``
with ``ROS_DOMAIN_ID`` = :attr:`Bringup.domain_id`); any node of another process then seen
is reported (:attr:`Bringup.foreign_nodes`, the summary's ``foreign_nodes``).

Namespaces. ``namespace`` puts every node of the loop in it (the topics are relative, and
``/clock`` is remapped into the namespace too), and ``context`` / ``executor`` of another
bringup let several loops share one context: :meth:`Bringup.step` advances only its own
simulator, so two loops in one process fly side by side, each as it would alone.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, Mapping, Optional, Sequence

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from rclpy.context import Context  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from robust_traj_ros.core.evaluation.metrics import rate_excess_of_limit  # noqa: E402
from robust_traj_ros.core.ocp.case import Case  # noqa: E402
from robust_traj_ros.core.problem import load_problem  # noqa: E402
from robust_traj_ros.core.sim.vehicle import physics_steps, whole_steps  # noqa: E402
from robust_traj_ros.nodes.controller import ControllerNode  # noqa: E402
from robust_traj_ros.nodes.drag_estimator import DragEstimatorNode  # noqa: E402
from robust_traj_ros.nodes.planner import PlannerNode  # noqa: E402
from robust_traj_ros.nodes.runner import autostart  # noqa: E402
from robust_traj_ros.nodes.sim_uav import SimUavNode, true_parameter_name  # noqa: E402
from robust_traj_ros.ros import topics  # noqa: E402
from robust_traj_ros.ros.isolation import foreign_nodes, init_isolated  # noqa: E402
from robust_traj_ros.ros.lockstep import LockstepExecutor  # noqa: E402
from robust_traj_ros.ros.monitor import FlightLog, FlightMonitor  # noqa: E402
from robust_traj_ros.ros.recording import recorded_topics  # noqa: E402

__all__ = ["Bringup", "FlightLog", "BringupError", "recorded_topics"]


class BringupError(RuntimeError):
    """The flight could not start (no plan in time, a node failed to start)."""


class _FixedDomain:
    """A domain id given by the caller (no lock)."""

    def __init__(self, domain: int):
        self.domain = int(domain)

    def release(self) -> None:
        pass


def _params(d: Optional[dict]) -> list:
    return [Parameter(k, value=v) for k, v in (d or {}).items()]


def loop_rates(control_rate_hz, physics_rate_hz: Optional[float] = None,
               field: str = "control_rate_hz") -> tuple[int, float]:
    """The lockstep loop's control and physics rates [Hz], checked. Every control period
    is a whole number of physics steps (the simulator advances whole steps; a period of
    1.67 steps would run its time 20 % ahead of the clock): the control rate is whole Hz
    (the controller's ``rate_hz``), and the physics rate a whole multiple of it, by default
    the smallest at or above 500 Hz (:func:`~robust_traj_ros.core.sim.vehicle.
    physics_steps`, as the ROS-free loop). ``field`` names the control rate in the errors."""
    rate = float(control_rate_hz)
    if not (math.isfinite(rate) and rate >= 1.0 and rate == round(rate) and rate <= 1000.0):
        raise ValueError(f"{field}: the lockstep loop flies a whole number of Hz in "
                         f"[1, 1000], got {control_rate_hz!r}")
    rate = int(rate)
    if physics_rate_hz is None:
        return rate, float(rate * physics_steps(rate))
    physics = float(physics_rate_hz)
    if not (math.isfinite(physics) and physics > 0) or whole_steps(1.0 / rate,
                                                                   1.0 / physics) is None:
        raise ValueError(f"physics_rate_hz: must be a whole multiple of the control rate "
                         f"({field} = {rate} Hz), got {physics_rate_hz!r}")
    return rate, physics


class Bringup:
    """Planner, estimator, controller and simulated UAV in one process, in lockstep.

    >>> with Bringup(case=3, true_parameters={"CD0": 0.0105}) as b:
    ...     b.wait_for_plan()
    ...     b.fly()
    ...     print(b.summary())

    ``mode``: the controller's law (default: the case's own, spec Table 3; cases 0 and 1,
    whose plans have no gains, fly ``open_loop`` only: another law is a ValueError).
    ``true_parameters``: the simulated aircraft's true values of (some of) the model's
    uncertain parameters, by name (default: the nominal values); the simulator checks
    their range. ``*_params``: extra parameter overrides per node (e.g.
    ``sim_params={"noise_std": [...]}``). ``record_dir``: write every topic to an MCAP bag
    there (a new directory, or an earlier bag's with ``overwrite``). ``namespace``,
    ``context``, ``executor``, ``discovery``: see the module docstring (``domain_id``: a
    domain of the caller's choice instead of a locked one).
    """

    #: a full executor wait (services, QoS events) every this many control periods
    FULL_WAIT_EVERY = 5

    def __init__(self, case: int = 3, mode: Optional[str] = None,
                 true_parameters: Optional[Mapping[str, float]] = None,
                 config: Optional[str] = None,
                 record_dir: Optional[str] = None, control_rate_hz: Optional[int] = None,
                 physics_rate_hz: Optional[float] = None,
                 noise_std: Optional[Sequence[float]] = None,
                 seed: int = 0, planner_params: Optional[dict] = None,
                 estimator_params: Optional[dict] = None,
                 controller_params: Optional[dict] = None, sim_params: Optional[dict] = None,
                 use_estimator: bool = True, domain_id: Optional[int] = None,
                 namespace: str = "/", context: Optional[Context] = None,
                 executor: Optional[LockstepExecutor] = None, discovery: str = "off",
                 overwrite: bool = False):
        self.problem = load_problem(config or None)        # parsed once, for every node
        self._config_file = config or ""
        m = self.model = self.problem.model
        unknown = sorted(set(true_parameters or {}) - set(m.parameter_names))
        if unknown:
            raise ValueError(f"true_parameters: {unknown} are not uncertain parameters of the "
                             f"model (those are {m.parameter_names})")
        control_rate_hz, physics_rate_hz = loop_rates(
            self.problem.flight.rate_hz if control_rate_hz is None else control_rate_hz,
            physics_rate_hz, "flight.rate_hz" if control_rate_hz is None else "control_rate_hz")
        self.case = int(Case(case))
        self.mode = mode or Case(case).control_law
        if self.mode not in topics.LAW_MODES:
            raise ValueError(f"mode: {self.mode!r} is not one of {list(topics.LAW_MODES)}")
        if self.mode not in Case(case).laws:     # (the controller would fly open loop)
            raise ValueError(f"mode: {self.mode!r}: the plan of case {self.case} has no gains "
                             f"K; allowed for case {self.case}: {list(Case(case).laws)}")
        self.period = 1.0 / int(control_rate_hz)
        self._periods = 0
        self.log = FlightLog()
        self.plan = None
        self.planner_plan = None
        self.wall_solve_s = None
        self.wall_flight_s = None
        self.nodes: list[Node] = []
        self.recorder = None
        self.estimator = None
        initial_time = 1.0
        self.start_time = initial_time + self.period          # the first control instant
        self.namespace = namespace or "/"
        self._cli_args = None if self.namespace == "/" else [
            "--ros-args", "-r", topics.CLOCK_REMAP]
        self._own_context = context is None
        self._domain_lock = None
        self.foreign_nodes: list[str] = []
        if record_dir is not None:               # before any work: refuse an existing bag
            from robust_traj_ros.ros.recording import prepare_bag_directory  # noqa: PLC0415

            try:
                prepare_bag_directory(record_dir, overwrite)
            except FileExistsError as e:
                raise ValueError(str(e)) from None
        if context is None:
            self.context = Context()
            if domain_id is None:
                self._domain_lock = init_isolated(self.context, discovery)
                self.domain_id = self._domain_lock.domain
            else:
                self._domain_lock = init_isolated(self.context, discovery,
                                                  domain=_FixedDomain(domain_id))
                self.domain_id = int(domain_id)
        else:
            self.context = context
            self.domain_id = context.get_domain_id()
        try:
            self.executor = executor if executor is not None else \
                LockstepExecutor(context=self.context)
            sim_over = dict(rate_hz=float(physics_rate_hz),
                            publish_rate_hz=float(control_rate_hz),
                            initial_time=initial_time, hold_until="reference_start",
                            seed=int(seed))
            sim_over.update({true_parameter_name(n): float(v)
                             for n, v in (true_parameters or {}).items()})
            if noise_std is not None:
                sim_over["noise_std"] = [float(v) for v in noise_std]
            # the sim goes first (it checks the true parameters); its initial /clock is
            # re-published while waiting for the plan
            self.sim = self._create(SimUavNode, dict(sim_over, **(sim_params or {})),
                                    sim_time=False, lockstep=True)
            if record_dir is not None:
                self._recorder(record_dir, overwrite, initial_time)
            self.monitor = self._create(FlightMonitor, {}, log=self.log,
                                        control_names=m.control_names,
                                        parameter_names=m.parameter_names, problem_arg=False)
            if use_estimator:
                self.estimator = self._create(DragEstimatorNode, dict(estimator_params or {}))
            self.controller = self._create(ControllerNode, dict(
                mode=self.mode, rate_hz=int(control_rate_hz), **(controller_params or {})),
                lockstep=True)
            autostart(self.controller, True, BringupError)   # configure + activate
            self._first_tick()
            # the planner last: its first plan (solved, or loaded from a plan file at once)
            # reaches a controller that has made its tick at the clock's start
            self.planner = self._create(PlannerNode, dict(case=self.case,
                                                          start_time=self.start_time,
                                                          **(planner_params or {})))
        except Exception:
            self.close()
            raise
        self.true_parameters = dict(zip(m.parameter_names,
                                        (float(v) for v in self.sim.vehicle.p_true)))

    #: how long the bringup waits for the controller's tick at the clock's start [s]
    FIRST_TICK_TIMEOUT_S = 30.0

    def _first_tick(self) -> None:
        """Spin on wall time until the controller has made its tick at the clock's start
        (the clock reaches it through discovery, republished every 20 ms meanwhile).

        That tick comes before any plan: so the controller's state before the plan's start
        (``waiting_for_reference`` at t = -period) is the same whether the plan is solved
        or loaded from a file. With the planner created first, a loaded plan reached the
        controller before or after its first /clock, as discovery happened to order them,
        and ``fly --plan`` printed one of two mode histories."""
        if not self.spin_wall(self.FIRST_TICK_TIMEOUT_S, lambda: self.controller.ticks > 0,
                              clock_every=0.02):
            raise BringupError(f"controller: no control tick within "
                               f"{self.FIRST_TICK_TIMEOUT_S:g} s of the clock's start")

    def _create(self, make, params: dict, sim_time: bool = True, problem_arg: bool = True,
                **kw) -> Node:
        """Create a node in this bringup's context with ``params`` (plus ``config_file``
        and ``use_sim_time``), give it the parsed problem, add it to the executor."""
        over = dict(params)
        if sim_time:
            over["use_sim_time"] = True
        if problem_arg:
            over = dict(config_file=self._config_file, **over)
            kw["problem"] = self.problem
        return self._add(make(context=self.context, parameter_overrides=_params(over),
                              namespace=self.namespace, cli_args=self._cli_args, **kw))

    def _add(self, node: Node) -> Node:
        """Add a node (created in :attr:`context`) to the flight's executor."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def _recorder(self, record_dir: str, overwrite: bool, initial_time: float) -> None:
        try:
            import mcap.writer  # noqa: F401, PLC0415 (optional: only for recording)
        except ImportError as e:
            raise BringupError("recording needs the PyPI package 'mcap' (and "
                               "'mcap-ros2-support' to read it back): pip install "
                               "mcap mcap-ros2-support") from e
        from robust_traj_ros.ros.recording import McapRecorder  # noqa: PLC0415 (needs mcap)
        node = self._create(Node, {}, problem_arg=False, node_name="mcap_recorder")
        # the bag's times are dates: the wall time at the start for the simulated start
        offset = time.time_ns() - int(round(initial_time * 1e9))
        self.recorder = McapRecorder(node, record_dir, recorded_topics(), overwrite=overwrite,
                                     time_offset_ns=offset)

    # ------------------------------------------------------------------ run
    def spin_wall(self, seconds: float, until=None, clock_every: float = 0.25) -> bool:
        """Spin on wall time (the clock does not move) until ``until()`` or the timeout.

        The executor blocks until something happens (a message, the planner's guard
        condition when a solve is done) or until the next re-publication of the clock,
        every ``clock_every`` seconds (4 times a second by default: no polling while the
        planner's thread solves)."""
        end = time.monotonic() + seconds
        next_clock = 0.0
        while (now := time.monotonic()) < end:
            if now >= next_clock:
                # late joiners get the (unchanged) clock; rarely, not to starve the solver
                self.sim._publish_clock()
                next_clock = now + clock_every
            self.executor.wait_and_drain(max(0.0, min(next_clock, end) - now))
            if until is not None and until():
                return True
        return until() if until is not None else True

    def wait_for_plan(self, timeout: float = 120.0) -> None:
        """Spin until the controller holds the planner's first plan."""
        t0 = time.monotonic()
        ok = self.spin_wall(timeout, lambda: self.controller.core.plan is not None
                            or (self.planner.solves > 0 and self.planner.plan is None))
        self.wall_solve_s = time.monotonic() - t0
        if not ok or self.controller.core.plan is None:
            err = self.planner.last_error
            raise BringupError("no plan: " + (f"the planner failed ({err})" if err else
                                              f"none received within {timeout:g} s"))
        self.plan = self.controller.core.plan
        self.planner_plan = self.planner.plan
        self.check_foreign_nodes()

    def check_foreign_nodes(self) -> list[str]:
        """The nodes of other processes this bringup's nodes see (none with discovery off);
        kept in :attr:`foreign_nodes` and logged once each."""
        # (the nodes of this executor: with a shared context, the other loops' too)
        own = [(n.get_name(), n.get_namespace()) for n in self.executor.get_nodes()]
        try:
            seen = foreign_nodes(self.sim, own) if self._own_context else []
        except Exception:  # noqa: BLE001 - a graph query must not end the flight
            seen = []
        for name in seen:
            if name not in self.foreign_nodes:
                self.foreign_nodes.append(name)
                self.sim.get_logger().warning(
                    f"a node of another run shares ROS domain {self.domain_id}: {name} "
                    "(this flight's messages may be seen or disturbed)")
        return list(self.foreign_nodes)

    def step(self) -> None:
        """One control period: advance the simulator, then run every ready callback.

        Every callback of the loop's chain (clock, state, timer, controls, estimate) runs in
        the period's drain; services (parameters, replan, reset) and QoS events are served
        by the full wait of every ``FULL_WAIT_EVERY``-th period (0.1 s of simulated time
        at 50 Hz; a few ms of wall time in lockstep; see
        :meth:`~robust_traj_ros.ros.lockstep.LockstepExecutor.drain`)."""
        self.sim.advance(self.period)
        self._periods += 1
        self.executor.drain(confirm=self._periods % self.FULL_WAIT_EVERY == 0)
        self._log_truth(self.sim.vehicle.u_applied)

    def _log_truth(self, u) -> None:
        v = self.sim.vehicle
        self.log.t.append(v.t)
        self.log.x_true.append(v.x.copy())
        self.log.u_applied.append(u.copy())

    def fly(self, margin: float = 1.0, until: Optional[float] = None) -> None:
        """Fly from the start until plan time tf + ``margin`` (or plan time ``until``)."""
        if self.plan is None:
            self.wait_for_plan()
        end = self.start_time + (self.plan.tf + margin if until is None else until)
        v = self.sim.vehicle
        self._log_truth(self.sim.u_cmd)
        w0 = time.monotonic()
        while v.t < end - 1e-9:
            self.step()
        self.wall_flight_s = time.monotonic() - w0
        self.check_foreign_nodes()

    # -------------------------------------------------------------- results
    def summary(self) -> dict[str, Any]:
        """The flight's numbers (JSON-ready)."""
        return summarize(self)

    def close(self) -> None:
        executor = getattr(self, "executor", None)
        if self.recorder is not None:
            try:
                executor.drain()
            except Exception:  # noqa: BLE001 - closing: record what is there
                pass
            self.recorder.close()
        controller = getattr(self, "controller", None)
        if controller is not None and getattr(controller, "active", False):
            try:
                controller.trigger_deactivate()     # stop commanding, then take it down
            except Exception:  # noqa: BLE001 - closing: nothing to save
                pass
        for node in reversed(self.nodes):
            try:
                executor.remove_node(node)
            except Exception:  # noqa: BLE001 - closing: nothing to save
                pass
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        self.nodes = []
        if not self._own_context:
            return
        if executor is not None:
            try:
                executor.shutdown()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.context.try_shutdown()
        except Exception:  # noqa: BLE001
            pass
        if self._domain_lock is not None:
            self._domain_lock.release()
            self._domain_lock = None

    def __enter__(self) -> "Bringup":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- summary
def _interp(t: np.ndarray, y: np.ndarray, tq: float) -> np.ndarray:
    return np.array([np.interp(tq, t, y[:, i]) for i in range(y.shape[1])])


def flown_samples(b: Bringup) -> np.ndarray:
    """Which samples of the flight log are the aircraft's: all, or after a simulation
    failure those before it (the vehicle's state is frozen from then on)."""
    tau = np.asarray(b.log.t) - b.start_time
    t_fail = b.sim.vehicle.failure_t
    if t_fail is None:
        return np.ones(len(tau), bool)
    return tau < t_fail - b.start_time - 1e-9


def summarize(b: Bringup) -> dict[str, Any]:
    m, plan, log = b.model, b.plan, b.log
    t = np.asarray(log.t)
    X = np.asarray(log.x_true)
    tau = t - b.start_time
    flown = flown_samples(b)
    inside = (tau >= -1e-9) & (tau <= plan.tf + 1e-9) & flown
    Xn = plan.state(np.clip(tau, 0.0, plan.tf))
    dev = X - Xn
    names = m.state_names
    # None: nothing was flown (the vehicle failed at the start, e.g. a JSBSim aircraft
    # that cannot take its first command)
    max_dev = {n: float(np.max(np.abs(dev[inside, i]))) for i, n in enumerate(names)} \
        if inside.any() else None
    if flown.any() and tau[flown][-1] >= plan.tf - 1e-9:
        xf = _interp(tau[flown], X[flown], plan.tf)
        final_error = {s.name: float(xf[i] - s.final) for i, s in enumerate(m.states)
                       if s.final is not None}
        final_state = {n: float(xf[i]) for i, n in enumerate(names)}
    else:                 # the simulation failed before tf
        final_error = final_state = None
    v = b.sim.vehicle
    failure = None if v.failure_reason is None else (   # (in plan time)
        f"t={v.failure_t - b.start_time:.4f} s: {v.failure_reason}")
    # the commands the controller sent (the simulator saturates what it applies, so the
    # applied controls are within the bounds whatever was sent): within bounds and rate
    # limits? (the rate excess per control as a fraction of its limit: unit-free)
    cu = np.array([u for _, u in log.controls]) if log.controls else np.zeros((0, m.nu))
    ct = np.array([tt for tt, _ in log.controls]) if log.controls else np.zeros(0)
    over = np.maximum(cu - m.u_ub, 0) + np.maximum(m.u_lb - cu, 0)
    rate_excess = np.zeros(m.nu)
    if len(cu) > 1:
        dt = np.diff(ct)
        keep = dt > 0     # a re-created controller may publish twice with one stamp
        r = np.diff(cu, axis=0)[keep] / dt[keep][:, None]
        rate_excess = np.max(rate_excess_of_limit(m, r), axis=0, initial=0.0)
    # per uncertain parameter p: <p>_true, <p>_estimate, <p>_estimate_sigma (the last
    # estimate and its standard deviation; None without an estimator, or for a parameter
    # the estimator does not estimate) and <p>_estimate_clamped (the estimate is at an end
    # of the estimator's clamp range: the true value may lie beyond it)
    est = log.estimates
    clamp = None if b.estimator is None else (b.estimator.config.cd0_min,
                                              b.estimator.config.cd0_max)
    truth = {}
    for i, name in enumerate(m.parameter_names):
        key = name.lower()
        value = float(est[-1][1][i]) if est else math.nan
        var = float(est[-1][2][i]) if est else math.nan
        truth[f"{key}_true"] = b.true_parameters[name]
        truth[f"{key}_estimate"] = value if math.isfinite(value) else None
        truth[f"{key}_estimate_sigma"] = math.sqrt(max(var, 0.0)) if math.isfinite(var) \
            else None
        truth[f"{key}_estimate_clamped"] = None if clamp is None or not math.isfinite(
            value) else not clamp[0] < value < clamp[1]
    events = [{"t": round(float(tt - b.start_time), 6), "mode": s} for tt, s in log.modes]
    planner_name = b.planner.get_fully_qualified_name()
    planner_diag = [d for d in log.diagnostics if d[1].startswith(planner_name + ":")]
    return {
        "case": b.case, "mode": b.mode, "tf": float(plan.tf),
        "plan_cost": None if b.planner_plan is None else float(b.planner_plan.cost["total"]),
        **truth,
        "x_dev_max_m": None if max_dev is None else max_dev["x"], "max_abs_deviation": max_dev,
        "final_error": final_error, "final_state": final_state,
        "controls_max_bound_excess": float(over.max()) if over.size else 0.0,
        "controls_rate_excess": dict(zip(m.control_names, map(float, rate_excess))),
        "controls_within_bounds": bool((over.max() if over.size else 0.0) <= 1e-9),
        "watchdog_events": events,
        "estimator_updates": None if b.estimator is None else int(
            b.estimator.estimator.stats.get("updates", 0)),
        "planner_status": planner_diag[-1][3] if planner_diag else None,
        "flight_time_s": float(tau[-1]), "control_period_s": b.period,
        "sim_failure": failure,
        "sim_failure_t": None if v.failure_t is None else v.failure_t - b.start_time,
        "ros_domain_id": b.domain_id, "foreign_nodes": list(b.foreign_nodes),
        "wall_time_solve_s": b.wall_solve_s, "wall_time_flight_s": b.wall_flight_s,
    }

