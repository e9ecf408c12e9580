"""Check before work, and the exit codes the documentation promises.

* Every bad option or output path of every command is refused before any solve, flight or
  link (exit status 2, the message names the option and its allowed range, nothing is
  written, no progress line of a solve or a flight appears): out-of-range N, rate, seeds,
  duration, speed, ids, CD0, noise; output files in missing directories, directories
  where files go and files where directories go, directories no file can be created in
  (/proc, /sys: their permission bits let root pass); a recording directory in use; non-loopback
  MAVLink connections; a campaign --out that is a file, a malformed --scheduler.
* IPOPT options in ``solver:`` are checked against IPOPT at load time: an unknown option,
  an unknown per-case option, a value out of IPOPT's range, a wrong type -> exit status 2
  naming ``solver.<key>``; with ``print_level: 5`` IPOPT's output goes to stderr and
  ``--json``'s stdout stays one JSON object.
* ``compare --out-dir`` is locked while a run writes it (a second run into it is refused,
  exit status 2, naming the lock file), and a figure that cannot be written (a full disk:
  exit status 6) leaves it as it was.
* Exit codes, one test per documented code not tested elsewhere: ``fly`` 3 (no plan) and 4
  (simulation failure), ``sitl`` 0 and 1 (a link that cannot be opened), ``campaign`` 4
  (failed batches) and 5 (scheduler unreachable). (0, 2 and 3 of solve and compare:
  tests/test_cli.py; 130 and 143: tests/test_reliability_interrupts.py.)
"""

import contextlib
import ctypes.util
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from background import Commands

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'uav_climb.yaml'
ENV = dict(os.environ, MPLBACKEND='Agg', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def run(*args, timeout=300, env=None):
    return subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=str(REPO),
                          env=env or ENV)


def config_with(tmp_path, old, new, name='c.yaml'):
    text = CONFIG.read_text()
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new))
    return p


SPEC = '''name: tiny
problem: {{config: {config}, overrides: {{ocp.nodes: 20}}}}
cases: [0]
dispersions: {{CD0: {{dist: uniform}}}}
samples: 2
seed: 1
execution: {{batch_size: 1}}
report: {{figures: false}}
'''

#: (arguments, what stderr must contain); {tmp} is the test's directory, {file} a file in
#: it, {dir} a directory in it that holds a file, {spec} a valid campaign spec
BAD = [
    (['solve', '--case', '0', '--nodes', '100000'],
     '--nodes: 100000 is outside the allowed range [2, 2000]'),
    (['solve', '--case', '0', '--nodes', '1'], '--nodes: 1 is outside the allowed range'),
    (['solve', '--case', '0', '--out', 'no/such/dir/p.npz'],
     "--out: the directory 'no/such/dir' of 'no/such/dir/p.npz' does not exist"),
    (['solve', '--case', '0', '--out', '{tmp}'], 'is a directory, expected a file'),
    (['compare', '--nodes', '20', '--out-dir', '{file}'],
     "--out-dir: '{file}' is not a directory"),
    (['compare', '--nodes', '20', '--out-dir', '{file}/sub'], 'is not a directory'),
    # (directories whose permission bits let root pass, where no file can be created)
    (['compare', '--nodes', '20', '--out-dir', '/proc/x'],
     "--out-dir: '/proc/x' cannot be created: its ancestor '/proc' is not writable (a file "
     "cannot be created there: "),
    (['fly', '--out-dir', '/sys'], "--out-dir: '/sys' is not writable (a file cannot be "
     "created there: "),
    (['solve', '--case', '0', '--out', '/proc/p.npz'],
     "--out: the directory '/proc' is not writable"),
    (['stress', '--rate', '0'], '--rate: 0.0 is outside the allowed range [1.0, 1000.0]'),
    (['stress', '--rate', '1e9'], '--rate: 1000000000.0 is outside the allowed range'),
    (['stress', '--rate', 'nan'], '--rate: NaN is not allowed'),
    (['stress', '--seeds', '-1'], '--seeds: -1 is outside the allowed range [0, 4294967295]'),
    (['stress', '--seeds', *map(str, range(1001))], '--seeds: 1001 seeds, allowed 1 to 1000'),
    (['stress', '--seeds', '3', '0', '1', '0', '3', '2'],
     '--seeds: 0, 3 given more than once (a seed flies the same runs again); give each seed '
     'once'),
    (['fly', '--seed', '-1'], '--seed: -1 is outside the allowed range [0, 4294967295]'),
    (['fly', '--out-dir', '{file}'], "--out-dir: '{file}' is not a directory"),
    (['fly', '--true-cd0', '0'], '--true-cd0: 0 is outside the allowed range (0, 0.2]'),
    (['fly', '--true-cd0', '0.5'], '--true-cd0: 0.5 is outside the allowed range (0, 0.2]'),
    (['fly', '--noise-std', '-1'], '--noise-std: -1.0 is outside the allowed range'),
    (['fly', '--record', '{dir}'], 'exists; pass --overwrite to replace its bag'),
    (['fly', '--record', '{file}'], "--record: '{file}' is not a directory"),
    (['sitl', '--duration', '-5'], '--duration: -5.0 is outside the allowed range (0, 1e+07]'),
    (['sitl', '--duration', '0'], '--duration: 0 is outside the allowed range (0, 1e+07]'),
    (['sitl', '--log', 'no/such/x.json'], "--log: the directory 'no/such' of 'no/such/x.json'"),
    (['sitl', '--log', '{tmp}'], 'is a directory, expected a file'),
    (['sitl', '--connect', '0.0.0.0:14999'],
     "--connect: '0.0.0.0:14999' is not loopback-only (it reaches all interfaces)"),
    (['sitl', '--connect', 'udpin:0.0.0.0:14540'], 'not loopback-only'),
    (['sitl', '--connect', 'udpout:10.1.2.3:14540'], "not loopback-only (it reaches '10.1.2.3')"),
    (['sitl', '--connect', 'udpbcast:127.255.255.255:14550'], 'not loopback-only'),
    (['sitl', '--speed', '0'], '--speed: 0.0 is outside the allowed range [0.01, 100.0]'),
    (['sitl', '--sysid', '0'], '--sysid: 0 is outside the allowed range [1, 255]'),
    (['sitl', '--home', '91', '0', '0'], '--home LAT: 91.0 is outside the allowed range'),
    (['campaign', '{spec}', '--out', '{file}'], "--out: '{file}' is not a directory"),
    (['campaign', '{spec}', '--out', '/proc/c'], "--out: '/proc' is not writable (a file cannot "
     "be created there: "),
    (['campaign', '{spec}', '--out', '{tmp}/c', '--scheduler', 'notanaddress'],
     "--scheduler: 'notanaddress' is not a Dask scheduler address"),
    (['campaign', '{spec}', '--out', '{tmp}/c', '--scheduler', 'nosuch://h:1'],
     "--scheduler: unknown scheme 'nosuch'"),
    (['campaign', '{spec}', '--out', '{tmp}/c', '--workers', '0'],
     '--workers: 0 is outside the allowed range'),
    (['campaign', '{spec}', '--out', '{tmp}/c', '--scheduler', 'tcp://127.0.0.1:1',
      '--connect-timeout', '0'],
     '--connect-timeout: 0.0 is outside the allowed range [0.1, 3600.0]'),
    (['campaign', '{spec}', '--out', '{tmp}/c', '--connect-timeout', '5'],
     '--connect-timeout: only with --scheduler'),
]


def _bad_setup(tmp):
    """A file, a directory that holds a file and a valid campaign spec in ``tmp``: the
    substitutions of :data:`BAD`."""
    f = tmp / 'notes.txt'
    f.write_text('a file')
    d = tmp / 'rec'
    d.mkdir()
    (d / 'keep.txt').write_text('the user\'s file')
    spec = tmp / 'spec.yaml'
    spec.write_text(SPEC.format(config=CONFIG))
    return {'{tmp}': str(tmp), '{file}': str(f), '{dir}': str(d), '{spec}': str(spec)}


def _sub(a, subs):
    for k, v in subs.items():
        a = a.replace(k, v)
    return a


def _listing(tmp):
    return sorted(p.relative_to(tmp) for p in tmp.rglob('*'))


@pytest.fixture(scope='module')
def refused(request, tmp_path_factory):
    """The commands of the selected cases of the two tests below, started at once in the
    background (tests/background.py), each in a directory of its own set up before it
    starts: ``refused.cases[nodeid]`` = (directory, substitutions, its files before)."""
    with Commands(env={'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}) as bg:
        bg.cases = {}
        for item in request.session.items:
            if getattr(item, 'module', None) is None or item.module.__name__ != __name__:
                continue
            if item.originalname == 'test_bad_options_are_refused_before_any_work':
                tmp = tmp_path_factory.mktemp('refused')
                subs = _bad_setup(tmp)
                args = [_sub(a, subs) for a in item.callspec.params['args']]
            elif item.originalname == 'test_ipopt_options_are_checked_at_load_time':
                tmp = tmp_path_factory.mktemp('ipopt')
                subs = {}
                args = ['solve', '--case', '0', '--config',
                        config_with(tmp, item.callspec.params['old'], item.callspec.params['new'])]
            else:
                continue
            bg.cases[item.nodeid] = (tmp, subs, _listing(tmp))
            bg.start(item.nodeid, args, timeout=120)
        yield bg


@pytest.mark.parametrize('args, message', BAD, ids=[' '.join(a[:3]) for a, _ in BAD])
def test_bad_options_are_refused_before_any_work(refused, request, args, message):
    tmp_path, subs, before = refused.cases[request.node.nodeid]
    r = refused.result(request.node.nodeid)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert _sub(message, subs) in r.stderr, r.stderr[-2000:]
    assert 'Traceback' not in r.stderr
    assert r.stdout == ''
    for progress in ('case 0:', 'fly: case', 'plans solved', 'local cluster', 'sitl: t ='):
        assert progress not in r.stderr          # no solve, flight, cluster or vehicle ran
    assert _listing(tmp_path) == before
    assert (tmp_path / 'rec' / 'keep.txt').read_text() == 'the user\'s file'


SOLVER_BAD = [
    ('max_iter: 3000', 'max_iter: 3000\n  nosuch_option: 1', 'solver.nosuch_option: not an '
     'IPOPT option'),
    ('tol: 1.0e-8', 'tol: -1.0', "solver.tol: '-1' is not a valid setting (0 < (1e-08) <= +inf)"),
    ('max_iter: 3000', 'max_iter: many', 'solver.max_iter: wrong type for this option'),
    ('max_iter: 3000', 'max_iter: 3000\n  case2.nosuch: 3', 'solver.case2.nosuch: not an IPOPT '
     'option'),
    ('max_iter: 3000', 'max_iter: 3000\n  case7.tol: 1.0e-3', 'solver.case7.tol: per-case '
     'options are case0.<option> ... case3.<option>'),
    ('max_iter: 3000', 'max_iter: 3000\n  start.nosuch: 3', 'solver.start.nosuch: not an IPOPT '
     'option'),
    ('max_iter: 3000', 'max_iter: 3000\n  start.case1.tol: 1.0e-3', 'solver.start.case1.tol: '
     'start options are start.<option>'),
    ('max_iter: 3000', 'max_iter: 3000\n  linear_solver: nosuch',
     "solver.linear_solver: 'nosuch' is not a valid setting (valid: ma27"),
    ('print_level: 0', 'print_level: 5.5', 'solver.print_level: 5.5 is outside the allowed '
     'range [0, 12]'),
    # a valid setting whose library IPOPT loads only when it starts (CasADi's wheels ship
    # no HSL: the solve would stop with Invalid_Option)
    ('max_iter: 3000', 'max_iter: 3000\n  linear_solver: ma27',
     'solver.linear_solver: refused by IPOPT when it starts: libhsl'),
]


@pytest.mark.parametrize('old, new, message', SOLVER_BAD, ids=[m.split(':')[0] + m.split(':')[1]
                                                               for _, _, m in SOLVER_BAD])
def test_ipopt_options_are_checked_at_load_time(refused, request, old, new, message):
    if 'ma27' in new and ctypes.util.find_library('hsl'):
        pytest.skip('HSL is installed here: ma27 is a solver IPOPT can load')
    r = refused.result(request.node.nodeid)
    assert r.returncode == 2, r.stderr[-2000:]
    assert message in r.stderr, r.stderr[-2000:]
    assert 'Traceback' not in r.stderr and 'case 0:' not in r.stderr


def test_solver_output_never_reaches_stdout_under_json(tmp_path):
    cfg = config_with(tmp_path, 'print_level: 0', 'print_level: 5')
    r = run('solve', '--case', '0', '--nodes', '20', '--config', cfg, '--json', timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)                          # exactly one JSON object
    assert out['status'] == 'Solve_Succeeded'
    assert 'Number of Iterations' in r.stderr           # IPOPT's report went to stderr


# ------------------------------------------------------------------------- exit codes
def test_fly_without_a_plan_exits_3(tmp_path):
    # no climb of 70 m in 3 s: the flown plan's tf bound (flight.final_time_upper) too
    cfg = config_with(tmp_path, 'final_time: {lower: 1.0, upper: 10.0, guess: 9.0}',
                      'final_time: {lower: 1.0, upper: 3.0, guess: 2.0}')
    cfg.write_text(cfg.read_text().replace('final_time_upper: 12.0', 'final_time_upper: 3.0'))
    r = run('fly', '--case', '0', '--config', cfg, '--out-dir', '', timeout=300)
    assert r.returncode == 3, r.stderr[-2000:]
    assert 'no plan' in r.stderr and 'Traceback' not in r.stderr


FLY_FAILS = r'''
import sys
from robust_traj_ros.apps import cli, fly
def failed(**kw):
    return {"case": 3, "mode": "predicted", "tf": 9.0, "flight_time_s": 2.0, "x_dev_max_m": 1.0,
            "final_error": {}, "controls_within_bounds": True, "controls_rate_excess": {},
            "watchdog_events": [], "sim_failure": "t=2.0 s: airspeed V=0.9 m/s <= v_min"}
fly.fly = failed
sys.exit(cli.main(["fly", "--out-dir", ""]))
'''


def test_fly_with_a_simulation_failure_exits_4():
    r = subprocess.run([sys.executable, '-c', FLY_FAILS], capture_output=True, text=True,
                       timeout=120, cwd=str(REPO), env=ENV)
    assert r.returncode == 4, r.stderr[-2000:]
    assert 'SIMULATION FAILED' in r.stdout


def test_sitl_exits_0_at_the_end_of_its_duration_and_1_without_a_link(tmp_path):
    log = tmp_path / 'log.json'
    r = run('sitl', '--duration', '0.5', '--speed', '5', '--connect',
            'udpout:127.0.0.1:9', '--log', log, '--json', timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)['t'] >= 0.5
    assert json.loads(log.read_text())['history']
    with socket.socket() as busy:                       # a TCP port that is taken
        busy.bind(('127.0.0.1', 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = run('sitl', '--connect', f'tcpin:127.0.0.1:{port}', '--duration', '1',
                timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    assert 'cannot open MAVLink connection' in r.stderr and 'Traceback' not in r.stderr


COMPARE_FIGURES = sorted(['deviation.png', 'case0_states_controls.png',
                          'case1_states_controls.png', 'case2_states_controls.png',
                          'case2_gains.png', 'case3_states_controls.png', 'case3_gains.png',
                          'sensitivities.png'])


def test_two_compares_into_one_out_dir_the_second_is_refused_naming_the_lock(tmp_path):
    """Two ``compare`` runs into one --out-dir wrote their figures into it at once, each
    one's mixed with the other's. The --out-dir is now locked from before the solves: the
    second run is refused (exit status 2, naming the lock file and its holder) before it
    solves anything, the first ends normally with its figures and leaves no lock file or
    temporary directory."""
    from robust_traj_ros.ros.isolation import DirectoryLock
    out = tmp_path / 'cmp'
    args = [sys.executable, '-m', 'robust_traj_ros.apps.cli', 'compare', '--nodes', '20',
            '--out-dir', str(out)]
    first = subprocess.Popen([*args, '--json'], cwd=str(REPO), env=ENV, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             start_new_session=True)
    lines, rest = [], ''
    try:
        for line in first.stderr:                   # (the solves start after the lock)
            lines.append(line)
            if line.startswith('case 0:'):
                break
        else:
            pytest.fail('the first compare ended before its solves\n' + ''.join(lines))
        second = subprocess.run(args, capture_output=True, text=True, timeout=300,
                                cwd=str(REPO), env=ENV)
        stdout, rest = first.communicate(timeout=600)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(first.pid, signal.SIGKILL)
    lock = out / DirectoryLock.NAME
    assert second.returncode == 2, second.stderr[-3000:]
    assert (f"robust-traj compare: --out-dir: {str(out)!r} is in use by another run (process "
            f"{first.pid} holds its lock file {str(lock)!r}); choose another directory"
            in second.stderr), second.stderr[-3000:]
    assert 'case 0:' not in second.stderr and 'Traceback' not in second.stderr
    assert second.stdout == ''
    assert first.returncode == 0, (''.join(lines) + rest)[-3000:]
    summary = json.loads(stdout)
    assert sorted(Path(p).name for p in summary['figures']) == COMPARE_FIGURES
    assert all(Path(p).parent == out for p in summary['figures'])
    assert sorted(p.name for p in out.iterdir()) == COMPARE_FIGURES     # no lock, no temp


#: ``robust-traj ARGS`` on a disk that fills up when case2_gains.png is written (in every
#: process that draws: the figure workers are forked copies)
COMPARE_DISK_FULL = r'''
import errno, sys
from pathlib import Path
from robust_traj_ros.core import atomic
real = atomic.atomic_open
def full(path, *args, **kwargs):
    if Path(path).name == "case2_gains.png":
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    return real(path, *args, **kwargs)
atomic.atomic_open = full
from robust_traj_ros.apps.cli import main
sys.exit(main(sys.argv[1:]))
'''


@pytest.mark.parametrize('where', ['new', 'earlier'])
def test_a_compare_whose_figure_cannot_be_written_leaves_its_out_dir_as_it_was(tmp_path,
                                                                              where):
    """A figure that cannot be written (a full disk) left the figures drawn before it in
    the --out-dir, beside an earlier compare's. Now none of the new figures is moved in:
    exit status 6, the table printed with a line naming the figure and the system's
    reason and saying the figures there are unchanged; the directory holds exactly what it
    held (a new one is removed), no lock file, no temporary directory."""
    out = tmp_path / 'cmp'
    if where == 'earlier':
        out.mkdir()
        for name in COMPARE_FIGURES:
            (out / name).write_bytes(b'an earlier figure')
    before = sorted(p.name for p in out.iterdir()) if out.exists() else None
    r = subprocess.run([sys.executable, '-c', COMPARE_DISK_FULL, 'compare', '--nodes', '20',
                        '--out-dir', str(out)], capture_output=True, text=True, timeout=600,
                       cwd=str(REPO), env=ENV)
    assert r.returncode == 6, r.stderr[-3000:]
    assert 'Traceback' not in r.stderr, r.stderr[-3000:]
    assert (f'figures not written: cannot write {out / "case2_gains.png"}: No space left on '
            f'device' in r.stdout), r.stdout[-3000:]
    assert f'the figures in {out} are unchanged' in r.stderr, r.stderr[-3000:]
    assert '\n   3  predicted' in r.stdout                   # the table is printed
    if before is None:
        assert not out.exists(), sorted(p.name for p in out.iterdir())
    else:
        assert sorted(p.name for p in out.iterdir()) == before
        assert all((out / n).read_bytes() == b'an earlier figure' for n in COMPARE_FIGURES)


def test_campaign_with_failed_batches_exits_4(tmp_path):
    pytest.importorskip('distributed')
    markers = tmp_path / 'markers'
    spec = tmp_path / 'spec.yaml'
    spec.write_text(SPEC.format(config=CONFIG) + f'fault_injection: {{marker_dir: {markers}, '
                    'batches: [{batch: 1, action: raise, times: 2}]}\n')
    r = run('campaign', spec, '--workers', '1', '--out', tmp_path / 'out', '--json',
            timeout=600)
    assert r.returncode == 4, r.stderr[-3000:]
    assert [b['batch'] for b in json.loads(r.stdout)['failed_batches']] == [1]


def test_campaign_with_an_unreachable_scheduler_exits_5(tmp_path):
    """Given up after ``--connect-timeout`` (2 s here, not the default 20 s)."""
    pytest.importorskip('distributed')
    spec = tmp_path / 'spec.yaml'
    spec.write_text(SPEC.format(config=CONFIG))
    with socket.socket() as s:                          # a port nobody listens on
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    r = run('campaign', spec, '--scheduler', f'tcp://127.0.0.1:{port}', '--connect-timeout',
            '2', '--out', tmp_path / 'out', timeout=300)
    assert r.returncode == 5, r.stderr[-2000:]
    assert 'cannot connect' in r.stderr, r.stderr[-2000:]
    assert 'within 2 s (--connect-timeout)' in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / 'out').exists()              # nothing written


@pytest.mark.ros
@pytest.mark.parametrize('content, message', [
    (None, 'no such file'),
    ('controller:\n  rate_hz: 50\n', 'Cannot have a value before ros__parameters')])
def test_a_bad_params_file_is_a_clear_error_not_a_traceback(tmp_path, content, message):
    pytest.importorskip('rclpy')
    params = tmp_path / 'params.yaml'
    if content is not None:
        params.write_text(content)
    r = subprocess.run([sys.executable, '-c', 'import sys; from robust_traj_ros.nodes.controller'
                        ' import main; sys.exit(main())', '--ros-args', '--params-file',
                        str(params)], capture_output=True, text=True, timeout=120, env=ENV)
    assert r.returncode == 1, r.stderr[-2000:]
    assert 'invalid arguments' in r.stderr and message in r.stderr, r.stderr[-2000:]
    assert 'Traceback' not in r.stderr


def test_every_command_lists_its_exit_codes_in_its_help():
    from robust_traj_ros.apps import cli
    ap = cli.build_parser()
    sub = next(a for a in ap._actions if a.__class__.__name__ == '_SubParsersAction')
    own = {'solve': ['3 solver failure'], 'compare': ['3 solver failure'],
           'stress': ['3 solver failure'], 'fly': ['3 no plan', '4 simulation failure'],
           'sitl': ['1 a link could not be opened'], 'campaign': ['4 finished with failed',
                                                                 '5 the cluster'],
           'jsbsim': []}
    for name, parser in sub.choices.items():
        text = ' '.join(parser.format_help().split())
        for code in ['0 success', '2 configuration error', '130 / 143 interrupted'] + own[name]:
            assert code in text, (name, code)
