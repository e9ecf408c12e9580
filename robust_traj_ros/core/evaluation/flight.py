"""The flown loop without ROS: sampled controller, real actuators, EKF in the loop.

This is what the nodes do, composed directly: a vehicle (by default the point mass
:class:`~robust_traj_ros.core.sim.vehicle.VehicleSim`: RK4 at the true parameter,
controls held between samples, clipped to their bounds), measured with seeded noise,
feeding the :class:`~.estimator.DragEstimator`
and the :class:`~.tracking.TrackingController` (laws (8)/(13), saturation, rate
limits, sample-and-hold compensation, confidence weighting of the estimate) at a
fixed rate. The controller holds the latest state and estimate messages it received
(value and stamp), as the controller node does. ``robust-traj stress``, the campaign and
the real-actuator tests fly it (:func:`fly_loop`); the ROS bringup flies the same
classes through topics.

One loop (:class:`FlownLoop`), with :class:`LoopHooks` between its parts: the re-plan
of :func:`fly_loop` and the fault injection of
:func:`robust_traj_ros.core.evaluation.faults.fly_faulted` are hooks.

The vehicle is injected (``vehicle``: a factory with VehicleSim's constructor, or an
instance with its interface). Vehicles are also registered by name
(:mod:`robust_traj_ros.core.sim.vehicles`: :func:`register_vehicle`,
:func:`vehicle_factory`, importable from here too), so that a name in a node parameter,
a command-line option or a campaign spec selects one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from robust_traj_ros.core.checks import ConfigError, check_number
from robust_traj_ros.core.control.law import command
from robust_traj_ros.core.control.tracking import ControlOutput, TrackingController
from robust_traj_ros.core.estimation.drag_estimator import (
    DragEstimator,
    estimated_index,
    estimator_config,
)
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.replan import METHODS as REPLAN_METHODS, replan_remaining
from robust_traj_ros.core.ocp.solve import SolveError
from robust_traj_ros.core.problem import FlightSettings
from robust_traj_ros.core.sim.vehicle import VehicleSim, physics_steps, whole_steps
from robust_traj_ros.core.sim.vehicles import (  # noqa: F401 (the registry's names, here too)
    VehicleFactory,
    VehicleKind,
    register_vehicle,
    vehicle_factory,
    vehicle_kind,
    vehicle_names,
    vehicle_options,
)


@dataclass(frozen=True)
class LoopSettings:
    """How the loop is flown (defaults: the flown system of docs/method.md, real actuators).

    ``rate_hz``, ``hold_compensation`` and ``estimate_weighting`` default to those of a
    problem file's ``flight`` section that does not set them (:class:`FlightSettings`):
    ``LoopSettings()`` is ``LoopSettings.from_flight(FlightSettings())``."""

    rate_hz: float = FlightSettings.rate_hz
    law: Optional[str] = None              # default: the plan's own law
    #: evaluate the reference mid-hold (lead = T/2)
    hold_compensation: bool = FlightSettings.hold_compensation
    estimator: bool = True                 # EKF in the loop (else: the true parameter)
    #: "none" | "shrink" (see TrackingController)
    estimate_weighting: str = FlightSettings.estimate_weighting
    noise_std: dict = field(default_factory=lambda: {"h": 0.05, "V": 0.05})
    #: the vehicle's RK4 step [s]; None: 1 / (rate_hz physics_steps(rate_hz)), 2 ms at
    #: 50 Hz (:attr:`physics_step`). A control period must be a whole number of steps
    physics_dt: Optional[float] = None
    extra_time: float = 0.0                # fly this long past tf (hold command)
    replan: bool = False                   # predicted law: re-plan the rest once the
    #                                        estimate has converged (other laws: ignored)
    replan_sigma: float = 0.1              # ... when sigma_est < this x P's half width
    replan_latency: float = 0.5            # s between the decision and the new plan flying
    replan_method: str = "zero_order"      # replan_remaining's: "zero_order" | "full"
    replan_margin: float = 0.0             # the zero-order solve's margin on the back-offs

    def __post_init__(self):
        check_number("rate_hz", self.rate_hz, 1.0, 1000.0)
        if self.physics_dt is not None:
            check_number("physics_dt", self.physics_dt, 1e-5, 0.1)
            if whole_steps(1.0 / self.rate_hz, self.physics_dt) is None:
                raise ConfigError(f"physics_dt: the control period 1/rate_hz = "
                                  f"{1 / self.rate_hz:g} s is not a whole number of steps "
                                  f"of {self.physics_dt:g} s")
        if self.replan_method not in REPLAN_METHODS:
            raise ConfigError(f"replan_method: {self.replan_method!r} is not one of "
                              f"{list(REPLAN_METHODS)}")
        check_number("replan_margin", self.replan_margin, 0.0, 0.1)

    @property
    def physics_step(self) -> float:
        """The vehicle's RK4 step [s]: ``physics_dt``, else whole steps per control period
        at or above 500 Hz (:func:`~robust_traj_ros.core.sim.vehicle.physics_steps`)."""
        if self.physics_dt is not None:
            return float(self.physics_dt)
        return 1.0 / (self.rate_hz * physics_steps(self.rate_hz))

    @classmethod
    def from_flight(cls, flight, **changes) -> "LoopSettings":
        """The loop of a problem's ``flight`` section (:class:`FlightSettings`)."""
        values = dict(rate_hz=flight.rate_hz, hold_compensation=flight.hold_compensation,
                      estimate_weighting=flight.estimate_weighting)
        values.update(changes)
        return cls(**values)


@dataclass
class FlightResult:
    t: np.ndarray            # (T,) sample times
    x: np.ndarray            # (T, nx) true states at the samples
    u: np.ndarray            # (T, nu) applied (held) controls
    u_law: np.ndarray        # (T, nu) commanded by the law before the limits
    p_est: np.ndarray        # (T, np) parameter used by the law (nan where none)
    variance: np.ndarray     # (T,) estimator variance (nan without estimator)
    modes: list
    failure: Optional[str]
    p_true: np.ndarray
    hold_period: float
    #: (t_start, plan) of every plan flown, the first at t = 0; re-plans follow
    segments: list = field(default_factory=list)
    replan_events: list = field(default_factory=list)

    @property
    def t_end(self) -> float:
        """End of the last plan flown (the flight's final time)."""
        t0, plan = self.segments[-1]
        return t0 + plan.tf

    @property
    def final_index(self) -> int:
        """Index of the last sample at or before :attr:`t_end`: the flight's final state
        (the nearest sample may lie after t_end, where the flown state has moved on by
        one hold period while the plan stays at x(tf))."""
        return int(np.searchsorted(self.t, self.t_end + 1e-9, side="right")) - 1

    def reference_state(self) -> np.ndarray:
        """The nominal state of the plan active at each sample (T, nx)."""
        ref = np.zeros_like(self.x)
        for i, (t0, plan) in enumerate(self.segments):
            t1 = self.segments[i + 1][0] if i + 1 < len(self.segments) else np.inf
            sel = (self.t >= t0 - 1e-12) & (self.t < t1 - 1e-12)
            ref[sel] = plan.state(self.t[sel] - t0)
        return ref


def predict_state(model: Model, plan: Plan, t: float, x, t_go: float, p, lead: float = 0.0,
                  period: Optional[float] = None, steps_per_s: int = 200,
                  p_law=None) -> np.ndarray:
    """x(t_go) predicted from x(t) by RK4 of the model at p under the predicted law (13)
    at ``p_law`` (default p; the controller's value, weighted and clamped to P, see
    :meth:`TrackingController.flown_parameter`): where the aircraft will be when a re-plan
    computed now starts flying.

    ``period``: the flight as the sampled controller flies it, a command at each tick
    t + k period before t_go (the law ``lead`` ahead, saturated) held until the next one.
    None: the continuous law, which a command held with the mid-hold lead (T/2) flies to
    O(T^2); a ``lead`` there would shift every control by it, so it must be 0.
    """
    if period is None and lead != 0.0:
        raise ValueError(f"lead: {lead!r} compensates the hold of a sampled command; "
                         "predict_state needs its period (period=None is the continuous "
                         "law, lead 0)")
    if period is not None and not (np.isfinite(period) and period > 0):
        raise ValueError(f"period: must be a time > 0 s, got {period!r}")
    x = np.asarray(x, float).copy()
    p_law = p if p_law is None else p_law

    def f(xx, u):
        return np.array(model.f(xx, u, p)).ravel()

    def law(tt):
        return np.clip(command(plan, "predicted", tt, p_est=p_law, lead=lead), model.u_lb,
                       model.u_ub)

    def rk4(x, ta, tb, held):
        n = max(1, int(np.ceil((tb - ta) * steps_per_s - 1e-9)))
        h = (tb - ta) / n
        for i in range(n):
            ti = ta + i * h
            if held is not None:
                ua = ub = uc = held
            else:
                ua, ub, uc = law(ti), law(ti + h / 2), law(ti + h)
            k1 = f(x, ua)
            k2 = f(x + h / 2 * k1, ub)
            k3 = f(x + h / 2 * k2, ub)
            k4 = f(x + h * k3, uc)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    if period is None:
        return rk4(x, t, t_go, None)
    k = 0
    while t + k * period < t_go - 1e-9:      # the ticks of the plan being replaced
        ta = t + k * period
        x = rk4(x, ta, min(ta + period, t_go), law(ta))
        k += 1
    return x


def _is_instance(vehicle) -> bool:
    """A vehicle object (not a class or another factory)?"""
    return not isinstance(vehicle, type) and hasattr(vehicle, "step") \
        and hasattr(vehicle, "measure")


#: a message as the controller holds it: (stamp, state) or (stamp, estimate, variance)
Message = tuple


@dataclass
class Tick:
    """One control period of a flown loop."""

    k: int
    t: float
    x: np.ndarray                  # true state at t
    y: np.ndarray                  # its measurement
    out: ControlOutput             # the controller's tick
    applied: np.ndarray            # what the vehicle holds until the next tick
    variance: float = np.nan       # the estimator's variance after the tick (nan: none)


class LoopHooks:
    """Where a flight can be altered between its parts. These defaults deliver every
    message as it is: the state of this tick, the estimator's latest output."""

    def before_tick(self, loop: "FlownLoop", t: float, y: np.ndarray) -> None:
        """Before the controller's tick (reference changes, re-plans, restarts)."""

    def state_message(self, loop: "FlownLoop", t: float, y: np.ndarray) -> Optional[Message]:
        """The (stamp, state) the controller holds at this tick; None: none yet."""
        return (t, y)

    def estimate_message(self, loop: "FlownLoop", t: float,
                         latest: Optional[Message]) -> Optional[Message]:
        """The (stamp, p, variance) the controller holds at this tick; ``latest``: the
        estimator's latest output (None before its first)."""
        return latest

    def after_tick(self, loop: "FlownLoop", tick: Tick) -> None:
        """After the tick (before the estimator's update and the vehicle's step)."""


class FlownLoop:
    """The parts of one flight (vehicle, estimator, controller) and what passes between
    them; :meth:`run` flies it. The controller's reference is set by the caller (or a
    hook); a hook may replace :attr:`ctl` (:meth:`new_controller`) or extend :attr:`n`.

    ``state_timeout`` defaults to 10 control periods; ``estimator_overrides`` go to
    :func:`~robust_traj_ros.core.estimation.drag_estimator.estimator_config`. Without the
    estimator (``settings.estimator`` false) the controller uses the true parameter.

    ``vehicle``: what flies. A factory (default :class:`VehicleSim`, the point mass; or
    one of :func:`vehicle_factory`) is called as ``vehicle(model, p_true, plan.x[0],
    settings.physics_step, noise_std=settings.noise_std, seed=seed)``; an instance with
    VehicleSim's interface is reset to ``plan.x[0]`` and flown as it is (its own true
    parameter, which must be ``p_true``, its step and noise).
    """

    def __init__(self, plan: Plan, model: Model, p_true, settings: LoopSettings,
                 seed: int = 0, estimator_overrides: Optional[dict] = None,
                 state_timeout: Optional[float] = None, estimate_timeout: float = 5.0,
                 vehicle: Optional[VehicleFactory] = None):
        self.plan, self.model, self.settings = plan, model, settings
        self.T = 1.0 / settings.rate_hz
        self.law = settings.law or plan.control_law
        self.p_true = np.asarray(p_true, float).reshape(model.np)
        self.state_timeout = 10 * self.T if state_timeout is None else state_timeout
        self.estimate_timeout = estimate_timeout
        noise = dict(settings.noise_std) if settings.noise_std else None
        if vehicle is not None and _is_instance(vehicle):
            if not np.allclose(np.asarray(vehicle.p_true, float).reshape(-1), self.p_true,
                               rtol=1e-12, atol=0.0):
                raise ValueError(f"vehicle: its true parameter {list(vehicle.p_true)} is not "
                                 f"p_true {self.p_true.tolist()}")
            vehicle.reset(plan.x[0])
            self.sim = vehicle
        else:
            make = VehicleSim if vehicle is None else vehicle
            self.sim = make(model, self.p_true, plan.x[0], settings.physics_step,
                            noise_std=noise, seed=seed)
        self.ekf = DragEstimator(estimator_config(model, **(estimator_overrides or {}))) \
            if settings.estimator else None
        self.ctl = self.new_controller()
        self.n = int(np.ceil((plan.tf + settings.extra_time) / self.T - 1e-9))
        self.estimate: Optional[Message] = None      # the estimator's latest (t, p, var)
        self._j = [model.state_names.index("h"), model.state_names.index("V"),
                   model.control_names.index("C_L"), model.control_names.index("delta_T")]
        # the estimate as the law takes it: the EKF's parameter, the others of a model of
        # several uncertain parameters at p0 with variance 0 (as the controller node holds
        # those an estimate leaves out)
        self._p_est = np.asarray(plan.p0, float).copy()
        self._var_est = np.zeros(model.np)
        self._i_est = estimated_index(model.parameter_names) if self.ekf is not None else 0

    def new_controller(self) -> TrackingController:
        ctl = TrackingController(self.model, mode=self.law, state_timeout=self.state_timeout,
                                 estimate_timeout=self.estimate_timeout,
                                 lead=0.5 * self.T if self.settings.hold_compensation else 0.0,
                                 estimate_weighting=self.settings.estimate_weighting)
        if self.ekf is None:
            ctl.set_fixed_parameter(self.p_true)
        return ctl

    def run(self, hooks: Optional[LoopHooks] = None) -> list[Tick]:
        """Ticks k = 0 .. n at t = k T (n may grow while flying): measure, hooks, the
        controller's tick, the estimator on the applied command, the vehicle held on it
        for T (a tick without a valid command holds the previous one, the plan's first
        control before any)."""
        hooks = hooks or LoopHooks()
        sim, ekf, T = self.sim, self.ekf, self.T
        jh, jV, jCL, jdT = self._j
        ticks: list[Tick] = []
        applied = self.plan.u[0].copy()
        k = -1
        while k < self.n:
            k += 1
            t = k * T
            y = sim.measure()
            hooks.before_tick(self, t, y)
            st = hooks.state_message(self, t, y)
            es = hooks.estimate_message(self, t, self.estimate)
            s_stamp, s_y = st if st is not None else (None, None)
            e_stamp, e_p, e_var = es if es is not None else (None, None, None)
            out = self.ctl.step(t, state=s_y, state_stamp=s_stamp, estimate=e_p,
                                estimate_stamp=e_stamp, estimate_variance=e_var)
            if out.valid:
                applied = np.asarray(out.u, float)
            tick = Tick(k, t, sim.x.copy(), y, out, applied.copy())
            hooks.after_tick(self, tick)
            if ekf is not None:
                r = ekf.update(t, y[jh], y[jV], applied[jCL], applied[jdT])
                p, var = self._p_est.copy(), self._var_est.copy()
                p[self._i_est], var[self._i_est] = r.cd0, r.variance
                self.estimate = (t, p, var)
                tick.variance = r.variance
            ticks.append(tick)
            if k < self.n:
                sim.step(applied, T)
        return ticks


class _Replan(LoopHooks):
    """:func:`fly_loop`'s re-plan: once the estimate's sigma is below ``replan_sigma`` x
    P's half width, the rest of the flight is re-solved from the state predicted
    ``replan_latency`` ahead, and flies from then on (once)."""

    def __init__(self, ocp_settings):
        self.ocp_settings = ocp_settings
        self.segments: list = []
        self.events: list = []
        self.pending = None

    def before_tick(self, loop: FlownLoop, t: float, y: np.ndarray) -> None:
        st, plan, model = loop.settings, loop.plan, loop.model
        est = loop.estimate
        half = np.array([q.half_width for q in model.parameters])
        if st.replan and loop.law == "predicted" and loop.ekf is not None \
                and self.pending is None and len(self.segments) == 1 \
                and est is not None and np.all(np.isfinite(est[1])) \
                and np.all(np.sqrt(est[2]) < st.replan_sigma * half) \
                and t + st.replan_latency < plan.tf - 1.0:
            p, var = est[1], est[2]
            t_go = t + st.replan_latency
            # the held commands fly the continuous law: the state from those commands
            # (their lead and period), the continuation from the law at t_go itself (the
            # lead is the new plan's, at its first tick); the law at the parameter the
            # controller flies (weighted, clamped to P), the new plan about the estimate
            p_law = loop.ctl.flown_parameter(p, var)
            x_go = predict_state(model, plan, t, y, t_go, p, loop.ctl.lead, loop.T,
                                 p_law=p_law)
            try:
                u_go = command(plan, "predicted", t_go, p_est=p_law)
                new = replan_remaining(model, self.ocp_settings, plan.case, plan, t_go, x_go,
                                       p, np.sqrt(var), u_now=u_go,
                                       method=st.replan_method,
                                       zero_order_margin=st.replan_margin)
                self.pending = (t_go, new)
                self.events.append({"t": t, "t_start": t_go, "status": new.stats.status,
                                    "tf_remaining": new.tf, "p0": new.p0.tolist(),
                                    "iterations": new.stats.iterations,
                                    "solve_time_s": new.stats.solve_time_s,
                                    **new.config.get("replan", {}),
                                    **({"zero_order": new.config["zero_order"]}
                                       if "zero_order" in new.config else {})})
            except SolveError as e:
                self.events.append({"t": t, "status": e.status, "error": str(e)})
                self.pending = (np.inf, None)
        pending = self.pending
        if pending is not None and pending[1] is not None and t >= pending[0] - 1e-9:
            loop.ctl.set_reference(pending[1], pending[0])
            self.segments.append(pending)
            loop.n = max(loop.n, int(np.ceil((pending[0] + pending[1].tf + st.extra_time)
                                             / loop.T - 1e-9)))
            self.pending = (np.inf, None)


def fly_loop(plan: Plan, model: Model, p_true, settings: LoopSettings = LoopSettings(),
             seed: int = 0, estimator_overrides: Optional[dict] = None,
             ocp_settings=None, vehicle: Optional[VehicleFactory] = None) -> FlightResult:
    """Fly ``plan`` once at the true parameter ``p_true`` (np,) on ``vehicle`` (see
    :class:`FlownLoop`; default the point mass).

    With ``settings.replan`` (needs ``ocp_settings``, the settings ``plan`` was solved
    with), the rest of the flight is re-planned once the estimate's sigma falls below
    ``replan_sigma`` x P's half width; the new plan flies ``replan_latency`` later (the
    solve runs off the control loop in the nodes; here it is applied after that delay)."""
    loop = FlownLoop(plan, model, p_true, settings, seed, estimator_overrides,
                     vehicle=vehicle)
    loop.ctl.set_reference(plan, 0.0)
    hooks = _Replan(ocp_settings)
    hooks.segments.append((0.0, plan))
    ticks = loop.run(hooks)
    nan_p = np.full(model.np, np.nan)
    return FlightResult(np.array([k.t for k in ticks]), np.array([k.x for k in ticks]),
                        np.array([k.applied for k in ticks]),
                        np.array([k.out.u_law for k in ticks]),
                        np.array([k.out.p_used if k.out.p_used is not None else nan_p
                                  for k in ticks]),
                        np.array([k.variance for k in ticks]), [k.out.mode for k in ticks],
                        loop.sim.failure, loop.p_true, loop.T, hooks.segments, hooks.events)
