"""Metrics of one flown run against its plan (the rows of ``stress`` and the campaign)."""

from __future__ import annotations

import numpy as np

from robust_traj_ros.core.estimation.drag_estimator import ESTIMATED, estimated_index
from robust_traj_ros.core.evaluation.flight import FlightResult
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.problem import Problem

DIVERGED_X_M = 10.0          # a run whose x leaves the plan by more than this has diverged


def error_parameter(parameter_names) -> int:
    """The index of the uncertain parameter whose estimate error :func:`run_metrics`
    reports: the one the EKF estimates (:data:`ESTIMATED`), else the first."""
    names = list(parameter_names)
    return estimated_index(names) if ESTIMATED in names else 0


def rate_excess_of_limit(model, rate) -> np.ndarray:
    """How far the control rates ``rate`` (..., nu), in the controls' units per second,
    exceed the model's rate limits, as a fraction of the limit exceeded (unit-free, so the
    controls compare: mu's rad/s with C_L's 1/s): 0 within the limits, 1 at twice the
    limit; inf where a zero limit is exceeded."""
    rate = np.asarray(rate, float)
    lb, ub = model.rate_lb, model.rate_ub
    up, down = np.maximum(rate - ub, 0.0), np.maximum(lb - rate, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):    # (the branches not taken)
        return np.where(up > 0, up / np.abs(ub), np.where(down > 0, down / np.abs(lb), 0.0))


def run_metrics(plan: Plan, problem: Problem, r: FlightResult) -> dict:
    m = problem.model
    ref = r.reference_state()          # the active plan (the original one unless re-planned)
    dev = r.x - ref
    ix, ih = m.state_names.index("x"), m.state_names.index("h")
    kf = r.final_index                 # the last sample of the plan
    terminal = {s.name: float(r.x[kf, i] - s.final) for i, s in enumerate(m.states)
                if s.final is not None}
    # commanded (applied) controls: bounds and rate limits, per sample
    u = r.u
    bound_exc = float(np.max(np.maximum(u - m.u_ub, 0) + np.maximum(m.u_lb - u, 0)))
    rate = np.diff(u, axis=0) / r.hold_period
    rate_exc = float(np.max(np.maximum(rate - m.rate_ub, 0) + np.maximum(m.rate_lb - rate, 0)))
    sat = ((r.u_law < m.u_lb - 1e-9) | (r.u_law > m.u_ub + 1e-9)).sum(axis=0) * r.hold_period
    # the error of the parameter the EKF estimates (the others are held at p0)
    j = error_parameter(m.parameter_names)
    pe = r.p_est[:kf, j]
    pe = pe[np.isfinite(pe)]
    est_err = float(100 * abs(pe[-1] - r.p_true[j]) / r.p_true[j]) if pe.size and plan.case == 3 \
        else float("nan")
    x_dev_max = float(np.max(np.abs(dev[:kf + 1, ix])))
    return {
        "p_true": r.p_true.tolist(), "x_dev_max_m": x_dev_max,
        "x_dev_final_m": float(abs(dev[kf, ix])),
        "h_dev_max_m": float(np.max(np.abs(dev[:kf + 1, ih]))),
        "terminal_error": terminal, "saturation_s": dict(zip(m.control_names, sat.tolist())),
        "estimate_error_pct": est_err,
        "diverged": bool(r.failure is not None or x_dev_max > DIVERGED_X_M),
        "failure": r.failure, "control_bound_excess": bound_exc, "control_rate_excess": rate_exc,
        "t_end": r.t_end, "replans": r.replan_events,
        "x_dev_vs_original_m": float(np.max(np.abs(r.x[:kf + 1, ix]
                                                   - plan.state(r.t[:kf + 1])[:, ix]))),
    }
