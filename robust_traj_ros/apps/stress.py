"""``robust-traj stress``: the flown loop under real actuators, cases 0-3.

Each case's plan (the ``flight`` OCP options for cases 2 and 3, and the
article's unconstrained case 2 for comparison) is flown with
:func:`~robust_traj_ros.core.evaluation.flight.fly_loop`: a sampled controller (default
50 Hz, sample and hold), controls clipped to their bounds and rate-limited as
Table 2 says, seeded measurement noise, the EKF in the loop, at both ends of P
and several seeds. Per case the worst over runs is reported, with the plan's certificate
(:mod:`~robust_traj_ros.core.ocp.certificate`: ``certificate`` ok, tolerance and the
relative sensitivity error per state) and the runs whose simulation failed (``failures``:
parameter, seed and the vehicle's reason, also after the case's row of the table: the
first :data:`MAX_LISTED_FAILURES` and how many more). Each seed is given once (a repeated
one would fly the same runs again: refused).

``--vehicle jsbsim [--aircraft NAME]`` flies the same loop on the 6-DOF JSBSim aircraft
(:func:`robust_traj_ros.jsbsim.flight.stress_rows`) at CD0 = p0 x 0.7, 1.0, 1.3 and
prints per case and CD0: the deviation from the plan, from the aircraft's own nominal
flight (the same plan and seed at p0), the point-mass prediction max |S (p - p0)| at the
applied dCD0, x and h at tf against the plan and the terminal errors (worst over the
seeds). See docs/jsbsim.md.
"""

from __future__ import annotations

import argparse
import collections
import time
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from robust_traj_ros.apps.common import (
    MAX_SEED,
    Ticker,
    add_problem_options,
    check_seed,
    check_vehicle,
    exit_codes,
    print_json,
    print_output,
    problem_from_args,
    standalone,
    stderr,
)
from robust_traj_ros.core.checks import ConfigError, check_number
from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop
from robust_traj_ros.core.evaluation.metrics import (
    DIVERGED_X_M,
    error_parameter,
    run_metrics,
)
from robust_traj_ros.core.ocp import certificate
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.replan import METHODS as REPLAN_METHODS
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, pipelined, start_plan
from robust_traj_ros.core.problem import Problem

#: the controller rates --rate accepts: from one command per second to the 1 kHz of the
#: validation simulation's own step
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1000.0
#: the most seeds of one run (--seeds): each costs 2 flights per case
MAX_SEEDS = 1000
#: the failed runs a table row names (the rest are counted, ``... and K more``; the JSON
#: summary lists them all)
MAX_LISTED_FAILURES = 10


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``stress`` to the ``robust-traj`` subcommands."""
    p = subparsers.add_parser("stress", epilog=exit_codes(),
                              description="Solve the plans that fly (cases 0, 1 as in "
                              "compare; 2, 3 with the flight options; the article's case 2 "
                              "for comparison) and fly each at both ends of P for every seed "
                              "through the sampled, saturated, rate-limited loop with noisy "
                              "measurements and the EKF; print the worst run per plan.")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], metavar="S",
                   help=f"seeds of the measurement noise, one run per seed and end of P, "
                        f"each in [0, {MAX_SEED}] and given once, at most {MAX_SEEDS} "
                        f"(default 0 1 2 3 4)")
    p.add_argument("--rate", type=float, default=None, help=f"controller rate [Hz], in "
                   f"[{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] (default: flight.rate_hz of the config); "
                   f"the point mass integrates at its smallest multiple at or above 500 Hz")
    p.add_argument("--no-estimator", action="store_true",
                   help="feed the true parameter instead of the EKF estimate")
    p.add_argument("--no-hold-compensation", action="store_true",
                   help="take the reference at the sample instant (naive sample and hold)")
    p.add_argument("--replan", nargs="?", const="zero_order", default=None,
                   choices=REPLAN_METHODS, metavar="METHOD",
                   help="re-plan the rest of the flight once the parameter estimate has "
                        "converged; METHOD zero_order (default: the gains held, the "
                        "sensitivities propagated, the full re-solve if it fails) or full "
                        "(gains and sensitivities optimized)")
    p.add_argument("--replan-margin", type=float, default=None, metavar="M",
                   help="with --replan zero_order: tighten each zero-order solve's "
                        "worst-case back-offs by M of each control's scale, in [0, 0.1] "
                        "(default 0): fewer solves per re-plan, a slower plan")
    p.add_argument("--vehicle", choices=("point_mass", "jsbsim"), default="point_mass",
                   help="what flies: the point mass (default) or the 6-DOF JSBSim aircraft "
                        "(then at CD0 x 0.7, 1.0, 1.3, against the plan and the aircraft's "
                        "own nominal flight)")
    p.add_argument("--aircraft", default=None, metavar="NAME",
                   help="with --vehicle jsbsim: the aircraft (default rtr_uav, the package's "
                        "own)")
    add_problem_options(p)
    p.set_defaults(func=run, exit_now=True)   # no teardown: see common.exit_now (JSBSim)
    return p


def run(args) -> int:
    """``robust-traj stress``: 0 on success (2 configuration error, 3 solver failure)."""
    check_arguments(args)                   # before the solves, not after them
    problem = problem_from_args(args)
    units = {st.name: st.unit for st in problem.model.states}
    if args.vehicle == "jsbsim":
        summary = run_stress_jsbsim(problem, seeds=tuple(args.seeds), rate_hz=args.rate,
                                    estimator=not args.no_estimator,
                                    hold_compensation=not args.no_hold_compensation,
                                    replan=args.replan is not None,
                                    replan_method=args.replan or "zero_order",
                                    replan_margin=args.replan_margin or 0.0,
                                    aircraft=args.aircraft)
        if args.json:
            print_json(summary)
        else:
            print(format_stress_jsbsim(summary, units))
        return 0
    summary = run_stress(problem, seeds=tuple(args.seeds), rate_hz=args.rate,
                         estimator=not args.no_estimator,
                         hold_compensation=not args.no_hold_compensation,
                         replan=args.replan is not None,
                         replan_method=args.replan or "zero_order",
                         replan_margin=args.replan_margin or 0.0)
    if args.json:
        print_json({**summary, "cases": {k: {kk: vv for kk, vv in v.items() if kk != "per_run"}
                                         for k, v in summary["cases"].items()}})
    else:
        print_output(format_stress(summary, problem.model.parameter_names, units))
    return 0


def check_arguments(args) -> None:
    """``--seeds`` (each in [0, MAX_SEED] and given once, at most :data:`MAX_SEEDS`) and
    ``--rate`` (in [:data:`MIN_RATE_HZ`, :data:`MAX_RATE_HZ`]): ConfigError naming the
    option and the range."""
    if not 1 <= len(args.seeds) <= MAX_SEEDS:
        raise ConfigError(f"--seeds: {len(args.seeds)} seeds, allowed 1 to {MAX_SEEDS}")
    for s in args.seeds:
        check_seed("--seeds", s)
    repeated = sorted(s for s, n in collections.Counter(args.seeds).items() if n > 1)
    if repeated:
        raise ConfigError(f"--seeds: {', '.join(map(str, repeated))} given more than once (a "
                          f"seed flies the same runs again); give each seed once")
    if args.rate is not None:
        check_number("--rate", args.rate, MIN_RATE_HZ, MAX_RATE_HZ)
    if args.replan_margin is not None:
        if args.replan != "zero_order":
            raise ConfigError("--replan-margin: only with --replan zero_order (the margin is "
                              "the zero-order solve's)")
        check_number("--replan-margin", args.replan_margin, 0.0, 0.1)
    check_vehicle(args)


def solve_flown_plans(problem: Problem, progress: Callable = stderr) -> dict[str, Plan]:
    """Cases 0, 1 (as in compare), 2 and 3 with the flight options, and '2-article'."""
    m = problem.model
    flight = problem.flight_ocp
    plans: dict[str, Plan] = {}
    specs = (("0", problem.ocp, Case.NOMINAL), ("1", problem.ocp, Case.OPEN_LOOP),
             ("2", flight, Case.CLOSED_LOOP), ("3", flight, Case.PREDICTED),
             ("2-article", problem.ocp, Case.CLOSED_LOOP))
    # the next plan's NLP builds (in its own thread) while this one solves
    makers = [lambda st=st, case=case: RobustOCP(m, st, case) for _, st, case in specs]
    start = None
    for key, ocp in zip((key for key, _, _ in specs), pipelined(makers)):
        if key != "0" and start is None:      # as in compare: the robust cases' start
            start = start_plan(m, problem.ocp, plans["0"])
        with Ticker(progress, f"plan {key}: IPOPT"):
            plans[key] = ocp.solve(start)
        progress(f"plan {key}: tf = {plans[key].tf:.4f} s, {plans[key].stats.iterations} "
                 f"iterations; build {ocp.build_time_s:.2f} s, IPOPT "
                 f"{plans[key].stats.solve_time_s:.2f} s")
    return plans


def run_stress(problem: Problem, seeds=(0, 1, 2, 3, 4), rate_hz=None, estimator=True,
               plans=None, progress: Callable = stderr, **loop_changes) -> dict:
    """Fly every plan at p_lb and p_ub for each seed; ``loop_changes`` override the
    :class:`LoopSettings` of the problem's flight section (e.g. ``replan=True``)."""
    plans = plans or solve_flown_plans(problem, progress)
    settings = _loop_settings(problem, rate_hz, estimator, **loop_changes)
    m = problem.model
    out = _summary_head(problem, settings, seeds, estimator)
    names = ", ".join(m.parameter_names)
    for key, plan in plans.items():
        t0 = time.perf_counter()
        runs, failures = [], []
        with Ticker(progress, f"case {key}: flying {2 * len(seeds)} runs"):
            for p in (m.p_lb, m.p_ub):
                for seed in seeds:
                    ocp = problem.flight_ocp if key in ("2", "3") else problem.ocp
                    runs.append(run_metrics(plan, problem, fly_loop(
                        plan, m, p, settings, seed=seed, ocp_settings=ocp)))
                    if runs[-1]["failure"]:
                        failures.append(f"{names} = {', '.join(f'{v:g}' for v in p)}, seed "
                                        f"{seed}: {runs[-1]['failure']}")
        worst = {
            "x_dev_max_m": max(r["x_dev_max_m"] for r in runs),
            "x_dev_final_m": max(r["x_dev_final_m"] for r in runs),
            "h_dev_max_m": max(r["h_dev_max_m"] for r in runs),
            "terminal_error": {s: max(abs(r["terminal_error"][s]) for r in runs)
                               for s in runs[0]["terminal_error"]},
            "saturation_s": max(max(r["saturation_s"].values()) for r in runs),
            "estimate_error_pct": max((r["estimate_error_pct"] for r in runs),
                                      default=float("nan")),
            "diverged": any(r["diverged"] for r in runs),
            "control_bound_excess": max(r["control_bound_excess"] for r in runs),
            "control_rate_excess": max(r["control_rate_excess"] for r in runs),
            "tf": plan.tf, "law": plan.control_law, "runs": len(runs),
            "certificate": _certificate_brief(plan.certificate), "failures": failures,
        }
        out["cases"][key] = {**worst, "per_run": runs}
        progress(f"case {key}: {len(runs)} runs flown in {time.perf_counter() - t0:.1f} s, "
                 f"worst x dev {worst['x_dev_max_m']:.3f} m")
    return out


def _loop_settings(problem: Problem, rate_hz, estimator, **loop_changes) -> LoopSettings:
    settings = LoopSettings.from_flight(problem.flight, estimator=estimator, **loop_changes)
    if rate_hz is not None:
        settings = LoopSettings(**{**settings.__dict__, "rate_hz": float(rate_hz)})
    return settings


def run_stress_jsbsim(problem: Problem, seeds=(0, 1, 2, 3, 4), rate_hz=None, estimator=True,
                      plans=None, progress: Callable = stderr, aircraft=None,
                      scales=None, **loop_changes) -> dict:
    """Every plan flown on the JSBSim ``aircraft`` at p0 x each of ``scales`` (default
    0.7, 1.0, 1.3) for each seed; per case and scale the worst over the seeds of
    :func:`robust_traj_ros.jsbsim.flight.deviation_table` (see the module docstring)."""
    import robust_traj_ros.jsbsim  # noqa: F401, PLC0415 (the jsbsim vehicle, only here)
    from robust_traj_ros.core.sim.vehicles import vehicle_options  # noqa: PLC0415
    from robust_traj_ros.jsbsim.flight import (  # noqa: PLC0415 (jsbsim, only here)
        STRESS_SCALES,
        stress_rows,
        worst_rows,
    )

    m = problem.model
    if m.parameter_names != ["CD0"]:
        raise ConfigError(f"uncertain: the JSBSim stress scales CD0 only; the problem's "
                          f"uncertain parameters must be ['CD0'], got {m.parameter_names}")
    aircraft = vehicle_options("jsbsim", {"aircraft": aircraft})["aircraft"]
    scales = tuple(STRESS_SCALES if scales is None else scales)
    plans = plans or solve_flown_plans(problem, progress)
    settings = _loop_settings(problem, rate_hz, estimator, **loop_changes)
    out = _summary_head(problem, settings, seeds, estimator,
                        vehicle={"vehicle": "jsbsim", "aircraft": aircraft}, scales=scales)
    for key, plan in plans.items():
        t0 = time.perf_counter()
        ocp = problem.flight_ocp if key in ("2", "3") else problem.ocp
        rows = stress_rows(plan, problem, settings, seeds=seeds, scales=scales,
                           aircraft=aircraft, ocp_settings=ocp)
        worst = worst_rows(rows)
        out["cases"][key] = {"tf": plan.tf, "law": plan.control_law, "rows": worst}
        progress(f"case {key} on JSBSim {aircraft}: {len(rows)} runs, worst x dev from the "
                 f"plan {max(w['x_dev_plan_m'] for w in worst):.3f} m "
                 f"({time.perf_counter() - t0:.1f} s)")
    return out


def _summary_head(problem: Problem, settings: LoopSettings, seeds, estimator,
                  vehicle: Optional[dict] = None, scales=None) -> dict:
    """What a stress summary (point mass or JSBSim) says of its loop before its cases:
    the problem, the vehicle (JSBSim), the rate, the seeds, the CD0 scales (JSBSim), the
    estimator, the hold compensation, the re-plan, the noise."""
    head = {"problem": problem.name, **(vehicle or {}), "rate_hz": settings.rate_hz,
            "seeds": list(seeds)}
    if scales is not None:
        head["scales"] = list(scales)
    return {**head, "estimator": estimator, "hold_compensation": settings.hold_compensation,
            **_replan_fields(settings), "noise_std": settings.noise_std, "cases": {}}


def _replan_fields(settings: LoopSettings) -> dict:
    """The re-plan of a stress summary: its method (False without one) and margin."""
    return {"replan": settings.replan and settings.replan_method,
            "replan_margin": settings.replan_margin if settings.replan else None}


def _loop_note(summary: dict) -> str:
    """The sampled loop in a stress table's header line."""
    return (f"{summary['rate_hz']:g} Hz sample and hold"
            f"{' (reference mid-hold)' if summary['hold_compensation'] else ''}")


def _noise_note(summary: dict, state_units: Optional[Mapping[str, str]] = None) -> str:
    """The measurement noise in a stress table's header line: ``noise sigma h 0.05 m, V
    0.05 m/s`` (the units of ``state_units``, state name -> unit, where given), ``no
    noise`` without."""
    units = state_units or {}
    noise = summary.get("noise_std") or {}
    if not any(noise.values()):
        return "no noise"
    return "noise sigma " + ", ".join(
        f"{k} {v:g}" + (f" {units[k]}" if units.get(k) else "") for k, v in noise.items())


def _replan_note(summary: dict) -> str:
    """The re-plan in a stress table's header line ('' without one)."""
    if not summary.get("replan"):
        return ""
    margin = summary.get("replan_margin")
    return (f", re-plan ({summary['replan']}" + (f", margin {margin:g}" if margin else "")
            + ") once the estimate converged")


def format_stress_jsbsim(summary: dict, state_units: Optional[Mapping[str, str]] = None
                         ) -> str:
    """The JSBSim stress table: one row per case and CD0 scale; ``state_units``: state name
    -> unit, for the noise (:func:`_noise_note`)."""
    head = (f"{'case':>10} {'CD0':>5} | {'x dev':>6} {'h dev':>6} | {'x nom':>6} {'h nom':>6} | "
            f"{'x pred':>6} {'h pred':>6} | {'x(tf)':>7} {'h(tf)':>7} | {'V(tf)':>6} "
            f"{'gam(tf)':>7} | {'CD0 err%':>8}")
    replan = _replan_note(summary)
    lines = [f"{summary['problem']} on JSBSim {summary['aircraft']}: {_loop_note(summary)}"
             f", {_noise_note(summary, state_units)}, EKF in the loop: "
             f"{'yes' if summary['estimator'] else 'no'}{replan}; "
             f"worst of seeds {summary['seeds']}",
             "x/h dev: max |x - x_plan|, |h - h_plan| over [0, tf]; nom: against the same plan "
             "flown at p0 (same seed); pred: the point mass's max |S (p - p0)|;",
             "x(tf), h(tf): against the plan at tf; V(tf), gam(tf) [deg]: terminal errors; "
             "all in m, m/s",
             head, "-" * len(head)]
    for key, c in summary["cases"].items():
        for w in c["rows"]:
            te = w["terminal_error"]
            est = w["estimate_error_pct"]
            gam = te.get("gamma", float("nan")) * 180 / np.pi
            lines.append(
                f"{key:>10} {'x' + format(w['scale'], 'g'):>5} | {w['x_dev_plan_m']:6.3f} "
                f"{w['h_dev_plan_m']:6.3f} | {w['x_dev_nominal_m']:6.3f} "
                f"{w['h_dev_nominal_m']:6.3f} | {w['x_pred_m']:6.3f} {w['h_pred_m']:6.3f} | "
                f"{w['x_tf_plan_m']:+7.3f} {w['h_tf_plan_m']:+7.3f} | "
                f"{te.get('V', float('nan')):+6.3f} {gam:+7.3f} | "
                f"{'-' if not np.isfinite(est) else f'{est:.2f}':>8}"
                + ("  DIVERGED" if w["diverged"] else "")
                + _failures_note(w["failures"]))
    return "\n".join(lines)


def _failures_note(failures: Sequence[str]) -> str:
    """The failed runs after a table row: ``  (<run>; <run>; ...)``, the first
    :data:`MAX_LISTED_FAILURES` of them and ``... and K more`` ('' without a failure)."""
    if not failures:
        return ""
    shown = list(failures[:MAX_LISTED_FAILURES])
    more = len(failures) - len(shown)
    return f"  ({'; '.join(shown)}{f'; ... and {more} more' if more else ''})"
def _certificate_brief(cert) -> dict | None:
    """The certificate's verdict: ok, tolerance, the relative error per state and the
    worst one."""
    if cert is None:
        return None
    return {k: cert[k] for k in ("ok", "tolerance", "sensitivity_error", "worst")}


def format_stress(summary: dict, parameter_names: Sequence[str],
                  state_units: Optional[Mapping[str, str]] = None) -> str:
    """The stress table (one row per plan); ``parameter_names``: the model's uncertain
    parameters (``Model.parameter_names``; the estimate error is that of the one the EKF
    estimates, CD0); ``state_units``: state name -> unit, for the noise
    (:func:`_noise_note`)."""
    names = ", ".join(parameter_names)
    estimated = parameter_names[error_parameter(parameter_names)]
    replan = _replan_note(summary)
    head = (f"{'case':>10} {'law':>10} {'x dev':>7} {'x final':>8} {'h dev':>7} {'h(tf)':>7} "
            f"{'V(tf)':>7} {'sat [s]':>7} {estimated + ' err%':>8} {'diverged':>8} "
            f"{'certificate':>11}")
    lines = [f"{summary['problem']}: {_loop_note(summary)}, saturation + "
             f"rate limits, {_noise_note(summary, state_units)}, EKF in the loop: "
             f"{'yes' if summary['estimator'] else 'no'}{replan}"
             f"; worst of {names} = p_lb, p_ub x seeds {summary['seeds']}",
             "x dev, h dev: max |x - x_plan|, |h - h_plan| over [0, tf]; x final: |x - x_plan| "
             "at tf; h(tf), V(tf): |error| against the final targets; all in m, m/s; sat: "
             "the time one control's command spent outside its bounds;",
             f"{estimated} err%: the error of the {estimated} the law uses at tf, in % of the "
             f"true value; diverged: a run more than {DIVERGED_X_M:g} m off the plan or whose "
             "simulation failed",
             head, "-" * len(head)]
    for key, c in summary["cases"].items():
        te = c["terminal_error"]
        est = c["estimate_error_pct"]
        lines.append(f"{key:>10} {c['law']:>10} {c['x_dev_max_m']:7.3f} {c['x_dev_final_m']:8.3f} "
                     f"{c['h_dev_max_m']:7.3f} {te.get('h', float('nan')):7.3f} "
                     f"{te.get('V', float('nan')):7.3f} {c['saturation_s']:7.2f} "
                     f"{'-' if not np.isfinite(est) else f'{est:.2f}':>8} "
                     f"{'yes' if c['diverged'] else 'no':>8} "
                     f"{certificate.summary(c.get('certificate')):>11}"
                     + _failures_note(c.get("failures")))
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.stress ...`` (= ``robust-traj stress``)."""
    return standalone(register, "stress", argv)


if __name__ == "__main__":
    raise SystemExit(main())
