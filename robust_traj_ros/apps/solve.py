"""``robust-traj solve``: solve one case of the robust OCP and optionally save the plan.

Prints one line (or, with ``--json``, one JSON object: ``case``, ``formulation``, ``tf``,
``cost``, ``status``, ``iterations``, ``build_time_s`` (building the NLP and its IPOPT
instance, in a thread of its own while the case-0 start solves), ``solve_time_s``
(IPOPT), ``nodes``, ``method``, ``start``, ``starts``, ``certificate``, ``out``); progress
on stderr. ``--out`` writes the plan (``.npz``,
:meth:`~robust_traj_ros.core.ocp.plan.Plan.save`, atomically: complete or absent) with the
problem file it was solved from, as solved: its stored config (``Plan.config``) is that
problem file with the effective ``ocp.nodes`` and, with ``--method``, ``ocp.method`` (and
no ``ocp.method_by_case``), plus a ``solve`` entry (case, formulation, N, transcription,
the command-line overrides), so it describes the plan and not only the file.
``robust-traj fly --plan`` and the planner node's ``plan_file`` fly it without solving.
``--flight`` solves the flight formulation (the problem's ``ocp`` with its ``flight``
options: the plans that ``fly`` and the planner solve); without it the article's (``ocp``
alone, as ``compare``). A failed certificate
(:mod:`~robust_traj_ros.core.ocp.certificate`) is a warning on stderr that says what it
means.
"""

from __future__ import annotations

import argparse
import copy

from robust_traj_ros.apps.common import (
    CASE_HELP,
    Ticker,
    add_problem_options,
    check_output_file,
    exit_codes,
    print_json,
    print_output,
    problem_from_args,
    standalone,
    stderr,
)
from robust_traj_ros.core.ocp import certificate
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``solve`` to the ``robust-traj`` subcommands."""
    p = subparsers.add_parser("solve", epilog=exit_codes(),
                              description="Solve one case of the robust OCP with IPOPT; print "
                              "tf, the cost and the solver's statistics, and write the plan "
                              "with --out (fly it with 'robust-traj fly --plan FILE').")
    p.add_argument("--case", type=int, choices=(0, 1, 2, 3), required=True,
                   help=CASE_HELP)
    p.add_argument("--flight", action="store_true",
                   help="the flight formulation (ocp + the flight options of the problem "
                        "file: the plans fly and the planner node solve) instead of the "
                        "article's")
    p.add_argument("--out", default=None, metavar="PLAN.npz",
                   help="write the plan (.npz, with the problem file it was solved from)")
    add_problem_options(p)
    p.set_defaults(func=run)
    return p


def stored_config(problem, settings, args, formulation: str) -> dict:
    """The ``config`` a plan of ``solve`` stores: the problem file with the settings the
    plan was solved with (``ocp.nodes``; with ``--method``, ``ocp.method`` and no
    ``ocp.method_by_case``), so that it describes the plan, and a ``solve`` entry: the
    case, the formulation (``article`` or ``flight``), N, the transcription of the case and
    the command-line overrides (``--nodes``, ``--method``; null when not given)."""
    config = copy.deepcopy(problem.raw)
    ocp = dict(config.get("ocp") or {})
    ocp["nodes"] = settings.nodes
    if args.method is not None:
        ocp["method"] = args.method
        ocp.pop("method_by_case", None)
    config["ocp"] = ocp
    config["solve"] = {"case": args.case, "formulation": formulation, "nodes": settings.nodes,
                       "method": settings.method_of(args.case),
                       "overrides": {"nodes": args.nodes, "method": args.method}}
    return config


def run(args) -> int:
    """``robust-traj solve``: 0 on success (2 configuration error, 3 solver failure)."""
    if args.out:
        check_output_file("--out", args.out)      # before the solve, not after it
    problem = problem_from_args(args)
    settings = problem.flight_ocp if args.flight else problem.ocp
    formulation = "flight" if args.flight else "article"
    say = stderr
    say(f"solve: case {args.case}, {formulation} formulation, N = {settings.nodes}, "
        f"{settings.method_of(args.case)}")
    # the NLP is built in its own thread; cases 1-3 start from a case-0 solve
    # (RobustOCP.solve's initial-guess strategy), which runs meanwhile
    ocp = RobustOCP(problem.model, settings, args.case)
    start = "" if args.case == 0 else " (after the case-0 solve it starts from)"
    with Ticker(say, f"case {args.case}: IPOPT{start}"):
        plan = ocp.solve()
    build = ocp.build_time_s
    plan.config = {**plan.config, **stored_config(problem, settings, args, formulation)}
    if args.out:
        plan.save(args.out)
        say(f"plan written to {args.out}")
    summary = {"case": plan.case, "formulation": formulation, "tf": plan.tf,
               "cost": plan.cost, "status": plan.stats.status,
               "iterations": plan.stats.iterations, "build_time_s": build,
               "solve_time_s": plan.stats.solve_time_s, "nodes": plan.N,
               "method": plan.method, "start": plan.stats.start or "guess",
               "starts": plan.stats.starts, "certificate": plan.certificate, "out": args.out}
    msg = certificate.warning(plan.certificate, f"case {plan.case}")
    if msg:
        say(f"robust-traj: warning: {msg}")
    if args.json:
        print_json(summary)
    else:
        print_output(f"case {plan.case} ({formulation}): tf = {plan.tf:.4f} s, cost = "
                     f"{plan.cost['total']:.6g} (mayer {plan.cost['mayer']:.6g}, sensitivity "
                     f"{plan.cost['sensitivity']:.4g}), {plan.stats.status}, "
                     f"{plan.stats.iterations} iterations; build {build:.2f} s, IPOPT "
                     f"{plan.stats.solve_time_s:.3f} s; certificate "
                     f"{certificate.summary(plan.certificate)}")
    return 0


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.solve ...`` (= ``robust-traj solve``)."""
    return standalone(register, "solve", argv)


if __name__ == "__main__":
    raise SystemExit(main())
