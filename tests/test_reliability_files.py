"""Files that are complete or absent, and plan files that load or raise PlanFileError.

* ``Plan.load`` raises :class:`PlanFileError` naming the entry for every malformed file:
  metadata (case "three", no ``stats``, meta a list, ...), arrays (strings, scalars, wrong
  shapes, NaN), the parameter interval (p_lb > p0, p_lb = p_ub), and files that are not
  plans at all; random mutations are fuzzed in ``tests/test_fuzz.py``.
* ``core.atomic``: a write that fails leaves the old file (or none) and no temporary file;
  an interrupt (:func:`discard`, in a subprocess: it keeps its lock until the process ends)
  removes the temporary file of a write under way, runs the hooks and lets no write finish;
  a directory counts as writable when a file can be created in it (``cannot_create_in``).
"""

import errno
import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from plan_cache import get_plan

from robust_traj_ros.core import atomic
from robust_traj_ros.core.ocp.plan import Plan, PlanFileError


@pytest.fixture(scope='module')
def plan_file(tmp_path_factory):
    path = tmp_path_factory.mktemp('plan') / 'case3.npz'
    get_plan(3).save(path)
    return path


def _rewrite(src, dst, meta=None, arrays=None, drop=()):
    with np.load(src, allow_pickle=False) as data:
        contents = {k: data[k] for k in data.files}
    m = json.loads(str(contents['meta']))
    if meta is not None:
        m = meta(m)
    contents['meta'] = np.array(m if isinstance(m, str) else json.dumps(m))
    for k, v in (arrays or {}).items():
        contents[k] = v
    for k in drop:
        contents.pop(k, None)
    with open(dst, 'wb') as fh:
        np.savez(fh, **contents)
    return dst


def _set(key, value):
    def f(m):
        m[key] = value
        return m
    return f


def _drop(key):
    def f(m):
        m.pop(key)
        return m
    return f


META_CASES = [
    ('case "three"', _set('case', 'three'), "meta 'case'"),
    ('case 7', _set('case', 7), "meta 'case'"),
    ('case true', _set('case', True), "meta 'case'"),
    ('case 3.0', _set('case', 3.0), "meta 'case'"),
    ('no case', _drop('case'), "meta 'case'"),
    ('no stats', _drop('stats'), "meta 'stats'"),
    ('stats a list', _set('stats', [1, 2]), "meta 'stats'"),
    ('stats with an unknown entry', lambda m: {**m, 'stats': {**m['stats'], 'x': 1}},
     "unknown entries ['x']"),
    ('stats iterations text', lambda m: {**m, 'stats': {**m['stats'], 'iterations': 'many'}},
     "meta 'stats'"),
    ('no method', _drop('method'), "meta 'method'"),
    ('method euler', _set('method', 'euler'), "meta 'method'"),
    ('state_names a string', _set('state_names', 'x'), "meta 'state_names'"),
    ('duplicate control names', _set('control_names', ['C_L', 'C_L', 'delta_T']),
     "duplicate names"),
    ('parameter_names missing', _drop('parameter_names'), "meta 'parameter_names'"),
    ('cost text', _set('cost', 'cheap'), "meta 'cost'"),
    ('cost with text', lambda m: {**m, 'cost': {'total': 'x'}}, "meta 'cost'"),
    ('config a list', _set('config', [1]), "meta 'config'"),
    ('versions a number', _set('versions', 3), "meta 'versions'"),
    ('meta a list', lambda m: [m], 'meta is a JSON list'),
    ('meta a number', lambda m: 3, 'meta is a JSON int'),
    ('meta null', lambda m: None, 'meta is a JSON NoneType'),
    ('meta not JSON', lambda m: '{"case": 3', 'corrupt meta data'),
    ('another format', _set('format', 'robust_traj_ros/plan/0'), 'not supported'),
    ('control names of another model', _set('control_names', ['a', 'b']), "field 'u'"),
]


@pytest.mark.parametrize('what, change, message', META_CASES, ids=[c[0] for c in META_CASES])
def test_malformed_meta_raises_plan_file_error(plan_file, tmp_path, what, change, message):
    bad = _rewrite(plan_file, tmp_path / 'bad.npz', meta=change)
    with pytest.raises(PlanFileError) as e:
        Plan.load(bad)
    assert message in str(e.value) and str(bad) in str(e.value)


def _arrays(plan_file):
    with np.load(plan_file) as d:
        return {k: d[k] for k in d.files}


ARRAY_CASES = [
    ('p_lb above p0', lambda a: {'p_lb': a['p0'] + 1e-4}, 'parameter interval inconsistent'),
    ('p_lb equal to p_ub', lambda a: {'p_lb': a['p_ub'].copy()},
     'parameter interval inconsistent'),
    ('p0 above p_ub', lambda a: {'p0': a['p_ub'] * 2}, 'parameter interval inconsistent'),
    ('t as text', lambda a: {'t': a['t'].astype(str)}, "array 't' has dtype"),
    ('x a scalar', lambda a: {'x': np.array(1.0)}, "array 'x'"),
    ('x transposed', lambda a: {'x': a['x'].T.copy()}, "field 'x' has shape"),
    ('NaN in K', lambda a: {'K': np.where(a['K'] == a['K'].flat[5], np.nan, a['K'])},
     "field 'K' contains NaN"),
    ('t going backwards', lambda a: {'t': a['t'][::-1].copy()}, 'strictly increasing'),
    ('complex u', lambda a: {'u': a['u'] + 0j}, "array 'u' has dtype"),
]


@pytest.mark.parametrize('what, change, message', ARRAY_CASES, ids=[c[0] for c in ARRAY_CASES])
def test_malformed_arrays_raise_plan_file_error(plan_file, tmp_path, what, change, message):
    bad = _rewrite(plan_file, tmp_path / 'bad.npz', arrays=change(_arrays(plan_file)))
    with pytest.raises(PlanFileError, match=message):
        Plan.load(bad)


@pytest.mark.parametrize('drop', ['x', 'p_ub', 'K', 'meta'])
def test_missing_entries_raise_plan_file_error(plan_file, tmp_path, drop):
    if drop == 'meta':
        with np.load(plan_file) as d:
            arrays = {k: d[k] for k in d.files if k != 'meta'}
        bad = tmp_path / 'bad.npz'
        np.savez(bad, **arrays)
    else:
        bad = _rewrite(plan_file, tmp_path / 'bad.npz', drop=[drop])
    with pytest.raises(PlanFileError, match=repr(drop) if drop != 'meta' else 'meta'):
        Plan.load(bad)


def test_files_that_are_not_plans_raise_plan_file_error(plan_file, tmp_path):
    data = plan_file.read_bytes()
    cases = {'empty': b'', 'random': bytes(range(256)) * 4, 'cut': data[:len(data) // 2],
             'text': b'case: 3\n'}
    for name, content in cases.items():
        p = tmp_path / f'{name}.npz'
        p.write_bytes(content)
        with pytest.raises(PlanFileError) as info:
            Plan.load(p)
        # (numpy's advice to load such a file "unsafely" as a pickle is not passed on)
        assert 'pickle' not in str(info.value), str(info.value)
    with pytest.raises(PlanFileError):
        Plan.load(tmp_path / 'missing.npz')
    with pytest.raises(PlanFileError):
        Plan.load(tmp_path)                                    # a directory
    z = tmp_path / 'zip.npz'                                   # a zip without arrays
    with zipfile.ZipFile(z, 'w') as f:
        f.writestr('readme.txt', 'no')
    with pytest.raises(PlanFileError):
        Plan.load(z)


def test_a_valid_plan_still_loads_bit_for_bit(plan_file):
    plan = get_plan(3)
    back = Plan.load(plan_file)
    for k in ('t', 'x', 'u', 'K', 'S', 'p0', 'p_lb', 'p_ub'):
        assert np.array_equal(getattr(plan, k), getattr(back, k)), k
    assert (back.case, back.method, back.stats) == (plan.case, plan.method, plan.stats)


# ------------------------------------------------------------------------ atomic files
def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / 'plan.npz'
    plan = get_plan(0)
    plan.save(target)
    before = target.read_bytes()

    def fail(fh, **arrays):
        fh.write(b'half a plan')
        raise OSError('disk full')
    monkeypatch.setattr(np, 'savez_compressed', fail)
    with pytest.raises(OSError, match='disk full'):
        plan.save(target)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['plan.npz']
    monkeypatch.undo()
    with pytest.raises(RuntimeError):
        with atomic.atomic_open(tmp_path / 'new.bin') as fh:
            fh.write(b'x')
            raise RuntimeError('stop')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['plan.npz']


def _figure(path):
    import matplotlib  # noqa: PLC0415 (this test only)
    matplotlib.use('Agg')
    from matplotlib.figure import Figure  # noqa: PLC0415
    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1])
    return atomic.save_figure(fig, path)


def test_a_file_set_replaces_an_earlier_runs_figures_and_keeps_other_files(tmp_path):
    """A run's figures replace the earlier run's as a set: the earlier figures the new set
    has no file for (``track.png`` of a model with a ground track, then one without; a
    `compare` into a `fly` directory) are removed with the commit, so the directory holds
    the figures of one run; a user's own files (a PNG PIL wrote, notes) are kept."""
    out = tmp_path / 'out'
    with atomic.FileSet(out) as fs:
        atomic.make_dirs(fs.staging)
        fs.commit([_figure(fs.staging / n) for n in ('deviation.png', 'track.png')])
    PIL = pytest.importorskip('PIL.Image')
    PIL.new('RGB', (2, 2)).save(out / 'mine.png')
    (out / 'notes.txt').write_text('kept')
    (out / 'broken.png').write_bytes(b'not a png')
    assert atomic.written_here(out / 'track.png')
    assert not atomic.written_here(out / 'mine.png')
    assert not atomic.written_here(out / 'broken.png')
    assert not atomic.written_here(out / 'notes.txt')
    with atomic.FileSet(out) as fs:
        atomic.make_dirs(fs.staging)
        paths = fs.commit([_figure(fs.staging / 'deviation.png')])
    assert paths == [out / 'deviation.png']
    assert sorted(p.name for p in out.iterdir()) == [
        'broken.png', 'deviation.png', 'mine.png', 'notes.txt']


def test_a_write_that_fails_at_close_leaves_no_temporary_and_names_the_file(tmp_path,
                                                                           monkeypatch):
    """A full disk: the buffered data cannot be flushed, so closing the temporary file
    raises too. The temporary file is removed all the same (it was left behind), the old
    file stays, and the error names the target."""
    target = tmp_path / 'out.bin'
    target.write_bytes(b'old')

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            return len(data)              # buffered

        def fileno(self):
            return self.fh.fileno()

        def flush(self):
            raise OSError(errno.ENOSPC, 'No space left on device')

        def close(self):
            self.fh.close()
            raise OSError(errno.ENOSPC, 'No space left on device')

    real_open = open
    monkeypatch.setattr(atomic, 'open', lambda *a, **k: Full(real_open(*a, **k)),
                        raising=False)
    with pytest.raises(OSError) as info:
        atomic.write_bytes(target, b'new data')
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert target.read_bytes() == b'old'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.bin']


def test_a_command_whose_output_the_system_refuses_exits_6_without_a_traceback(
        tmp_path, monkeypatch, capsys):
    """``solve --out`` on a full disk: exit 6 and one line naming the file and the system's
    reason (it was a traceback and exit 1), no temporary file."""
    from robust_traj_ros.apps.cli import main

    def full(fh, **arrays):
        raise OSError(errno.ENOSPC, 'No space left on device')
    monkeypatch.setattr(np, 'savez_compressed', full)
    out = tmp_path / 'plan.npz'
    assert main(['solve', '--case', '0', '--nodes', '10', '--out', str(out)]) == 6
    err = capsys.readouterr().err
    assert f'cannot write {out}: No space left on device' in err and 'Traceback' not in err
    assert list(tmp_path.iterdir()) == []


def test_a_directory_is_writable_if_a_file_can_be_created_in_it(tmp_path):
    """``cannot_create_in`` creates and removes a file to tell: os.access, which the
    output checks used, lets root pass on /proc and /sys (the command then failed with exit
    6 after its work instead of exit 2 before it)."""
    (tmp_path / 'keep.txt').write_text('x')
    assert atomic.cannot_create_in(tmp_path) is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ['keep.txt']     # nothing left
    for d in ('/proc', '/sys'):
        assert isinstance(atomic.cannot_create_in(d), OSError), d
    assert isinstance(atomic.cannot_create_in(tmp_path / 'missing'), FileNotFoundError)


DISCARD_CHILD = r'''
import sys, threading, time
from pathlib import Path
from robust_traj_ros.core import atomic
d = Path(sys.argv[1])
started, finished = threading.Event(), []
def writer():
    with atomic.atomic_open(d / 'out.bin') as fh:
        fh.write(b'partial')
        started.set()
        time.sleep(0.5)
        fh.write(b' and the rest')
    finished.append('renamed')            # never reached: the rename waits for the lock
th = threading.Thread(target=writer, daemon=True)
th.start()
started.wait(5)
hooks = []
with atomic.on_discard(lambda: hooks.append('hook')):
    atomic.discard()
    th.join(1.0)
    print(sorted(p.name for p in d.iterdir()), hooks, finished, atomic.discarded(),
          flush=True)
import os
os._exit(0)                               # as the interrupted command does
'''


def test_discard_removes_unfinished_outputs_runs_hooks_and_blocks_later_writes(tmp_path):
    r = subprocess.run([sys.executable, '-c', DISCARD_CHILD, str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[] ['hook'] [] True"
    assert list(tmp_path.iterdir()) == []
