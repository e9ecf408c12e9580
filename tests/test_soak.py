"""Short soak (robust_traj_ros/apps/soak.py): 120 s of simulated time, the climb flown back to
back (13 manoeuvres) by one long-lived controller and estimator, re-solved every 4th
manoeuvre and re-sent through the reference message in between, estimator reset each
time, true CD0 cycling through P. The full 30-minute run is benchmarks/soak.py.

Bounds (measured when written: RSS +1.1 MiB after 2 warm-up manoeuvres over 90 s;
tick p99 / median ~10 (the ticks with an EKF block update, 1 in 25, dominate the p99);
x dev <= 0.32 m):
* RSS growth after warm-up < 16 MiB (a leak of one plan or one tick's arrays per
  manoeuvre / per tick would exceed it: 6000 ticks x 3 kB = 18 MB);
* Python heap (tracemalloc) growth over the last manoeuvres < 2 MiB;
* tick wall-time p99 <= 50 x median, and no slowdown: the median of the last third of
  the ticks <= 2 x the median of the first third;
* no non-finite command or state, no simulation failure, every manoeuvre within 0.5 m.
"""

import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from robust_traj_ros.apps.soak import SoakResult, run_soak

REPO = Path(__file__).resolve().parents[1]


def test_soak_short():
    r = run_soak(120.0, resolve_every=4, nodes=30, seed=1, warmup_manoeuvres=2)
    print('\n' + r.table())
    # a manoeuvre lasts its plan's tf (about 10 s for the flown, trim-ending case-3 plan
    # at N = 30) and a short gap: at least 11 in 120 s
    assert r.sim_s >= 120.0 and r.manoeuvres >= 11, r.manoeuvres
    assert r.nonfinite == 0 and not r.failures
    assert max(r.x_dev) < 0.5
    assert (r.rss_end - r.rss_warm) < 16 * 2**20
    lat = r.latency()
    assert lat["p99_ms"] <= 50 * lat["median_ms"]
    w = r.tick_wall
    third = w.size // 3
    assert np.median(w[-third:]) <= 2.0 * np.median(w[:third])
    assert r.speedup > 1.0          # faster than real time


def test_soak_python_heap_does_not_grow():
    """tracemalloc over 6 manoeuvres after 3 warm-up ones (re-sent plan, no re-solve)."""
    run_soak(27.0, resolve_every=0, nodes=20, seed=2)          # warm caches (CasADi, numpy)
    tracemalloc.start()
    try:
        run_soak(27.0, resolve_every=0, nodes=20, seed=2)
        a, _ = tracemalloc.get_traced_memory()
        run_soak(54.0, resolve_every=0, nodes=20, seed=2)
        b, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert b - a < 2 * 2**20, f'Python heap grew by {(b - a) / 2**20:.2f} MiB'


@pytest.mark.parametrize('duration', [0.0, -30.0, float('nan'), float('inf')])
def test_soak_duration_must_be_positive(duration):
    with pytest.raises(ValueError, match=r'^duration_s: .* > 0'):
        run_soak(duration)


def test_soak_benchmark_refuses_a_duration_that_is_not_positive():
    """benchmarks/soak.py --minutes 0 (or < 0): a usage error naming the option (exit 2),
    before anything is solved or flown."""
    for args, option in ((['--minutes', '0'], '--minutes: '), (['--minutes', '-1'], '--minutes: '),
                         (['--nodes', '5'], '--nodes: 5 is outside'),
                         (['--resolve-every', '-1'], '--resolve-every: -1')):
        r = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'soak.py'), *args],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert option in r.stderr and 'Traceback' not in r.stderr


def test_soak_result_without_ticks_reports_instead_of_raising():
    r = SoakResult(0.0, 1.0, 0, 0, 0.0, 1, 1, 1, np.zeros(0), 0.02)
    assert r.latency() == {'median_ms': None, 'p99_ms': None, 'max_ms': None, 'ticks': 0,
                           'deadline_misses': 0}
    assert 'nan' in r.table() and '(0 ticks)' in r.table()
