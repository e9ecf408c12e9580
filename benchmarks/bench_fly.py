#!/usr/bin/env python3
"""End-to-end benchmarks of the ROS loop (needs rclpy; skipped without it):

* executor latency: one lockstep control period of :class:`robust_traj_ros.apps.bringup.Bringup`
  (the simulator publishes clock and state, the controller's timer fires and publishes
  the command, the estimator runs, the simulator receives it: :meth:`Bringup.step`),
  median / 95th percentile / max over the flight, in-process;
* the planner's first solve as seen by the loop (``wait_for_plan``);
* ``robust-traj fly --case 3 --json`` as a subprocess: wall time, CPU time (user + sys)
  and peak RSS of the child (``/usr/bin/time -v``, ru_maxrss), with the per-phase breakdown
  the command reports (``wall_time_phases``: startup = interpreter + imports, bringup,
  plan, flight, summary, close, plots; ``exit`` = the rest: JSON output and interpreter
  teardown), repeated. The 1-minute load average is printed with every measurement (the
  machine is shared: compare CPU times, not only wall times).

    .venv/bin/python benchmarks/bench_fly.py [--repeats 2] [--true-cd0 V] \
        [--out-dir DIR|''] [--plan FILE] [--no-executor] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from typing import Optional


def executor_latency(case: int = 3) -> dict:
    from robust_traj_ros.apps.bringup import Bringup  # noqa: PLC0415

    with Bringup(case=case) as b:
        t0 = time.perf_counter()
        b.wait_for_plan()
        plan_s = time.perf_counter() - t0
        lat = []
        n = int(b.plan.tf / b.period) + 1
        for _ in range(n):
            c0 = time.perf_counter()
            b.step()
            lat.append(time.perf_counter() - c0)
    lat.sort()
    return {"case": case, "periods": len(lat), "plan_wait_s": plan_s,
            "step_median_ms": 1e3 * statistics.median(lat),
            "step_p95_ms": 1e3 * lat[int(0.95 * (len(lat) - 1))],
            "step_max_ms": 1e3 * lat[-1], "load": os.getloadavg()[0]}


def _time_v(stderr: str, label: str) -> Optional[float]:
    m = re.search(re.escape(label) + r": ([0-9.]+)", stderr)
    return float(m.group(1)) if m else None


def fly_subprocess(case: int = 3, true_cd0: Optional[float] = None,
                   out_dir: Optional[str] = None, plan: Optional[str] = None) -> dict:
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "robust_traj_ros.apps.cli", "fly",
           "--case", str(case), "--json"]
    if plan is not None:
        cmd += ["--plan", plan]
    if true_cd0 is not None:
        cmd += ["--true-cd0", repr(float(true_cd0))]
    if out_dir is not None:
        cmd += ["--out-dir", out_dir]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    rss = _time_v(r.stderr, "Maximum resident set size (kbytes)")
    user = _time_v(r.stderr, "User time (seconds)")
    sys_ = _time_v(r.stderr, "System time (seconds)")
    out = {"case": case, "true_cd0": true_cd0, "plan": plan, "returncode": r.returncode,
           "wall_s": wall,
           "cpu_s": None if user is None or sys_ is None else user + sys_,
           "user_s": user, "sys_s": sys_,
           "max_rss_mb": rss / 1024 if rss is not None else None,
           "load_before": load0, "load": os.getloadavg()[0], "phases": None}
    try:
        summary = json.loads(r.stdout)
    except ValueError:
        summary = None
    if isinstance(summary, dict):
        out["x_dev_max_m"] = summary.get("x_dev_max_m")
        phases = summary.get("wall_time_phases")
        if phases:
            phases = dict(phases)
            inside = sum(p["wall_s"] for p in phases.values())
            inside_cpu = sum(p["cpu_s"] for p in phases.values())
            phases["exit"] = {"wall_s": wall - inside,
                              "cpu_s": None if out["cpu_s"] is None
                              else out["cpu_s"] - inside_cpu}
            out["phases"] = phases
    return out


def format_phases(phases: dict) -> str:
    return ", ".join(f"{k} {v['wall_s']:.2f}" + ("" if v.get("cpu_s") is None else
                                                 f"/{v['cpu_s']:.2f}")
                     for k, v in phases.items())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--true-cd0", type=float, default=None,
                    help="passed to robust-traj fly (default: its own, the nominal CD0)")
    ap.add_argument("--out-dir", default=None,
                    help="passed to robust-traj fly (default: its own, out/fly; '' = no plots)")
    ap.add_argument("--plan", default=None,
                    help="passed to robust-traj fly: fly this saved plan (robust-traj solve "
                         "--case 3 --flight --out FILE) without solving")
    ap.add_argument("--no-executor", action="store_true",
                    help="skip the in-process executor-latency measurement")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        import rclpy  # noqa: F401, PLC0415
    except ImportError:
        print("rclpy not importable: skipped", file=sys.stderr)
        return 0
    res = {"executor": None if args.no_executor else executor_latency(),
           "fly": [fly_subprocess(true_cd0=args.true_cd0, out_dir=args.out_dir,
                                  plan=args.plan)
                   for _ in range(args.repeats)]}
    e = res["executor"]
    if e is not None:
        print(f"executor: {e['periods']} control periods, step median "
              f"{e['step_median_ms']:.2f} ms, p95 {e['step_p95_ms']:.2f} ms, max "
              f"{e['step_max_ms']:.2f} ms; first plan after {e['plan_wait_s']:.2f} s "
              f"(load {e['load']:.2f})")
    for f in res["fly"]:
        cpu = "?" if f["cpu_s"] is None else f"{f['cpu_s']:.2f}"
        rss = "?" if f["max_rss_mb"] is None else f"{f['max_rss_mb']:.0f}"
        print(f"robust-traj fly --case 3: wall {f['wall_s']:.2f} s, CPU {cpu} s, peak RSS "
              f"{rss} MB, rc {f['returncode']} (load {f['load_before']:.2f} -> "
              f"{f['load']:.2f})")
        if f["phases"]:
            print("  phases wall/CPU [s]: " + format_phases(f["phases"]))
    runs = [f for f in res["fly"] if f["returncode"] == 0]
    if runs:
        walls = [f["wall_s"] for f in runs]
        print(f"median over {len(runs)} runs: wall {statistics.median(walls):.2f} s"
              + ("" if args.plan is None else f" (plan {args.plan} reused)"))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
