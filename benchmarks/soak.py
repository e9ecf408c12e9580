#!/usr/bin/env python3
"""Soak benchmark: the climb flown back to back for 30 min of simulated time (default),
re-planned before each manoeuvre, estimator reset each time; prints the table of
docs/reliability.md (simulated duration, wall time, speed-up, RSS start/end, tick latency
median/p99/max, deadline misses = ticks whose wall time exceeds the 20 ms control period).

    .venv/bin/python benchmarks/soak.py [--minutes 30] [--resolve-every 1] [--nodes 30]
        [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from robust_traj_ros.apps.soak import run_soak
from robust_traj_ros.core import atomic


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--minutes', type=float, default=30.0, help='simulated minutes (> 0)')
    ap.add_argument('--resolve-every', type=int, default=1,
                    help='re-solve the OCP every K manoeuvres (else re-send the last plan); '
                         '0: solve once')
    ap.add_argument('--nodes', type=int, default=30)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--json', default=None)
    a = ap.parse_args(argv)
    if not (math.isfinite(a.minutes) and a.minutes > 0):
        ap.error(f'--minutes: {a.minutes:g} must be a finite number of minutes > 0')
    if not 10 <= a.nodes <= 2000:
        ap.error(f'--nodes: {a.nodes} is outside the allowed range [10, 2000]')
    if a.resolve_every < 0:
        ap.error(f'--resolve-every: {a.resolve_every} must be >= 0 (0: solve once)')
    r = run_soak(a.minutes * 60.0, resolve_every=a.resolve_every, nodes=a.nodes, seed=a.seed,
                 progress=lambda s: print(s, file=sys.stderr, flush=True))
    print(r.table())
    if a.json:
        with atomic.atomic_open(a.json, 'w') as fh:      # renamed into place when whole
            json.dump({'sim_s': r.sim_s, 'wall_s': r.wall_s, 'speedup': r.speedup,
                       'manoeuvres': r.manoeuvres, 'solves': r.solves,
                       'solve_wall_s': r.solve_wall_s, 'rss_start': r.rss_start,
                       'rss_warm': r.rss_warm, 'rss_end': r.rss_end,
                       'rss_trace': r.rss_trace, 'latency': r.latency(),
                       'x_dev_max_m': max(r.x_dev, default=None), 'x_dev': r.x_dev,
                       'h_err': r.h_err,
                       'nonfinite': r.nonfinite, 'failures': r.failures}, fh, indent=1)
    ok = r.nonfinite == 0 and not r.failures
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
