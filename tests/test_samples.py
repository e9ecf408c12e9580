"""The sample outputs of README.md and docs/results.md are the program's: each block
between ``<!-- sample:NAME -->`` markers must be what scripts/update_samples.py renders
from the stored JSON of that run (docs/samples/), with today's format_summary and
format_table; a change of the program's output format without a new sample fails here."""

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location('update_samples',
                                              REPO / 'scripts' / 'update_samples.py')
update_samples = importlib.util.module_from_spec(spec)
spec.loader.exec_module(update_samples)


@pytest.mark.parametrize('doc', update_samples.DOCS, ids=lambda p: p.name)
def test_sample_blocks_are_the_programs_output(doc):
    blocks = list(update_samples.BLOCK.finditer(doc.read_text()))
    assert blocks, f'{doc.name} has no sample blocks'
    for m in blocks:
        assert m.group('body') == update_samples.render(m.group('name')), (
            f"{doc.name}: block {m.group('name')!r} is not what the program prints for "
            "docs/samples/; run .venv/bin/python scripts/update_samples.py")


def test_samples_say_when_where_and_how():
    for name, cmd in update_samples.COMMANDS.items():
        s = json.loads((REPO / 'docs' / 'samples' / f'{name}.json').read_text())
        p = s['_sample']
        assert p['date'] and 'cores' in p['machine'] and 'load average' in p['machine']
        assert p['command'] == './robust-traj ' + ' '.join(c for c in cmd if c != '--json')
    fly = json.loads((REPO / 'docs' / 'samples' / 'fly.json').read_text())
    assert fly['hold']['within_targets'] and fly['hold']['duration_s'] >= 4.97


def test_the_fly_summary_says_which_parameters_were_not_estimated():
    """A parameter without an estimate reads 'no estimator' when there is none in the loop,
    'not estimated: p0 used' when the estimator estimates others (np = 3: CD0 alone)."""
    from robust_traj_ros.apps.fly import format_summary
    s = json.loads((REPO / 'docs' / 'samples' / 'fly.json').read_text())
    s.update(m_true=6.0, m_estimate=None, m_estimate_sigma=None)
    text = format_summary(s)
    assert '  m: true 6, estimate none (not estimated: p0 used)' in text
    assert '  cd0: true 0.0195, estimate 0.0' in text
    s.update(estimator_updates=None, cd0_estimate=None, cd0_estimate_sigma=None)
    text = format_summary(s)
    assert '  m: true 6, estimate none (no estimator)' in text
    assert '  cd0: true 0.0195, estimate none (no estimator)' in text
