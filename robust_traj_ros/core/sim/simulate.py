"""Nonlinear simulation of a plan's control law, independent of the collocation.

Fixed-step classical RK4 at a fine step (default 1 ms) integrates the model
``xdot = f(x, u; p_true)`` with the applied controls given by the plan's law (open
loop, update (8) or update (13) of :mod:`robust_traj_ros.core.control.law`: the RK4
step is built from its formula on its reference rows), followed by the actuator model:
saturation to the control bounds (on by default: real actuators saturate), and
optionally rate limiting and a sample-and-hold period. Many parameter values are
simulated at once (the model function is mapped over the batch).

The reference is the plan's interpolant (consistent with its transcription),
so the only differences between a simulation at p0 and the plan come from the
transcription's discretization error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import casadi as ca
import numpy as np

from robust_traj_ros.core.codegen import compiled
from robust_traj_ros.core.control import law as control_law
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.plan import Plan


@dataclass(frozen=True)
class Actuators:
    """Actuator model between the control law and the dynamics."""

    saturate: bool = True          # clip to the control bounds
    rate_limit: bool = False       # slew-limit to the control-rate bounds
    hold_period: Optional[float] = None   # sample-and-hold period [s]; None: continuous


@dataclass
class SimResult:
    """Simulated trajectories of a batch of M parameter values."""

    law: str
    t: np.ndarray                 # (T,)
    x: np.ndarray                 # (M, T, nx)
    u: np.ndarray                 # (M, T, nu) applied (after the actuator model)
    u_cmd: np.ndarray             # (M, T, nu) commanded by the law
    p_true: np.ndarray            # (M, np)
    p_est: np.ndarray             # (M, np)
    saturation_time: np.ndarray   # (M, nu) seconds with the command outside its bounds
    control_names: list[str] = field(default_factory=list)
    state_names: list[str] = field(default_factory=list)

    @property
    def batch(self) -> int:
        return self.x.shape[0]


def _step_function(model: Model, law: str, actuators: Actuators) -> ca.Function:
    """One RK4 step of the closed loop, as a CasADi function, made once per dynamics, law
    and actuator kind (:meth:`Model.cached_function`) and compiled once per machine
    (:func:`~robust_traj_ros.core.codegen.compiled`; the same numbers).

    Inputs: z = [x; u_applied_prev], the law's reference at t_k, t_k + dt/2, t_k + dt
    (rows of :func:`~robust_traj_ros.core.control.law.pack` stacked), sample flag,
    p_true, p_est, p0, dt, and the period the rate limits act over (dt, or the hold
    period). Outputs: z_next, [u_cmd; u_applied; saturated flags] at t_k.
    """
    key = _step_key(law, actuators)
    return model.cached_function(key, lambda: compiled(_make_step_function(model, *key[1:])))


def _step_key(law: str, actuators: Actuators) -> tuple:
    """What the step function's expressions depend on: the law and the actuator kind
    (saturated, rate-limited, control held over the step); dt and the periods are inputs."""
    held = actuators.rate_limit or actuators.hold_period is not None
    return ("closed_loop_rk4", law, actuators.saturate, actuators.rate_limit, held)


def _flight_function(model: Model, law: str, actuators: Actuators, n: int) -> ca.Function:
    """The step accumulated over the n steps of a flight (one call per run)."""
    return model.cached_function((*_step_key(law, actuators), n), lambda: _step_function(
        model, law, actuators).mapaccum("flight", n, 1))


def _make_step_function(model: Model, law: str, saturate: bool, rate_limit: bool,
                        held: bool) -> ca.Function:
    nx, nu, npar = model.nx, model.nu, model.np
    nref = control_law.row_size(law, nx, nu, npar)
    z = ca.SX.sym("z", nx + nu)
    refs = ca.SX.sym("refs", 3 * nref)
    flag = ca.SX.sym("sample")
    p, pe, p0 = ca.SX.sym("p", npar), ca.SX.sym("p_est", npar), ca.SX.sym("p0", npar)
    dt, step_dt = ca.SX.sym("dt"), ca.SX.sym("step_dt")
    x, u_prev = z[:nx], z[nx:]
    lb, ub = ca.DM(model.u_lb), ca.DM(model.u_ub)

    def law_at(stage, xs):   # the law's command (8)/(13) at an RK4 stage, as a column
        ref = control_law.unpack(law, refs[stage * nref:(stage + 1) * nref], nx, nu, npar)
        return control_law.update(ref, x=xs.T, p_est=pe.T, p0=p0.T).T

    def actuate(cmd, prev=None):
        u = ca.fmin(ca.fmax(cmd, lb), ub) if saturate else cmd
        if rate_limit and prev is not None:
            u = prev + ca.fmin(ca.fmax(u - prev, ca.DM(model.rate_lb) * step_dt),
                               ca.DM(model.rate_ub) * step_dt)
        return u

    def f(xs, us):
        return model.f(xs, us, p)

    cmd0 = law_at(0, x)
    if held:   # control constant over the step; refreshed only at sample instants
        u0 = ca.if_else(flag, actuate(cmd0, u_prev), u_prev)
        k1 = f(x, u0)
        k2 = f(x + dt / 2 * k1, u0)
        k3 = f(x + dt / 2 * k2, u0)
        k4 = f(x + dt * k3, u0)
    else:      # continuous-time law evaluated at every RK4 stage
        u0 = actuate(cmd0)
        k1 = f(x, u0)
        xa = x + dt / 2 * k1
        k2 = f(xa, actuate(law_at(1, xa)))
        xb = x + dt / 2 * k2
        k3 = f(xb, actuate(law_at(1, xb)))
        xc = x + dt * k3
        k4 = f(xc, actuate(law_at(2, xc)))
    x_next = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    sat = (cmd0 < lb - 1e-9) + (cmd0 > ub + 1e-9)
    return ca.Function("closed_loop_rk4", [z, refs, flag, p, pe, p0, dt, step_dt],
                       [ca.vertcat(x_next, u0), ca.vertcat(cmd0, u0, sat)], {"cse": True})


def simulate(plan: Plan, model: Model, p_true, law: Optional[str] = None, p_est=None,
             dt: float = 1e-3, actuators: Actuators = Actuators(),
             t_end: Optional[float] = None, lead: Optional[float] = None) -> SimResult:
    """Simulate ``plan``'s control law at the parameter values ``p_true`` (M, np).

    ``law`` defaults to the plan's own (open loop for cases 0/1, (8) for 2, (13) for 3);
    ``p_est`` (predicted law) defaults to the true parameters. The whole flight of the
    batch is one call of a CasADi ``mapaccum`` of the RK4 step. ``lead``: evaluate the
    reference that far ahead at each sample (with a hold period; ``None``: half the hold
    period, the sample-and-hold-aware controller; 0: the naive one).
    """
    law = control_law.check_law(law or plan.control_law)
    if law != "open_loop" and plan.K is None:
        raise ValueError(f"law: {law!r} needs gains K(t); plan of case {plan.case} has none")
    p_true = np.atleast_2d(np.asarray(p_true, float))
    M = p_true.shape[0]
    if p_true.shape[1] != model.np:
        raise ValueError(f"p_true: expected {model.np} parameter(s) per row, "
                         f"got {p_true.shape[1]}")
    p_est = p_true.copy() if p_est is None else np.broadcast_to(
        np.atleast_2d(np.asarray(p_est, float)), p_true.shape).copy()
    t_end = plan.tf if t_end is None else float(t_end)
    n = max(1, int(round(t_end / dt)))
    dt = t_end / n
    t = np.linspace(0.0, t_end, n + 1)
    hold_steps = None
    if actuators.hold_period is not None:
        hold_steps = max(1, int(round(actuators.hold_period / dt)))
        actuators = Actuators(actuators.saturate, actuators.rate_limit, hold_steps * dt)
    th = np.linspace(0.0, t_end, 2 * n + 1)
    if hold_steps is None:
        lead = 0.0
    elif lead is None:
        lead = 0.5 * actuators.hold_period
    R = control_law.reference_rows(plan, law, th)                    # (2n+1, nref)
    R0 = control_law.reference_rows(plan, law, t[:-1], lead) if lead else R[0:-1:2]
    refs = np.hstack([R0, R[1::2], R[2::2]]).T                        # (3 nref, n)
    flags = np.ones(n) if hold_steps is None else (np.arange(n) % hold_steps == 0).astype(float)
    run = _flight_function(model, law, actuators, n)
    step_dt = dt if actuators.hold_period is None else actuators.hold_period
    x0 = plan.x[0]
    # initial applied control: the law at t0 (initial controls are free), saturated
    u_init = np.clip(_command(plan, law, 0.0, np.tile(x0, (M, 1)), p_est, lead),
                     model.u_lb if actuators.saturate else -np.inf,
                     model.u_ub if actuators.saturate else np.inf)
    nx, nu = model.nx, model.nu
    x = np.zeros((M, n + 1, nx))
    ua = np.zeros((M, n + 1, nu))
    uc = np.zeros((M, n + 1, nu))
    sat_time = np.zeros((M, nu))
    refs, flags = ca.DM(refs), ca.DM(flags).T      # converted once for the M runs
    for i in range(M):   # one C call per run
        zs, ys = run(np.concatenate([x0, u_init[i]]), refs, flags, p_true[i], p_est[i],
                     plan.p0, dt, step_dt)
        zs, ys = np.array(zs), np.array(ys)
        x[i, 0] = x0
        x[i, 1:] = zs[:nx].T
        uc[i, :n], ua[i, :n] = ys[:nu].T, ys[nu:2 * nu].T
        sat_time[i] = ys[2 * nu:].sum(axis=1) * dt
    # the command at t_end (recorded for completeness; not integrated)
    u_last = _command(plan, law, t_end, x[:, -1], p_est)
    uc[:, -1] = u_last
    ua[:, -1] = np.clip(u_last, model.u_lb, model.u_ub) if actuators.saturate else u_last
    if actuators.rate_limit or hold_steps is not None:
        ua[:, -1] = ua[:, -2]
    return SimResult(law, t, x, ua, uc, p_true, p_est, sat_time,
                     list(model.control_names), list(model.state_names))


def _command(plan: Plan, law: str, t: float, x, p_est, lead: float = 0.0) -> np.ndarray:
    """The law's command at plan time ``t`` for the batch's states x (M, nx) and
    estimates p_est (M, np): (M, nu)."""
    u = control_law.command(plan, law, t, x=x, p_est=p_est, lead=lead)
    return np.broadcast_to(u, (len(x), plan.u.shape[1])).copy()   # open loop: (nu,)


def deviation_from_plan(plan: Plan, sim: SimResult) -> dict[str, np.ndarray]:
    """Per run: max |x_i(t) - x_i(t; p0)| over the flight and the final deviation."""
    ref = plan.state(sim.t)                     # (T, nx)
    dev = sim.x - ref[None]
    return {"max": np.max(np.abs(dev), axis=1), "final": dev[:, -1], "dev": dev}


def control_violations(model: Model, sim: SimResult) -> dict[str, np.ndarray]:
    """Largest excess of the applied controls over their bounds and rate limits, per run."""
    u = sim.u
    over = np.maximum(u - model.u_ub, 0) + np.maximum(model.u_lb - u, 0)
    rate = np.diff(u, axis=1) / np.diff(sim.t)[None, :, None]
    r_over = np.maximum(rate - model.rate_ub, 0) + np.maximum(model.rate_lb - rate, 0)
    return {"bounds": over.max(axis=1), "rate": r_over.max(axis=1) if rate.size else
            np.zeros((sim.batch, model.nu))}


def state_violations(model: Model, sim: SimResult) -> np.ndarray:
    """Largest excess of the simulated states over their bounds, per run (M, nx)."""
    over = np.maximum(sim.x - model.x_ub, 0) + np.maximum(model.x_lb - sim.x, 0)
    return over.max(axis=1)


def parameter_grid(model: Model, values: Sequence[float], name: Optional[str] = None):
    """Rows of p with one parameter set to each of ``values`` (others nominal)."""
    j = 0 if name is None else model.parameter_names.index(name)
    rows = np.tile(model.p0, (len(values), 1))
    rows[:, j] = values
    return rows
