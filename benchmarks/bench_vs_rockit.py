#!/usr/bin/env python3
"""Ours against rockit in one run: construction + first solve and re-solve, per N.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_vs_rockit.py \
        [--nodes 50 100 200] [--repeats 3] [--json benchmarks/results/vs_rockit.json]

Needs rockit (``pip install -e '.[bench]'``). For each N and each of cases 0 and 1 of the
shipped config, in this process:

* ours with each transcription (trapezoidal, Hermite-Simpson); rockit with
  ``MultipleShooting`` (one Heun step per interval) and ``expand=True`` (its NLP as SX,
  the stronger peer; benchmarks/bench_rockit.py has the formulation: controls as states
  driven by their bounded rates, the same scales and IPOPT options, per-case ones included);
* "construction + first solve": from an empty build cache, everything from the problem
  to the plan. Case 0 from the default guess; case 1 from case 0's plan, and for ours
  case 0's construction and solve are counted in (rockit gets the same case-0 plan as its
  guess, uncounted; with the config's ``start.`` options the robust cases' start, the
  case-0 plan solved with them, is that guess and counted in too). Ours case 1 solves
  from the one start rockit gets (``starts``
  left out: the shipped config tries three, see docs/performance.md);
* "re-solve": the built problem solved again from the same guess (median of
  ``--repeats``), the solver call alone; with its iterations and ms per iteration.

Prints a table of medians per N and the growth of the re-solve time from the smallest to
the largest N; writes every row as JSON. Times are wall times; each row carries the CPU
time of this process and the 1-minute load average.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_control import load  # noqa: E402
from run_all import machine, timed  # noqa: E402

from robust_traj_ros.core.ocp.robust_ocp import (  # noqa: E402
    Case,
    HermiteSimpson,
    RobustOCP,
    Trapezoidal,
    clear_build_cache,
    start_settings,
)
from robust_traj_ros.core.problem import load_problem  # noqa: E402


def ours(problem, N: int, transcription, repeats: int) -> tuple[list[dict], object, object]:
    """Cases 0 and 1 of ours: construction + first solve from an empty cache, re-solves.
    Returns the rows, case 1's start and the case-1 OCP (rockit's case-1 guess)."""
    m = problem.model
    st = problem.ocp.with_(nodes=N, starts={})
    rows = []
    clear_build_cache()

    def first0():
        o = RobustOCP(m, st, Case.NOMINAL, transcription=transcription)
        return o, o.solve()
    (o0, p0), w0, c0 = timed(first0)

    def first1():
        # the robust cases' start: case 0's plan, or with the config's start. options
        # (start_settings) case 0 solved with them, as compare does
        first = p0 if start_settings(st) is st else RobustOCP(
            m, start_settings(st), Case.NOMINAL, transcription=transcription).solve()
        o = RobustOCP(m, st, Case.OPEN_LOOP, transcription=transcription)
        return o, o.solve(first), first
    (o1, p1, s1), w1, c1 = timed(first1)
    for case, ocp, plan, w, c, guess in ((0, o0, p0, w0, c0, None),
                                         (1, o1, p1, w0 + w1, c0 + c1, s1)):
        again = [timed(lambda: ocp.solve(guess)) for _ in range(repeats)]
        last = again[-1][0]
        solve = statistics.median(a[0].stats.solve_time_s for a in again)
        rows.append({"who": f"ours {transcription.name}", "N": N, "case": case,
                     "first_s": w, "first_cpu_s": c, "resolve_s": solve,
                     "resolve_cpu_s": statistics.median(a[2] for a in again),
                     "iterations": last.stats.iterations, "tf": last.tf,
                     "cost": last.cost["total"], "first_tf": plan.tf, "load": load()})
    return rows, s1, o1


def rockit_rows(problem, N: int, plan0, o1, repeats: int) -> list[dict]:
    import bench_rockit  # noqa: PLC0415 (needs rockit)
    rows = []
    g0 = RobustOCP(problem.model, problem.ocp.with_(nodes=N), Case.NOMINAL).default_guess()
    g1 = o1.complete_guess(o1.guess_from_plan(plan0))
    for case, g in ((0, g0), (1, g1)):
        ocp = bench_rockit.build_rockit(problem, N, case, g, "heun", expand=True)
        sol, w, c = timed(ocp.solve)
        again = [timed(ocp.solve) for _ in range(repeats)]
        sol = again[-1][0]
        rows.append({"who": "rockit", "N": N, "case": case, "first_s": w, "first_cpu_s": c,
                     "resolve_s": statistics.median(a[1] for a in again),
                     "resolve_cpu_s": statistics.median(a[2] for a in again),
                     "iterations": int(sol.stats["iter_count"]),
                     "tf": float(sol.value(ocp.T)), "cost": float(sol.value(ocp.objective)),
                     "status": sol.stats["return_status"], "load": load()})
    return rows


def table(rows: list[dict]) -> str:
    """Per N and case: first and re-solve of each, and rockit / ours."""
    out = ["| N | case | | ours trapezoidal | ours Hermite-Simpson | rockit | rockit / ours "
           "(trapezoidal) |", "|---|---|---|---|---|---|---|"]
    key = {(r["who"], r["N"], r["case"]): r for r in rows}
    for N in sorted({r["N"] for r in rows}):
        for case in (0, 1):
            tr = key.get(("ours trapezoidal", N, case))
            hs = key.get(("ours hermite-simpson", N, case))
            rk = key.get(("rockit", N, case))
            cells = (tr, hs, rk)
            for what, field in (("construction + first solve", "first_s"),
                                ("re-solve", "resolve_s")):
                vals = []
                for r in cells:
                    if r is None:
                        vals.append("-")
                        continue
                    v = f"{r[field]:.3f} s"
                    if field == "resolve_s":
                        v += (f" ({r['iterations']} it, "
                              f"{1e3 * r[field] / max(r['iterations'], 1):.1f} ms/it)")
                    if field == "first_s":
                        v += f" (tf {r['first_tf' if 'first_tf' in r else 'tf']:.4f})"
                    vals.append(v)
                ratio = (f"{rk[field] / tr[field]:.1f}x" if rk and tr else "-")
                out.append(f"| {N} | {case} | {what} | " + " | ".join(vals) + f" | {ratio} |")
    return "\n".join(out)


def growth(rows: list[dict]) -> str:
    """Exponent a of re-solve time per iteration ~ N^a between the smallest and largest N."""
    lines = []
    for who in sorted({r["who"] for r in rows}):
        for case in (0, 1):
            rs = sorted((r for r in rows if r["who"] == who and r["case"] == case),
                        key=lambda r: r["N"])
            if len(rs) < 2:
                continue
            a, b = rs[0], rs[-1]
            pa = a["resolve_s"] / max(a["iterations"], 1)
            pb = b["resolve_s"] / max(b["iterations"], 1)
            k = math.log(pb / pa) / math.log(b["N"] / a["N"])
            lines.append(f"{who}, case {case}: time per iteration ~ N^{k:.2f} "
                         f"(N = {a['N']} -> {b['N']})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-rockit", action="store_true", help="ours only")
    ap.add_argument("--json", default=str(HERE / "results" / "vs_rockit.json"))
    args = ap.parse_args(argv)
    if not args.no_rockit:
        import bench_rockit  # noqa: PLC0415
        missing = bench_rockit.rockit_missing()
        if missing:
            ap.error(f"{missing}; --no-rockit measures ours only")
    problem = load_problem(args.config)
    rows = []
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    for N in args.nodes:
        tr_rows, p0, o1 = ours(problem, N, Trapezoidal(), args.repeats)
        hs_rows, _, _ = ours(problem, N, HermiteSimpson(), args.repeats)
        rows += tr_rows + hs_rows
        if not args.no_rockit:
            rows += rockit_rows(problem, N, p0, o1, args.repeats)
        print(f"N = {N} done (load {load()})", file=sys.stderr, flush=True)
    print(table(rows))
    print()
    print(growth(rows))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"started": started, "machine": machine(),
                                           "command": " ".join(sys.argv), "rows": rows},
                                          indent=2))
    print(f"\nJSON: {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
