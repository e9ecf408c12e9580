"""Campaign store integrity: a part file says what it holds, and one campaign per --out.

* A part replaced by another valid part of the same campaign (batch 1's file copied over
  batch 2's), a part of another campaign (another seed: another spec hash), and a part
  whose metadata is right but whose rows are another batch's are each detected on
  ``--resume`` and their batch recomputed: the result holds exactly the rows of the
  uninterrupted campaign, none twice, none missing.
* A part that changes after it was recorded is caught again when the results are combined:
  its batch is marked failed (``--resume`` recomputes it) instead of entering the table.
* While one campaign runs in ``--out`` (holds ``OUT/.lock``), a second one on the same
  directory is refused with a ConfigError naming the holder; after it, it runs.
"""

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pq = pytest.importorskip('pyarrow.parquet')
pa = pytest.importorskip('pyarrow')
pytest.importorskip('distributed')

from robust_traj_ros.campaign import VOLATILE_COLUMNS, run_campaign, spec_from_dict  # noqa: E402
from robust_traj_ros.campaign.store import Store  # noqa: E402
from robust_traj_ros.core.checks import ConfigError  # noqa: E402

pytestmark = pytest.mark.timeout(900)

CONFIG = str(Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml')
BASE = {'name': 'integrity', 'problem': {'config': CONFIG, 'overrides': {'ocp.nodes': 20}},
        'cases': [0], 'dispersions': {'CD0': {'dist': 'uniform'}}, 'samples': 6, 'seed': 5,
        'execution': {'batch_size': 2}, 'report': {'figures': False}}


def spec(**changes):
    return spec_from_dict({**BASE, **changes})


def rows(table):
    """The rows without the columns that depend on where and when they ran (NaN made
    comparable)."""
    t = table.drop_columns([c for c in VOLATILE_COLUMNS if c in table.column_names])
    out = [{k: 'NaN' if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()}
           for r in t.to_pylist()]
    return sorted(out, key=lambda r: (r['point'], r['case'], r['draw']))


def campaign(out, s=None, **kw):
    logs = []
    summary = run_campaign(s or spec(), out, workers=1, progress=False, log=logs.append, **kw)
    return summary, logs


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp('reference') / 'out'
    summary, _ = campaign(out)
    assert summary['status'] == 'complete'
    return out, rows(pq.read_table(out / 'results.parquet'))


def part(out, b):
    return out / 'parts' / f'batch-{b:06d}.parquet'


def test_a_part_file_says_what_it_holds(reference):
    out, _ = reference
    meta = pq.read_metadata(part(out, 1)).schema.to_arrow_schema().metadata
    got = {k.decode(): v.decode() for k, v in meta.items()}
    assert {k: got[k] for k in ('batch', 'point', 'case', 'start', 'stop')} == \
        {'batch': '1', 'point': '0', 'case': '0', 'start': '2', 'stop': '4'}
    assert got['spec_hash'] == spec().hash


def _resume_after(tmp_path, reference, tamper):
    src, want = reference
    out = tmp_path / 'out'
    shutil.copytree(src, out)
    (out / 'results.parquet').unlink()
    tamper(out)
    summary, logs = campaign(out, resume=True)
    assert summary['status'] == 'complete'
    got = rows(pq.read_table(out / 'results.parquet'))
    assert got == want                         # the same rows: none twice, none missing
    keys = [(r['point'], r['case'], r['draw']) for r in got]
    assert len(set(keys)) == len(keys) == 6
    return summary, logs


def test_a_part_replaced_by_another_batch_is_recomputed(tmp_path, reference):
    summary, logs = _resume_after(tmp_path, reference,
                                  lambda out: shutil.copy(part(out, 1), part(out, 2)))
    assert any("batch 2: part file batch-000002.parquet not trusted (it holds batch '1'"
               in m for m in logs), logs
    assert summary['timing']['this_invocation']['runs'] == 2


def test_a_part_of_another_campaign_is_recomputed(tmp_path, reference):
    other = tmp_path / 'other'
    campaign(other, spec(seed=6))              # another spec: another hash, other draws

    def tamper(out):
        shutil.copy(part(other, 0), part(out, 0))
    summary, logs = _resume_after(tmp_path, reference, tamper)
    assert any('batch 0:' in m and 'spec_hash' in m for m in logs), logs


def test_a_part_with_the_right_metadata_but_other_rows_is_recomputed(tmp_path, reference):
    def tamper(out):
        t = pq.read_table(part(out, 0))
        t = t.set_column(t.column_names.index('draw'), 'draw',
                         pa.array([d + 2 for d in t.column('draw').to_pylist()], pa.int64()))
        pq.write_table(t, part(out, 0))         # metadata kept, draws are batch 1's
    summary, logs = _resume_after(tmp_path, reference, tamper)
    assert any("batch 0:" in m and "its rows are not this batch's draws" in m for m in logs)


def test_a_part_changed_after_it_was_recorded_is_not_combined(tmp_path, reference):
    src, _ = reference
    out = tmp_path / 'out'
    shutil.copytree(src, out)
    store = Store(out, spec())
    store.check(resume=True)
    store.open()                               # all three recorded as done
    assert len(store.done_batches()) == 3
    shutil.copy(part(out, 0), part(out, 1))    # then batch 1's file is replaced
    table = store.combine()
    assert sorted(set(table.column('batch').to_pylist())) == [0, 2]
    failed = store.failed()
    assert [f['batch'] for f in failed] == [1] and 'changed during the run' in failed[0]['error']


HOLD_LOCK = r'''
import fcntl, sys, time
fh = open(sys.argv[1], "a+")
fcntl.flock(fh, fcntl.LOCK_EX)
fh.seek(0); fh.truncate(); fh.write("pid 4242 on testhost since now\n"); fh.flush()
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
'''


def test_a_second_campaign_on_one_out_is_refused_while_the_first_runs(tmp_path):
    out = tmp_path / 'out'
    out.mkdir()
    holder = subprocess.Popen([sys.executable, '-c', HOLD_LOCK, str(out / '.lock'), '60'],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == 'locked'
        with pytest.raises(ConfigError, match=r'--out: .* is in use by another campaign '
                                              r'\(pid 4242 on testhost since now\)'):
            campaign(out)
        with pytest.raises(ConfigError, match='in use by another campaign'):
            campaign(out, resume=True)
        assert sorted(p.name for p in out.iterdir()) == ['.lock']     # nothing written
    finally:
        holder.kill()
        holder.wait()
    summary, _ = campaign(out)                 # the holder is gone: it runs
    assert summary['status'] == 'complete'
    summary, _ = campaign(out, resume=True)    # and its own lock went with it
    assert summary['timing']['this_invocation']['runs'] == 0


def test_two_campaign_processes_on_one_out(tmp_path):
    """Two ``robust-traj campaign`` processes started together on one --out: exactly one
    runs (exit 0), the other is refused at once (exit 2, 'in use by another campaign'),
    and the manifest lists one invocation with every run."""
    spec_file = tmp_path / 'spec.yaml'
    spec_file.write_text(json.dumps(BASE))
    out = tmp_path / 'out'
    cmd = [sys.executable, '-m', 'robust_traj_ros.apps.cli', 'campaign', str(spec_file),
           '--workers', '1', '--out', str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    time.sleep(0.5)
    procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True))
    res = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in res)
    assert codes == [0, 2], res
    refused = next(err for rc, err in res if rc == 2)
    assert 'in use by another campaign' in refused or 'already holds a campaign' in refused
    manifest = json.loads((out / 'manifest.json').read_text())
    assert len(manifest['invocations']) == 1
    assert manifest['status'] == 'complete' and manifest['batch_counts'] == {'done': 3}


def test_a_part_that_cannot_be_written_ends_with_exit_6_naming_it(tmp_path, monkeypatch,
                                                                  capsys, reference):
    """A full disk while the campaign runs (the second part cannot be written) was reported
    as a cluster failure (exit 5, with a traceback). It is a file of --out: exit 6, the
    file and the system's reason named; the first batch's part is kept and --resume
    finishes the campaign with the rows of the uninterrupted one."""
    import errno

    import yaml

    from robust_traj_ros.apps.cli import main
    from robust_traj_ros.core import atomic
    real_open = atomic.atomic_open
    written = []

    def disk_full_at_the_second_part(path, *a, **kw):
        if Path(path).name.startswith('batch-'):
            written.append(path)
            if len(written) == 2:
                raise OSError(errno.ENOSPC, 'No space left on device', str(path))
        return real_open(path, *a, **kw)

    spec_file = tmp_path / 'spec.yaml'
    spec_file.write_text(yaml.safe_dump(BASE))
    out = tmp_path / 'out'
    monkeypatch.setattr(atomic, 'atomic_open', disk_full_at_the_second_part)
    rc = main(['campaign', str(spec_file), '--workers', '1', '--out', str(out)])
    err = capsys.readouterr().err
    assert rc == 6, err[-2000:]
    assert f'cannot write {written[1]}: No space left on device; finished batches are ' \
           'kept, continue with --resume' in err
    assert 'Traceback' not in err
    assert Path(written[0]).exists() and not Path(written[1]).exists()
    monkeypatch.setattr(atomic, 'atomic_open', real_open)
    summary, _ = campaign(out, resume=True)
    assert summary['status'] == 'complete'
    assert rows(pq.read_table(out / 'results.parquet')) == reference[1]
