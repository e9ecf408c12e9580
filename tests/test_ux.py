"""What a user sees: --version, help texts and examples, progress lines, the figures'
units and legends, the backend left to the user, plan files checked against the problem,
fly --plan flying a saved plan without a solve, and the hold it reports."""

import argparse
import ast
import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from plan_cache import get_plan

from robust_traj_ros.apps import cli, common, compare, figure_process, plots
from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop
from robust_traj_ros.core.ocp.plan_file import check_plan_for, load_plan_for
from robust_traj_ros.version import __version__

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, MPLBACKEND='Agg')


def _subparsers():
    ap = cli.build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return ap, sub.choices


# ------------------------------------------------------------------------ the CLI
def test_version_from_the_one_source():
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', '--version'],
                       capture_output=True, text=True, timeout=60, env=ENV)
    assert r.returncode == 0 and r.stdout.strip() == f'robust-traj {__version__}'


def test_every_option_has_help_and_every_command_examples():
    ap, subs = _subparsers()
    texts = [ap.format_help()]
    for name, p in subs.items():
        for act in p._actions:
            assert act.help, f'{name} {act.option_strings or act.dest}: no help text'
        assert p.epilog and p.epilog.startswith('examples:'), name
        assert f'robust-traj {name}' in p.epilog
        texts.append(p.format_help())
    assert 'examples:' in texts[0]
    for text in texts:           # terminal output, not reStructuredText
        for markup in ('``', ':func:', ':class:', ':mod:', ':meth:'):
            assert markup not in text, (markup, text[:200])


def test_every_config_option_takes_a_shipped_configs_name():
    """--config of every command says what load_problem takes: a path or a shipped name
    (sitl's said only 'problem file')."""
    from robust_traj_ros.apps.common import CONFIG_HELP
    _, subs = _subparsers()
    having = {name: [a for a in p._actions if '--config' in a.option_strings]
              for name, p in subs.items()}
    having = {name: acts[0] for name, acts in having.items() if acts}
    assert {'solve', 'compare', 'stress', 'fly', 'sitl'} <= set(having)
    for name, act in having.items():
        assert act.help == CONFIG_HELP and act.metavar == 'FILE', name


def test_plots_leave_the_backend_to_the_user():
    """No matplotlib.use() in apps/plots.py; importing it keeps the user's MPLBACKEND, and
    its figures are written whatever the backend (their own Agg canvas)."""
    src = (REPO / 'robust_traj_ros' / 'apps' / 'plots.py').read_text()
    calls = [n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.Call)
             and getattr(n.func, 'attr', None) == 'use']
    assert not calls
    code = ('import matplotlib, robust_traj_ros.apps.plots as p; '
            'f = p.figure((2, 2)); f.add_subplot().plot([0, 1]); '
            'import sys; p.save(f, __import__("pathlib").Path(sys.argv[1])); '
            'print(matplotlib.get_backend())')
    out = REPO / 'out' / 'test_backend.png'
    out.parent.mkdir(exist_ok=True)
    r = subprocess.run([sys.executable, '-c', code, str(out)], capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, MPLBACKEND='svg'), cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == 'svg' and out.stat().st_size > 1000


def test_ticker_says_something_while_a_step_runs():
    lines = []
    with common.Ticker(lines.append, 'step', every=0.01) as tick:
        while len(lines) < 3:
            time.sleep(0.005)
    n = len(lines)
    time.sleep(0.05)
    assert len(lines) == n                      # silent once the step is over
    assert all(line.startswith('step ... ') and line.endswith(' s wall') for line in lines)
    assert tick.elapsed > 0 and common.TICK_S <= 2.0


def test_compare_table_names_its_timings():
    worst = {'x_dev_max_m': 1.0, 'h_dev_max_m': 1.0, 'V_dev_max_mps': 0.1,
             'x_dev_final_m': 1.0, 'x_dev_predicted_m': 1.0, 'saturation_s': {'u': 0.0}}
    summary = {'problem': 'p', 'nodes': 10, 'method': 'trapezoidal', 'cases': {'0': {
        'control_law': 'open_loop', 'tf': 1.0, 'sensitivity_cost': 0.0, 'worst_case': worst,
        'build_time_s': 1.25, 'solve_time_s': 0.5, 'iterations': 3,
        'validation_time_s': 7.5}}}
    table = compare.format_table(summary, ['CD0'])
    head = table.splitlines()[1]
    assert 'build [s]' in head and 'IPOPT [s]' in head and 'valid. [s]' in head
    assert 'solve [s]' not in head
    assert table.splitlines()[-1].split()[-4:] == ['1.25', '0.500', '3', '7.5']


def test_stress_tables_say_their_units_and_noise_in_words():
    """The stress table's header said no unit for x dev, h(tf), V(tf) and printed the
    noise as a Python dict and the estimator as True; now a line names the columns' units,
    the noise is 'sigma h 0.05 m, V 0.05 m/s' (JSBSim's table too)."""
    from robust_traj_ros.apps import stress
    case = {'terminal_error': {'h': 0.1, 'V': 0.2}, 'estimate_error_pct': 0.9,
            'law': 'predicted', 'x_dev_max_m': 0.3, 'x_dev_final_m': 0.2, 'h_dev_max_m': 1.0,
            'saturation_s': 0.0, 'diverged': False}
    summary = {'problem': 'p', 'rate_hz': 50.0, 'seeds': [0], 'estimator': True,
               'hold_compensation': True, 'replan': False,
               'noise_std': {'h': 0.05, 'V': 0.05}, 'cases': {'3': case}}
    units = {'h': 'm', 'V': 'm/s'}
    lines = stress.format_stress(summary, ['CD0'], units).splitlines()
    head = '\n'.join(lines[:-3])
    assert 'noise sigma h 0.05 m, V 0.05 m/s, EKF in the loop: yes;' in lines[0]
    assert 'all in m, m/s' in head and 'x final: |x - x_plan| at tf' in head
    assert 'CD0 err%: the error of the CD0 the law uses at tf, in % of the true value' in head
    assert "{'h'" not in head and 'True' not in head
    assert lines[-3].split()[2:5] == ['x', 'dev', 'x']           # the column header row
    quiet = {**summary, 'noise_std': {'h': 0.0}, 'estimator': False}
    assert 'no noise, EKF in the loop: no' in stress.format_stress(quiet, ['CD0'])
    jsb = {**summary, 'aircraft': 'rtr_uav', 'cases': {}}
    assert 'noise sigma h 0.05 m, V 0.05 m/s, EKF in the loop: yes' in \
        stress.format_stress_jsbsim(jsb, units)


# -------------------------------------------------------------------- the figures
def _axes_have_units(fig):
    for ax in fig.axes:
        for lab in (ax.get_xlabel(), ax.get_ylabel()):
            if lab:
                assert lab.endswith(']') and '[' in lab, lab
        if ax.name != '3d' and ax.get_visible() and ax.axison:
            assert ax.get_ylabel(), ax


def _legends_clear_of_the_axes(fig):
    """Every legend (the figure's, or one above each panel) lies outside every panel and
    inside the figure."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legends = list(fig.legends) + [a.get_legend() for a in fig.axes if a.get_legend()]
    assert legends
    for leg in legends:
        box = leg.get_window_extent(r).padded(-1.0)
        assert fig.bbox.contains(box.x0, box.y0) and fig.bbox.contains(box.x1, box.y1), leg
        assert not any(box.overlaps(a.get_window_extent(r)) for a in fig.axes
                       if a.axison and a.name != '3d'), leg


def test_gain_figure_units_per_panel(problem, tmp_path, monkeypatch):
    plan = get_plan(3)
    figs = []
    monkeypatch.setattr(plots, 'save', lambda fig, path: figs.append(fig) or path)
    plots.plot_gains(plan, problem.model, tmp_path / 'g.png', 'gains', (-0.5, 0.5))
    fig = figs[0]
    labels = [a.get_ylabel() for a in fig.axes]
    assert 'dC_L/dV [s/m]' in labels and 'dC_L/d(x, y, h) [1/m]' in labels
    assert 'dmu/d(chi, gamma) [-]' in labels and 'dmu/d(x, y, h) [deg/m]' in labels
    assert 'ddelta_T/dV [s/m]' in labels
    assert all(a.get_legend() is not None for a in fig.axes)
    assert any('gain bounds (30)' in t.get_text() for a in fig.axes for t in a.texts)
    assert plots.ratio_unit('-', 'm/s') == 's/m' and plots.ratio_unit('deg', 'm/s') == 'deg s/m'


@pytest.fixture(scope='module')
def flown_data(problem):
    """A case-3 flight of the ROS-free loop 5 s past tf, as the fly figures take it."""
    plan = get_plan(3)
    m = problem.model
    r = fly_loop(plan, m, m.p_ub, LoopSettings.from_flight(problem.flight, extra_time=5.0))
    within = np.clip(r.u_law, m.u_lb, m.u_ub)
    hold = next(t for t, mode in zip(r.t, r.modes) if t >= plan.tf and mode.startswith('hold'))
    d = plots.FlightData(
        t=r.t, x=r.x, ctl_t=r.t, u_law=r.u_law, u=r.u,
        saturated=np.abs(r.u_law - within) > 1e-9, rate_limited=np.abs(r.u - within) > 1e-9,
        est_t=r.t, est_p=r.p_est, est_var=np.repeat(r.variance[:, None], m.np, axis=1),
        p_true=m.p_ub, title='case 3, test', period=r.hold_period, hold_start=float(hold))
    return plan, d


def test_fly_figures_have_units_and_legends_outside(problem, flown_data, tmp_path,
                                                    monkeypatch):
    plan, d = flown_data
    figs = {}
    real_save = plots.save
    monkeypatch.setattr(plots, 'save', lambda fig, path: figs.setdefault(path.name, fig)
                        and real_save(fig, path))
    paths = plots.flight_figures(problem.model, plan, d, tmp_path, workers=1)  # saved here
    assert [p.name for p in paths] == ['deviation.png', 'states.png', 'controls.png',
                                       'track.png', 'estimate.png']
    assert all(p.stat().st_size > 10_000 for p in paths)
    for name, fig in figs.items():
        _axes_have_units(fig)
        _legends_clear_of_the_axes(fig)
    legend = [t.get_text() for leg in figs['controls.png'].legends for t in leg.get_texts()]
    assert {'rate-limited', 'bounds (Table 2)', 'final time tf', 'hold after tf'} <= set(legend)
    dev = figs['deviation.png']
    assert [a.get_ylabel() for a in dev.axes] == ['x - x_plan [m]', 'y - y_plan [m]',
                                                  'h - h_plan [m]', 'V - V_plan [m/s]']
    assert all(len(a.lines) == 3 for a in dev.axes)          # zero, flown, prediction


def _hold_bands(fig):
    """The x extents of the hold bands of a figure's panels."""
    from matplotlib.colors import to_rgba
    grey = to_rgba(plots.HOLD_BAND['color'])
    return [tuple(np.round(p.get_path().get_extents(p.get_patch_transform()
                                                     + p.get_data_transform()
                                                     - ax.transData).intervalx, 9))
            for ax in fig.axes for p in ax.patches if p.get_facecolor() == grey]


def test_fly_hold_band_starts_at_the_holds_first_command(problem, flown_data, tmp_path,
                                                         monkeypatch):
    """The band 'hold after tf' of the states, controls and estimate figures starts where
    the summary's hold does, at the controller's first hold command (it started at tf), and
    the track's dotted hold too; a flight that did not hold has no band and no legend
    entry for it."""
    import dataclasses
    plan, d = flown_data
    start = plan.tf + 0.5                      # (the fixture's: one control period after tf)
    figs = {}
    monkeypatch.setattr(plots, 'save', lambda fig, path: figs.setdefault(path.name, fig) and
                        path)
    for draw in (plots._fly_states, plots._fly_controls, plots._fly_estimate,
                 plots._fly_track):
        draw(problem.model, plan, dataclasses.replace(d, hold_start=start),
             tmp_path / f'{draw.__name__}.png')
    for name in ('_fly_states.png', '_fly_controls.png', '_fly_estimate.png'):
        bands = _hold_bands(figs[name])
        assert bands and all(b[0] == pytest.approx(start) for b in bands), (name, bands)
        assert bands[0][1] == pytest.approx(d.t[-1], abs=d.period), name
    dotted = [ln for ln in figs['_fly_track.png'].axes[0].lines if ln.get_linestyle() == ':']
    assert dotted[0].get_xdata()[0] == pytest.approx(
        d.x[np.searchsorted(d.t, start - 1e-9), 0])
    figs.clear()
    no_hold = dataclasses.replace(d, hold_start=None)
    for draw in (plots._fly_states, plots._fly_track):
        draw(problem.model, plan, no_hold, tmp_path / f'{draw.__name__}.png')
    assert not _hold_bands(figs['_fly_states.png'])
    for fig in figs.values():
        legend = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
        assert not any('hold' in t for t in legend), legend


def test_fly_figures_drawn_in_parallel_are_the_serial_ones(problem, flown_data, tmp_path):
    plan, d = flown_data
    serial = plots.flight_figures(problem.model, plan, d, tmp_path / 'serial', workers=1)
    parallel = plots.flight_figures(problem.model, plan, d, tmp_path / 'parallel', workers=3)
    assert [p.name for p in parallel] == [p.name for p in serial]
    for a, b in zip(serial, parallel):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert sorted(f.name for f in (tmp_path / 'parallel').iterdir()) == sorted(
        p.name for p in serial)                                  # no temporary file left


def _jobs(tmp_path, behaviour):
    """Four figure jobs writing '<name> by <pid>'; ``behaviour(name)`` runs first in the
    drawing process (raise, die, hang)."""
    def draw(path):
        behaviour(path.name)
        atomic.write_text(path, f'{path.name} by {os.getpid()}')
        return path
    return [plots.FigureJob(tmp_path / f'f{i}.png', (lambda p=tmp_path / f'f{i}.png': draw(p)))
            for i in range(4)]


def test_figure_workers_draw_in_other_processes(tmp_path):
    paths = plots.render(_jobs(tmp_path, lambda name: None), workers=2)
    writers = {p.read_text().split(' by ')[1] for p in paths}
    assert len(writers) == 2 and str(os.getpid()) in writers


@pytest.mark.parametrize('failure', ['raises', 'dies', 'hangs'])
def test_a_failed_figure_worker_is_redrawn_here(tmp_path, monkeypatch, capfd, failure):
    me = os.getpid()
    monkeypatch.setattr(plots, 'WORKER_TIMEOUT_S', 2.0)

    def behaviour(name):
        if os.getpid() == me:
            return
        if failure == 'raises':
            raise RuntimeError('no ink')
        if failure == 'dies':
            os.kill(os.getpid(), signal.SIGKILL)
        with atomic.atomic_open(tmp_path / name, 'w') as fh:      # a temporary file, then
            fh.write('half')
            time.sleep(60)                                       # a hang: killed at 2 s
    paths = plots.render(_jobs(tmp_path, behaviour), workers=2)
    assert all(p.read_text().endswith(f' by {me}') for p in paths)   # all drawn here
    assert sorted(f.name for f in tmp_path.iterdir()) == [p.name for p in paths]
    if failure == 'raises':
        assert 'no ink' in capfd.readouterr().err


def test_figures_are_drawn_here_when_no_worker_can_be_forked(tmp_path, monkeypatch):
    def no_fork():
        raise OSError(11, 'Resource temporarily unavailable')
    monkeypatch.setattr(os, 'fork', no_fork)
    paths = plots.render(_jobs(tmp_path, lambda name: None), workers=3)
    assert all(p.read_text().endswith(f' by {os.getpid()}') for p in paths)


def test_a_figure_that_cannot_be_drawn_raises_here(tmp_path):
    def behaviour(name):
        if name == 'f3.png':
            raise RuntimeError('f3 is broken')
    with pytest.raises(RuntimeError, match='f3 is broken'):
        plots.render(_jobs(tmp_path, behaviour), workers=2)


# the figure process fly forks before its nodes (apps/figure_process.py)
def _fields(d):
    return {f: getattr(d, f) for f in plots.FlightData.__dataclass_fields__}


def test_the_figure_process_draws_the_figures_here_drawn(problem, flown_data, tmp_path):
    plan, d = flown_data
    here = plots.flight_figures(problem.model, plan, d, tmp_path / 'here', workers=1)
    with figure_process.FigureProcess(tmp_path / 'there') as fp:
        child = fp.pid
        assert child is not None and child != os.getpid()
        there = fp.flight_figures(problem.model, plan, _fields(d))
        assert fp.note is None                          # drawn by the figure process
    assert [p.name for p in there] == [p.name for p in here]
    for a, b in zip(here, there):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert sorted(f.name for f in (tmp_path / 'there').iterdir()) == sorted(
        p.name for p in here)                                    # no temporary file left
    assert not Path(f'/proc/{child}').exists()                    # reaped


@pytest.mark.parametrize('failure', ['killed', 'hangs', 'unpicklable'])
def test_a_failed_figure_process_leaves_the_figures_to_this_one(problem, flown_data,
                                                                tmp_path, monkeypatch,
                                                                capfd, failure):
    plan, d = flown_data
    me = os.getpid()
    fields = _fields(d)
    real = plots.flight_figures
    monkeypatch.setattr(figure_process, 'TIMEOUT_S', 2.0)

    def drawing(model, plan, data, out_dir, workers=None):
        if os.getpid() != me and failure == 'hangs':             # the figure process
            with atomic.atomic_open(out_dir / 'states.png', 'w') as fh:
                fh.write('half')
                time.sleep(60)                                   # killed at 2 s
        return real(model, plan, data, out_dir, workers=1)
    monkeypatch.setattr(plots, 'flight_figures', drawing)

    def no_pickle(obj, *args, **kw):
        raise TypeError('cannot pickle this')
    with figure_process.FigureProcess(tmp_path) as fp:
        child = fp.pid
        if failure == 'killed':
            os.kill(child, signal.SIGKILL)
        if failure == 'unpicklable':                   # (the child is forked already)
            monkeypatch.setattr(figure_process.pickle, 'dumps', no_pickle)
        paths = fp.flight_figures(problem.model, plan, fields)
    assert fp.note == {'killed': "the figure process did not take the figures' data",
                       'hangs': 'the figure process did not answer within 2 s',
                       'unpicklable': "the figures' data cannot be sent to the figure "
                                      "process (TypeError('cannot pickle this'))"}[failure]
    assert 'drawing them here' in capfd.readouterr().err
    assert [p.name for p in paths] == ['deviation.png', 'states.png', 'controls.png',
                                       'track.png', 'estimate.png']
    assert all(p.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' for p in paths)
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted(p.name for p in paths)
    time.sleep(0.2)
    assert not Path(f'/proc/{child}').exists() or \
        'Z' in Path(f'/proc/{child}/stat').read_text().split()[2]


def test_a_figure_process_not_asked_is_gone_with_its_block(tmp_path):
    with figure_process.FigureProcess(tmp_path) as fp:
        child = fp.pid
        assert Path(f'/proc/{child}').exists()
    assert not Path(f'/proc/{child}').exists()
    assert list(tmp_path.iterdir()) == []


def test_compare_figures_have_units(problem, plans, tmp_path, monkeypatch):
    figs = {}
    real_save = plots.save
    monkeypatch.setattr(plots, 'save', lambda fig, path: figs.setdefault(path.name, fig)
                        and real_save(fig, path))
    compare.write_figures(problem, plans, tmp_path, workers=1)        # saved here
    assert {'deviation.png', 'sensitivities.png', 'case2_gains.png',
            'case0_states_controls.png'} <= set(figs)
    for name, fig in figs.items():
        _axes_have_units(fig)
        _legends_clear_of_the_axes(fig)
    sens = [a.get_ylabel() for a in figs['sensitivities.png'].axes if a.axison]
    assert sens[0] == '|dx/dCD0| x 0.0045 [m]' and sens[4] == '|dgamma/dCD0| x 0.0045 [deg]'
    # a failed certificate's S is an artefact of the transcription: the legend says so
    legend = [t.get_text() for leg in figs['sensitivities.png'].legends
              for t in leg.get_texts()]
    failed = [c for c, plan in plans.items() if not plan.certificate['ok']]
    assert failed, 'the test needs a plan whose certificate fails'
    for c, plan in plans.items():
        entry = next(t for t in legend if t.startswith(f'case {c}'))
        assert ('certificate FAIL' in entry) == (c in failed), entry


def test_sensitivity_legend_of_failed_certificates_fits_the_figure(problem, tmp_path,
                                                                   monkeypatch):
    """At N = 30 the certificates of cases 1-3 fail, and their long legend entries in
    four columns ran off both sides of sensitivities.png."""
    figs = []
    monkeypatch.setattr(plots, 'save', lambda fig, path: figs.append(fig) or path)
    sens = {}
    for c in range(4):
        plan = get_plan(c)
        S = plan.S if plan.S is not None else plots.plan_sensitivity(plan, problem.model)
        sens[f'case {c} (certificate FAIL 0.500: the transcription\'s S, not the flown '
             "system's)"] = (plan.t, S)
    plots.plot_sensitivities(sens, problem.model, tmp_path / 's.png')
    _legends_clear_of_the_axes(figs[0])


def test_compare_prints_its_table_when_the_figures_cannot_be_written(problem, tmp_path,
                                                                    monkeypatch, capsys):
    """A full disk under the figures: the validation's table is kept (it was thrown away
    with a traceback), the summary says why the figures are missing, and ``compare``
    prints the table and exits 6."""
    import errno

    def full(*a, **k):
        raise OSError(errno.ENOSPC, 'No space left on device', str(tmp_path / 'deviation.png'))
    monkeypatch.setattr(compare, 'write_figures', full)
    pb = problem.with_ocp(nodes=30)
    out = compare.run_compare(pb, tmp_path, progress=lambda msg: None,
                              plans={c: get_plan(c) for c in range(4)})
    assert set(out['cases']) == {'0', '1', '2', '3'} and 'figures' not in out
    assert out['figures_error'] == (f'cannot write {tmp_path / "deviation.png"}: No space '
                                    'left on device')
    monkeypatch.setattr(compare, 'run_compare', lambda problem, out_dir: out)
    args = cli.build_parser(['compare']).parse_args(['compare', '--out-dir', str(tmp_path)])
    assert compare.run(args) == common.EXIT_OUTPUT == 6
    text = capsys.readouterr().out
    assert 'worst' in text.lower() and 'figures not written: cannot write' in text


# ------------------------------------------------------------------- plan files
def test_plan_file_is_checked_against_the_problem(problem, tmp_path):
    m, raw = problem.model, problem.raw
    plan = get_plan(3)
    plan.config = copy.deepcopy(raw)
    path = plan.save(tmp_path / 'p.npz')
    assert load_plan_for(path, m, raw).tf == plan.tf

    def refused(change, match):
        bad = copy.deepcopy(plan)
        change(bad)
        with pytest.raises(ConfigError, match=match):
            check_plan_for(bad, m, raw)

    refused(lambda p: p.versions.update(robust_traj_ros='0.0.1'),
            'solved by robust_traj_ros 0.0.1')
    refused(lambda p: p.state_names.reverse(), 'state names')
    refused(lambda p: p.p_ub.__setitem__(0, 0.02), 'p_ub')
    refused(lambda p: p.config['constants'].update(m=7.0), "'constants' section than the "
            "problem file's: constants.m is 7.0 in the plan, 6.0 in the problem file$")
    refused(lambda p: p.config['states']['V'].update(scale=3), r"file's: states\.V\.scale "
            r"is 3 in the plan, 20 in the problem file$")
    refused(lambda p: p.x.__setitem__((-1, 2), 99.0), 'final h')
    refused(lambda p: p.x.__setitem__((0, 5), 16.0), 'initial V')
    refused(lambda p: p.u.__setitem__((5, 0), p.u[4, 0] + 0.1), 'C_L exceeds its rate limits')
    refused(lambda p: p.u.__setitem__((5, 0), 1.5), r'C_L leaves its bounds \[0, 1\]')
    with pytest.raises(ConfigError, match='plan file'):
        load_plan_for(tmp_path / 'missing.npz', m, raw)


def test_a_plan_of_another_model_is_refused_without_a_problem_file(problem, tmp_path):
    """A plan saved by ``Plan.save`` (no problem file in it, as the API writes it) of a
    model with other constants but the same names and bounds: its node derivatives are not
    the problem's dynamics, and ``fly --plan`` / ``plan_file`` refuse it naming the state
    and node (it was flown, 22 m off its own nominal trajectory)."""
    from robust_traj_ros.core.problem import problem_from_dict
    plan = get_plan(3)
    plan.config = {}
    path = plan.save(tmp_path / 'api.npz')
    assert load_plan_for(path, problem.model, problem.raw).tf == plan.tf   # its own model
    raw = copy.deepcopy(problem.raw)
    raw['constants']['m'] = 7.5
    other = problem_from_dict(raw).model
    with pytest.raises(ConfigError, match=r'^plan file .*api\.npz: xdot: d\w+/dt = .* at node '
                                          r'\d+ .*solved for another model'):
        load_plan_for(path, other, raw)


@pytest.mark.ros
def test_fly_plan_flies_a_saved_plan_without_solving(tmp_path):
    """solve --flight --out, then fly --plan: the planner publishes the file's plan (no
    solve), the flight holds 5 s past tf within the hold targets; a plan of another case
    than --case is refused with exit code 2."""
    pytest.importorskip('rclpy')
    plan_path = tmp_path / 'plan.npz'
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'solve', '--case',
                        '3', '--flight', '--nodes', '50', '--out', str(plan_path), '--json'],
                       capture_output=True, text=True, timeout=600, env=ENV)
    assert r.returncode == 0, r.stderr
    solved = json.loads(r.stdout)
    assert solved['formulation'] == 'flight' and 'build_time_s' in solved
    # fly takes a ROS domain of its own, discovery off (apps/bringup.py)
    env = dict(ENV, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--plan',
                        str(plan_path), '--true-cd0', '0.0105', '--json', '--out-dir', ''],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s['plan_source'] == str(plan_path) and s['case'] == 3
    # the file's plan (through the reference message: times to the nanosecond)
    assert s['tf'] == pytest.approx(solved['tf'], abs=1e-9)
    assert 'solving' not in r.stderr and 'solved (start)' not in r.stderr
    hold = s['hold']
    assert hold['duration_s'] >= 5.0 - 0.03 and hold['h_final_m'] == 100.0, hold
    assert hold['h_loss_max_m'] < 0.5 and hold['h_dev_max_m'] < 1.0
    assert -3.0 < hold['gamma_min_deg'] <= hold['gamma_max_deg'] < 3.0
    assert s['watchdog_events'][-1]['mode'].startswith('hold: plan finished') and \
        'holding h = 100 m' in s['watchdog_events'][-1]['mode']
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--plan',
                        str(plan_path), '--case', '2', '--out-dir', ''],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2 and 'holds case 3' in r.stderr
    # a drag ten times the plan's P flies the aircraft into the ground: a simulation
    # failure (exit 4), told in plan time (before, the point mass flew on underground)
    r = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', 'fly', '--plan',
                        str(plan_path), '--true-cd0', '0.2', '--json', '--out-dir', ''],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 4, r.stderr[-2000:]
    crash = json.loads(r.stdout)
    assert 'ground contact at altitude' in crash['sim_failure'], crash['sim_failure']
    assert crash['sim_failure'].startswith(f"t={crash['sim_failure_t']:.4f} s")
    assert 0.0 < crash['sim_failure_t'] < crash['tf'] + 5.0
    # the figures cannot be written (a full disk): the flight's summary is printed all the
    # same, says why, and the exit status is 6 (it was a traceback, and no summary)
    figs = tmp_path / 'figs'
    r = subprocess.run([sys.executable, '-c', FLY_WITH_A_FULL_DISK, str(plan_path), str(figs)],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 6, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s['figures'] == [] and s['tf'] == pytest.approx(solved['tf'], abs=1e-9)
    assert s['figures_error'] == f'cannot write {figs}/states.png: No space left on device'
    assert 'Traceback' not in r.stderr


FLY_WITH_A_FULL_DISK = """
import errno, sys
from robust_traj_ros.apps import figure_process, plots
def full(*args, **kwargs):
    raise OSError(errno.ENOSPC, 'No space left on device', sys.argv[2] + '/states.png')
figure_process.FigureProcess.flight_figures = full
plots.flight_figures = full
from robust_traj_ros.apps.cli import main
sys.exit(main(['fly', '--plan', sys.argv[1], '--out-dir', sys.argv[2], '--hold-time', '0',
               '--json']))
"""


def test_bootstrap_refuses_an_unknown_profile():
    r = subprocess.run(['bash', str(REPO / 'scripts' / 'bootstrap.sh'), '--everything'],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "allowed: --test" in r.stderr
