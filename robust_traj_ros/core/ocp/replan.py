"""Estimate-driven re-plan of the remaining flight.

Once the in-flight estimate of p has converged, the rest of the manoeuvre can
be re-solved from the current state with the estimate as the new nominal p0
and a parameter interval shrunk to the estimate's confidence (p0 +- n_sigma
sigma, inside the original P). The re-plan is warm-started from the current
plan shifted to the current time; it needs no update delay any more (the
estimate is there). The result is a plan whose t = 0 is "now".

Two methods (``method``):

* ``zero_order`` (the default): the gains of the current plan are held and the
  sensitivities frozen in the NLP (:meth:`RobustOCP.solve_zero_order`, zoRO), which then
  has the size of case 0; S is propagated along each new trajectory and the NLP solved
  again until the worst-case rows (13)-(15) hold with it. A feasible plan of the robust
  problem with those gains, not its optimum; if it fails, the full re-solve runs;
* ``full``: the robust OCP of the case, gains and sensitivities optimized
  (:meth:`RobustOCP.solve`).

Flown in the stress loop both re-plans deviate alike; for the flown case 3 at N = 100 the
zero-order one takes 0.07-0.09 s of IPOPT, the full one 1.7-3.7 s (docs/performance.md,
"The zero-order re-plan").
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from robust_traj_ros.core.model.model import Model, Parameter
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
from robust_traj_ros.core.ocp.settings import OCPSettings
from robust_traj_ros.core.ocp.solve import STOPPED, SolveError
from robust_traj_ros.core.ocp.transcription import transcription_for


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


#: the re-plan methods of :func:`replan_remaining`
METHODS = ("zero_order", "full")

#: a re-plan that continues from the applied control widens the state bounds of its first
#: :data:`WIDEN_TIME` seconds by :data:`WIDEN_FRACTION` of each state's scale
#: (:meth:`RobustOCP.widen_state_bounds`; V 1 m/s, chi and gamma 1.5 deg for the UAV)
WIDEN_TIME = 1.0
WIDEN_FRACTION = 0.05


def replan_remaining(model: Model, settings: OCPSettings, case: Case | int, plan: Plan,
                     t_now: float, x_now, p_hat, sigma, n_sigma: float = 3.0,
                     nodes: Optional[int] = None, u_now=None,
                     widen_time: float = WIDEN_TIME,
                     widen_fraction: float = WIDEN_FRACTION,
                     method: str = "zero_order", zero_order_margin: float = 0.0) -> Plan:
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

    ``method``: ``zero_order`` (gains held, sensitivities frozen and propagated; the full
    re-solve if it fails; cases 2 and 3 with the trapezoidal transcription, the others
    re-solve in full) or ``full`` (see the module docstring). ``zero_order_margin``: the
    zero-order solve's margin on the back-offs (:meth:`RobustOCP.solve_zero_order`;
    fewer solves, a slower plan). The
    plan's ``config["replan"]`` says which one made it (``method``) and, after a failed
    zero-order solve, its status (``zero_order_status``).

    Raises :class:`~.ocp.SolveError` if the re-plan fails (the caller keeps ``plan``).
    """
    if not 0.0 <= t_now < plan.tf:
        raise ValueError(f"t_now: {t_now} is outside the plan's flight [0, {plan.tf})")
    if not 0.0 <= widen_time <= 1e3:
        raise ValueError(f"widen_time: {widen_time} s is outside [0, 1000]")
    if not 0.0 <= widen_fraction <= 1.0:
        raise ValueError(f"widen_fraction: {widen_fraction} is outside [0, 1]")
    if method not in METHODS:
        raise ValueError(f"method: {method!r} is not one of {list(METHODS)}")
    m2 = model.with_initial_state(x_now).with_parameters(
        shrunk_parameters(model, p_hat, sigma, n_sigma))
    t_rem = plan.tf - t_now
    nodes = settings.nodes if nodes is None else nodes
    st = replace(settings, nodes=nodes, update_delay=0.0,
                 tf_lower=min(settings.tf_lower, 0.5 * t_rem),
                 tf_upper=max(settings.tf_upper - t_now, 1.1 * t_rem),
                 tf_guess=t_rem)
    guess = shifted_guess(plan, t_now, nodes)
    widened = int(np.ceil(widen_time * nodes / t_rem - 1e-9))
    margin = widen_fraction * np.array([s.scale for s in model.states])

    def solve(zero_order: bool, fixed: bool, note: dict) -> Plan:
        ocp = RobustOCP(m2, st, case, zero_order=zero_order)
        note.update(t_now=t_now, method="zero_order" if zero_order else "full",
                    initial_control_fixed=fixed)
        if fixed:
            ocp.fix_initial_control(u_now)
            if widened > 0 and widen_fraction > 0:
                ocp.widen_state_bounds(widened, margin)
                note["state_bounds_widened"] = {"until_s": widen_time, "nodes": widened,
                                                "margin": margin.tolist()}
        new = (ocp.solve_zero_order(guess, margin=zero_order_margin) if zero_order
               else ocp.solve(ocp.complete_guess(guess)))
        new.config = {**new.config, "replan": note}
        return new

    # (zero order?, from the applied control?), in order: the zero-order re-plan falls
    # back to the full one; the full one continuing from the applied control can still be
    # infeasible (a bound the widening does not cover), and a free initial control is then
    # left to the rate limiter
    attempts = []
    if method == "zero_order" and plan.K is not None and RobustOCP.zero_order_supported(
            case, transcription_for(st.method_of(case))):
        attempts.append((True, u_now is not None))
    if u_now is not None:
        attempts.append((False, True))
    attempts.append((False, False))
    failed: dict = {}
    for i, (zero_order, fixed) in enumerate(attempts):
        try:
            return solve(zero_order, fixed, dict(failed))
        except SolveError as e:
            if i == len(attempts) - 1 or e.status == STOPPED:
                raise
            failed["zero_order_status" if zero_order else "fixed_control_status"] = e.status
    raise AssertionError("unreachable")      # the last attempt returns or raises
