"""Estimate-driven re-plan of the remaining flight.

Once the in-flight estimate of p has converged, the rest of the manoeuvre can
be re-solved from the current state with the estimate as the new nominal p0
and a parameter interval shrunk to the estimate's confidence (p0 +- n_sigma
sigma, inside the original P). The re-plan is warm-started from the current
plan shifted to the current time; it needs no update delay any more (the
estimate is there). The result is a plan whose t = 0 is "now"."""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from robust_traj_ros.core.model.model import Model, Parameter
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
from robust_traj_ros.core.ocp.settings import OCPSettings
from robust_traj_ros.core.ocp.solve import SolveError


def shrunk_parameters(model: Model, p_hat, sigma, n_sigma: float = 3.0) -> list[Parameter]:
    """p0 := p_hat (clipped into P), interval p_hat +- n_sigma sigma within the original P."""
    out = []
    for q, ph, s in zip(model.parameters, np.ravel(p_hat), np.ravel(sigma)):
        ph = float(np.clip(ph, q.lower, q.upper))
        half = max(float(n_sigma * s), 1e-6 * max(abs(ph), 1e-12))
        lo, hi = max(q.lower, ph - half), min(q.upper, ph + half)
        if not lo < hi:   # the estimate sits at a bound of P: keep a sliver inside
            lo, hi = (hi - 2 * half, hi) if ph >= q.upper else (lo, lo + 2 * half)
        out.append(Parameter(q.name, min(max(ph, lo), hi), lo, hi, q.unit))
    return out


def shifted_guess(plan: Plan, t_now: float, nodes: int) -> dict:
    """The remaining part of ``plan`` (from t_now to tf) re-gridded on ``nodes`` intervals."""
    t_rem = max(plan.tf - t_now, 1e-3)
    t = t_now + np.linspace(0.0, t_rem, nodes + 1)
    g = {"tf": np.array([t_rem]), "x": plan.state(t), "u": plan.control(t)}
    if plan.K is not None:
        g["K"] = plan.gain(t)
    return g


#: a re-plan that continues from the applied control widens the state bounds of its first
#: :data:`WIDEN_TIME` seconds by :data:`WIDEN_FRACTION` of each state's scale
#: (:meth:`RobustOCP.widen_state_bounds`; V 1 m/s, chi and gamma 1.5 deg for the UAV)
WIDEN_TIME = 1.0
WIDEN_FRACTION = 0.05


def replan_remaining(model: Model, settings: OCPSettings, case: Case | int, plan: Plan,
                     t_now: float, x_now, p_hat, sigma, n_sigma: float = 3.0,
                     nodes: Optional[int] = None, u_now=None,
                     widen_time: float = WIDEN_TIME,
                     widen_fraction: float = WIDEN_FRACTION) -> Plan:
    """Re-solve the rest of the flight of ``plan`` from (t_now, x_now) with p_hat,
    continuing from the applied control ``u_now`` if given.

    Continuing from ``u_now``, the state bounds of the nodes in the first ``widen_time``
    seconds are widened by ``widen_fraction`` of each state's scale: the flown state can
    sit just inside a bound the plan rides, and the held, rate-limited controls cannot keep
    the next nodes inside it (without the widening the continuation of the flown case 3 at
    CD0 = 0.0195 is infeasible from t = 4.1 s, and the free-control fallback then jumps
    the control: 5.5 m of x deviation instead of 0.4 m). ``widen_time`` 0 widens nothing.

    ``nodes``: intervals of the re-plan; by default the settings' N, so that every
    re-plan has the structure of the original OCP and reuses its built solver (the
    in-process cache of :mod:`.ocp`: ~0.3 s instead of ~1 s with a rebuild), on a grid
    that is finer than the original's by plan.tf / (plan.tf - t_now).

    Raises :class:`~.ocp.SolveError` if the re-plan fails (the caller keeps ``plan``).
    """
    if not 0.0 <= t_now < plan.tf:
        raise ValueError(f"t_now: {t_now} is outside the plan's flight [0, {plan.tf})")
    if not 0.0 <= widen_time <= 1e3:
        raise ValueError(f"widen_time: {widen_time} s is outside [0, 1000]")
    if not 0.0 <= widen_fraction <= 1.0:
        raise ValueError(f"widen_fraction: {widen_fraction} is outside [0, 1]")
    m2 = model.with_initial_state(x_now).with_parameters(
        shrunk_parameters(model, p_hat, sigma, n_sigma))
    t_rem = plan.tf - t_now
    nodes = settings.nodes if nodes is None else nodes
    st = replace(settings, nodes=nodes, update_delay=0.0,
                 tf_lower=min(settings.tf_lower, 0.5 * t_rem),
                 tf_upper=max(settings.tf_upper - t_now, 1.1 * t_rem),
                 tf_guess=t_rem)
    guess = shifted_guess(plan, t_now, nodes)
    ocp = RobustOCP(m2, st, case)
    note = {"t_now": t_now, "initial_control_fixed": u_now is not None}
    if u_now is not None:
        ocp.fix_initial_control(u_now)
        widened = int(np.ceil(widen_time * nodes / t_rem - 1e-9))
        if widened > 0 and widen_fraction > 0:
            margin = widen_fraction * np.array([s.scale for s in model.states])
            ocp.widen_state_bounds(widened, margin)
            note["state_bounds_widened"] = {"until_s": widen_time, "nodes": widened,
                                            "margin": margin.tolist()}
        try:
            new = ocp.solve(ocp.complete_guess(guess))
            new.config = {**new.config, "replan": note}
            return new
        except SolveError as e:
            # continuing from the applied control can still be infeasible (a bound the
            # widening does not cover); a free initial control is then left to the rate
            # limiter
            note.update(initial_control_fixed=False, fixed_control_status=e.status)
            note.pop("state_bounds_widened", None)
            ocp = RobustOCP(m2, st, case)
    new = ocp.solve(ocp.complete_guess(guess))
    new.config = {**new.config, "replan": note}
    return new
