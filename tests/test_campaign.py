"""Robustness campaigns on Dask (robust_traj_ros.campaign): reproducibility for any number
of workers, resume after an interruption, retries after a worker death, the Pareto trade,
spec validation. Small problems (N = 30, a few draws); one shared 2-worker LocalCluster on
127.0.0.1 (no dashboard) serves most tests through ``scheduler=ADDRESS``."""

import atexit
import copy
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from robust_traj_ros.campaign import VOLATILE_COLUMNS, draw_values, spec_from_dict
from robust_traj_ros.core.checks import ConfigError

pq = pytest.importorskip('pyarrow.parquet')
pytest.importorskip('distributed')
pytest.importorskip('tqdm')

pytestmark = pytest.mark.timeout(600)

# a snapshot of the shipped problem: the spec hash covers the problem file, and the
# reference rows must not change if the working tree's config is edited during the run
_SNAPSHOT = Path(tempfile.mkdtemp(prefix='campaign-config-'))
atexit.register(shutil.rmtree, _SNAPSHOT, True)
CONFIG = str(shutil.copy(Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml',
                         _SNAPSHOT / 'uav_climb.yaml'))
BASE = {
    'name': 'test_campaign',
    'problem': {'config': CONFIG, 'overrides': {'ocp.nodes': 30}},
    'cases': [0, 3],
    'dispersions': {
        'CD0': {'dist': 'uniform'},                                           # on P
        'm': {'dist': 'normal', 'sigma': 0.1, 'clip': True,             # truth only
              'lower': 5.7, 'upper': 6.3},
    },
    'samples': 5,
    'seed': 11,
    'execution': {'batch_size': 2},            # 3 batches per case: draws 0-1, 2-3, 4
    'report': {'figures': False},
}
N_ROWS = 10
N_BATCHES = 6


def spec_dict(**changes):
    d = copy.deepcopy(BASE)
    d.update(changes)
    return d


def rows_of(table):
    """The rows without the columns that depend on where and when they ran."""
    return table.drop_columns([c for c in VOLATILE_COLUMNS if c in table.column_names]).to_pylist()


def same(a, b):
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a)
                      and math.isnan(b))


def assert_same_rows(got, want):
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want)):
        diff = {k: (g[k], w[k]) for k in w if not same(g[k], w[k])}
        assert not diff, f'row {i}: {diff}'


@pytest.fixture(scope='module')
def cluster():
    """A 2-worker LocalCluster, one death per task allowed (as run_campaign's own)."""
    import dask
    from distributed import LocalCluster

    from robust_traj_ros.campaign.runner import local_cluster_options
    with dask.config.set({'distributed.scheduler.allowed-failures': 1}):
        cl = LocalCluster(**local_cluster_options(2))
    yield cl.scheduler_address
    cl.close()


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """The uninterrupted campaign on its own local cluster of one worker (the default path)."""
    from robust_traj_ros.campaign import run_campaign
    out = tmp_path_factory.mktemp('reference')
    summary = run_campaign(spec_from_dict(spec_dict()), out, workers=1, progress=False,
                           log=lambda m: None)
    return summary, pq.read_table(out / 'results.parquet')


def test_one_and_two_workers_give_identical_tables(reference, cluster, tmp_path):
    from robust_traj_ros.campaign import run_campaign
    summary1, table1 = reference
    assert summary1['status'] == 'complete' and summary1['runs']['done'] == N_ROWS
    summary2 = run_campaign(spec_from_dict(spec_dict()), tmp_path, scheduler=cluster,
                            progress=False, log=lambda m: None)
    table2 = pq.read_table(tmp_path / 'results.parquet')
    assert summary2['status'] == 'complete'
    assert_same_rows(rows_of(table2), rows_of(table1))
    assert len(set(table1.column('worker').to_pylist())) == 1
    assert len(set(table2.column('worker').to_pylist())) == 2      # both workers ran batches
    # sorted by (point, case, draw), each run once, the draws shared by the cases
    rows = rows_of(table1)
    keys = [(r['point'], r['case'], r['draw']) for r in rows]
    assert keys == sorted(keys) and len(set(keys)) == N_ROWS
    by_case = {c: [(r['true_CD0'], r['true_m'], r['noise_seed']) for r in rows if r['case'] == c]
               for c in (0, 3)}
    assert by_case[0] == by_case[3]                       # common random numbers
    assert all(0.0105 <= r['true_CD0'] <= 0.0195 and 5.7 <= r['true_m'] <= 6.3 for r in rows)
    assert all(r['ok'] and r['plan_status'] == 'Solve_Succeeded' for r in rows)
    assert {r['software_version'] for r in rows} == {'0.1.0'}
    # one part file per batch plus the manifest
    parts = sorted(p.name for p in (tmp_path / 'parts').glob('*.parquet'))
    assert len(parts) == N_BATCHES
    manifest = json.loads((tmp_path / 'manifest.json').read_text())
    assert manifest['status'] == 'complete'
    assert all(b['status'] == 'done' for b in manifest['batches'].values())
    # the predicted law of case 3 beats open-loop case 0 on the same draws
    g = {gr['case']: gr for gr in summary1['groups']}
    assert g[3]['x_dev_max_m']['p95'] < g[0]['x_dev_max_m']['p95']


def test_interrupted_campaign_resumes_to_the_same_rows(reference, cluster, tmp_path):
    """The CLI is stopped after 2 batches (abort hook, exit 130), then resumed with --json:
    the result holds exactly the rows of the uninterrupted campaign, none twice."""
    spec_file = tmp_path / 'spec.yaml'
    spec_file.write_text(json.dumps(spec_dict()))          # JSON is YAML
    out = tmp_path / 'out'
    cmd = [sys.executable, '-m', 'robust_traj_ros.apps.campaign', str(spec_file),
           '--scheduler', cluster, '--out', str(out)]
    env = dict(os.environ, ROBUST_TRAJ_CAMPAIGN_ABORT_AFTER='2')
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 130, r.stderr
    assert 'continue with --resume' in r.stderr
    manifest = json.loads((out / 'manifest.json').read_text())
    assert manifest['status'] == 'interrupted'
    done = [b for b in manifest['batches'].values() if b['status'] == 'done']
    assert 2 <= len(done) < N_BATCHES
    assert not (out / 'results.parquet').exists()
    # without --resume the directory is refused; with another spec too
    from robust_traj_ros.campaign import run_campaign
    with pytest.raises(ConfigError, match='pass --resume'):
        run_campaign(str(spec_file), out, scheduler=cluster, progress=False, log=print)
    with pytest.raises(ConfigError, match='spec hash'):
        run_campaign(spec_from_dict(spec_dict(seed=12)), out, scheduler=cluster, resume=True,
                     progress=False, log=print)
    # resume
    r = subprocess.run([*cmd, '--resume', '--json'], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)                        # stdout is one JSON object
    assert summary['status'] == 'complete'
    assert summary['runs']['done'] == N_ROWS
    assert summary['timing']['this_invocation']['runs'] == N_ROWS - sum(b['rows'] for b in done)
    table = pq.read_table(out / 'results.parquet')
    assert_same_rows(rows_of(table), rows_of(reference[1]))
    manifest = json.loads((out / 'manifest.json').read_text())
    assert [i['status'] for i in manifest['invocations']] == ['interrupted', 'complete']


def test_killed_worker_is_retried_and_twice_failed_batch_recorded(reference, cluster, tmp_path):
    """Batch 1's worker dies (os._exit) after one run, on the first execution only: the
    batch is retried and completes. Batch 4 raises on both executions (retries=1): it is
    recorded as failed with its error, the rest of the campaign completes; resuming
    without the faults fills it in."""
    from robust_traj_ros.campaign import run_campaign
    markers = tmp_path / 'markers'
    faulty = spec_dict(fault_injection={'marker_dir': str(markers), 'batches': [
        {'batch': 1, 'action': 'exit', 'after_runs': 1, 'times': 1},
        {'batch': 4, 'action': 'raise', 'times': 2}]})
    out = tmp_path / 'out'
    summary = run_campaign(spec_from_dict(faulty), out, scheduler=cluster, progress=False,
                           log=lambda m: None)
    assert sorted(p.name for p in markers.iterdir()) == [
        'batch-1.execution-1', 'batch-1.execution-2',
        'batch-4.execution-1', 'batch-4.execution-2']
    assert summary['status'] == 'incomplete'
    assert [f['batch'] for f in summary['failed_batches']] == [4]
    assert 'InjectedFault' in summary['failed_batches'][0]['error']
    manifest = json.loads((out / 'manifest.json').read_text())
    assert manifest['batches']['1']['status'] == 'done'
    assert manifest['batches']['4']['status'] == 'failed'
    assert 'InjectedFault' in manifest['batches']['4']['error']
    want = rows_of(reference[1])
    got = rows_of(pq.read_table(out / 'results.parquet'))
    assert_same_rows(got, [r for r in want if r['batch'] != 4])
    assert summary['runs']['missing'] == sum(r['batch'] == 4 for r in want)
    # the spec hash ignores fault injection: resume without it
    summary = run_campaign(spec_from_dict(spec_dict()), out, scheduler=cluster, resume=True,
                           progress=False, log=lambda m: None)
    assert summary['status'] == 'complete' and not summary['failed_batches']
    assert summary['timing']['this_invocation']['runs'] == sum(r['batch'] == 4 for r in want)
    assert_same_rows(rows_of(pq.read_table(out / 'results.parquet')), want)


def test_pareto_sweep_trades_time_for_robustness(cluster, tmp_path):
    """Case 1 (open loop) over w_x: higher weights give a lower sensitivity and a tf no
    shorter; the flown deviation drops; figures are written."""
    from robust_traj_ros.campaign import run_campaign
    weights = [0.0, 2e-6, 2e-5]
    spec = spec_dict(name='pareto', cases=[1], dispersions={'CD0': {'dist': 'uniform'}},
                     samples=4, execution={'batch_size': 4}, report={'figures': True},
                     sweep={'points': {'ocp.sensitivity_weights.x.CD0': weights}})
    logs = []
    summary = run_campaign(spec_from_dict(spec), tmp_path, scheduler=cluster, progress=False,
                           log=logs.append)
    assert summary['status'] == 'complete' and summary['runs']['ok'] == 12
    # the log line names the directory the figures are in (not the sweep points drawn)
    assert f"figures: 3 PNG file(s) in {tmp_path / 'figures'}" in logs, logs
    front = summary['pareto'][0]['points']
    assert [p['sweep']['ocp.sensitivity_weights.x.CD0'] for p in front] == weights
    tf = [p['tf'] for p in front]
    sens = [p['plan_pred_dev_x_m'] for p in front]
    assert all(b >= a - 1e-6 for a, b in zip(tf, tf[1:])), tf          # tf no shorter
    assert all(b < a for a, b in zip(sens, sens[1:])), sens             # lower sensitivity
    assert tf[-1] > tf[0] + 0.1
    assert front[-1]['x_dev_p95_m'] < 0.6 * front[0]['x_dev_p95_m']
    assert front[-1]['x_dev_worst_m'] < 0.6 * front[0]['x_dev_worst_m']
    assert front[0]['on_front_p95'] and front[-1]['on_front_p95']
    table = pq.read_table(tmp_path / 'results.parquet')
    assert table.column('sweep.ocp.sensitivity_weights.x.CD0').to_pylist() == \
        [w for w in weights for _ in range(4)]
    figs = {Path(p).name for p in summary['files']['figures']}
    assert figs == {'histograms_case1.png', 'dispersion_case1.png', 'pareto.png'}
    assert all(Path(p).stat().st_size > 10_000 for p in summary['files']['figures'])


def test_ideal_simulator_and_truth_only_dispersion_without_dask():
    """The work units are plain functions: solve and fly a batch in-process with the ideal
    simulation (no saturation, continuous law). A grid on the truth-only mass: at the
    nominal mass and CD0 the run follows the plan; a heavier true vehicle does not."""
    from robust_traj_ros.campaign.runner import batch_job, plan_jobs, run_context
    from robust_traj_ros.campaign.worker import run_batch, solve_plan
    spec = spec_from_dict(spec_dict(
        cases=[0], dispersions={'m': {'dist': 'grid', 'values': [6.0, 6.6]}}, samples=1,
        loop={'simulator': 'ideal', 'saturation': False, 'rate_limits': False,
              'rate_hz': None}))
    assert spec.draws == 2 and not spec.loop.estimator
    jobs, job_of = plan_jobs(spec)
    plan = solve_plan(jobs[job_of[(0, 0)]])
    assert plan['ok'] and plan['worker'] == 'local'
    b = spec.batches()[0]
    res = run_batch(run_context(spec), batch_job(spec, b), plan)
    r6, r66 = res['rows']
    assert r6['true_m'] == 6.0 and r66['true_m'] == 6.6 and r6['true_CD0'] == 0.015
    assert r6['ok'] and r66['ok'] and r6['error'] is None
    assert r6['x_dev_max_m'] < 0.5                # open loop at N = 30: transcription error
    assert r66['x_dev_max_m'] > 5 * r6['x_dev_max_m'] and abs(r66['terminal_h']) > 1.0
    assert r6['estimate_error_pct'] != r6['estimate_error_pct']   # NaN: not case 3


def test_draws_are_reproducible_and_independent_of_the_other_dispersions():
    spec = spec_from_dict(spec_dict(samples=3, dispersions={
        'CD0': {'dist': 'uniform'}, 'k': {'dist': 'grid', 'lower': 0.018, 'upper': 0.022,
                                          'points': 3}}))
    assert spec.draws == 9 and spec.grid_nodes == 3
    vals = [draw_values(spec, d) for d in range(spec.draws)]
    assert [v[2] for v in vals] == [0, 0, 0, 1, 1, 1, 2, 2, 2]           # grid node = d // samples
    assert [v[0]['k'] for v in vals] == pytest.approx([0.018] * 3 + [0.02] * 3 + [0.022] * 3)
    assert vals == [draw_values(spec.draw_plan, d) for d in range(spec.draws)]
    alone = spec_from_dict(spec_dict(samples=9, dispersions={'CD0': {'dist': 'uniform'}}))
    assert [draw_values(alone, d)[0]['CD0'] for d in range(9)] == [v[0]['CD0'] for v in vals]
    assert len({v[1] for v in vals}) == 9                                # noise seeds differ
    other = spec_from_dict(spec_dict(seed=12))
    assert draw_values(other, 0) != draw_values(spec_from_dict(spec_dict()), 0)


BAD_SPECS = [
    ({'dispersion': {}}, "<root>: unknown key(s) ['dispersion']"),
    ({'format': 'robust_traj_ros/campaign/9'}, 'format:'),
    ({'problem': {'config': 'nope.yaml'}}, "problem.config: config file 'nope.yaml' not found"),
    ({'problem': {'config': CONFIG, 'overrides': {'ocp.nodes': 1}}},
     'ocp.nodes: 1 is outside the allowed range [2, 100000]'),
    ({'cases': [0, 4]}, 'cases[1]: 4 is outside the allowed range [0, 3]'),
    ({'cases': [3, 3]}, 'cases: duplicate case'),
    ({'dispersions': {'Cd': {'dist': 'uniform'}}}, 'dispersions.Cd: unknown parameter'),
    ({'dispersions': {'CD0': {'dist': 'beta'}}},
     "dispersions.CD0.dist: 'beta' is not one of ['uniform', 'normal', 'grid']"),
    ({'dispersions': {'CD0': {'dist': 'normal'}}}, 'dispersions.CD0: give exactly one of sigma'),
    ({'dispersions': {'m': {'dist': 'uniform'}}},
     'dispersions.m.lower: missing required key (m is not an uncertain parameter'),
    ({'dispersions': {'m': {'dist': 'normal', 'sigma': 2.0}}},
     'dispersions.m: mean - 6 sigma is -6, but m must be > 0'),
    ({'dispersions': {'CD0': {'dist': 'normal', 'sigma': 0.001, 'lower': 0.01}}},
     'dispersions.CD0: lower/upper only apply with clip: true'),
    ({'dispersions': {'CD0': {'dist': 'uniform', 'lower': 0.02, 'upper': 0.01}}},
     'dispersions.CD0: lower 0.02 must be < upper 0.01'),
    ({'samples': 0}, 'samples: 0 is outside the allowed range [1, 10000000]'),
    ({'samples': 2.5}, 'samples: expected an integer'),
    ({'seed': -1}, 'seed: -1 is outside the allowed range'),
    ({'sweep': {'points': {'ocp.sensitivity_weight.x.CD0': [0.0, 1e-6]}}},
     "sweep point 0 (x.CD0=0): ocp: unknown key(s) ['sensitivity_weight']"),
    ({'sweep': {'points': {'ocp.nodes': [30, 1]}}},
     'sweep point 1 (nodes=1): ocp.nodes: 1 is outside the allowed range [2, 100000]'),
    ({'sweep': {'points': {'ocp.gain_regularization': [0, 0.0]}}},   # one value, one point
     'sweep.points.ocp.gain_regularization: duplicate values in [0, 0.0]'),
    ({'sweep': {'points': {'ocp.gain_regularization': [0.0, -0.0]}}},
     'sweep.points.ocp.gain_regularization: duplicate values in [0.0, -0.0]'),
    ({'sweep': {'points': {'solver.print_level': [1, True]}}},   # not the check's 1
     "sweep point 1 (print_level=True): solver.print_level: expected an IPOPT option value "
     "(number or string), got the boolean True"),
    ({'cases': [0], 'sweep': {'points': {'solver.start.mu_init': [1e-3, 1e-2]}}},
     'sweep.points.solver.start.mu_init: solver.start.mu_init is an option of the case-0 '
     'solve that the robust cases 1-3 start from, but this campaign has cases [0]'),
    ({'sweep': {'points': {'solver.case2.mu_init': [1e-3, 1e-2]}}},
     "sweep.points.solver.case2.mu_init: solver.case2.mu_init is an option of case 2's own "
     'solve, but this campaign has cases [0, 3]'),
    ({'sweep': {'points': {'solver.case3.nosuch': [1, 2]}}},
     'sweep point 0 (case3.nosuch=1): solver.case3.nosuch: not an IPOPT option'),
    ({'sweep': {'points': {'ocp.gain_bounds.upper': [0.5, -1.0]}}},
     'sweep point 1 (gain_bounds.upper=-1): ocp.gain_bounds.upper: -1.0 is outside'),
    ({'sweep': {'points': {'name': ['a', 'b']}}},
     'must start with one of the problem-file sections'),
    ({'sweep': {'mode': 'zip',
                'points': {'ocp.nodes': [30, 40], 'ocp.gain_bounds.upper': [0.5]}}},
     'sweep.points: mode zip needs lists of equal length'),
    ({'sweep': {'points': {'ocp.nodes': []}}},
     'sweep.points.ocp.nodes: expected a non-empty list'),
    ({'loop': {'saturation': False}}, 'loop.saturation: false needs loop.simulator: ideal'),
    ({'loop': {'simulator': 'ideal', 'estimator': True}},
     'loop.estimator: true needs loop.simulator: flown'),
    ({'loop': {'rate_hz': 0.5}}, 'loop.rate_hz: 0.5 is outside the allowed range [1.0, 1000.0]'),
    ({'loop': {'rate_hz': 30}}, 'loop.physics_dt: the control period'),
    ({'loop': {'noise_std': {'z': 0.1}}}, 'loop.noise_std.z: unknown state'),
    ({'loop': {'simulator': 'ideal', 'noise_std': {'h': 0.1}}},
     'loop.noise_std: only applies to loop.simulator: flown'),
    ({'loop': {'estimator': False}, 'dispersions': {'CD0': {'dist': 'normal', 'sigma': 0.001}}},
     'dispersions.CD0: with loop.estimator: false the flown controller is given the true value'),
    ({'problem': {'config': CONFIG, 'overrides': {'uncertain.m': {
        'nominal': 6.0, 'lower': 5.5, 'upper': 6.5}}}},
     "loop.estimator: the in-loop EKF estimates CD0 only"),
    ({'execution': {'batch_size': 0}}, 'execution.batch_size: 0 is outside the allowed range'),
    # loop settings in the flight section: the loop takes them once, from loop.*
    ({'sweep': {'points': {'flight.rate_hz': [10, 50]}}},
     'sweep.points.flight.rate_hz: flight.rate_hz is not a plan option but a loop setting, '
     'taken once for the whole campaign from loop.rate_hz'),
    ({'sweep': {'points': {'flight.hold_compensation': [True, False]}}},
     'sweep.points.flight.hold_compensation: flight.hold_compensation is not a plan option'),
    ({'sweep': {'points': {'flight.estimate_weighting': ['none', 'shrink']}}},
     'from loop.estimate_weighting'),
    ({'sweep': {'points': {'flight': [{'rate_hz': 10}, {'rate_hz': 50}]}}},
     'sweep.points.flight: flight.rate_hz is not a plan option but a loop setting'),
    # the other flight options shape the plans of cases 2 and 3 (plan_options: flight) only
    ({'cases': [0, 1], 'sweep': {'points': {'flight.gain_rate_limit': [0.5, 1.0]}}},
     'sweep.points.flight.gain_rate_limit: the flight options shape only the plans of '
     'cases 2 and 3 with plan_options: flight, but this campaign has cases [0, 1]'),
    ({'plan_options': 'article', 'sweep': {'points': {'flight.gain_rate_limit': [0.5, 1.0]}}},
     'and plan_options: article, so every sweep point would fly the same plans'),
    ({'cases': [0], 'sweep': {'points': {'ocp.gain_bounds.upper': [0.5, 1.0]}}},
     'sweep.points.ocp.gain_bounds.upper: ocp.gain_bounds shapes only the plans of cases '
     '2, 3, but this campaign has cases [0]'),
    ({'cases': [0], 'sweep': {'points': {'ocp.sensitivity_weights.x.CD0': [1e-5, 1e-4]}}},
     'ocp.sensitivity_weights shapes only the plans of cases 1, 2, 3'),
    # ocp options that flight replaces in the plans of cases 2, 3 (Problem.flight_ocp),
    # and options that shape one robust case only
    ({'sweep': {'points': {'ocp.update_delay': [0.0, 1.0]}}},
     'sweep.points.ocp.update_delay: ocp.update_delay shapes only the plans of cases 2, 3; '
     'with plan_options: flight they take flight.update_delay instead'),
    ({'sweep': {'points': {'ocp.gain_rate_limit': [0.1, 1.0]}}},
     'with plan_options: flight they take flight.gain_rate_limit instead'),
    ({'cases': [2], 'sweep': {'points': {'ocp.bounded_updates': [True, False]}}},
     'with plan_options: flight they take flight.bounded_updates instead'),
    ({'sweep': {'points': {'ocp': [{'nodes': 30, 'update_delay': 0.0},
                                   {'nodes': 30, 'update_delay': 1.0}]}}},
     'sweep.points.ocp: ocp.update_delay shapes only the plans of cases 2, 3'),
    ({'plan_options': 'article', 'sweep': {'points': {'ocp.bounded_updates': [True, False]}}},
     'sweep.points.ocp.bounded_updates: ocp.bounded_updates shapes only the plans of case 2, '
     'but this campaign has cases [0, 3] and plan_options: article'),
    ({'sweep': {'points': {'flight.bounded_updates': [True, False]}}},
     'sweep.points.flight.bounded_updates: flight.bounded_updates shapes only the plans of '
     'case 2 (case 3 always bounds its updates), but this campaign has cases [0, 3]'),
    ({'cases': [0, 2], 'sweep': {'points': {'flight.terminal_trim': [True, False]}}},
     'flight.terminal_trim shapes only the plans of case 3 (case 2 never ends on a trim'),
    ({'sweep': {'points': {'flight': [{'bounded_updates': True, 'gain_rate_limit': 0.5},
                                      {'bounded_updates': False, 'gain_rate_limit': 0.5}]}}},
     'sweep.points.flight: flight.bounded_updates shapes only the plans of case 2'),
    ({'sweep': {'points': {'ocp.worst_case': ['bounds', 'vertices']}}},
     'sweep.points.ocp.worst_case: with one uncertain parameter the bounds of P are the '
     'vertices of the box'),
    ({'cases': [0, 1], 'sweep': {'points': {'ocp.feedback_states': [['x', 'h'], ['h']]}}},
     'sweep.points.ocp.feedback_states: ocp.feedback_states shapes only the plans of cases 2, 3'),
    ({'cases': [0], 'sweep': {'points': {'ocp.weight_units': ['sensitivity', 'deviation']}}},
     'ocp.weight_units shapes only the plans of cases 1, 2, 3, but this campaign has cases [0]'),
    # nothing random between the samples of a grid node: identical runs
    ({'dispersions': {'m': {'dist': 'grid', 'values': [6.0, 6.6]}}, 'samples': 3,
      'loop': {'simulator': 'ideal'}},
     'samples: 3 samples per grid node would fly 3 identical runs: no dispersion is random '
     'and loop.simulator: ideal has no measurement noise'),
    ({'dispersions': {}, 'samples': 2, 'loop': {'noise_std': {'h': 0.0}}},
     'samples: 2 samples per grid node would fly 2 identical runs: no dispersion is random '
     'and loop.noise_std is zero'),
    ({'loop': {'simulator': 'ideal', 'rate_hz': None, 'hold_compensation': True}},
     'loop.hold_compensation: only applies with a hold period; with loop.rate_hz: null'),
    # one grid point is the nominal: bounds would be ignored
    ({'dispersions': {'m': {'dist': 'grid', 'points': 1, 'lower': 5.0, 'upper': 7.0}}},
     'dispersions.m.points: 1 grid point is the nominal value 6, so lower/upper would be '
     'ignored; for one fixed true value write values: [v]'),
    ({'dispersions': {'CD0': {'dist': 'grid', 'points': 1, 'upper': 0.02}}},
     'dispersions.CD0.points: 1 grid point is the nominal value 0.015, so upper would be'),
    ({'name': 'a' * 256}, 'name: 256 bytes long; the name is the default output directory'),
    ({'report': {'ellipse': ['x', 'q']}}, "report.ellipse[1]: 'q' is not one of"),
    ({'fault_injection': {'marker_dir': '/tmp/x', 'batches': [{'batch': 99, 'action': 'exit'}]}},
     'fault_injection.batches[0].batch: 99 is outside the allowed range [0, 5]'),
]


@pytest.mark.parametrize('change, message', BAD_SPECS, ids=[m[:40] for _, m in BAD_SPECS])
def test_bad_specs_are_rejected_naming_field_and_reason(change, message):
    with pytest.raises(ConfigError) as e:
        spec_from_dict(spec_dict(**change))
    assert message in str(e.value)


def test_accepted_neighbours_of_the_refused_specs():
    """What the refusals above leave allowed: a flight option swept with case 3 flown, one
    grid point without bounds (the nominal), the loop settings set by loop.*, a name of
    255 bytes."""
    spec = spec_from_dict(spec_dict(sweep={'points': {'flight.gain_rate_limit': [0.5, 1.0]}}))
    assert len(spec.points) == 2
    spec = spec_from_dict(spec_dict(dispersions={'m': {'dist': 'grid', 'points': 1}}))
    assert spec.dispersions[0].values == (6.0,)
    spec = spec_from_dict(spec_dict(loop={'rate_hz': 100, 'hold_compensation': False}))
    assert spec.loop.rate_hz == 100 and not spec.loop.hold_compensation
    assert spec_from_dict(spec_dict(name='a' * 255)).name == 'a' * 255
    for change in ({'dispersions': {}, 'samples': 3},            # measurement noise only
                   {'dispersions': {'m': {'dist': 'grid', 'values': [6.0, 6.6]}},
                    'samples': 1, 'loop': {'simulator': 'ideal'}}):
        assert spec_from_dict(spec_dict(**change)).draws == change['samples'] * (
            2 if change['dispersions'] else 1), change
    for change in ({'plan_options': 'article',
                    'sweep': {'points': {'ocp.update_delay': [0.0, 1.0]}}},
                   {'plan_options': 'article', 'cases': [2],
                    'sweep': {'points': {'ocp.bounded_updates': [True, False]}}},
                   {'cases': [2], 'sweep': {'points': {'flight.bounded_updates': [True, False]}}},
                   {'sweep': {'points': {'ocp.feedback_states': [['x', 'h'], ['h']]}}},
                   {'problem': {'config': CONFIG, 'overrides': {'ocp.nodes': 30, 'uncertain.m': {
                       'nominal': 6.0, 'lower': 5.5, 'upper': 6.5}}}, 'loop': {'estimator': False},
                    'sweep': {'points': {'ocp.worst_case': ['bounds', 'vertices']}}},
                   {'cases': [3], 'sweep': {'points': {'flight.terminal_trim': [True, False]}}},
                   {'sweep': {'points': {'ocp': [{'nodes': 30, 'update_delay': 0.0},
                                                 {'nodes': 40, 'update_delay': 1.0}]}}}):
        assert len(spec_from_dict(spec_dict(**change)).points) == 2, change


def test_the_refused_ocp_sweeps_are_replaced_by_the_flight_options():
    """What the has-effect check relies on: with plan_options: flight the robust cases'
    update_delay, gain_rate_limit and bounded_updates are flight's, whatever ocp says."""
    from robust_traj_ros.campaign.spec import FLIGHT_REPLACED_OCP_FIELDS
    from robust_traj_ros.campaign.worker import plan_settings, problem_of
    spec = spec_from_dict(spec_dict(plan_options='article', cases=[2, 3], sweep={'points': {
        'ocp.update_delay': [0.0, 1.0], 'ocp.gain_rate_limit': [0.1, 1.0],
        'ocp.bounded_updates': [True, False]}}))
    for f in FLIGHT_REPLACED_OCP_FIELDS:
        for opts, distinct in (('flight', 1), ('article', 2)):
            got = {getattr(plan_settings(problem_of(p.raw_json), c, opts), f)
                   for p in spec.points for c in (2, 3)}
            assert len(got) == distinct, (f, opts, got)


def test_robust_jobs_share_the_start_and_case_0_jobs_ignore_robust_solver_options():
    """With start. options the robust jobs start from a shared start job (case 0 solved
    with them), one per distinct start problem; sweeps of robust-only options (a case-3
    or a start option, gain_regularization) share one case-0 job."""
    from robust_traj_ros.campaign.runner import plan_jobs
    for path, vals in (('solver.case3.mu_init', [1e-3, 1e-2]),
                       ('ocp.gain_regularization', [0.0, 1e-6])):
        jobs, of = plan_jobs(spec_from_dict(spec_dict(sweep={'points': {path: vals}})))
        assert sorted(j for j in jobs if j[0] in 'gs') == ['g0', 's0'], (path, jobs)
        assert jobs['s0'].start and jobs['p0c3'].guess == jobs['p1c3'].guess == 's0'
        assert of[(0, 0)] == of[(1, 0)] == 'g0'
    jobs, _ = plan_jobs(spec_from_dict(spec_dict(
        sweep={'points': {'solver.start.mu_init': [1e-3, 1e-2]}})))
    assert sorted(j for j in jobs if j[0] in 'gs') == ['g0', 's0', 's1']
    assert jobs['p1c3'].guess == 's1'
    jobs, of = plan_jobs(spec_from_dict(spec_dict(cases=[3])))
    assert sorted(jobs) == ['p0c3', 's0']          # no case-0 job nobody flies or starts from


def test_a_sweep_of_case_0s_options_is_a_sweep_of_the_start_too():
    spec_from_dict(spec_dict(cases=[3], sweep={'points': {'solver.case0.tol': [1e-8, 1e-7]}}))


def test_a_sweep_sets_solver_options_by_their_dotted_names():
    """The solver section's option names hold dots (case<N>.<option>, start.<option>):
    ``solver.case3.mu_init`` sets that option, not a mapping ``case3``."""
    spec = spec_from_dict(spec_dict(sweep={'points': {'solver.case3.mu_init': [1e-3, 1e-2],
                                                      'solver.start.mu_init': [1e-3]}}))
    solvers = [json.loads(p.raw_json)['solver'] for p in spec.points]
    assert [s['case3.mu_init'] for s in solvers] == [1e-3, 1e-2]
    assert all(s['start.mu_init'] == 1e-3 and 'case3' not in s for s in solvers)


def test_sizes_beyond_the_limits_are_refused_not_wrapped_around():
    """Four truth grids of 60 000 points: 1.3e19 draws, which numpy's product wrapped to a
    negative number (a "complete" campaign of no runs); a product sweep beyond MAX_POINTS
    went on building its points into a MemoryError; a zip sweep had no limit."""
    from robust_traj_ros.campaign.spec import MAX_POINTS
    grids = {n: {'dist': 'grid', 'points': 60000, 'lower': lo, 'upper': hi}
             for n, lo, hi in (('m', 5.5, 6.5), ('g', 9.7, 9.9), ('rho', 1.1, 1.3),
                               ('Tmax', 65.0, 75.0))}
    with pytest.raises(ConfigError, match=r'^samples: 25920000000000000000 runs \(1 sweep '
                                          r'point\(s\) x 2 case\(s\) x 12960000000000000000 '
                                          r'draws, the draws 12960000000000000000 grid node'):
        spec_from_dict(spec_dict(dispersions=grids, samples=1))
    paths = [f'ocp.sensitivity_weights.{s}.CD0' for s in ('y', 'h', 'V')]
    big = {p: [1e-6 * (i + 1) for i in range(60)] for p in paths}
    with pytest.raises(ConfigError, match=rf'^sweep.points: 216000 points exceed the limit '
                                          rf'{MAX_POINTS}'):
        spec_from_dict(spec_dict(sweep={'points': big}))
    with pytest.raises(ConfigError, match=rf'^sweep.points: {MAX_POINTS + 1} points exceed'):
        spec_from_dict(spec_dict(sweep={'mode': 'zip', 'points': {
            'ocp.sensitivity_weights.x.CD0': [1e-6 * (i + 1) for i in range(MAX_POINTS + 1)]}}))


def test_a_swept_path_inside_another_is_refused():
    """``ocp.gain_bounds`` and ``ocp.gain_bounds.upper`` both swept: the mapping overwrote
    the inner values, so the two points flew the same problem under two labels."""
    with pytest.raises(ConfigError, match=r"^sweep.points: 'ocp.gain_bounds.upper' is inside "
                                          r"the swept 'ocp.gain_bounds'"):
        spec_from_dict(spec_dict(sweep={'points': {
            'ocp.gain_bounds.upper': [1.0, 2.0],
            'ocp.gain_bounds': [{'lower': -1.0, 'upper': 5.0}]}}))
    with pytest.raises(ConfigError, match=r"'solver.case3.mu_init' is inside the swept "
                                          r"'solver'"):
        spec_from_dict(spec_dict(sweep={'points': {
            'solver': [{'case3.mu_init': 0.1}], 'solver.case3.mu_init': [0.1, 0.01]}}))
    # siblings, and a path that only starts with the same letters, are fine
    spec_from_dict(spec_dict(sweep={'points': {'ocp.gain_bounds.upper': [1.0, 2.0],
                                               'ocp.gain_bounds.lower': [-1.0]}}))


def test_terminal_columns_cover_every_sweep_point(cluster, tmp_path):
    """A sweep point that adds a final-state constraint (x.final = 150 m) gets its
    terminal_x column and summary entry; the point without it has nulls there."""
    from robust_traj_ros.campaign import run_campaign
    spec = spec_from_dict(spec_dict(
        name='terminal', cases=[0], dispersions={}, samples=1,
        sweep={'points': {'states.x.final': ['free', 150]}},
        loop={'simulator': 'ideal', 'saturation': False, 'rate_limits': False,
              'rate_hz': None}))
    summary = run_campaign(spec, tmp_path, scheduler=cluster, progress=False,
                           log=lambda m: None)
    assert summary['status'] == 'complete' and summary['runs']['ok'] == 2
    table = pq.read_table(tmp_path / 'results.parquet')
    assert [c for c in table.column_names if c.startswith('terminal_')] == [
        'terminal_x', 'terminal_h', 'terminal_chi', 'terminal_gamma', 'terminal_V']
    tx = table.column('terminal_x').to_pylist()
    assert tx[0] is None and isinstance(tx[1], float) and abs(tx[1]) < 5.0
    free, fixed = summary['groups']
    assert free['terminal_error']['x']['mean'] is None
    assert fixed['terminal_error']['x']['mean'] == pytest.approx(tx[1])
    assert fixed['terminal_error']['h']['mean'] is not None


def test_cli_out_that_cannot_be_created_is_a_configuration_error(tmp_path, capsys):
    """An --out whose name the file system refuses (a component > 255 bytes) exits with 2
    naming --out, before any cluster is started; nothing is left behind."""
    import argparse

    from robust_traj_ros.apps import campaign
    ap = argparse.ArgumentParser()
    campaign.register(ap.add_subparsers(dest='command'))
    spec_file = tmp_path / 'spec.yaml'
    spec_file.write_text(json.dumps(spec_dict()))
    for out in (tmp_path / ('b' * 300), tmp_path / 'new' / ('b' * 300) / 'deeper'):
        args = ap.parse_args(['campaign', str(spec_file), '--out', str(out), '--json'])
        assert args.func(args) == 2
        cap = capsys.readouterr()
        assert cap.out == ''
        assert 'configuration error: --out:' in cap.err
        assert 'File name too long' in cap.err or 'longer than the 255 bytes' in cap.err
        assert '--resume' not in cap.err and 'Traceback' not in cap.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['spec.yaml']


def test_store_lock_turns_os_errors_on_out_into_configuration_errors(tmp_path, monkeypatch):
    """mkdir of --out failing after the checks passed (read-only file system, ...) is a
    ConfigError naming --out, not a crash of the campaign."""
    import errno
    import pathlib

    from robust_traj_ros.campaign.store import Store

    def refuse(self, *a, **k):
        raise OSError(errno.EROFS, 'Read-only file system', str(self))

    store = Store(tmp_path / 'out', spec_from_dict(spec_dict()))
    monkeypatch.setattr(pathlib.Path, 'mkdir', refuse)
    with pytest.raises(ConfigError, match=r"--out: .*out' cannot be used as the output "
                                          r"directory: Read-only file system"):
        store.lock()
    assert store._lock_fh is None


def test_cli_rejects_bad_spec_file_with_exit_code_2(tmp_path, capsys):
    import argparse

    from robust_traj_ros.apps import campaign
    ap = argparse.ArgumentParser()
    campaign.register(ap.add_subparsers(dest='command'))
    bad = tmp_path / 'bad.yaml'
    bad.write_text('name: x\nproblem: {config: uav_climb.yaml}\ndispersions:\n'
                   '  CD0: {dist: uniform}\n')
    args = ap.parse_args(['campaign', str(bad), '--json'])
    assert args.func(args) == 2
    cap = capsys.readouterr()
    assert cap.out == ''
    assert 'samples: missing required key' in cap.err and str(bad) in cap.err
    with pytest.raises(SystemExit):            # --workers and --scheduler exclude each other
        ap.parse_args(['campaign', str(bad), '--workers', '2', '--scheduler', 'tcp://x:1'])


def test_example_specs_are_valid():
    from robust_traj_ros.campaign import load_spec
    root = Path(__file__).resolve().parents[1] / 'config' / 'campaigns'
    specs = {p.stem: load_spec(p) for p in sorted(root.glob('*.yaml'))}
    assert {'monte_carlo', 'pareto'} <= set(specs)
    mc, pa = specs['monte_carlo'], specs['pareto']
    assert {d.name: d.in_plan for d in mc.dispersions} == {'CD0': True, 'Tmax': False, 'm': False}
    assert len(pa.points) == 5 and pa.cases == (1, 3)
    assert np.isclose(mc.draws, 200)
