#!/usr/bin/env python3
"""What each real-actuator improvement buys (robust gains that real actuators
can fly). Flies case 3 (predicted) and case 2 (feedback) through the sampled,
saturated, rate-limited loop with the EKF at both ends of P, adding one improvement
at a time, and the hold-compensation effect at 20/50/100 Hz. Prints tables.

    .venv/bin/python benchmarks/real_actuators.py [--seeds 0 1 2 3 4]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop
from robust_traj_ros.core.ocp.robust_ocp import Case, RobustOCP, start_plan
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.core.sim.simulate import Actuators, deviation_from_plan, simulate


def worst_x(plan, model, settings, seeds):
    devs = []
    for p in (model.p_lb, model.p_ub):
        for s in seeds:
            r = fly_loop(plan, model, p, settings, seed=s)
            devs.append(np.max(np.abs(r.x[:, 0] - plan.state(r.t)[:, 0])))
            if r.failure:
                devs[-1] = np.inf
    return max(devs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    args = ap.parse_args(argv)
    pb = load_problem(args.config)
    m, f = pb.model, pb.flight
    p0 = start_plan(m, pb.ocp)      # the robust cases' start
    steps = [
        ("article's OCP, naive sample and hold", pb.ocp, False),
        ("+ reference taken mid-hold", pb.ocp, True),
        ("+ bounded updates, gain-rate limit", pb.ocp.with_(
            bounded_updates=True, gain_rate_limit=f.gain_rate_limit), True),
        ("+ update delay (estimator-aware plan)", pb.ocp.with_(
            bounded_updates=True, gain_rate_limit=f.gain_rate_limit,
            update_delay=f.update_delay), True),
        ("+ terminal sensitivity penalty (= flight config)", pb.flight_ocp, True),
    ]
    print(f"worst max |x - x_plan| [m], {f.rate_hz:g} Hz, saturation + rate limits, EKF in the "
          f"loop, CD0 in {{p_lb, p_ub}} x seeds {args.seeds}")
    print(f"{'step':52s} {'case 2 (8)':>11} {'case 3 (13)':>12}")
    for label, st, mid in steps:
        ls = LoopSettings.from_flight(f, hold_compensation=mid)
        row = []
        for case in (Case.CLOSED_LOOP, Case.PREDICTED):
            plan = RobustOCP(m, st, case).solve(p0)
            row.append(worst_x(plan, m, ls, args.seeds))
        print(f"{label:52s} {row[0]:11.3f} {row[1]:12.3f}", flush=True)
    plan = RobustOCP(m, pb.flight_ocp, Case.PREDICTED).solve(p0)
    ls = LoopSettings.from_flight(f, estimator=False)
    print(f"{'flight config, true CD0 instead of the EKF':52s} {'':11s} "
          f"{worst_x(plan, m, ls, args.seeds):12.3f}")
    print()
    print("sample and hold at the nominal CD0 (case 3 flight plan, true parameter, no noise):"
          " max |x - x_plan| [m]")
    print(f"{'rate':>6} {'naive':>8} {'mid-hold':>9}")
    for hz in (20, 50, 100):
        act = Actuators(saturate=True, rate_limit=True, hold_period=1.0 / hz)
        d = [deviation_from_plan(plan, simulate(plan, m, m.p0[None], actuators=act, lead=lead))
             ["max"][0, 0] for lead in (0.0, None)]
        print(f"{hz:>4}Hz {d[0]:8.3f} {d[1]:9.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
