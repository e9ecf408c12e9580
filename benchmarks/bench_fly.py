#!/usr/bin/env python3
"""End-to-end benchmarks of the ROS loop (needs rclpy; skipped without it):

* executor latency: one lockstep control period of :class:`robust_traj_ros.bringup.Bringup`
  (the simulator publishes clock and state, the controller's timer fires and publishes
  the command, the estimator runs, the simulator receives it: :meth:`Bringup.step`),
  median / 95th percentile / max over the flight, in-process;
* the planner's first solve as seen by the loop (``wait_for_plan``);
* ``robust-traj fly --case 3 --json`` as a subprocess: wall time and peak RSS
  (``/usr/bin/time -v``), repeated.

    /work/venv/bin/python benchmarks/bench_fly.py [--repeats 2] [--json FILE]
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


def executor_latency(case: int = 3) -> dict:
    from robust_traj_ros.bringup import Bringup  # noqa: PLC0415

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


def fly_subprocess(case: int = 3) -> dict:
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "robust_traj_ros.cli", "fly",
           "--case", str(case), "--json"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr)
    out = {"case": case, "returncode": r.returncode, "wall_s": wall,
           "max_rss_mb": int(rss.group(1)) / 1024 if rss else None,
           "load": os.getloadavg()[0]}
    try:
        out["x_dev_max_m"] = json.loads(r.stdout)["x_dev_max_m"]
    except (ValueError, KeyError):
        pass
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        import rclpy  # noqa: F401, PLC0415
    except ImportError:
        print("rclpy not importable: skipped", file=sys.stderr)
        return 0
    res = {"executor": executor_latency(),
           "fly": [fly_subprocess() for _ in range(args.repeats)]}
    e = res["executor"]
    print(f"executor: {e['periods']} control periods, step median {e['step_median_ms']:.2f} ms,"
          f" p95 {e['step_p95_ms']:.2f} ms, max {e['step_max_ms']:.2f} ms; first plan after "
          f"{e['plan_wait_s']:.2f} s (load {e['load']:.2f})")
    for f in res["fly"]:
        print(f"robust-traj fly --case 3: wall {f['wall_s']:.1f} s, peak RSS "
              f"{f['max_rss_mb']:.0f} MB, rc {f['returncode']} (load {f['load']:.2f})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
