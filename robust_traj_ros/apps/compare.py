"""``robust-traj compare``: solve the four cases, validate them, tabulate, plot.

The summary dictionary (also the ``--json`` output) has, per case under
``cases."<n>"``: ``tf``, ``sensitivity_cost``, ``status``, ``iterations``, the wall
times ``build_time_s`` (building the NLP and its IPOPT instance, or taking them from the
build cache), ``solve_time_s`` (IPOPT) and ``validation_time_s`` (the nonlinear
simulations of the validation), ``method`` (the case's transcription), ``start`` (the
winning start of the solve, ``starts`` every start tried, see ``ocp.starts``),
``certificate`` (the plan's, :mod:`~robust_traj_ros.core.ocp.certificate`: ``ok``,
``tolerance``, ``sensitivity_error`` state -> relative error, ...) and ``worst_case``
(the largest over the runs at every corner of P): ``x_dev_max_m``, ``h_dev_max_m``,
``V_dev_max_mps``, ``x_dev_final_m``; plus ``update_violations`` (the commanded
controls' largest excess over their bounds and rate limits at the corners), Monte Carlo
and imperfect-estimate figures and saturation times. A failed certificate is also a
warning on stderr.

Figures (``--out-dir``, default ``out/compare``): ``deviation.png`` (|x - x_nom| and
|h - h_nom| over time of every case at p_lb and p_ub, log scale: the method's result at a
glance), ``case<n>_states_controls.png``, ``case<n>_gains.png`` (cases 2, 3) and
``sensitivities.png`` (the plans' S at the nodes; a case whose certificate failed is named
so in the legend: its S is the transcription's, not that of the system that flies it).
The ``--out-dir`` is locked from before the solves to the end
(:class:`~robust_traj_ros.apps.common.OutDir`: another run into it is refused, exit status
2, naming its lock file); the figures are drawn into a temporary directory inside it and
moved into place together, so the directory holds the figures of one whole compare, this
one's or the earlier ones (also when a figure cannot be written, exit status 6, or the run
is interrupted, 130 / 143), and no lock file or temporary directory after the run.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from robust_traj_ros.apps.common import (
    EXIT_CONFIG,
    EXIT_OUTPUT,
    OutDir,
    Ticker,
    add_problem_options,
    check_output_dir,
    exit_codes,
    print_json,
    print_output,
    problem_from_args,
    standalone,
    stderr,
)
from robust_traj_ros.core import atomic
from robust_traj_ros.core.evaluation.validation import CaseValidation, validate_plan
from robust_traj_ros.core.ocp import certificate
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.guess import discrete_sensitivity
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, pipelined, start_plan
from robust_traj_ros.core.problem import Problem
from robust_traj_ros.core.sim.simulate import SimResult, simulate

#: what each case is, in the figures
CASE_NAMES = {0: "nominal min-time", 1: "open-loop sensitivity penalty",
              2: "closed loop, feedback (8)", 3: "closed loop, predicted feedback (13)"}


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``compare`` to the ``robust-traj`` subcommands."""
    p = subparsers.add_parser("compare", epilog=exit_codes(),
                              description="Solve cases 0-3 of the robust OCP, fly each plan "
                              "with its own law through an independent nonlinear simulation "
                              "at every corner of P, at random parameters and (case 3) with an "
                              "imperfect estimate; print the table and write the figures.")
    p.add_argument("--out-dir", default="out/compare", metavar="DIR",
                   help="where to write the PNG figures, locked while compare runs; they "
                        "replace the ones there together, at the end (default out/compare; "
                        "'' for none)")
    add_problem_options(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """``robust-traj compare``: 0 on success (2 configuration error or an --out-dir in use by
    another run, 3 solver failure, 6 figures not written: the table is printed)."""
    if args.out_dir:
        check_output_dir("--out-dir", args.out_dir)     # before the solves, not after them
    problem = problem_from_args(args)
    from robust_traj_ros.ros.isolation import DirectoryInUseError  # noqa: PLC0415 (with OutDir)

    try:
        summary = run_compare(problem, Path(args.out_dir) if args.out_dir else None)
    except DirectoryInUseError as e:
        print(f"robust-traj compare: {e}", file=sys.stderr)
        return EXIT_CONFIG
    for c, s in summary["cases"].items():
        msg = certificate.warning(s.get("certificate"), f"case {c}")
        if msg:
            stderr(f"robust-traj: warning: {msg}")
    if args.json:
        print_json(summary)
    else:
        text = format_table(summary, problem.model.parameter_names)
        if summary.get("figures"):
            text += f"\nfigures in {args.out_dir}: " + ", ".join(Path(p).name
                                                              for p in summary["figures"])
        if summary.get("figures_error"):
            text += f"\nfigures not written: {summary['figures_error']}"
        print_output(text)
    return EXIT_OUTPUT if summary.get("figures_error") else 0


def solve_all(problem: Problem, progress: Callable[[str], None] = stderr,
              build_times: Optional[dict] = None) -> dict[int, Plan]:
    """Case 0 first; its plan warm-starts cases 1-3 (the initial-guess strategy; case 0
    solved with the ``start.`` solver options where the config has them,
    :func:`~robust_traj_ros.core.ocp.robust_ocp.start_plan`).
    ``build_times``: filled with each case's wall time to build its NLP [s] (each builds
    in a thread of its own while the case before it solves)."""
    plans, first = {}, None
    # the next case's NLP builds (in its own thread) while this one solves
    makers = [lambda case=case: RobustOCP(problem.model, problem.ocp, case) for case in Case]
    for c, ocp in zip((int(case) for case in Case), pipelined(makers)):
        if c > 0 and first is None:
            with Ticker(progress, "start of cases 1-3: IPOPT"):
                first = start_plan(problem.model, problem.ocp, plans[0])
        with Ticker(progress, f"case {c}: IPOPT"):
            plan = plans[c] = ocp.solve(first)
        build = ocp.build_time_s
        if build_times is not None:
            build_times[c] = build
        start = f", start {plan.stats.start}" if plan.stats.start else ""
        progress(f"case {c}: tf = {plan.tf:.4f} s, {plan.stats.iterations} iterations"
                 f"{start}, certificate {certificate.summary(plan.certificate)}; build "
                 f"{build:.2f} s, IPOPT {plan.stats.solve_time_s:.2f} s")
    return plans


def case_summary(plan: Plan, val: CaseValidation) -> dict:
    def worst(state, final=False):
        return val.worst(state, "worst", final)

    mc = val.by_label("mc/")
    summary = {
        "tf": plan.tf,
        "sensitivity_cost": plan.cost["sensitivity"],
        "cost": plan.cost,
        "status": plan.stats.status,
        "iterations": plan.stats.iterations,
        "solve_time_s": plan.stats.solve_time_s,
        "control_law": plan.control_law,
        "method": plan.method,
        "start": plan.stats.start or "guess",
        "starts": plan.stats.starts,
        "certificate": plan.certificate,
        "update_violations": val.update_violations(),
        "worst_case": {
            "x_dev_max_m": worst("x"), "h_dev_max_m": worst("h"),
            "V_dev_max_mps": worst("V"), "x_dev_final_m": worst("x", True),
            "x_dev_predicted_m": max(r.predicted_dev_max["x"] for r in val.by_label("worst")),
            "saturation_s": {c: max(r.saturation_s[c] for r in val.by_label("worst"))
                             for c in val.runs[0].saturation_s},
        },
        "nominal": {"x_dev_max_m": val.worst("x", "nominal"),
                    "h_dev_max_m": val.worst("h", "nominal")},
    }
    if mc:
        xs = np.array([r.dev_max["x"] for r in mc])
        summary["monte_carlo"] = {"samples": len(mc), "x_dev_max_m": float(xs.max()),
                                  "x_dev_p95_m": float(np.percentile(xs, 95)),
                                  "x_dev_mean_m": float(xs.mean())}
    est = val.by_label("estimate/")
    if est:
        summary["imperfect_estimate"] = {
            "x_dev_max_m": max(r.dev_max["x"] for r in est),
            "h_dev_max_m": max(r.dev_max["h"] for r in est),
            "x_dev_final_m": max(abs(r.dev_final["x"]) for r in est)}
    return summary


def run_compare(problem: Problem, out_dir: Optional[Path] = None,
                progress: Callable[[str], None] = stderr,
                plans: Optional[dict[int, Plan]] = None) -> dict:
    """Solve cases 0-3 (or take ``plans``, those of :func:`solve_all`), validate each
    (spec section 6) and write the figures into ``out_dir``, locked from the start
    (:class:`~robust_traj_ros.apps.common.OutDir`:
    :class:`~robust_traj_ros.ros.isolation.DirectoryInUseError` before any solve if another
    run holds it); they replace the ones there together, at the end."""
    with OutDir(out_dir) if out_dir is not None else contextlib.nullcontext() as out:
        return _run_compare(problem, out, progress, plans)


def _run_compare(problem: Problem, out: Optional[OutDir], progress: Callable[[str], None],
                 plans: Optional[dict[int, Plan]]) -> dict:
    build = {}
    plans = plans or solve_all(problem, progress, build)
    summary = {"config": problem.source, "problem": problem.name, "nodes": problem.ocp.nodes,
               "method": problem.ocp.method,
               "estimate_error": problem.validation.estimate_error,
               "estimate_error_of": problem.validation.estimate_error_of, "cases": {}}
    v = problem.validation
    for c, plan in plans.items():
        corners = "p_lb, p_ub" if problem.model.np == 1 else \
            f"the {2 ** problem.model.np} corners of P"
        progress(f"case {c}: validating (nonlinear RK4 at {v.sim_dt * 1e3:g} ms: {corners}, "
                 f"p0, {v.monte_carlo_samples} random parameters"
                 + (", the imperfect estimate)" if c == 3 else ")"))
        with Ticker(progress, f"case {c}: validating") as tick:
            val = validate_plan(plan, problem.model, v)
        s = case_summary(plan, val)
        s["build_time_s"] = build.get(c, float("nan"))
        s["validation_time_s"] = tick.elapsed
        summary["cases"][str(c)] = s
        progress(f"case {c}: validated in {tick.elapsed:.1f} s, worst x dev "
                 f"{s['worst_case']['x_dev_max_m']:.3f} m")
    if out is not None:
        progress(f"figures to {out.path} ...")
        try:
            with Ticker(progress, "drawing the figures"):
                paths = out.commit(write_figures(problem, plans, out.staging))
            summary["figures"] = [str(p) for p in paths]
        except OSError as e:          # the table is not lost with them
            where = f" {out.final(e.filename)}" if e.filename else ""
            summary["figures_error"] = f"cannot write{where}: {e.strerror or e}"
            if not atomic.discarded():    # an interrupted run has said its last line
                progress(f"figures not written: {summary['figures_error']} (the figures in "
                         f"{out.path} are unchanged)")
    return summary


def worst_case_runs(problem: Problem, plans: dict[int, Plan]) -> dict[int, dict[str, SimResult]]:
    """Each case's plan flown by the nonlinear model with its own law at p_lb and at p_ub
    (the worst-case runs of the validation, spec section 6), keyed ``"p_lb"``, ``"p_ub"``."""
    m = problem.model
    return {c: {lab: simulate(plan, m, p[None], dt=problem.validation.sim_dt)
                for lab, p in (("p_lb", m.p_lb), ("p_ub", m.p_ub))}
            for c, plan in plans.items()}


def deviations(plans: dict[int, Plan], runs: dict[int, dict[str, SimResult]]
               ) -> dict[int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """|x(t) - x_nom(t)| of every state for each run of :func:`worst_case_runs`:
    ``{case: {"p_lb": (t, |dev| (T, nx)), "p_ub": ...}}``."""
    return {c: {lab: (sim.t, np.abs(sim.x[0] - plans[c].state(sim.t)))
                for lab, sim in runs[c].items()} for c in runs}


def write_figures(problem: Problem, plans: dict[int, Plan], out_dir: Path,
                  workers: Optional[int] = None) -> list[Path]:
    """The PNG figures of the module docstring, in ``out_dir``; returns their paths.
    ``workers``: processes drawing at once (:func:`robust_traj_ros.apps.plots.render`)."""
    from robust_traj_ros.apps import plots  # noqa: PLC0415 (matplotlib, only for figures)

    atomic.make_dirs(out_dir)             # (not after an interrupt)
    m = problem.model
    runs = worst_case_runs(problem, plans)
    bounds = {"p_lb": m.p_lb, "p_ub": m.p_ub}
    devs = deviations(plans, runs)
    labels = {c: f"case {c}: {CASE_NAMES[c]}" for c in plans}
    path = out_dir / "deviation.png"
    jobs = [plots.FigureJob(path, lambda p=path: plots.plot_deviation(devs, m, bounds, labels,
                                                                      p), 4)]
    sens = {}
    for c, plan in plans.items():
        sims = {f"{m.parameter_names[0]} = {bounds[lab][0]:g} ({lab})": sim
                for lab, sim in runs[c].items()}
        path = out_dir / f"case{c}_states_controls.png"
        title = f"Case {c}: {CASE_NAMES[c]} (tf = {plan.tf:.3f} s)"
        jobs.append(plots.FigureJob(path, lambda p=path, plan=plan, sims=sims, title=title:
                                    plots.plot_case(plan, m, sims, p, title), m.nx + m.nu))
        if plan.K is not None:
            path = out_dir / f"case{c}_gains.png"
            jobs.append(plots.FigureJob(path, lambda p=path, plan=plan, c=c: plots.plot_gains(
                plan, m, p, f"Case {c}: optimized gains K(t)",
                (problem.ocp.gain_lower, problem.ocp.gain_upper)), m.nu * 2))
        S = plan.S if plan.S is not None else discrete_sensitivity(m, plan.t, plan.x, plan.u)
        label = f"case {c}" + (" (open loop, not optimized)" if plan.S is None else "")
        if plan.certificate and not plan.certificate["ok"]:     # S is the nodes' only
            label += (f" (certificate {certificate.summary(plan.certificate)}: the "
                      "transcription's S, not the flown system's)")
        sens[label] = (plan.t, S)
    path = out_dir / "sensitivities.png"
    jobs.append(plots.FigureJob(path, lambda p=path: plots.plot_sensitivities(sens, m, p),
                                m.nx))
    return plots.render(jobs, workers)


def format_table(summary: dict, parameter_names: Sequence[str]) -> str:
    """The compare table (one row per case); ``parameter_names``: the model's uncertain
    parameters (``Model.parameter_names``)."""
    head = (f"{'case':>4} {'law':>10} {'tf [s]':>8} {'sens.cost':>10} {'x dev':>8} "
            f"{'h dev':>7} {'V dev':>7} {'x final':>8} {'x pred':>7} {'MC p95 x':>9} "
            f"{'sat [s]':>7} {'certificate':>11} {'build [s]':>9} {'IPOPT [s]':>9} "
            f"{'iter':>5} {'valid. [s]':>10}")
    other = "".join(f", case {c} {s['method']}" for c, s in summary["cases"].items()
                    if s.get("method", summary["method"]) != summary["method"])
    where = "p_lb and p_ub" if len(parameter_names) == 1 else "every corner of P"
    lines = [f"problem {summary['problem']} (N = {summary['nodes']}, {summary['method']}"
             f"{other}); "
             f"deviations: worst of {', '.join(parameter_names)} at {where}, nonlinear "
             "simulation vs the plan, in m and m/s; wall times: build (NLP and IPOPT "
             "instance), IPOPT, validation", head, "-" * len(head)]
    for c, s in summary["cases"].items():
        w = s["worst_case"]
        mc = s.get("monte_carlo", {}).get("x_dev_p95_m", float("nan"))
        sat = max(w["saturation_s"].values())
        lines.append(
            f"{c:>4} {s['control_law']:>10} {s['tf']:8.4f} {s['sensitivity_cost']:10.3e} "
            f"{w['x_dev_max_m']:8.3f} {w['h_dev_max_m']:7.3f} {w['V_dev_max_mps']:7.3f} "
            f"{w['x_dev_final_m']:8.3f} {w['x_dev_predicted_m']:7.3f} {mc:9.3f} {sat:7.2f} "
            f"{certificate.summary(s.get('certificate')):>11} "
            f"{s.get('build_time_s', float('nan')):9.2f} {s['solve_time_s']:9.3f} "
            f"{s['iterations']:5d} {s.get('validation_time_s', float('nan')):10.1f}")
    c3 = summary["cases"].get("3", {}).get("imperfect_estimate")
    if c3:
        of = {"nominal": "the nominal", "deviation": "the parameter's change"}[
            summary.get("estimate_error_of", "nominal")]
        lines.append(f"case 3 with an estimate off by {100 * summary['estimate_error']:g} % of "
                     f"{of}: x dev {c3['x_dev_max_m']:.3f} m, "
                     f"h dev {c3['h_dev_max_m']:.3f} m, "
                     f"final x {c3['x_dev_final_m']:.3f} m")
    for c, s in summary["cases"].items():
        lines += _case_notes(c, s)
    return "\n".join(lines)


def _case_notes(c: str, s: dict) -> list[str]:
    """The lines under the table for one case: the starts of a multi-start solve, the
    continuous-time numbers of a failed certificate, violated updated controls."""
    out = []
    if s.get("starts"):
        tried = ", ".join(f"{n} (tf {v['tf']:.4f} s, cost {v['cost']:.4f})" if "tf" in v
                          else f"{n} ({v['status']})" for n, v in s["starts"].items())
        out.append(f"case {c}: starts {tried}: kept {s['start']}")
    cert = s.get("certificate")
    if cert and not cert["ok"]:
        w = cert["worst"]
        st, p = w["state"], w["parameter"]
        out.append(f"case {c}: certificate FAILED: max |dx_{st}/d{p}| "
                   f"{cert['S_max_nodes'][st][p]:.4g} at the nodes, "
                   f"{cert['S_max_true'][st][p]:.4g} in continuous time (relative error "
                   f"{w['error']:.3f} > {cert['tolerance']:g}); sensitivity cost "
                   f"{cert['sensitivity_cost']:.4g} (plan) vs "
                   f"{cert['sensitivity_cost_true']:.4g} (continuous time)")
    viol = s.get("update_violations")
    if viol and viol["violated"] and s.get("control_law") == "predicted":
        out.append(f"case {c}: updated controls leave their limits at the corners of P: "
                   f"bounds by {viol['bounds']:.3g}, rates by {viol['rate']:.3g}/s")
    return out


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.compare ...`` (= ``robust-traj compare``)."""
    return standalone(register, "compare", argv)


if __name__ == "__main__":
    raise SystemExit(main())
