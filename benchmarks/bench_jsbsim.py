#!/usr/bin/env python3
"""The plans flown on the 6-DOF JSBSim aircraft: deviation tables for docs/jsbsim.md.

Solves case 0 (``ocp``) and case 3 (``flight`` settings, as ``robust-traj stress`` flies
it) of the problem, flies each at CD0 x 0.7, 1.0, 1.3 (estimate = truth, no EKF, no
noise) with the sampled tracking controller at the problem's rate on JSBSim
(robust_traj_ros.jsbsim.flight.fly_plan) and, for comparison, through the same sampled
loop on the point mass (core.evaluation.flight.fly_loop, EKF off, no noise). Prints the
deviations against the plan, against the aircraft's own nominal flight (CD0 x 1.0), the
point-mass prediction max |S (p - p0)|, the state at tf, and the inner loops' tracking.
Then case 3 through the flown loop with the EKF and noise (core.evaluation.flight.fly_loop
with the JSBSim vehicle injected, vehicle_factory("jsbsim")), beside the same loop on the
point mass.

    .venv/bin/python benchmarks/bench_jsbsim.py [--aircraft rtr_uav] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import numpy as np

import robust_traj_ros.jsbsim  # noqa: F401  (registers the jsbsim vehicle)
from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop, vehicle_factory
from robust_traj_ros.core.ocp.robust_ocp import Case, RobustOCP, start_plan
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.jsbsim.flight import deviation_table, fly_plan


def _p(model, scale):
    return np.clip(model.p0 * scale, model.p_lb, model.p_ub)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--aircraft", default="rtr_uav")
    ap.add_argument("--scales", type=float, nargs="+", default=[0.7, 1.0, 1.3])
    ap.add_argument("--json", default=None, help="write the rows here")
    ap.add_argument("--ekf-seeds", type=int, nargs="*", default=[0, 1, 2],
                    help="also fly case 3 through fly_loop (EKF, noise) on the JSBSim vehicle")
    args = ap.parse_args(argv)
    pb = load_problem(args.config)
    m = pb.model
    rate = pb.flight.rate_hz
    stamp = (f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
             f"{platform.node()} ({os.cpu_count()} cores, load "
             f"{os.getloadavg()[0]:.1f}), python {platform.python_version()}")
    print(f"# {stamp}\n# {' '.join(sys.argv)}")
    t0 = time.perf_counter()
    p0 = start_plan(m, pb.ocp)      # the robust cases' start
    p3 = RobustOCP(m, pb.flight_ocp, Case.PREDICTED).solve(p0)
    print(f"# plans: case 0 tf {p0.tf:.4f} s, case 3 tf {p3.tf:.4f} s "
          f"({time.perf_counter() - t0:.1f} s)")
    rows, tracking = [], []
    for plan in (p0, p3):
        flights, pm = {}, {}
        for s in args.scales:
            t1 = time.perf_counter()
            r = fly_plan(plan, m, _p(m, s), rate_hz=rate, aircraft=args.aircraft)
            wall = time.perf_counter() - t1
            flights[f"x{s:g}"] = r
            err = np.abs(r.achieved[1:] - r.u[:-1])
            tracking.append({"case": plan.case, "scale": s, "wall_s": wall,
                             "C_L_err_max": float(err[:, 0].max()),
                             "mu_err_max_deg": float(np.degrees(err[:, 1].max())),
                             "delta_T_err_max": float(err[:, 2].max())})
            ls = LoopSettings(rate_hz=rate, estimator=False, noise_std={})
            q = fly_loop(plan, m, _p(m, s), ls)
            kf = int(np.argmin(np.abs(q.t - plan.tf)))
            dev = q.x[:kf + 1] - plan.state(q.t[:kf + 1])
            pm[f"x{s:g}"] = (float(np.max(np.abs(dev[:, 0]))), float(np.max(np.abs(dev[:, 2]))))
        nominal = flights.get("x1") or flights[next(iter(flights))]
        for row in deviation_table(plan, pb, flights, nominal):
            row["pm_x_dev_plan_m"], row["pm_h_dev_plan_m"] = pm[row["label"]]
            rows.append(row)
    hdr = (f"{'case':>4} {'CD0':>5} | {'x dev plan':>10} {'h dev plan':>10} | "
           f"{'x dev nom':>9} {'h dev nom':>9} | {'x pred':>6} {'h pred':>6} | "
           f"{'x(tf)':>6} {'h(tf)':>7} | {'pm x dev':>8} {'pm h dev':>8}")
    print(hdr + "\n" + "-" * len(hdr))
    for r in rows:
        print(f"{r['case']:>4} {r['label']:>5} | {r['x_dev_plan_m']:10.3f} "
              f"{r['h_dev_plan_m']:10.3f} | {r['x_dev_nominal_m']:9.3f} "
              f"{r['h_dev_nominal_m']:9.3f} | {r['x_pred_m']:6.3f} {r['h_pred_m']:6.3f} | "
              f"{r['x_tf_plan_m']:+6.3f} {r['h_tf_m']:7.3f} | {r['pm_x_dev_plan_m']:8.3f} "
              f"{r['pm_h_dev_plan_m']:8.3f}" + (f"  FAILED {r['failure']}" if r["failure"]
                                                else ""))
    print("\ninner loops: max |flown - commanded| at the samples (the command held before)")
    for t in tracking:
        print(f"  case {t['case']} CD0 x{t['scale']:g}: C_L {t['C_L_err_max']:.4f}, "
              f"mu {t['mu_err_max_deg']:.2f} deg, delta_T {t['delta_T_err_max']:.4f}; "
              f"flight {t['wall_s']:.1f} s wall")
    ekf = []
    if args.ekf_seeds:
        ls = LoopSettings.from_flight(pb.flight)
        jsb = vehicle_factory("jsbsim", {"aircraft": args.aircraft})
        print(f"\ncase 3 through fly_loop with the EKF on the JSBSim vehicle, noise "
              f"{ls.noise_std}, seeds {args.ekf_seeds}; the same on the point mass")
        print(f"{'CD0':>5} {'seed':>4} | {'x dev':>6} {'h dev':>6} {'x(tf)':>7} {'h(tf)':>8} "
              f"{'est err %':>9} | {'pm x dev':>8} {'pm h(tf)':>8}")
        for s in args.scales:
            if s == 1.0:
                continue
            for seed in args.ekf_seeds:
                out = {}
                for kind in ("jsbsim", "pm"):
                    r = fly_loop(p3, m, _p(m, s), ls, seed=seed,
                                 vehicle=jsb if kind == "jsbsim" else None)
                    kf = r.final_index
                    dev = r.x[:kf + 1] - p3.state(r.t[:kf + 1])
                    pe = r.p_est[np.isfinite(r.p_est[:, 0]), 0]
                    out[kind] = {"x_dev_plan_m": float(np.max(np.abs(dev[:, 0]))),
                                 "h_dev_plan_m": float(np.max(np.abs(dev[:, 2]))),
                                 "x_tf_plan_m": float(dev[-1, 0]), "h_tf_m": float(r.x[kf, 2]),
                                 "est_err_pct": float(100 * (pe[-1] / _p(m, s)[0] - 1)),
                                 "failure": r.failure}
                j, q = out["jsbsim"], out["pm"]
                ekf.append({"scale": s, "seed": seed, **{f"jsbsim_{k}": v for k, v in j.items()},
                            **{f"pm_{k}": v for k, v in q.items()}})
                print(f"{s:5g} {seed:4d} | {j['x_dev_plan_m']:6.3f} {j['h_dev_plan_m']:6.3f} "
                      f"{j['x_tf_plan_m']:+7.3f} {j['h_tf_m']:8.3f} {j['est_err_pct']:+9.2f} | "
                      f"{q['x_dev_plan_m']:8.3f} {q['h_tf_m']:8.3f}"
                      + (f"  FAILED {j['failure']}" if j["failure"] else ""))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"stamp": stamp, "command": " ".join(sys.argv), "rows": rows,
                       "tracking": tracking, "ekf": ekf}, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
