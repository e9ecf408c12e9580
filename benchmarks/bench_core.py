#!/usr/bin/env python3
"""Core benchmark: median solve time and IPOPT iterations per case and N, and the
time of one validation simulation. Prints a table of medians; --json writes it too.

    .venv/bin/python benchmarks/bench_core.py [--repeats 3] [--nodes 50 100 200] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

from robust_traj_ros.core.ocp.robust_ocp import Case, RobustOCP, start_plan
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.core.sim.simulate import simulate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    problem = load_problem(args.config)
    rows = []
    for N in args.nodes:
        settings = problem.ocp.with_(nodes=N)
        base = start_plan(problem.model, settings)    # the robust cases' start
        for case in Case:
            times, iters, build = [], [], []
            for _ in range(args.repeats):
                ocp = RobustOCP(problem.model, settings, case)
                build.append(ocp.build_time_s)      # (built in a thread of its own)
                plan = ocp.solve(None if case == Case.NOMINAL else base)
                times.append(plan.stats.solve_time_s)
                iters.append(plan.stats.iterations)
            solve, it = statistics.median(times), statistics.median(iters)
            rows.append({"N": N, "case": int(case), "solve_s": solve, "iterations": int(it),
                         "per_iter_ms": 1e3 * solve / max(1, it),
                         "build_s": statistics.median(build), "tf": plan.tf})
            print(f"N={N} case {int(case)} done", file=sys.stderr)
    plan3 = RobustOCP(problem.model, problem.ocp, Case.PREDICTED).solve()
    sim_times = []
    for _ in range(max(3, args.repeats)):
        t0 = time.perf_counter()
        simulate(plan3, problem.model, problem.model.p_ub[None], dt=problem.validation.sim_dt)
        sim_times.append(time.perf_counter() - t0)
    sim_med = statistics.median(sim_times)
    print(f"machine: {platform.processor() or platform.machine()}, "
          f"{platform.python_version()}, repeats {args.repeats} (cases 1-3 warm-started "
          f"from case 0; solve time excludes build)")
    print(f"{'N':>5} {'case':>4} {'solve [s]':>10} {'iter':>5} {'ms/iter':>8} "
          f"{'build [s]':>9} {'tf [s]':>8}")
    for r in rows:
        print(f"{r['N']:>5} {r['case']:>4} {r['solve_s']:10.3f} {r['iterations']:>5} "
              f"{r['per_iter_ms']:8.2f} {r['build_s']:9.3f} {r['tf']:8.4f}")
    print(f"one validation simulation (case 3, RK4 dt = {problem.validation.sim_dt} s): "
          f"{sim_med * 1e3:.1f} ms median")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"solves": rows, "simulation_s": sim_med, "repeats": args.repeats,
                       "machine": platform.platform()}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
