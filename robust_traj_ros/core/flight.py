"""The flown loop without ROS: sampled controller, real actuators, EKF in the loop.

This is what the nodes do, composed directly: a :class:`~.vehicle.VehicleSim`
(RK4 at the true parameter, controls held between samples, clipped to their
bounds), measured with seeded noise, feeding the :class:`~.estimator.DragEstimator`
and the :class:`~.tracking.TrackingController` (laws (8)/(13), saturation, rate
limits, sample-and-hold compensation, confidence weighting of the estimate) at a
fixed rate. ``robust-traj stress`` and the real-actuator tests fly it; the ROS
bringup flies the same classes through topics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .estimator import DragEstimator, EstimatorConfig
from .model import Model
from .plan import Plan
from .tracking import TrackingController
from .vehicle import VehicleSim


@dataclass(frozen=True)
class LoopSettings:
    """How the loop is flown (defaults: the flown system of the real-actuator issue)."""

    rate_hz: float = 50.0
    law: Optional[str] = None              # default: the plan's own law
    hold_compensation: bool = True         # evaluate the reference mid-hold (lead = T/2)
    estimator: bool = True                 # EKF in the loop (else: the true parameter)
    estimate_weighting: str = "shrink"     # "shrink" | "none" (see TrackingController)
    noise_std: dict = field(default_factory=lambda: {"h": 0.05, "V": 0.05})
    physics_dt: float = 0.002
    extra_time: float = 0.0                # fly this long past tf (hold command)

    @classmethod
    def from_flight(cls, flight, **changes) -> "LoopSettings":
        """The loop of a problem's ``flight`` section (:class:`~.config.FlightSettings`)."""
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


def estimator_config(model: Model, **overrides) -> EstimatorConfig:
    """EKF settings from a UAV model: Table 1 constants, prior = p0 with sigma = P's half
    width, clamp range P widened by its width on each side, 0.5 s energy blocks."""
    j = model.parameter_names.index("CD0")
    q = model.parameters[j]
    c = model.constants
    width = q.upper - q.lower
    values = dict(m=c["m"], g=c["g"], rho=c["rho"], S=c["S"], k=c["k"], Tmax=c["Tmax"],
                  cd0_initial=q.nominal, cd0_sigma0=q.half_width,
                  cd0_min=max(0.0, q.lower - width), cd0_max=q.upper + width, window=0.5)
    values.update(overrides)
    return EstimatorConfig(**values)


def fly_loop(plan: Plan, model: Model, p_true, settings: LoopSettings = LoopSettings(),
             seed: int = 0, estimator_overrides: Optional[dict] = None) -> FlightResult:
    """Fly ``plan`` once at the true parameter ``p_true`` (np,)."""
    T = 1.0 / settings.rate_hz
    law = settings.law or plan.control_law
    p_true = np.asarray(p_true, float).reshape(model.np)
    noise = None
    if settings.noise_std:
        noise = {k: v for k, v in settings.noise_std.items()}
    sim = VehicleSim(model, p_true, plan.x[0], settings.physics_dt, noise_std=noise, seed=seed)
    ctl = TrackingController(model, mode=law, state_timeout=10 * T, estimate_timeout=5.0,
                             lead=0.5 * T if settings.hold_compensation else 0.0,
                             estimate_weighting=settings.estimate_weighting)
    ctl.set_reference(plan, 0.0)
    if not settings.estimator:
        ctl.set_fixed_parameter(p_true)
    ekf = DragEstimator(estimator_config(model, **(estimator_overrides or {}))) \
        if settings.estimator else None
    jh, jV = model.state_names.index("h"), model.state_names.index("V")
    jCL, jdT = model.control_names.index("C_L"), model.control_names.index("delta_T")
    n = int(np.ceil((plan.tf + settings.extra_time) / T - 1e-9))
    ts, xs, us, uls, ps, vs, modes = [], [], [], [], [], [], []
    est, var = None, None
    for k in range(n + 1):
        t = k * T
        y = sim.measure()
        out = ctl.step(t, state=y, state_stamp=t, estimate=est, estimate_stamp=t,
                       estimate_variance=var)
        u = out.u
        ts.append(t)
        xs.append(sim.x.copy())
        us.append(u.copy())
        uls.append(out.u_law)
        ps.append(out.p_used if out.p_used is not None else np.full(model.np, np.nan))
        modes.append(out.mode)
        if ekf is not None:
            r = ekf.update(t, y[jh], y[jV], u[jCL], u[jdT])
            est, var = np.array([r.cd0]), np.array([r.variance])
            vs.append(r.variance)
        else:
            vs.append(np.nan)
        if k < n:
            sim.step(u, T)
    return FlightResult(np.array(ts), np.array(xs), np.array(us), np.array(uls), np.array(ps),
                        np.array(vs), modes, sim.failure, p_true, T)
