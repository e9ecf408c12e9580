"""``python benchmarks/soak.py``: the soak run (:func:`run_soak`), the flown loop for many
manoeuvres, ROS-free, on simulated time, faster than real time.

The manoeuvre (the shipped climb, case 3, predicted law, EKF in the loop, seeded noise)
is flown back to back by *one* long-lived TrackingController and DragEstimator, on one
continuous simulated clock. Before each manoeuvre: the vehicle is reset to the initial
state, the plan is re-planned (re-solved every ``resolve_every`` manoeuvres, warm-started
by IPOPT from scratch; in between the last plan is re-sent through the reference message,
``plan_to_trajectory`` -> ``trajectory_to_plan``, as the planner node would), the
estimator is reset (``DragEstimator.reset``), and the true CD0 cycles through P.

Measured: RSS (``/proc/self/status`` VmRSS) at start, after warm-up and at the end; the
wall time of every control tick (controller step + estimator update + one control period
of physics); a *deadline miss* is a tick whose wall time exceeds the control period
(20 ms at 50 Hz): a real-time loop at 1x would have been late at that tick. Also per
manoeuvre: max |x - x_plan|, terminal error; any non-finite command or state.
"""

from __future__ import annotations

import math
import numbers
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robust_traj_ros.core.control.tracking import TrackingController
from robust_traj_ros.core.estimation.drag_estimator import DragEstimator, estimator_config
from robust_traj_ros.core.evaluation.flight import LoopSettings
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.core.sim.vehicle import VehicleSim
from robust_traj_ros.ros.conversions import plan_to_trajectory, trajectory_to_plan


def rss_bytes() -> int:
    """Current resident set size of this process (Linux /proc; else peak from getrusage)."""
    try:
        with open('/proc/self/status') as fh:
            for line in fh:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@dataclass
class SoakResult:
    sim_s: float
    wall_s: float
    manoeuvres: int
    solves: int
    solve_wall_s: float
    rss_start: int
    rss_warm: int
    rss_end: int
    tick_wall: np.ndarray          # wall seconds per control tick
    period: float
    x_dev: list = field(default_factory=list)     # per manoeuvre, m
    h_err: list = field(default_factory=list)     # per manoeuvre, h(tf) - plan, m
    nonfinite: int = 0
    failures: list = field(default_factory=list)
    rss_trace: list = field(default_factory=list)   # (manoeuvre, rss bytes)

    @property
    def speedup(self) -> float:
        return self.sim_s / self.wall_s

    def latency(self) -> dict:
        """Tick wall-time statistics [ms]; None for each without a tick."""
        w = self.tick_wall
        if w.size == 0:
            return {'median_ms': None, 'p99_ms': None, 'max_ms': None, 'ticks': 0,
                    'deadline_misses': 0}
        return {'median_ms': float(np.median(w) * 1e3),
                'p99_ms': float(np.percentile(w, 99) * 1e3),
                'max_ms': float(w.max() * 1e3), 'ticks': int(w.size),
                'deadline_misses': int(np.sum(w > self.period))}

    def table(self) -> str:
        lat = {k: float('nan') if v is None else v for k, v in self.latency().items()}
        mb = 1 / 2**20
        x_worst, x_median = ((max(self.x_dev), float(np.median(self.x_dev))) if self.x_dev
                             else (float('nan'), float('nan')))
        h_worst = max((abs(v) for v in self.h_err), default=float('nan'))
        rows = [
            ('simulated duration', f'{self.sim_s:.1f} s ({self.manoeuvres} manoeuvres)'),
            ('wall time', f'{self.wall_s:.1f} s (of which re-solves {self.solve_wall_s:.1f} s, '
                          f'{self.solves} solves)'),
            ('speed-up (sim / wall)', f'{self.speedup:.1f}x'),
            ('RSS start / after warm-up / end', f'{self.rss_start * mb:.1f} / '
                                                f'{self.rss_warm * mb:.1f} / '
                                                f'{self.rss_end * mb:.1f} MiB'),
            ('RSS growth after warm-up', f'{(self.rss_end - self.rss_warm) * mb:+.2f} MiB'),
            ('tick latency median / p99 / max', f'{lat["median_ms"]:.3f} / {lat["p99_ms"]:.3f} / '
                                                f'{lat["max_ms"]:.2f} ms ({lat["ticks"]} ticks)'),
            ('deadline misses (tick wall > 20 ms)', f'{lat["deadline_misses"]}'),
            ('max |x - x_plan| worst / median', f'{x_worst:.3f} / {x_median:.3f} m'),
            ('|h(tf) error| worst', f'{h_worst:.3f} m'),
            ('non-finite ticks / failures', f'{self.nonfinite} / {len(self.failures)}'),
        ]
        w = max(len(a) for a, _ in rows)
        return '\n'.join(f'{a:<{w}}  {b}' for a, b in rows)


def run_soak(duration_s: float = 120.0, resolve_every: int = 1, nodes: int = 30,
             seed: int = 0, warmup_manoeuvres: int = 2,
             progress: Callable[[str], None] | None = None) -> SoakResult:
    """Fly the manoeuvre back to back for ``duration_s`` simulated seconds (> 0: at least
    one manoeuvre); ValueError naming the argument otherwise."""
    if isinstance(duration_s, bool) or not isinstance(duration_s, numbers.Real) or not (
            math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f'duration_s: {duration_s!r} must be a finite number of simulated '
                         'seconds > 0')
    rss0 = rss_bytes()
    w_start = time.perf_counter()
    pb = load_problem()
    m = pb.model
    ocp = pb.flight_ocp.with_(nodes=nodes)
    settings = LoopSettings.from_flight(pb.flight)
    T = 1.0 / settings.rate_hz
    ctl = TrackingController(m, mode='predicted', state_timeout=0.25, estimate_timeout=2.0,
                             lead=0.5 * T, estimate_weighting=settings.estimate_weighting)
    ekf = DragEstimator(estimator_config(m))
    cd0s = (m.p_lb[0], m.p0[0], m.p_ub[0])      # the true parameter cycles through P
    jh, jV = m.state_names.index('h'), m.state_names.index('V')
    jx = m.state_names.index('x')
    jCL, jdT = m.control_names.index('C_L'), m.control_names.index('delta_T')
    plan = None
    solves, solve_wall = 0, 0.0
    ticks: list[float] = []
    t_abs = 0.0
    res = SoakResult(0.0, 0.0, 0, 0, 0.0, rss0, rss0, rss0, np.zeros(0), T)
    rng = np.random.default_rng(seed)
    k = 0
    while t_abs < duration_s - 1e-9:
        # ------------------------------------------------------------ re-plan
        if plan is None or (resolve_every > 0 and k % resolve_every == 0):
            w = time.perf_counter()
            plan = RobustOCP(m, ocp, 3).solve()
            solve_wall += time.perf_counter() - w
            solves += 1
        msg = plan_to_trajectory(plan, max(t_abs, 0.0))
        flown, t0 = trajectory_to_plan(msg)
        ctl.set_reference(flown, t0)
        ctl.reset()          # the vehicle is put back at x0: restart the rate limiter
        ekf.reset()
        cd0 = cd0s[k % len(cd0s)]
        sim = VehicleSim(m, [cd0], flown.x[0], settings.physics_step,
                         noise_std=dict(settings.noise_std), seed=int(rng.integers(2**31)))
        n = int(math.ceil(flown.tf / T - 1e-9))
        est = var = None
        xs, ts = [], []
        for i in range(n + 1):
            w = time.perf_counter()
            t = t0 + i * T
            y = sim.measure()
            out = ctl.step(t, state=y, state_stamp=t, estimate=est, estimate_stamp=t,
                           estimate_variance=var)
            u = out.u
            if u is None or not np.all(np.isfinite(u)):
                res.nonfinite += 1
                u = flown.u[0]
            r = ekf.update(t, y[jh], y[jV], u[jCL], u[jdT])
            est, var = np.array([r.cd0]), np.array([r.variance])
            if i < n:
                sim.step(u, T)
            ticks.append(time.perf_counter() - w)
            xs.append(sim.x.copy())
            ts.append(t - t0 + T if i < n else t - t0)
        if sim.failure:
            res.failures.append((k, sim.failure))
        xs_a, ts_a = np.array(xs), np.array(ts)
        if not np.all(np.isfinite(xs_a)):
            res.nonfinite += 1
        inside = ts_a <= flown.tf + 1e-9
        res.x_dev.append(float(np.max(np.abs(xs_a[inside, jx]
                                             - flown.state(ts_a[inside])[:, jx]))))
        res.h_err.append(float(np.interp(flown.tf, ts_a, xs_a[:, jh]) - flown.x[-1, jh]))
        t_abs = t0 + n * T + T
        k += 1
        if k == warmup_manoeuvres:
            res.rss_warm = rss_bytes()
        if k % 10 == 0 or t_abs >= duration_s:
            res.rss_trace.append((k, rss_bytes()))
            if progress:
                progress(f'{t_abs:7.1f} s simulated, {k} manoeuvres, '
                         f'RSS {rss_bytes() / 2**20:.1f} MiB, '
                         f'wall {time.perf_counter() - w_start:.1f} s')
    res.sim_s = t_abs
    res.wall_s = time.perf_counter() - w_start
    res.manoeuvres, res.solves, res.solve_wall_s = k, solves, solve_wall
    res.rss_end = rss_bytes()
    if k < warmup_manoeuvres:
        res.rss_warm = res.rss_end
    res.tick_wall = np.array(ticks)
    return res
