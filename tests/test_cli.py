"""The robust-traj command line: the subcommand table, JSON contract on stdout, progress on
stderr, exit codes, the figures of compare."""

import argparse
import json
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from background import Commands, selected
from plan_cache import get_plan

from robust_traj_ros import apps
from robust_traj_ros.apps import cli, common, compare, stress
from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.robust_ocp import SolveError

ENV = dict(os.environ, MPLBACKEND='Agg')


def run(*args, timeout=300):
    return subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', *args],
                          capture_output=True, text=True, timeout=timeout, env=ENV)


@pytest.fixture(scope='module')
def background(request, tmp_path_factory):
    """The long commands of the selected tests below, started at once (tests/background.py);
    ``background.dirs[name]`` is the output directory of each."""
    commands = {
        'test_compare_json_contract': ['compare', '--nodes', '40', '--json', '--out-dir', '{d}'],
        # (the figures are test_compare_json_contract's)
        'test_compare_table_is_readable': ['compare', '--nodes', '30', '--out-dir', ''],
        'test_solve_writes_a_plan': ['solve', '--case', '3', '--nodes', '40', '--method',
                                     'hermite-simpson', '--out', '{d}/plan.npz', '--json'],
    }
    with Commands() as bg:
        bg.dirs = {}
        for name, args in commands.items():
            if selected(request, name):
                d = bg.dirs[name] = tmp_path_factory.mktemp(name)
                bg.start(name, [a.replace('{d}', str(d)) for a in args], timeout=300)
        yield bg


def test_compare_json_contract(background):
    r = background.result('test_compare_json_contract')
    tmp_path = background.dirs['test_compare_json_contract']
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)            # stdout holds exactly one JSON object
    assert set(out['cases']) == {'0', '1', '2', '3'}
    for c in out['cases'].values():
        for key in ('tf', 'sensitivity_cost', 'status', 'iterations', 'solve_time_s'):
            assert key in c
        for key in ('x_dev_max_m', 'h_dev_max_m', 'V_dev_max_mps', 'x_dev_final_m'):
            assert isinstance(c['worst_case'][key], float)
        assert c['status'] == 'Solve_Succeeded'
    worst = {c: v['worst_case']['x_dev_max_m'] for c, v in out['cases'].items()}
    assert worst['3'] < worst['0']
    assert 'case 3' in r.stderr               # progress went to stderr
    pngs = sorted(p.name for p in tmp_path.glob('*.png'))
    assert 'deviation.png' in pngs and Path(out['figures'][0]).name == 'deviation.png'
    assert 'sensitivities.png' in pngs and 'case3_states_controls.png' in pngs
    assert 'case2_gains.png' in pngs
    assert all((tmp_path / p).stat().st_size > 10_000 for p in pngs)


def test_compare_table_is_readable(background):
    r = background.result('test_compare_table_is_readable')
    assert r.returncode == 0, r.stderr
    assert 'case' in r.stdout and 'predicted' in r.stdout and 'feedback' in r.stdout


def test_solve_writes_a_plan(background):
    out = background.dirs['test_solve_writes_a_plan'] / 'plan.npz'
    r = background.result('test_solve_writes_a_plan')
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    plan = Plan.load(out)
    assert plan.case == 3 and plan.method == 'hermite-simpson' and plan.N == 40
    assert summary['tf'] == pytest.approx(plan.tf)
    assert plan.config['name'] == 'uav_climb'


def test_bad_config_exit_code_and_message(tmp_path):
    bad = tmp_path / 'bad.yaml'
    src = (Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml').read_text()
    bad.write_text(src.replace('nodes: 100', 'nodes: -3'))
    r = run('solve', '--case', '0', '--config', str(bad))
    assert r.returncode == 2
    assert 'ocp.nodes: -3 is outside the allowed range [2, 100000]' in r.stderr


def test_infeasible_exit_code(tmp_path):
    bad = tmp_path / 'short.yaml'
    src = (Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml').read_text()
    bad.write_text(src.replace('final_time: {lower: 1.0, upper: 10.0, guess: 9.0}',
                               'final_time: {lower: 1.0, upper: 3.0, guess: 2.0}'))
    r = run('solve', '--case', '0', '--config', str(bad))
    assert r.returncode == 3
    assert 'solver status' in r.stderr


# ------------------------------------------------------------------ the subcommand table
SUBCOMMANDS = {'solve', 'compare', 'stress', 'campaign', 'sitl', 'fly', 'jsbsim'}


def subparsers(ap):
    return next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))


def test_every_subcommand_is_registered_with_help_and_func():
    sub = subparsers(cli.build_parser())
    assert set(sub.choices) == SUBCOMMANDS == set(cli.COMMANDS)
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name in cli.COMMANDS:
        p = sub.choices[name]
        assert helps[name] == cli.COMMANDS[name] and len(helps[name]) > 10, name
        assert p.get_default('func') is cli.command_module(name).run, name  # its own handler


def test_stress_replan_takes_an_optional_method():
    parse = cli.build_parser(['stress']).parse_args
    assert parse(['stress']).replan is None
    assert parse(['stress', '--replan']).replan == 'zero_order'
    assert parse(['stress', '--replan', '--json']).replan == 'zero_order'
    assert parse(['stress', '--replan', 'full']).replan == 'full'
    with pytest.raises(SystemExit):
        parse(['stress', '--replan', 'fast'])
    summary = {'problem': 'p', 'rate_hz': 50.0, 'seeds': [0], 'estimator': True,
               'hold_compensation': True, 'replan': 'zero_order', 'noise_std': {},
               'cases': {}}
    assert 're-plan (zero_order) once the estimate converged' in stress.format_stress(
        summary, ['CD0'])
    assert 're-plan (zero_order, margin 5e-05) once' in stress.format_stress(
        {**summary, 'replan_margin': 5e-5}, ['CD0'])
    assert parse(['stress', '--replan', '--replan-margin', '5e-5']).replan_margin == 5e-5
    for argv, why in ((['stress', '--replan-margin', '1e-4'], 'only with --replan zero_order'),
                      (['stress', '--replan', 'full', '--replan-margin', '1e-4'],
                       'only with --replan zero_order'),
                      (['stress', '--replan', '--replan-margin', '0.5'],
                       r'0.5 is outside the allowed range \[0.0, 0.1\]')):
        with pytest.raises(ConfigError, match='--replan-margin: ' + why):
            stress.check_arguments(parse(argv))


def test_every_app_with_register_is_in_the_table():
    """An app module that can register a subcommand is in cli.COMMANDS (none forgotten)."""
    mods = [m.name for m in pkgutil.iter_modules(apps.__path__)]
    with_register = {m for m in mods
                     if 'def register(' in (Path(apps.__path__[0]) / f'{m}.py').read_text()}
    assert with_register == set(cli.COMMANDS)


def test_help_lists_every_subcommand():
    r = run('--help', timeout=120)
    assert r.returncode == 0, r.stderr
    sub = subparsers(cli.build_parser())
    for a in sub._choices_actions:
        assert a.dest in r.stdout
        assert a.help.split()[0] in r.stdout
    assert '``' not in r.stdout                          # no RST markup in the terminal


_IMPORTED = """
import sys
from robust_traj_ros.apps import cli
try:
    cli.main(sys.argv[1:])
except SystemExit:
    pass
print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in (
    'robust_traj_ros', 'rclpy', 'matplotlib', 'casadi', 'scipy', 'filterpy', 'pymavlink'))))
"""


@pytest.mark.parametrize('argv, absent', [
    (['--help'], {'casadi', 'scipy', 'rclpy', 'robust_traj_ros.apps.common'}),
    (['--version'], {'casadi', 'rclpy'}),
    (['solve', '--help'], {'rclpy', 'matplotlib', 'filterpy', 'pymavlink',
                           'robust_traj_ros.apps.fly', 'robust_traj_ros.apps.sitl'}),
    (['fly', '--help'], {'matplotlib', 'robust_traj_ros.apps.sitl',
                         'robust_traj_ros.apps.compare'}),
])
def test_a_command_line_imports_only_its_command(argv, absent):
    """robust-traj --help imports no command, robust-traj solve only solve's module."""
    r = subprocess.run([sys.executable, '-c', _IMPORTED, *argv], capture_output=True,
                       text=True, timeout=120, env=ENV)
    assert r.returncode == 0, r.stderr
    loaded = set(r.stdout.split())
    assert not absent & loaded, absent & loaded
    own = f'robust_traj_ros.apps.{argv[0]}'
    assert (own in loaded) == (argv[0] in cli.COMMANDS)


@pytest.mark.parametrize('name', list(cli.COMMANDS))
def test_every_command_runs_as_its_module(name):
    """python -m robust_traj_ros.apps.NAME is robust-traj NAME (apps/__init__.py)."""
    r = subprocess.run([sys.executable, '-m', f'robust_traj_ros.apps.{name}', '--help'],
                       capture_output=True, text=True, timeout=120, env=ENV)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f'usage: robust-traj {name}')


@pytest.mark.parametrize('name', list(cli.COMMANDS))
def test_subcommand_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([name, '--help'])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert f'usage: robust-traj {name}' in out
    # the epilogue lists each exit code once (fly listed 6 twice, with two meanings)
    codes_text = ' '.join(out.split('exit codes:')[1].split())
    codes = re.findall(r'(?:^|,)\s*(\d+)\b', re.sub(r'\([^()]*\)', '', codes_text))
    assert codes[:2] == ['0', '2'] and len(codes) == len(set(codes)), codes_text


@pytest.mark.parametrize('error, code', [(ConfigError('ocp.nodes: bad'), 2),
                                         (SolveError('no', 'Infeasible', 3), 3),
                                         (KeyboardInterrupt(), 130)])
def test_errors_map_to_exit_codes(error, code, capsys):
    def fail(args):
        raise error
    assert common.run_command(argparse.Namespace(func=fail)) == code
    if code != 130:
        assert str(error).split(':')[0] in capsys.readouterr().err


def test_standalone_entry_is_the_subcommand(capsys):
    """python -m robust_traj_ros.apps.<module> ARGS parses as robust-traj <command> ARGS."""
    def register(sub):
        p = sub.add_parser('demo', help='demo')
        p.add_argument('--n', type=int, default=1)
        p.set_defaults(func=lambda a: a.n + 40)
        return p
    assert common.standalone(register, 'demo', ['--n', '2']) == 42


# --------------------------------------------- the uncertain parameter's name in the tables
def test_tables_name_the_models_parameter():
    worst = {'x_dev_max_m': 1.0, 'h_dev_max_m': 1.0, 'V_dev_max_mps': 1.0, 'x_dev_final_m': 1.0,
             'x_dev_predicted_m': 1.0, 'saturation_s': {'C_L': 0.0}}
    summary = {'problem': 'p', 'nodes': 10, 'method': 'trapezoidal', 'estimate_error': 0.05,
               'cases': {'0': {'control_law': 'open_loop', 'tf': 9.0, 'sensitivity_cost': 0.0,
                               'worst_case': worst, 'solve_time_s': 1.0, 'iterations': 3}}}
    assert 'worst of Tmax, m at every corner of P' in compare.format_table(summary, ['Tmax', 'm'])
    case = {'terminal_error': {'h': 0.1}, 'estimate_error_pct': float('nan'), 'law': 'open_loop',
            'x_dev_max_m': 1.0, 'x_dev_final_m': 1.0, 'h_dev_max_m': 1.0, 'saturation_s': 0.0,
            'diverged': False}
    stress_summary = {'problem': 'p', 'rate_hz': 50.0, 'seeds': [0], 'estimator': True,
                      'hold_compensation': True, 'replan': False, 'noise_std': {},
                      'cases': {'0': case}}
    table = stress.format_stress(stress_summary, ['Tmax'])
    assert 'worst of Tmax = p_lb, p_ub' in table and 'Tmax err%' in table and 'CD0' not in table


def test_stress_names_the_runs_whose_simulation_failed(problem, monkeypatch):
    """A run whose vehicle failed (a stall) was a 'diverged yes' row with no reason
    anywhere (the point-mass summary left each run's failure out); now the case lists
    them, in the table and the JSON, as the JSBSim table does."""
    import functools

    from robust_traj_ros.core.evaluation import flight
    from robust_traj_ros.core.sim.vehicle import VehicleSim
    monkeypatch.setattr(flight, 'VehicleSim', functools.partial(VehicleSim, v_min=17.5))
    plans = {'0': get_plan(0)}
    summary = stress.run_stress(problem, seeds=(3,), plans=plans, progress=lambda m: None)
    c = summary['cases']['0']
    assert c['diverged'] is True and len(c['failures']) == 2, c['failures']
    assert c['failures'][0].startswith('CD0 = 0.0105, seed 3: t=0.0020 s: airspeed') and \
        c['failures'][1].startswith('CD0 = 0.0195, seed 3: '), c['failures']
    table = stress.format_stress(summary, problem.model.parameter_names)
    assert c['failures'][-1] in table.splitlines()[-1], table
    monkeypatch.undo()
    assert stress.run_stress(problem, seeds=(3,), plans=plans,
                             progress=lambda m: None)['cases']['0']['failures'] == []


def test_stress_tables_name_the_first_failed_runs_and_count_the_rest():
    """A sweep of many seeds where most runs fail: the table row names the first
    MAX_LISTED_FAILURES failed runs and counts the others (it listed every one, thousands on
    one line); the summary (--json) keeps them all."""
    failures = [f'CD0 = 0.0105, seed {k}: t=0.0020 s: airspeed 17 below v_min' for k in range(25)]
    case = {'terminal_error': {'h': 0.1}, 'estimate_error_pct': float('nan'), 'law': 'open_loop',
            'x_dev_max_m': 1.0, 'x_dev_final_m': 1.0, 'h_dev_max_m': 1.0, 'saturation_s': 0.0,
            'diverged': True, 'failures': failures}
    summary = {'problem': 'p', 'rate_hz': 50.0, 'seeds': list(range(25)), 'estimator': True,
               'hold_compensation': True, 'replan': False, 'noise_std': {},
               'cases': {'0': case}}
    row = stress.format_stress(summary, ['CD0']).splitlines()[-1]
    n = stress.MAX_LISTED_FAILURES
    assert row.endswith(f"({'; '.join(failures[:n])}; ... and {25 - n} more)"), row
    assert failures[n] not in row
    few = {**summary, 'cases': {'0': {**case, 'failures': failures[:2]}}}
    assert stress.format_stress(few, ['CD0']).endswith(f"  ({'; '.join(failures[:2])})")


# ---------------------------------------------------------------------- deviation.png
def test_deviation_figure_shows_the_validation_runs(problem, plans):
    """The curves of deviation.png are the validation's worst-case runs (spec section 6):
    their maxima are the table's worst-case deviations, they start at 0 (x0 is fixed), and
    the figure has a log y axis with units and its legends outside the panels."""
    from robust_traj_ros.apps import plots
    from robust_traj_ros.core.evaluation.validation import validate_plan

    m = problem.model
    devs = compare.deviations(plans, compare.worst_case_runs(problem, plans))
    ix, ih = m.state_names.index('x'), m.state_names.index('h')
    for c, plan in plans.items():
        val = validate_plan(plan, m, problem.validation, monte_carlo=False)
        assert set(devs[c]) == {'p_lb', 'p_ub'}
        for i, s in ((ix, 'x'), (ih, 'h')):
            assert max(d[:, i].max() for _, d in devs[c].values()) == pytest.approx(
                val.worst(s), rel=1e-9, abs=1e-12)
        for t, d in devs[c].values():
            assert t[0] == 0 and t[-1] == pytest.approx(plan.tf) and np.all(d[0] == 0)
    fig = plots.deviation_figure(devs, m, {'p_lb': m.p_lb, 'p_ub': m.p_ub},
                                 {c: f'case {c}' for c in plans})
    try:
        axes = fig.axes
        assert [a.get_ylabel() for a in axes] == ['|x - x_nom| [m]', '|h - h_nom| [m]']
        assert axes[-1].get_xlabel() == 't [s]'
        assert all(a.get_yscale() == 'log' and len(a.lines) == 2 * len(plans) for a in axes)
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        for leg in fig.legends:
            box = leg.get_window_extent(r)
            assert not any(box.overlaps(a.get_window_extent(r)) for a in axes)
        labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
        assert any(lab.startswith('case 0: max x ') for lab in labels)
        assert any('CD0 = 0.0105' in lab for lab in labels)
    finally:
        import matplotlib.pyplot as plt
        plt.close(fig)


def test_the_fly_seed_limit_is_the_sim_nodes():
    """``fly --seed`` is checked at the command line against the one seed limit, which is
    the range of the sim_uav node's ``seed`` (a seed the command line accepts does not fail
    in the node)."""
    pytest.importorskip('rclpy')
    from robust_traj_ros.apps import fly
    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.nodes import sim_uav
    seed = {p.name: p for p in sim_uav.parameters(load_problem())}['seed']
    assert seed.range == (0, common.MAX_SEED)
    parse = cli.build_parser(['fly']).parse_args
    for ok in (0, 3000000000, common.MAX_SEED):
        fly.check_arguments(parse(['fly', '--seed', str(ok), '--out-dir', '']))
    for bad in (-1, common.MAX_SEED + 1):
        with pytest.raises(ConfigError, match=r'^--seed: '):
            fly.check_arguments(parse(['fly', '--seed', str(bad), '--out-dir', '']))


def test_a_saved_plan_stores_the_settings_it_was_solved_with(tmp_path):
    """``solve --out``'s stored config is the problem file with the effective --nodes and
    --method (not the file's 100 trapezoidal), plus a ``solve`` entry; it still loads as
    the problem file (fly --plan, the planner's plan_file) and fits the problem."""
    from robust_traj_ros.core.ocp.plan_file import check_plan_for
    from robust_traj_ros.core.problem import load_problem, problem_from_dict
    out = tmp_path / 'p.npz'
    r = run('solve', '--case', '0', '--nodes', '12', '--method', 'hermite-simpson', '--flight',
            '--out', str(out), '--json')
    assert r.returncode == 0, r.stderr
    plan = Plan.load(out)
    assert plan.N == 12 and plan.method == 'hermite-simpson'
    cfg = plan.config
    assert cfg['name'] == 'uav_climb'
    assert cfg['ocp']['nodes'] == 12 and cfg['ocp']['method'] == 'hermite-simpson'
    assert 'method_by_case' not in cfg['ocp']
    assert cfg['solve'] == {'case': 0, 'formulation': 'flight', 'nodes': 12,
                            'method': 'hermite-simpson',
                            'overrides': {'nodes': 12, 'method': 'hermite-simpson'}}
    again = problem_from_dict({k: v for k, v in cfg.items() if k != 'solve'})
    assert again.flight_ocp.nodes == plan.N
    assert again.flight_ocp.method_of(plan.case) == plan.method
    pb = load_problem()
    check_plan_for(plan, pb.model, pb.raw)


def test_fly_hold_time_error_names_the_option():
    """``fly --hold-time`` out of range: the error names the command-line option (not the
    keyword argument behind it), before anything is started."""
    r = run('fly', '--hold-time', '-1', '--out-dir', '', timeout=120)
    assert r.returncode == 2, r.stderr
    assert '--hold-time: -1' in r.stderr and 'hold_time' not in r.stderr


def test_sitl_true_cd0_error_names_the_option():
    """``sitl --true-cd0`` is checked with the other options, naming the option."""
    pytest.importorskip('pymavlink')
    from robust_traj_ros.apps import sitl
    parse = cli.build_parser(['sitl']).parse_args
    for bad in ('-1', '0', '0.5', 'nan'):
        with pytest.raises(ConfigError, match=r'^--true-cd0: .*outside the allowed range '
                                              r'\(0, 0\.2\]'):
            sitl.check_arguments(parse(['sitl', '--true-cd0', bad]))
    sitl.check_arguments(parse(['sitl', '--true-cd0', '0.02']))


def test_sitl_refuses_a_connection_without_a_valid_port():
    """``sitl --connect udpout:127.0.0.1:99999`` ran with nothing sent and exited 0; a
    bad port is now a configuration error naming --connect and the range."""
    pytest.importorskip('pymavlink')
    from robust_traj_ros.apps import sitl
    parse = cli.build_parser(['sitl']).parse_args
    for bad in ('udpout:127.0.0.1:99999', 'tcp:127.0.0.1:99999', 'udpout:127.0.0.1:abc',
                'udpin:127.0.0.1:0'):
        with pytest.raises(ConfigError, match=r"^--connect: .*the port .* not a number in "
                                              r"\[1, 65535\]"):
            sitl.check_arguments(parse(['sitl', '--connect', bad]))
    sitl.check_arguments(parse(['sitl', '--connect', 'udpout:127.0.0.1:14550']))


def test_vehicle_options_are_checked_by_their_option_names():
    """--aircraft without --vehicle jsbsim, an unknown aircraft, --noise-std of the wrong
    length, and --record in the --out-dir: refused by the option's name before any work
    (they named the node parameters, or failed after the out-dir lock had made it)."""
    pytest.importorskip('rclpy')
    from robust_traj_ros.apps import fly, stress
    for name, mod in (('fly', fly), ('stress', stress)):
        parse = cli.build_parser([name]).parse_args
        with pytest.raises(ConfigError, match=r'^--aircraft: only with --vehicle jsbsim'):
            mod.check_arguments(parse([name, '--aircraft', 'c172p']))
        with pytest.raises(ConfigError, match=r"^--aircraft: 'nosuch' not found"):
            mod.check_arguments(parse([name, '--vehicle', 'jsbsim', '--aircraft', 'nosuch']))
    parse = cli.build_parser(['fly']).parse_args
    with pytest.raises(ConfigError, match=r'^--noise-std: 3 values; expected 1 \(all states\) '
                                          r'or 6'):
        fly.check_arguments(parse(['fly', '--noise-std', '0.1', '0.1', '0.1', '--out-dir', '']))
    fly.check_arguments(parse(['fly', '--noise-std', '0.1', '--out-dir', '']))
    with pytest.raises(ConfigError, match=r'^--record: .* is the --out-dir as well'):
        fly.check_arguments(parse(['fly', '--out-dir', 'out/x', '--record', 'out/x']))
    with pytest.raises(ConfigError, match=r'^--overwrite: only with --record'):
        fly.check_arguments(parse(['fly', '--overwrite', '--out-dir', '']))


def test_fly_refuses_a_law_its_case_has_no_gains_for(tmp_path):
    """``fly --case 0 --mode feedback`` flew open loop (case 0's plan has no gains K, and
    the controller falls back) while its summary said ``law feedback``. Cases 0 and 1 fly
    open loop only: another --mode is refused by the option's name with the laws allowed
    for the case, exit 2 before any work (no solve, no --out-dir made); cases 2 and 3
    take every law. A --plan file's case is checked once it is read, and Bringup refuses
    the combination too (its summary's ``mode`` is the law flown)."""
    pytest.importorskip('rclpy')
    from robust_traj_ros.apps import fly
    from robust_traj_ros.apps.bringup import Bringup
    from robust_traj_ros.core.problem import load_problem
    parse = cli.build_parser(['fly']).parse_args
    for case, name in (('0', 'minimum time'), ('1', 'robust open loop')):
        for law in ('feedback', 'predicted'):
            with pytest.raises(ConfigError, match=rf'^--mode {law}: the plan of case {case} '
                                                  rf'\({name}\) has no gains K .*allowed for '
                                                  rf'case {case}: open_loop \(its default\)'):
                fly.check_arguments(parse(['fly', '--case', case, '--mode', law,
                                           '--out-dir', '']))
        fly.check_arguments(parse(['fly', '--case', case, '--mode', 'open_loop',
                                   '--out-dir', '']))
    for case in ('2', '3'):
        for law in fly.LAW_CHOICES:
            fly.check_arguments(parse(['fly', '--case', case, '--mode', law, '--out-dir', '']))
    with pytest.raises(ValueError, match=r"^mode: 'feedback': the plan of case 0 has no gains "
                                         r"K; allowed for case 0: \['open_loop'\]"):
        Bringup(case=0, mode='feedback')
    out = tmp_path / 'fig'
    r = run('fly', '--case', '0', '--mode', 'feedback', '--out-dir', str(out), '--json',
            timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert '--mode feedback: the plan of case 0' in r.stderr and 'Traceback' not in r.stderr
    assert r.stdout == '' and 'solving' not in r.stderr and not out.exists()
    # a plan file of case 1 (read after the lock: the --out-dir it made is removed again)
    plan = get_plan(1)
    plan.config = load_problem().raw
    path = plan.save(tmp_path / 'p1.npz')
    r = run('fly', '--plan', str(path), '--mode', 'predicted', '--out-dir', str(out),
            timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert '--mode predicted: the plan of case 1 (robust open loop)' in r.stderr
    assert not out.exists()


def test_jsbsim_fit_checks_its_grid_before_any_trim(monkeypatch, capsys):
    """--speeds outside the trim's [1, 500] m/s, --gammas outside +-68.75 deg (it reported
    the trim's radians), fewer than 3 distinct points: exit 2 naming the option, no trim."""
    from robust_traj_ros.apps import jsbsim
    parse = cli.build_parser(['jsbsim']).parse_args
    for argv, message in ((['--speeds', '-5', '10'], r'^--speeds: -5\.0 is outside the allowed '
                                                     r'range \[1\.0, 500\.0\]'),
                          (['--gammas', '95'], r'^--gammas: 95\.0 is outside the allowed range '
                                               r'\[-68\.75, 68\.75\]'),
                          (['--speeds', '17', '17', '--gammas', '0', '0'],
                           r'^--speeds, --gammas: 1 distinct trim point')):
        with pytest.raises(ConfigError, match=message):
            jsbsim.check_grid(parse(['jsbsim', 'fit', *argv]))
    jsbsim.check_grid(parse(['jsbsim', 'fit']))


def test_json_safe_makes_plain_json_of_numpy_values():
    """Every --json output goes through json_safe (sitl's and jsbsim fit's too, which used
    json.dumps(default=float) and would print NaN, which is not JSON): numpy booleans and
    arrays become plain values, NaN and inf null."""
    import json

    import numpy as np

    from robust_traj_ros.core.jsonio import json_safe
    obj = {'ok': np.bool_(True), 'x': np.array([1.0, np.nan]), 1: np.float32(np.inf),
           'n': [np.int64(3), (np.nan,)]}
    text = json.dumps(json_safe(obj), allow_nan=False)
    assert json.loads(text) == {'ok': True, 'x': [1.0, None], '1': None, 'n': [3, [None]]}
