#!/usr/bin/env python3
"""Control-tick benchmarks: the tick in-process, and state -> command through ROS.

* ``step``: one control tick in-process without ROS, per law (predicted (13), feedback
  (8), open loop): :func:`robust_traj_ros.core.control.law.command` alone (the law:
  reference lookup and update) and :meth:`TrackingController.step` (the law with the
  watchdogs and actuator limits), the step per setting: ``ideal`` (lead 0, no stamps,
  estimate without variance) and ``flight`` (the shipped flight settings: lead = half
  the control period with ``hold_compensation``, the config's ``estimate_weighting``,
  stamped inputs and an estimate variance as
  :func:`robust_traj_ros.core.evaluation.flight.fly_loop` passes them). 50 Hz ticks
  inside the plan (the reference is re-set, untimed, when a pass through the plan ends);
  median over repeats of the mean per call, printed as a table. At 50 Hz the period is
  20 ms: 100 us per tick is 0.5 % of it.
* ``e2e``: state -> command latency through one SingleThreadedExecutor in one process:
  a driver node publishes an Odometry, the controller node (the shipped
  :class:`~robust_traj_ros.nodes.controller.ControllerNode`, its ``_on_state`` followed by
  its ``_tick``, i.e. the state callback computes and publishes the command at once;
  its own timer is cancelled) publishes the JointState, the driver receives it. Median,
  p95, and the part spent in our callback (conversion + step + publish).

    OPENBLAS_NUM_THREADS=1 ROS_DOMAIN_ID=77 .venv/bin/python benchmarks/bench_control.py
        [--sections step e2e] [--n 20000] [--repeats 5] [--e2e-n 2000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

LAWS = ("predicted", "feedback", "open_loop")


def load() -> float:
    return round(os.getloadavg()[0], 2)


def solve_plan(problem, case: int = 3):
    from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, start_plan  # noqa: PLC0415
    base = start_plan(problem.model, problem.ocp)
    return RobustOCP(problem.model, problem.ocp, case).solve(base)


def settings(problem) -> dict:
    fl = problem.flight
    T = 1.0 / fl.rate_hz
    return {
        "ideal": {"lead": 0.0, "weighting": "none", "stamped": False, "variance": False,
                  "state_timeout": 0.25, "estimate_timeout": 2.0},
        "flight": {"lead": 0.5 * T if fl.hold_compensation else 0.0,
                   "weighting": fl.estimate_weighting, "stamped": True, "variance": True,
                   "state_timeout": 10 * T, "estimate_timeout": 5.0},
    }


def step_timing(problem, plan, law: str, setting: dict, n: int = 20000,
                repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean time per call [us] of ``TrackingController.step``."""
    from robust_traj_ros.core.control.tracking import TrackingController  # noqa: PLC0415
    m = problem.model
    T = 1.0 / problem.flight.rate_hz
    M = int(plan.tf / T)                      # ticks per pass through the plan
    taus = [k * T for k in range(M)]
    xs = [plan.state(tau) + 0.01 for tau in taus]
    est = np.array([0.016])
    var = np.array([1e-9]) if setting["variance"] else None
    stamped = setting["stamped"]
    c = TrackingController(m, mode=law, lead=setting["lead"],
                           estimate_weighting=setting["weighting"],
                           state_timeout=setting["state_timeout"],
                           estimate_timeout=setting["estimate_timeout"])
    fn = c.step
    reps = []
    t0 = 100.0                                   # increasing over the repeats too
    for _ in range(repeats):
        total, done = 0.0, 0
        while done < n:
            c.set_reference(plan, t0)            # untimed
            k = min(M, n - done)
            ts = [t0 + tau for tau in taus[:k]]
            if stamped:
                c0 = time.perf_counter()
                for t, x in zip(ts, xs):
                    fn(t, x, t, est, t, var)
                total += time.perf_counter() - c0
            else:
                c0 = time.perf_counter()
                for t, x in zip(ts, xs):
                    fn(t, x, None, est, None, var)
                total += time.perf_counter() - c0
            done += k
            t0 = ts[-1] + T
        reps.append(total / n * 1e6)
    return statistics.median(reps)


def law_timing(plan, law: str, lead: float, n: int = 20000, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean time per call [us] of :func:`law.command` at
    50 Hz times through the plan."""
    from robust_traj_ros.core.control.law import command  # noqa: PLC0415
    T = 0.02
    M = int(plan.tf / T)
    taus = [k * T for k in range(M)]
    xs = [plan.state(tau) + 0.01 for tau in taus]
    p = np.array([0.016])
    reps = []
    for _ in range(repeats):
        c0 = time.perf_counter()
        for i in range(n):
            k = i % M
            command(plan, law, taus[k], x=xs[k], p_est=p, lead=lead)
        reps.append((time.perf_counter() - c0) / n * 1e6)
    return statistics.median(reps)


def section_step(problem, plan, n, repeats, out):
    """The law alone and the controller's step per law and setting; a table of medians."""
    rows = []
    for law in LAWS:
        r = {"law": law}
        for name, st in settings(problem).items():
            r[f"law_{name}_us"] = law_timing(plan, law, st["lead"], n, repeats)
            r[f"step_{name}_us"] = step_timing(problem, plan, law, st, n, repeats)
        r["load"] = load()
        rows.append(r)
        print(f"step {law:9s} " + "  ".join(f"{k[:-3]} {v:6.1f} us" for k, v in r.items()
                                           if k.endswith("_us"))
              + f"  (median of {repeats} x {n}; load {r['load']})", flush=True)
    print(step_table(rows, n, repeats), flush=True)
    out["step"] = rows
    return rows


def step_table(rows, n, repeats) -> str:
    """The ``step`` section as a Markdown table (us per call, medians)."""
    lines = [f"median us per call ({repeats} repeats x {n} ticks at 50 Hz)", "",
             "| law | law.command, ideal | step, ideal | law.command, flight | step, flight "
             "| load |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['law']} | {r['law_ideal_us']:.1f} | {r['step_ideal_us']:.1f} | "
                     f"{r['law_flight_us']:.1f} | {r['step_flight_us']:.1f} | {r['load']} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------ end to end
def e2e_latency(problem, plan, law: str = "predicted", n: int = 2000, warmup: int = 100,
                timeout: float = 2.0, executor: str = "single") -> dict:
    """State -> command latency through one SingleThreadedExecutor (see the module doc)."""
    import rclpy  # noqa: PLC0415
    from nav_msgs.msg import Odometry  # noqa: F401, PLC0415
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415
    from rclpy.parameter import Parameter  # noqa: PLC0415
    from sensor_msgs.msg import JointState  # noqa: PLC0415

    from robust_traj_ros.nodes.controller import ControllerNode  # noqa: PLC0415
    from robust_traj_ros.ros import topics as tp  # noqa: PLC0415
    from robust_traj_ros.ros.conversions import (  # noqa: PLC0415
        estimate_to_joint_state,
        plan_to_trajectory,
        state_to_odometry,
    )

    class EventController(ControllerNode):
        """The shipped node, configured and activated (``autostart``); the state callback
        runs the tick at once (timed: entry, exit, and the command's publish call)."""

        def _configure(self):
            super()._configure()
            self.cb = []                      # (entry, exit, publish duration, publish end)
            pub = self.pub_controls
            real = pub.publish
            self._pub = [0.0, 0.0]

            def publish(m):
                c = time.perf_counter()
                real(m)
                self._pub[:] = [c, time.perf_counter()]

            pub.publish = publish

        def _on_state(self, msg):
            c0 = time.perf_counter()
            super()._on_state(msg)
            self._tick()
            c1 = time.perf_counter()
            self.cb.append((c0, c1, self._pub[1] - self._pub[0], self._pub[1]))

    rclpy.init()
    if executor == "events":
        from rclpy.experimental import EventsExecutor  # noqa: PLC0415
        ex = EventsExecutor()
    else:
        ex = SingleThreadedExecutor()
    try:
        ctl = EventController(parameter_overrides=[Parameter("mode", value=law),
                                                   Parameter("autostart", value=True)])
        ctl._stop_timer()                     # active, ticking on each state instead
        drv = rclpy.create_node("e2e_driver")
        ex.add_node(ctl)
        ex.add_node(drv)
        pub_ref = drv.create_publisher(type(plan_to_trajectory(plan, 0.0)), tp.REFERENCE_TOPIC,
                                       tp.REFERENCE_QOS)
        pub_state = drv.create_publisher(Odometry, tp.STATE_TOPIC, tp.STATE_QOS)
        pub_est = drv.create_publisher(JointState, tp.ESTIMATE_TOPIC, tp.ESTIMATE_QOS)
        got = []
        drv.create_subscription(JointState, tp.CONTROLS_TOPIC,
                                lambda m: got.append(time.perf_counter()), tp.CONTROLS_QOS)
        now = ctl.get_clock().now().nanoseconds * 1e-9
        t0 = now + 0.5
        pub_ref.publish(plan_to_trajectory(plan, t0))
        deadline = time.monotonic() + 20.0
        while ctl.references == 0 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        if ctl.references == 0:
            raise RuntimeError("controller did not get the reference")
        names = problem.model.parameter_names
        T = 1.0 / problem.flight.rate_hz
        # wait until the plan has started (tau >= 0), then tick inside it
        while ctl.get_clock().now().nanoseconds * 1e-9 < t0:
            ex.spin_once(timeout_sec=0.01)
        lat, parts, lost = [], [], 0
        for i in range(n + warmup):
            now = ctl.get_clock().now().nanoseconds * 1e-9
            if now - t0 > plan.tf - 0.1:      # stay inside the plan: start it again (untimed)
                refs, t0 = ctl.references, now + 0.05
                pub_ref.publish(plan_to_trajectory(plan, t0))
                while ctl.references == refs:
                    ex.spin_once(timeout_sec=0.05)
                while ctl.get_clock().now().nanoseconds * 1e-9 < t0:
                    ex.spin_once(timeout_sec=0.01)
                now = ctl.get_clock().now().nanoseconds * 1e-9
            tau = min(max(now - t0, 0.0), plan.tf)
            if i % 5 == 0:      # a fresh estimate every 5th state (10 Hz)
                pub_est.publish(estimate_to_joint_state(now, [0.016], [1e-9], names))
                ex.spin_once(timeout_sec=timeout)
            msg = state_to_odometry(now, plan.state(tau) + 0.01)
            k = len(got)
            c0 = time.perf_counter()
            pub_state.publish(msg)
            end = c0 + timeout
            while len(got) == k and time.perf_counter() < end:
                ex.spin_once(timeout_sec=timeout)
            if len(got) == k:
                lost += 1
                continue
            if i >= warmup:
                lat.append(got[-1] - c0)
                e0, e1, pub, pub_end = ctl.cb[-1]
                # rclpy + DDS to our callback, our code, our publish call, DDS + rclpy back
                parts.append((e0 - c0, e1 - e0 - pub, pub, got[-1] - pub_end))
            time.sleep(max(0.0, T - (time.perf_counter() - c0)))   # 50 Hz, like the node
        last = ctl._last_output
        lat.sort()
        med = [1e3 * statistics.median(p[j] for p in parts) for j in range(4)]
        return {"law": law, "executor": executor, "n": len(lat), "lost": lost,
                "median_ms": 1e3 * statistics.median(lat),
                "p95_ms": 1e3 * lat[int(0.95 * (len(lat) - 1))],
                "max_ms": 1e3 * lat[-1],
                "to_callback_median_ms": med[0], "our_code_median_ms": med[1],
                "our_publish_median_ms": med[2], "back_median_ms": med[3],
                "mode": last.mode_string if last is not None else None,
                "load": load()}
    finally:
        ex.shutdown()
        rclpy.try_shutdown()


def section_e2e(problem, plan, n, out, executors=("single",)):
    rows = []
    for ex in executors:
        for law in ("predicted", "feedback"):
            r = e2e_latency(problem, plan, law, n, executor=ex)
            rows.append(r)
            print(f"e2e [{ex}] {law:9s} state -> command median {r['median_ms']:.3f} ms, p95 "
                  f"{r['p95_ms']:.3f} ms, max {r['max_ms']:.2f} ms = (medians) publish -> "
                  f"our callback {r['to_callback_median_ms']:.3f} + our code (conversions, "
                  f"step) {r['our_code_median_ms']:.3f} + our publish call "
                  f"{r['our_publish_median_ms']:.3f} + back to the receiver "
                  f"{r['back_median_ms']:.3f} ms; n = {r['n']}, lost {r['lost']}; "
                  f"last mode {r['mode']!r} (load {r['load']})", flush=True)
    out["e2e"] = rows
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", nargs="+", default=["step", "e2e"])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--e2e-n", type=int, default=2000)
    ap.add_argument("--executors", nargs="+", default=["single"], choices=["single", "events"],
                    help="e2e: rclpy SingleThreadedExecutor and/or rclpy.experimental."
                         "EventsExecutor")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from robust_traj_ros.core.problem import load_problem  # noqa: PLC0415
    problem = load_problem(HERE.parent / "config" / "uav_climb.yaml")
    plan = solve_plan(problem, 3)
    out = {"load_start": os.getloadavg()}
    for sec in args.sections:
        if sec == "step":
            section_step(problem, plan, args.n, args.repeats, out)
        elif sec == "e2e":
            section_e2e(problem, plan, args.e2e_n, out, tuple(args.executors))
        else:
            raise SystemExit(f"unknown section {sec!r}")
    out["load_end"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
