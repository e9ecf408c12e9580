"""``robust-traj stress``: the flown loop under real actuators, cases 0-3.

Each case's plan (the ``flight`` OCP options for cases 2 and 3, and the
article's unconstrained case 2 for comparison) is flown with
:func:`~robust_traj_ros.core.flight.fly_loop`: a sampled controller (default
50 Hz, sample and hold), controls clipped to their bounds and rate-limited as
Table 2 says, seeded measurement noise, the EKF in the loop, at both ends of P
and several seeds. Per case the worst over runs is reported.
"""

from __future__ import annotations

import sys
import time
from typing import Callable

import numpy as np

from .core.config import Problem
from .core.flight import FlightResult, LoopSettings, fly_loop
from .core.ocp import Case, RobustOCP
from .core.plan import Plan

DIVERGED_X_M = 10.0          # a run whose x leaves the plan by more than this has diverged


def _stderr(msg):
    print(msg, file=sys.stderr, flush=True)


def run_metrics(plan: Plan, problem: Problem, r: FlightResult) -> dict:
    m = problem.model
    ref = r.reference_state()          # the active plan (the original one unless re-planned)
    dev = r.x - ref
    ix, ih = m.state_names.index("x"), m.state_names.index("h")
    kf = int(np.argmin(np.abs(r.t - r.t_end)))
    terminal = {s.name: float(r.x[kf, i] - s.final) for i, s in enumerate(m.states)
                if s.final is not None}
    # commanded (applied) controls: bounds and rate limits, per sample
    u = r.u
    bound_exc = float(np.max(np.maximum(u - m.u_ub, 0) + np.maximum(m.u_lb - u, 0)))
    rate = np.diff(u, axis=0) / r.hold_period
    rate_exc = float(np.max(np.maximum(rate - m.rate_ub, 0) + np.maximum(m.rate_lb - rate, 0)))
    sat = ((r.u_law < m.u_lb - 1e-9) | (r.u_law > m.u_ub + 1e-9)).sum(axis=0) * r.hold_period
    pe = r.p_est[:kf, 0]
    pe = pe[np.isfinite(pe)]
    est_err = float(100 * abs(pe[-1] - r.p_true[0]) / r.p_true[0]) if pe.size and plan.case == 3 \
        else float("nan")
    x_dev_max = float(np.max(np.abs(dev[:kf + 1, ix])))
    return {
        "p_true": r.p_true.tolist(), "x_dev_max_m": x_dev_max,
        "x_dev_final_m": float(abs(dev[kf, ix])), "h_dev_max_m": float(np.max(np.abs(dev[:kf + 1, ih]))),
        "terminal_error": terminal, "saturation_s": dict(zip(m.control_names, sat.tolist())),
        "estimate_error_pct": est_err,
        "diverged": bool(r.failure is not None or x_dev_max > DIVERGED_X_M),
        "failure": r.failure, "control_bound_excess": bound_exc, "control_rate_excess": rate_exc,
        "t_end": r.t_end, "replans": r.replan_events,
        "x_dev_vs_original_m": float(np.max(np.abs(r.x[:kf + 1, ix] - plan.state(r.t[:kf + 1])[:, ix]))),
    }


def solve_flown_plans(problem: Problem, progress: Callable = _stderr) -> dict[str, Plan]:
    """Cases 0, 1 (as in compare), 2 and 3 with the flight options, and '2-article'."""
    m = problem.model
    flight = problem.flight_ocp
    p0 = RobustOCP(m, problem.ocp, Case.NOMINAL).solve()
    plans = {"0": p0, "1": RobustOCP(m, problem.ocp, Case.OPEN_LOOP).solve(p0),
             "2": RobustOCP(m, flight, Case.CLOSED_LOOP).solve(p0),
             "3": RobustOCP(m, flight, Case.PREDICTED).solve(p0),
             "2-article": RobustOCP(m, problem.ocp, Case.CLOSED_LOOP).solve(p0)}
    progress("plans solved: " + ", ".join(f"{k}: tf {v.tf:.4f} s" for k, v in plans.items()))
    return plans


def run_stress(problem: Problem, seeds=(0, 1, 2, 3, 4), rate_hz=None, estimator=True,
               plans=None, progress: Callable = _stderr, **loop_changes) -> dict:
    """Fly every plan at p_lb and p_ub for each seed; ``loop_changes`` override the
    :class:`LoopSettings` of the problem's flight section (e.g. ``replan=True``)."""
    plans = plans or solve_flown_plans(problem, progress)
    settings = LoopSettings.from_flight(problem.flight, estimator=estimator, **loop_changes)
    if rate_hz is not None:
        settings = LoopSettings(**{**settings.__dict__, "rate_hz": float(rate_hz)})
    m = problem.model
    out = {"problem": problem.name, "rate_hz": settings.rate_hz, "seeds": list(seeds),
           "estimator": estimator, "hold_compensation": settings.hold_compensation,
           "replan": settings.replan,
           "noise_std": settings.noise_std, "cases": {}}
    for key, plan in plans.items():
        t0 = time.perf_counter()
        runs = []
        for p in (m.p_lb, m.p_ub):
            for seed in seeds:
                ocp = problem.flight_ocp if key in ("2", "3") else problem.ocp
                runs.append(run_metrics(plan, problem, fly_loop(plan, m, p, settings, seed=seed,
                                                                ocp_settings=ocp)))
        worst = {
            "x_dev_max_m": max(r["x_dev_max_m"] for r in runs),
            "x_dev_final_m": max(r["x_dev_final_m"] for r in runs),
            "h_dev_max_m": max(r["h_dev_max_m"] for r in runs),
            "terminal_error": {s: max(abs(r["terminal_error"][s]) for r in runs)
                               for s in runs[0]["terminal_error"]},
            "saturation_s": max(max(r["saturation_s"].values()) for r in runs),
            "estimate_error_pct": max((r["estimate_error_pct"] for r in runs), default=float("nan")),
            "diverged": any(r["diverged"] for r in runs),
            "control_bound_excess": max(r["control_bound_excess"] for r in runs),
            "control_rate_excess": max(r["control_rate_excess"] for r in runs),
            "tf": plan.tf, "law": plan.control_law, "runs": len(runs),
        }
        out["cases"][key] = {**worst, "per_run": runs}
        progress(f"case {key}: {len(runs)} runs, worst x dev {worst['x_dev_max_m']:.3f} m "
                 f"({time.perf_counter() - t0:.1f} s)")
    return out


def format_stress(summary: dict) -> str:
    head = (f"{'case':>10} {'law':>10} {'x dev':>7} {'x final':>8} {'h dev':>7} {'h(tf)':>7} "
            f"{'V(tf)':>7} {'sat [s]':>7} {'est err%':>8} {'diverged':>8}")
    lines = [f"{summary['problem']}: {summary['rate_hz']:g} Hz sample and hold"
             f"{' (reference mid-hold)' if summary['hold_compensation'] else ''}, saturation + "
             f"rate limits, noise {summary['noise_std']}, EKF in the loop: "
             f"{summary['estimator']}{', re-plan once the estimate converged' if summary.get('replan') else ''}"
             f"; worst of CD0 = p_lb, p_ub x seeds {summary['seeds']}",
             head, "-" * len(head)]
    for key, c in summary["cases"].items():
        te = c["terminal_error"]
        est = c["estimate_error_pct"]
        lines.append(f"{key:>10} {c['law']:>10} {c['x_dev_max_m']:7.3f} {c['x_dev_final_m']:8.3f} "
                     f"{c['h_dev_max_m']:7.3f} {te.get('h', float('nan')):7.3f} "
                     f"{te.get('V', float('nan')):7.3f} {c['saturation_s']:7.2f} "
                     f"{'-' if not np.isfinite(est) else f'{est:.2f}':>8} "
                     f"{'yes' if c['diverged'] else 'no':>8}")
    return "\n".join(lines)
