#!/usr/bin/env python3
"""Campaign throughput: runs per second on 1 and 2 local Dask workers, and the per-run
cost split into OCP solve (amortized over the runs of the plan) and closed-loop
simulation. Each worker count runs the same campaign from scratch (plans solved again)
into a temporary directory; the cluster start is reported apart.

    .venv/bin/python benchmarks/bench_campaign.py [--workers 1 2] [--draws 40] [--nodes 100]
        [--cases 0 3] [--batch-size 10] [--simulator flown|ideal] [--json FILE]

Writes benchmarks/results/campaign.json by default.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def spec_dict(args) -> dict:
    loop = {"simulator": args.simulator}
    if args.simulator == "ideal":
        loop.update(estimator=False)
    return {
        "name": "bench_campaign",
        "problem": {"config": str(ROOT / "config" / "uav_climb.yaml"),
                    "overrides": {"ocp.nodes": args.nodes}},
        "cases": args.cases,
        "dispersions": {"CD0": {"dist": "uniform"}},
        "samples": args.draws, "seed": 1,
        "loop": loop,
        "execution": {"batch_size": args.batch_size},
        "report": {"figures": False},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--draws", type=int, default=40, help="draws per case")
    ap.add_argument("--nodes", type=int, default=100)
    ap.add_argument("--cases", type=int, nargs="+", default=[0, 3])
    ap.add_argument("--batch-size", type=int, default=10)
    ap.add_argument("--simulator", choices=("flown", "ideal"), default="flown")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "campaign.json"))
    args = ap.parse_args(argv)

    from robust_traj_ros.campaign import run_campaign, spec_from_dict

    spec = spec_from_dict(spec_dict(args))
    load_before = os.getloadavg()
    rows = []
    for n in args.workers:
        with tempfile.TemporaryDirectory(prefix="bench-campaign-") as out:
            t0 = time.perf_counter()
            s = run_campaign(spec, out, workers=n, progress=False, log=lambda m: None)
            total = time.perf_counter() - t0
        t = s["timing"]
        inv = t["this_invocation"]
        plans = [p for p in s["plans"] if p["ok"]]
        rows.append({
            "workers": n, "runs": inv["runs"], "wall_s": inv["wall_s"],
            "cluster_start_s": inv["setup_s"], "total_s": total,
            "runs_per_s": inv["runs_per_s"],
            "solves": len(plans), "solve_s_total": t["solve_s_total"],
            "solve_s_per_run": t["solve_s_per_run"], "sim_s_per_run": t["sim_s_per_run"],
            "plan_cpu_s_per_run": t["plan_task_cpu_s_per_run"],
            "sim_cpu_s_per_run": t["sim_cpu_s_per_run"],
            "cpu_s_per_run": t["plan_task_cpu_s_per_run"] + t["sim_cpu_s_per_run"],
            "solve_s": {p["job"]: p["solve_time_s"] for p in plans},
        })
        print(f"{n} worker(s): {inv['runs']} runs in {inv['wall_s']:.1f} s", file=sys.stderr,
              flush=True)
    base = rows[0]["runs_per_s"]
    for r in rows:
        r["speedup"] = r["runs_per_s"] / base
        r["efficiency"] = r["speedup"] / (r["workers"] / rows[0]["workers"])
        # what the cores could do if nothing else ran: the CPU cost of a run per worker
        r["cpu_bound_runs_per_s"] = r["workers"] / r["cpu_s_per_run"]
    head = (f"{'workers':>7} {'runs':>5} {'wall [s]':>9} {'runs/s':>7} {'speedup':>8} "
            f"{'solve/run':>10} {'plan CPU/run':>12} {'sim/run':>8} {'sim CPU/run':>11} "
            f"{'start':>6}")
    load_after = os.getloadavg()
    print(f"campaign benchmark: cases {args.cases}, N = {args.nodes}, {args.draws} draws per "
          f"case, batches of {args.batch_size}, {args.simulator} loop; "
          f"{os.cpu_count()} CPU(s) on this machine, load average {load_before[0]:.1f} before, "
          f"{load_after[0]:.1f} after (other processes compete for the cores)")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['workers']:>7} {r['runs']:>5} {r['wall_s']:>9.2f} {r['runs_per_s']:>7.2f} "
              f"{r['speedup']:>8.2f} {r['solve_s_per_run']:>10.4f} "
              f"{r['plan_cpu_s_per_run']:>12.4f} {r['sim_s_per_run']:>8.4f} "
              f"{r['sim_cpu_s_per_run']:>11.4f} {r['cluster_start_s']:>6.2f}")
    cpu = rows[0]["cpu_s_per_run"]
    print(f"CPU per run (contention-free cost): {cpu:.3f} s = {rows[0]['plan_cpu_s_per_run']:.3f} "
          f"plan + {rows[0]['sim_cpu_s_per_run']:.3f} simulation -> at most "
          f"{1 / cpu:.1f} runs/s per idle core")
    print("seconds; wall: first submission to last batch, plan solves included; solve/run: "
          "the plans' IPOPT wall time over the runs; plan CPU/run: CPU of the plan tasks "
          "(NLP build + solve) over the runs; sim/run, sim CPU/run: one closed-loop run on a "
          "worker (wall, CPU); start: cluster start (not in wall)")
    result = {"benchmark": "campaign", "machine": {"cpus": os.cpu_count(),
                                                   "python": platform.python_version(),
                                                   "platform": platform.platform(),
                                                   "loadavg_1min_before": load_before[0],
                                                   "loadavg_1min_after": load_after[0]},
              "settings": {"cases": args.cases, "nodes": args.nodes, "draws": args.draws,
                           "batch_size": args.batch_size, "simulator": args.simulator},
              "rows": rows,
              "scaling_ratio": rows[-1]["runs_per_s"] / base if len(rows) > 1 else None}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
