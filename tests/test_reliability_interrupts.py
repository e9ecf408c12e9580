"""SIGINT and SIGTERM at any point of any command: the process ends at once with 130 / 143,
without a traceback, and every output it was writing is complete or absent.

Each command runs as ``robust-traj`` in a subprocess; the signal is sent when a chosen line
appears on its stderr (a phase: imports, IPOPT solving, validation, figures, flight, a
campaign batch, a running vehicle) plus a delay. IPOPT does not look at Python's signals:
the commands run on a worker thread and the main thread ends the process (see
``robust_traj_ros.apps.common``), so a 5-13 s solve does not delay the exit. Checked after
the exit: the exit status, no ``Traceback``, stdout empty or one whole JSON object, no
temporary file (``.*.tmp-*``) left, every output file that exists loads (plan, PNG, JSON,
Parquet), a recording that was started is gone, no worker process of a campaign is left,
the ``--out-dir`` of ``fly`` and ``compare`` is as it was (no lock file, no temporary
directory; a new one removed, an existing one with the files it had) and the next ``fly``
into it runs; an ``--out-dir`` whose holder was killed by SIGKILL is free at once.
The time from the signal to the exit is bounded here by 3 s (liveness: the solves and
flights interrupted take longer); the measured times are in docs/reliability.md.
"""

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'uav_climb.yaml'
ENV = dict(os.environ, MPLBACKEND='Agg', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
           PYTHONUNBUFFERED='1')
EXIT_BOUND_S = 3.0
CODES = {'INT': 130, 'TERM': 143}


def _children_of(pid: int) -> list[int]:
    """The child processes of ``pid`` (of every thread of it)."""
    pids = []
    for task in Path(f'/proc/{pid}/task').glob('*'):
        try:
            pids += [int(p) for p in (task / 'children').read_text().split()]
        except OSError:
            pass
    return pids


class Run:
    """``robust-traj ARGS`` with stderr read line by line on a thread."""

    def __init__(self, args, cwd, module='robust_traj_ros.apps.cli', code=None):
        how = ['-c', code] if code else ['-m', module]      # code: python -c CODE ARGS
        self.proc = subprocess.Popen([sys.executable, *how,
                                      *map(str, args)], cwd=str(cwd), env=ENV,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.err: list[str] = []
        self.out = ''
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self._o = threading.Thread(target=self._read_out, daemon=True)
        self._o.start()

    def _read(self):
        for line in self.proc.stderr:
            self.err.append(line)

    def _read_out(self):
        self.out = self.proc.stdout.read()

    def wait_for(self, text, timeout=240.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in ln for ln in self.err):
                return
            if self.proc.poll() is not None:
                pytest.fail(f'ended before {text!r}: rc {self.proc.returncode}\n'
                            + ''.join(self.err[-30:]))
            time.sleep(0.01)
        self.kill()
        pytest.fail(f'no {text!r} within {timeout} s\n' + ''.join(self.err[-30:]))

    def children(self) -> list[int]:
        return _children_of(self.proc.pid)

    def descendants(self) -> list[int]:
        """Every process below this one (children, theirs, ...)."""
        found, todo = [], [self.proc.pid]
        while todo:
            kids = _children_of(todo.pop())
            found += kids
            todo += kids
        return found

    def signal(self, name) -> float:
        t0 = time.monotonic()
        self.proc.send_signal(getattr(signal, f'SIG{name}'))
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail('did not end within 30 s of the signal\n' + ''.join(self.err[-30:]))
        dt = time.monotonic() - t0
        self._t.join(5)
        self._o.join(5)
        return dt

    def kill(self):
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _check_outputs(root: Path):
    """No temporary file; every output that exists is whole."""
    leftovers = [p for p in root.rglob('.*.tmp-*')]
    assert not leftovers, leftovers
    for p in root.rglob('*'):
        if p.suffix == '.png':
            data = p.read_bytes()
            assert data[:8] == b'\x89PNG\r\n\x1a\n' and data[-8:-4] == b'IEND', p
        elif p.suffix == '.npz':
            from robust_traj_ros.core.ocp.plan import Plan
            Plan.load(p)
        elif p.suffix == '.json':
            json.loads(p.read_text())
        elif p.suffix == '.parquet':
            import pyarrow.parquet as pq
            pq.read_table(p)


def _alive(pids, wait_s=5.0) -> list[int]:
    """The processes of ``pids`` still running (not zombies) after up to ``wait_s``."""
    end = time.monotonic() + wait_s
    alive = list(pids)
    while alive and time.monotonic() < end:
        alive = [p for p in alive if Path(f'/proc/{p}').exists()
                 and 'Z' not in Path(f'/proc/{p}/stat').read_text().split()[2]]
        time.sleep(0.05)
    return alive


def _check_ended(run: Run, sig: str, dt: float):
    err = ''.join(run.err)
    assert run.proc.returncode == CODES[sig], (run.proc.returncode, err[-3000:])
    assert 'Traceback' not in err, err[-3000:]
    assert f'interrupted by SIG{sig}' in err
    assert run.out.strip() == '' or json.loads(run.out) is not None
    assert dt < EXIT_BOUND_S, f'{dt:.2f} s from the signal to the exit'
    print(f'exit {dt:.3f} s after SIG{sig}')


CASES = [   # (id, arguments, the stderr line to wait for, delay after it [s], signal)
    ('solve-imports', ['solve', '--case', '3', '--nodes', '300', '--out', '{o}/p.npz'],
     None, 0.3, 'TERM'),
    ('solve-ipopt', ['solve', '--case', '3', '--nodes', '400', '--out', '{o}/p.npz', '--json'],
     'case 3: IPOPT', 1.0, 'INT'),
    ('compare-solves', ['compare', '--nodes', '60', '--out-dir', '{o}/fig'], 'case 0:', 0.0,
     'TERM'),
    ('compare-figures', ['compare', '--nodes', '30', '--out-dir', '{o}/fig'],
     'figures to', 0.4, 'INT'),
    ('stress-flights', ['stress', '--nodes', '30', '--seeds', '0', '1', '--json'],
     'runs flown in', 0.1, 'INT'),
    ('fly-solve', ['fly', '--out-dir', '{o}/fly', '--record', '{o}/rec', '--json'],
     'waiting_for_reference', 1.5, 'TERM'),
    ('fly-flight', ['fly', '--out-dir', '{o}/fly', '--record', '{o}/rec'], 'flying ...', 0.3,
     'INT'),
    # the figures are drawn by worker processes: they are stopped and leave no file behind
    ('fly-figures', ['fly', '--case', '0', '--hold-time', '0', '--out-dir', '{o}/fly'],
     'figures to', 0.3, 'TERM'),
]


@pytest.mark.parametrize('sig, delays', [('INT', (0.3, 0.7, 1.1)), ('TERM', (0.5, 0.9))])
def test_a_planner_node_stopped_while_its_nlp_builds_ends_with_the_signal(tmp_path, sig,
                                                                          delays):
    """The planner node (``planner_node``, not a ``robust-traj`` command: it ends through
    the interpreter's own exit) signalled while case 3's NLP builds in its thread beside
    the case-0 start: the solve stops, the build finishes, the node ends with 130 / 143.
    With the build on a daemon thread the process aborted in CasADi during the
    interpreter's finalization (status 134, "pure virtual method called") at some of
    these delays."""
    for delay in delays:
        run = Run([], tmp_path, module='robust_traj_ros.nodes.planner')
        try:
            run.wait_for('solving case 3')
            time.sleep(delay)
            run.signal(sig)
        finally:
            run.kill()
        err = ''.join(run.err)
        assert run.proc.returncode == CODES[sig], (delay, run.proc.returncode, err[-3000:])
        assert 'terminate called' not in err and 'Traceback' not in err, err[-3000:]


@pytest.mark.parametrize('name, args, marker, delay, sig', CASES, ids=[c[0] for c in CASES])
def test_a_signal_ends_the_command_at_once(tmp_path, name, args, marker, delay, sig):
    out = tmp_path / 'out'
    out.mkdir()
    run = Run([a.replace('{o}', str(out)) for a in args], tmp_path)
    try:
        if marker:
            run.wait_for(marker)
        time.sleep(delay)
        if run.proc.poll() is not None:
            pytest.fail(f'{name}: ended before the signal\n' + ''.join(run.err[-20:]))
        below = run.descendants()
        dt = run.signal(sig)
    finally:
        run.kill()
    _check_ended(run, sig, dt)
    if name.startswith('fly'):          # fly's figure process (and its worker) is gone too
        assert not _alive(below), f'{name}: processes of the command outlived it'
        assert below, f'{name}: no figure process'
    if name.endswith('figures'):        # no figure worker outlives the command
        files = sorted(out.rglob('*'))
        time.sleep(2.0)
        assert sorted(out.rglob('*')) == files
    _check_outputs(out)
    if 'fly' in name:
        assert not (out / 'rec').exists()           # the recording it had started is gone


def test_the_figure_process_of_a_killed_fly_ends_by_itself(tmp_path):
    """SIGKILL leaves fly no time to clean up: its figure process sees the job pipe close
    and exits without drawing."""
    out = tmp_path / 'out'
    run = Run(['fly', '--case', '0', '--out-dir', out], tmp_path)
    below = []
    try:
        run.wait_for('flying ...')
        below = run.descendants()
        os.kill(run.proc.pid, signal.SIGKILL)          # the command alone, not its group
        run.proc.wait(timeout=30)
        assert below
        assert not _alive(below, wait_s=10.0)
    finally:
        run.kill()
        for pid in below:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert not list(out.glob('*.png')) and not list(out.glob('.*.tmp-*'))


def _png(seed: int) -> bytes:
    """A small whole PNG file of its own (the figures of an earlier flight)."""
    import io

    import PIL.Image
    buf = io.BytesIO()
    PIL.Image.new('RGB', (4, 4), (seed, 0, 0)).save(buf, format='png')
    return buf.getvalue()


FLY_FIGURES = ['controls.png', 'deviation.png', 'estimate.png', 'states.png', 'track.png']


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _listing(d: Path) -> dict:
    """Every entry of ``d``, hidden ones included: name -> (inode, digest of the bytes)."""
    return {p.name: (p.stat().st_ino, _digest(p.read_bytes()) if p.is_file() else None)
            for p in d.iterdir()}


def _draws_and_waits(function: str) -> str:
    """``robust-traj ARGS`` whose figures, once ``plots.<function>`` has written every one,
    wait (before they are answered for or moved into place): an interrupt then comes after
    all the figures are drawn."""
    return f'''
import sys, time
from robust_traj_ros.apps import plots
real = plots.{function}
def drawn_then_waits(*args, **kwargs):
    paths = real(*args, **kwargs)
    print("test: every figure written", file=sys.stderr, flush=True)
    time.sleep(120)
    return paths
plots.{function} = drawn_then_waits
from robust_traj_ros.apps.cli import main
sys.exit(main(sys.argv[1:]))
'''


def _interrupted_into(tmp_path, out: Path, earlier, args, code, marker: str, delay: float,
                      sig: str) -> None:
    """``robust-traj ARGS`` (or ``code`` with them) into ``out``, which holds the figures
    ``earlier`` of an earlier run (none: ``out`` does not exist), interrupted by ``sig``
    ``delay`` s after the line ``marker``: the interrupt's exit status and message, no
    summary, no process left, and ``out`` as it was (removed if the run created it)."""
    if earlier:
        out.mkdir()
        for i, name in enumerate(earlier):
            (out / name).write_bytes(_png(i))
    before = _listing(out) if out.exists() else None
    run = Run(args, tmp_path, code=code)
    try:
        run.wait_for(marker)
        time.sleep(delay)
        if run.proc.poll() is not None:
            pytest.fail('ended before the signal\n' + ''.join(run.err[-20:]))
        below = run.descendants()
        run.signal(sig)
    finally:
        run.kill()
    err = ''.join(run.err)
    assert run.proc.returncode == CODES[sig], (run.proc.returncode, err[-3000:])
    assert f'interrupted by SIG{sig}' in err and 'Traceback' not in err, err[-3000:]
    assert run.out == ''                          # no summary of an interrupted run
    assert not _alive(below)                      # no figure worker outlives it
    if before is None:
        assert not out.exists(), sorted(p.name for p in out.iterdir())
    else:
        assert _listing(out) == before, sorted(_listing(out))


#: fly's figure process waits once it has written every figure
FLY_DRAWS_AND_WAITS = _draws_and_waits('flight_figures')


@pytest.mark.parametrize('where, hold, marker, delay, sig', [   # (the flight: 5 s past tf)
    ('new', '5', 'flying to tf', 0.3, 'INT'),
    ('earlier', '5', 'flying to tf', 0.3, 'TERM'),
    ('earlier', '0', 'figures to', 0.3, 'TERM'),
    ('earlier', '0', 'figures to', 0.3, 'INT'),
    ('earlier', '0', 'test: every figure written', 0.0, 'TERM'),
])
def test_an_interrupted_fly_leaves_its_out_dir_as_it_was(tmp_path, where, hold, marker, delay,
                                                         sig):
    """An interrupted ``fly`` left its --out-dir behind with the lock file in it (naming the
    dead process), and, interrupted among the figures, some figures of its own beside the
    earlier flight's. Now the lock file goes with the run, an --out-dir the run created
    is removed, and one that held an earlier flight's figures holds exactly those (the new
    figures are moved in together at the end, also when all of them were drawn before the
    interrupt); the next ``fly`` into it writes its five."""
    out = tmp_path / 'fly'
    _interrupted_into(tmp_path, out, where == 'earlier' and FLY_FIGURES,
                      ['fly', '--case', '0', '--hold-time', hold, '--out-dir', out, '--json'],
                      FLY_DRAWS_AND_WAITS if marker.startswith('test:') else None, marker,
                      delay, sig)
    # the next flight into it is not refused and leaves its figures, and nothing else
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--case', '0',
                        '--hold-time', '0', '--out-dir', str(out), '--json'],
                       capture_output=True, text=True, timeout=300, env=ENV, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(Path(f).name for f in json.loads(r.stdout)['figures']) == FLY_FIGURES
    after = _listing(out)
    assert sorted(after) == FLY_FIGURES
    assert all(after[n][1] != _digest(_png(i)) for i, n in enumerate(FLY_FIGURES))
    _check_outputs(out)


def test_an_interrupted_fly_recording_into_its_new_out_dir_leaves_nothing(tmp_path):
    """``fly --out-dir D --record D/bag`` interrupted mid-flight: the bag is removed before
    the --out-dir is closed, so the directory the run created goes as well (it was left
    behind, empty: the bag was still in it when the --out-dir was closed)."""
    out = tmp_path / 'fly'
    _interrupted_into(tmp_path, out, None, ['fly', '--case', '0', '--out-dir', out,
                                            '--record', out / 'bag', '--json'],
                      None, 'flying to tf', 0.3, 'INT')


KILLED_HOLDER = r'''
import os, signal, sys, time
from robust_traj_ros.ros.isolation import DirectoryLock
lock = DirectoryLock(sys.argv[1])
r, w = os.pipe()
child = os.fork()
if child == 0:                      # a process the holder started, outliving it
    os.write(w, b"up")              # (os.fork has returned in the child)
    time.sleep(120)
    os._exit(0)
os.read(r, 2)
print(child, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
'''


def test_a_lock_holder_killed_by_sigkill_leaves_its_out_dir_free(tmp_path):
    """SIGKILL leaves the holder no time to release its --out-dir; the kernel drops its
    ``flock``, but a process it had forked (fly's figure process, drawing on) kept a copy
    of the lock's descriptor, and the next ``fly`` was refused in the name of the dead
    process until that one ended. A forked child now closes its copy: the lock is free
    once the holder is dead. A live holder is named with the lock file."""
    from robust_traj_ros.ros.isolation import DirectoryInUseError, DirectoryLock
    out = tmp_path / 'out'
    r = subprocess.Popen([sys.executable, '-c', KILLED_HOLDER, str(out)], stdout=subprocess.PIPE,
                         text=True, env=ENV, cwd=str(REPO), start_new_session=True)
    child = None
    try:
        child = int(r.stdout.readline())
        assert r.wait(timeout=60) == -signal.SIGKILL
        assert Path(f'/proc/{child}').exists()                    # it still runs
        assert (out / DirectoryLock.NAME).exists()                # the file is left ...
        lock = DirectoryLock(out)                                 # ... and free
        try:
            with pytest.raises(DirectoryInUseError) as e:
                DirectoryLock(out)
            assert str(e.value) == (
                f"--out-dir: {str(out)!r} is in use by another run (process {os.getpid()} "
                f"holds its lock file {str(out / DirectoryLock.NAME)!r}); choose another "
                "directory")
        finally:
            lock.release()
        assert not (out / DirectoryLock.NAME).exists()            # released: removed
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(r.pid, signal.SIGKILL)
        if child is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child, signal.SIGKILL)


def test_a_fly_killed_among_its_figures_leaves_its_out_dir_to_the_next(tmp_path):
    """``fly`` killed by SIGKILL while its figure process draws: the figure process does not
    keep the --out-dir locked, and the next ``fly`` into it takes it over: it removes what
    the killed one left (its lock file, its figures' temporary directory) and writes its
    own figures."""
    from robust_traj_ros.ros.isolation import DirectoryLock
    out = tmp_path / 'out'
    run = Run(['fly', '--case', '0', '--hold-time', '0', '--out-dir', out], tmp_path)
    below = []
    try:
        run.wait_for('figures to')
        time.sleep(0.3)
        below = run.descendants()
        os.kill(run.proc.pid, signal.SIGKILL)          # the command alone, not its group
        run.proc.wait(timeout=30)
        assert below
        DirectoryLock(out).release()                   # free at once, figures drawn or not
    finally:
        run.kill()
        for pid in below:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--case', '0',
                        '--hold-time', '0', '--out-dir', str(out), '--json'],
                       capture_output=True, text=True, timeout=300, env=ENV, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == FLY_FIGURES
    _check_outputs(out)


COMPARE_FIGURES = sorted(['deviation.png', 'case0_states_controls.png',
                          'case1_states_controls.png', 'case2_states_controls.png',
                          'case2_gains.png', 'case3_states_controls.png', 'case3_gains.png',
                          'sensitivities.png'])
#: compare's figures wait, once every one is written, before they are moved into place
COMPARE_DRAWS_AND_WAITS = _draws_and_waits('render')
#: ``robust-traj ARGS`` that says on stderr when each figure is written (by this process or
#: a figure worker forked from it): an interrupt then comes among the figures
COMPARE_TELLS_EACH_FIGURE = r'''
import sys
from pathlib import Path
from robust_traj_ros.apps import plots
real = plots.save
def told(fig, path):
    written = real(fig, path)
    print(f"test: figure {Path(path).name} written", file=sys.stderr, flush=True)
    return written
plots.save = told
from robust_traj_ros.apps.cli import main
sys.exit(main(sys.argv[1:]))
'''


@pytest.mark.parametrize('where, marker, delay, sig', [
    ('new', 'figures to', 0.4, 'INT'),
    ('earlier', 'figures to', 0.4, 'TERM'),
    ('new', 'test: figure', 0.0, 'TERM'),
    ('earlier', 'test: figure', 0.0, 'INT'),
    ('earlier', 'test: every figure written', 0.0, 'TERM'),
])
def test_an_interrupted_compare_leaves_its_out_dir_as_it_was(tmp_path, where, marker, delay,
                                                             sig):
    """``compare`` interrupted among its figures (before the first is written, after one,
    after all of them) kept the ones it had written, mixed with an earlier compare's, and
    took no lock. Its --out-dir is now handled as fly's: locked
    from before the solves, the figures drawn into a temporary directory and moved in
    together; an interrupt leaves a new directory removed and an earlier one with exactly
    its files (no lock file, no temporary directory)."""
    out = tmp_path / 'cmp'
    code = {'test: figure': COMPARE_TELLS_EACH_FIGURE,
            'test: every figure written': COMPARE_DRAWS_AND_WAITS}.get(marker)
    _interrupted_into(tmp_path, out, where == 'earlier' and COMPARE_FIGURES,
                      ['compare', '--nodes', '20', '--out-dir', out], code, marker, delay, sig)


def test_a_compare_killed_among_its_figures_leaves_its_out_dir_to_the_next(tmp_path):
    """``compare`` killed by SIGKILL while it draws leaves its lock file (unlocked) and its
    figures' temporary directory; the next run into the directory takes both over: the
    lock is free at once, and the temporary directory goes when the lock's holder
    closes it."""
    from robust_traj_ros.apps.common import OutDir
    from robust_traj_ros.ros.isolation import DirectoryLock
    out = tmp_path / 'cmp'
    out.mkdir()
    (out / 'deviation.png').write_bytes(_png(1))
    run = Run(['compare', '--nodes', '20', '--out-dir', out], tmp_path,
              code=COMPARE_TELLS_EACH_FIGURE)
    below = []
    try:
        run.wait_for('test: figure')
        below = run.descendants()
        os.killpg(run.proc.pid, signal.SIGKILL)        # the command and its figure workers
        run.proc.wait(timeout=30)
    finally:
        run.kill()
        for pid in below:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert (out / DirectoryLock.NAME).exists()
    with OutDir(out) as next_run:                      # taken at once
        assert not list(out.glob('.figures.tmp-*'))    # the killed run's staging is gone
        assert next_run.lock.held
    assert sorted(p.name for p in out.iterdir()) == ['deviation.png']


@pytest.mark.parametrize('sig', ['TERM', 'INT'])
def test_sitl_stops_writes_its_log_and_exits_with_the_signal(tmp_path, sig):
    log = tmp_path / 'sitl.json'
    run = Run(['sitl', '--connect', 'udpout:127.0.0.1:9', '--log', log, '--json'], tmp_path)
    try:
        run.wait_for('robust-traj sitl: px4 fixed wing')
        time.sleep(1.0)
        dt = run.signal(sig)
    finally:
        run.kill()
    _check_ended(run, sig, dt)
    data = json.loads(log.read_text())              # complete
    assert data['history'] and data['summary']['t'] > 0.5
    assert json.loads(run.out)['t'] > 0.5           # the summary, whole
    _check_outputs(tmp_path)


pytest.importorskip('distributed')

SPEC = '''name: tiny
problem: {{config: {config}, overrides: {{ocp.nodes: 30}}}}
cases: [0, 3]
dispersions: {{CD0: {{dist: uniform}}}}
samples: 12
seed: 3
execution: {{batch_size: 2}}
report: {{figures: false}}
'''


def _campaign_with_parts(tmp_path, parts: int):
    """The small campaign ``SPEC`` started on one local worker, once ``parts`` batches are
    on disk (at most 120 s): (spec, out, run)."""
    spec = tmp_path / 'spec.yaml'
    spec.write_text(SPEC.format(config=CONFIG))
    out = tmp_path / 'out'
    run = Run(['campaign', spec, '--workers', '1', '--out', out], tmp_path)
    try:
        run.wait_for('local cluster:')
        end = time.monotonic() + 120
        while time.monotonic() < end and len(list((out / 'parts').glob('*.parquet'))) < parts:
            time.sleep(0.05)
    except BaseException:
        run.kill()
        raise
    return spec, out, run


def _resume_completes(spec, out, tmp_path) -> None:
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'campaign',
                        str(spec), '--workers', '1', '--out', str(out), '--resume', '--json'],
                       capture_output=True, text=True, timeout=600, env=ENV, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)['runs']['done'] == 24


@pytest.mark.parametrize('sig', ['INT', 'TERM'])
def test_campaign_ends_keeps_its_parts_and_leaves_no_worker(tmp_path, sig):
    spec, out, run = _campaign_with_parts(tmp_path, 2)
    try:
        children = run.children()
        dt = run.signal(sig)
    finally:
        run.kill()
    _check_ended(run, sig, dt)
    _check_outputs(out)
    assert children
    alive = _alive(children)
    # the worker processes are gone (the resource tracker ends by itself when its pipe does)
    workers = [p for p in alive if 'spawn_main' in Path(f'/proc/{p}/cmdline').read_text()]
    assert not workers, workers
    # and --resume completes from the parts on disk
    _resume_completes(spec, out, tmp_path)


def test_campaign_killed_by_sigkill_leaves_no_worker_and_resumes(tmp_path):
    """SIGKILL gives the command no chance to stop its local workers: each ends by itself,
    mid-batch, once the command is gone (distributed's worker processes exit when the pipe
    from their parent closes). The lock goes with the command and --resume completes."""
    spec, out, run = _campaign_with_parts(tmp_path, 1)
    try:
        workers = [p for p in run.children()
                   if 'spawn_main' in Path(f'/proc/{p}/cmdline').read_text()]
        os.kill(run.proc.pid, signal.SIGKILL)       # the command only, not its group
        run.proc.wait(timeout=30)
        alive = _alive(workers, wait_s=30.0)
    finally:
        run.kill()
    assert workers
    assert not alive, alive
    _resume_completes(spec, out, tmp_path)
