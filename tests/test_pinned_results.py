"""`robust-traj compare` pinned on every shipped problem file: a change of the solver
options, the formulation or the validation that lands in another optimum or changes a
reported number fails here. One compare per config per session (the shipped problem
reuses the session's plans); the README's results table is checked against the pins.

Tolerances: tf to 1e-4 s and the total cost to 1e-5 relative (local optima of one
problem differ by far more: the wings-level case 1 has one at tf 9.0536 s, cost 10.619,
and the better one at the 10 s limit, cost 10.486), the worst-case x deviation to 5 %
(+ 1 mm), the certificate's verdict exactly. Where the gains are not determined by the
cost (docs/method.md 7.6: only K S enters, and with np = 3 only one column of it is
penalized), IPOPT's path picks among nearly equivalent gains, and the path changes with
the BLAS threads of MUMPS (OPENBLAS_NUM_THREADS=1 against the default 2 on the 2-core
machine): the flown deviation of those plans is pinned loosely (:data:`LOOSE`), and the
certificate of np3's case 3, whose gains then cancel S_x/dCD0 at the nodes or do not, not
at all (:data:`UNSETTLED`; its config says why).
"""

import functools
import json
import re
from pathlib import Path

import numpy as np
import pytest
from background import Commands, selected

from robust_traj_ros.apps.compare import run_compare
from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.model.model import Control, Model, Parameter, State
from robust_traj_ros.core.ocp.description import RobustProblem
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
from robust_traj_ros.core.ocp.settings import OCPSettings
from robust_traj_ros.core.problem import load_problem, problem_from_dict

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted(p.name for p in (REPO / 'config').glob('*.yaml'))

#: config -> case -> (tf [s], total cost, worst-case x deviation [m], certificate ok);
#: 2026-12-17, ./robust-traj compare --json on each config (docs/results.md)
PINS = {
    'article.yaml': {
        0: (9.053582579356972, 9.053582579356972, 3.040866905735612, True),
        1: (10.000000099992254, 496.3662896955851, 1.1049454818734574, True),
        2: (9.052405365728056, 9.05250874958121, 0.0032885937491755612, True),
        3: (9.055634742230787, 9.057389319293423, 0.009047051915445081, True),
    },
    'uav_climb.yaml': {
        0: (8.872313065140998, 8.872313065140998, 3.120355406338831, True),
        1: (9.91914634618327, 10.353306583012584, 1.051182799999836, True),
        2: (8.872313065070884, 8.872313187667542, 0.046559358804643125, False),
        3: (8.87254925780024, 8.87284292855413, 0.05081583572419035, True),
    },
    'uav_climb_np3.yaml': {
        0: (8.872313065140998, 8.872313065140998, 24.153975821748972, True),
        1: (9.919146349301279, 10.353306583027853, 11.820976231618118, True),
        2: (8.872313065070594, 8.872313187905535, 4.278798056402323, False),
        3: (8.872313482032302, 8.872313726833394, 10.997013566208423, True),
    },
    'uav_climb_wings_level.yaml': {
        0: (9.053582579356972, 9.053582579356972, 3.040866905735612, True),
        1: (10.00000005904856, 10.486366569853171, 1.1049457901560515, True),
        2: (9.053582579356936, 9.053582748399124, 0.01374590964564959, False),
        3: (9.054022011026976, 9.054401394714025, 0.051402631749418504, True),
    },
}


#: (config, case) -> relative tolerance of the x deviation where the gains are not unique:
#: article case 2 0.0033 m (2 BLAS threads) / 0.0051 m (1), np3 case 3 11.0 / 9.7 m
LOOSE = {('article.yaml', 2): 0.6, ('uav_climb_np3.yaml', 3): 0.2}
#: (config, case) whose certificate depends on IPOPT's path (np3 case 3: 0.030 with 2 BLAS
#: threads, 0.39 with 1)
UNSETTLED = {('uav_climb_np3.yaml', 3)}


def test_every_shipped_config_is_pinned():
    assert sorted(PINS) == CONFIGS


#: the tests that read a compare of a config other than the shipped problem's, by config
USES = {'test_wings_level_case1_reaches_its_tf_limit': ['uav_climb_wings_level.yaml'],
        'test_article_table_is_reproduced': ['article.yaml']}


@pytest.fixture(scope='module')
def compare_of(request):
    """config name -> compare summary: the shipped problem's from the session's plans, every
    other config's by ``robust-traj compare --config C --json`` (the command the pins come
    from), the selected tests' configs started at once in the background (tests/background.py),
    the longest first."""
    wanted = {item.callspec.params['name'] for item in request.session.items
              if getattr(item, 'originalname', '') == 'test_compare_is_pinned'
              and item.module.__name__ == __name__}
    wanted |= {n for test, names in USES.items() if selected(request, test) for n in names}
    longest_first = ['uav_climb_np3.yaml', 'article.yaml', 'uav_climb_wings_level.yaml']
    with Commands() as bg:
        def start(name):
            bg.start(name, ['compare', '--config', REPO / 'config' / name, '--json',
                            '--out-dir', ''], timeout=900)
        for name in [n for n in longest_first if n in wanted] + sorted(
                wanted - set(longest_first) - {'uav_climb.yaml'}):
            start(name)
        problem, plans = request.getfixturevalue('problem'), request.getfixturevalue('plans')

        @functools.lru_cache(maxsize=None)
        def get(name):
            if name == 'uav_climb.yaml':
                return run_compare(problem, None, progress=lambda m: None, plans=plans)
            if name not in wanted:
                start(name)
            r = bg.result(name)
            assert r.returncode == 0, r.stderr[-3000:]
            return json.loads(r.stdout)
        yield get


@pytest.mark.parametrize('name', CONFIGS)
def test_compare_is_pinned(compare_of, name):
    out = compare_of(name)
    for case, (tf, cost, xdev, ok) in PINS[name].items():
        c = out['cases'][str(case)]
        assert c['tf'] == pytest.approx(tf, abs=1e-4), (name, case, c['tf'])
        assert c['cost']['total'] == pytest.approx(cost, rel=1e-5), (name, case, c['cost'])
        rel = LOOSE.get((name, case), 0.05)
        assert c['worst_case']['x_dev_max_m'] == pytest.approx(xdev, rel=rel, abs=1e-3), \
            (name, case, c['worst_case'])
        if (name, case) not in UNSETTLED:
            assert c['certificate']['ok'] is ok, (name, case, c['certificate']['worst'])
        assert c['status'] in ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
    # a certificate that fails is the article's case 2 of a trapezoidal config (or np3's
    # unsettled case 3), and the config says why
    text = (REPO / 'config' / name).read_text()
    for case in PINS[name]:
        if not PINS[name][case][3]:
            assert case == 2 and 'Case 2' in text and 'fails' in text
        if (name, case) in UNSETTLED:
            assert f'Case {case}' in text and 'depends on' in text


def test_wings_level_case1_reaches_its_tf_limit(compare_of):
    """The better optimum of the wings-level case 1 sits at the 10 s limit; the kept start
    and every start tried are in the JSON."""
    c1 = compare_of('uav_climb_wings_level.yaml')['cases']['1']
    assert c1['tf'] == pytest.approx(10.0, abs=1e-6)
    assert set(c1['starts']) == {'guess', 'slow_climb', 'continuation'}
    assert c1['start'] in c1['starts']
    best = min(v['cost'] for v in c1['starts'].values() if 'cost' in v)
    assert c1['cost']['total'] == pytest.approx(best, rel=1e-6)


def test_article_table_is_reproduced(compare_of):
    """The article's results (spec section 6, its Table 3 cases): tf 9.05, 10 (the limit),
    9.05, 9.07 s; x deviations at CD0 +-30 % about 3 m (case 0), about 1 m (case 1),
    below 1 cm (cases 2, 3); case 3 with the 5 % estimate error up to 15 cm. Ours: case 3
    at 9.056 s (docs/results.md says why)."""
    out = compare_of('article.yaml')
    cases = out['cases']
    x = {c: cases[str(c)]['worst_case']['x_dev_max_m'] for c in range(4)}
    tf = {c: cases[str(c)]['tf'] for c in range(4)}
    assert tf[0] == pytest.approx(9.05, abs=0.01) and tf[2] == pytest.approx(9.05, abs=0.01)
    assert tf[1] == pytest.approx(10.0, abs=1e-6)
    assert 9.05 < tf[3] < 9.07
    assert 2.5 < x[0] < 3.5 and 0.8 < x[1] < 1.2 and x[2] < 0.01 and x[3] < 0.01
    est = cases['3']['imperfect_estimate']['x_dev_max_m']
    assert out['estimate_error_of'] == 'deviation' and 0.10 < est < 0.17
    assert cases['1']['sensitivity_cost'] > 10 * cases['1']['tf']    # the penalty dominates
    assert all(cases[str(c)]['certificate']['ok'] for c in range(4))


def _readme_rows():
    text = (REPO / 'README.md').read_text()
    rows = {}
    for m in re.finditer(r'^\| (\d) [^|]+\|[^|]+\| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| '
                         r'([\d.]+) \| ([\d.]+) \| (\w+) [\d.]+ \|$', text, re.M):
        rows[int(m[1])] = [float(v) for v in m.groups()[1:6]] + [m[7]]
    return rows


def test_readme_results_table_is_what_compare_gives(compare_of):
    rows = _readme_rows()
    assert sorted(rows) == [0, 1, 2, 3], rows
    out = compare_of('uav_climb.yaml')
    for case, (tf, xdev, hdev, xpred, mc, cert) in rows.items():
        c = out['cases'][str(case)]
        w = c['worst_case']
        got = (c['tf'], w['x_dev_max_m'], w['h_dev_max_m'], w['x_dev_predicted_m'],
               c['monte_carlo']['x_dev_p95_m'])
        assert tf == pytest.approx(got[0], abs=1e-4), (case, got)
        for shown, value in zip((xdev, hdev, xpred, mc), got[1:]):
            assert shown == pytest.approx(value, abs=6e-4), (case, got)
        assert cert == ('ok' if c['certificate']['ok'] else 'FAIL')


# --------------------------------------------------------------- solve strategies
def test_starts_are_validated():
    raw = load_problem().raw
    ocp = dict(raw['ocp'])
    with pytest.raises(ConfigError, match=r"ocp.starts.1: 'warm' is not one of"):
        problem_from_dict({**raw, 'ocp': {**ocp, 'starts': {1: ['warm']}}})
    with pytest.raises(ConfigError, match=r'ocp.starts \(case\): 4 is outside'):
        problem_from_dict({**raw, 'ocp': {**ocp, 'starts': {4: ['guess']}}})
    with pytest.raises(ConfigError, match='ocp.starts.1: a start is listed twice'):
        OCPSettings(starts={1: ('guess', 'guess')})
    with pytest.raises(ConfigError, match=r"ocp.method_by_case.2: 'euler' is not one of"):
        problem_from_dict({**raw, 'ocp': {**ocp, 'method_by_case': {2: 'euler'}}})
    with pytest.raises(ConfigError, match="validation.estimate_error_of: 'p0' is not one of"):
        problem_from_dict({**raw, 'validation': {'estimate_error_of': 'p0'}})
    pb = problem_from_dict({**raw, 'ocp': {**ocp, 'method_by_case': {2: 'hermite-simpson'}}})
    assert pb.ocp.method_of(2) == 'hermite-simpson' and pb.ocp.method_of(3) == 'trapezoidal'
    assert RobustOCP(pb.model, pb.ocp.with_(nodes=6), 2).method == 'hermite-simpson'


def test_starts_keep_the_best_and_report_every_one():
    """Case 0 with the boundary-condition guess and the slow climb: the lower cost is
    kept, both are reported, and a start that does not apply says so."""
    pb = load_problem()
    st = pb.ocp.with_(nodes=30, starts={0: ('guess', 'slow_climb', 'continuation')})
    plan = RobustOCP(pb.model, st, 0).solve()
    tried = plan.stats.starts
    assert set(tried) == {'guess', 'slow_climb', 'continuation'}
    assert tried['continuation']['status'] == 'not_applicable'
    costs = {k: v['cost'] for k, v in tried.items() if 'cost' in v}
    assert plan.cost['total'] == pytest.approx(min(costs.values()), rel=1e-6)
    assert plan.stats.start in costs
    assert plan.stats.solve_time_s > 0


# ------------------------------------------------------------------- np > 1
def cart2():
    """A cart with uncertain friction c and mass mc (two parameters)."""
    import casadi as ca  # noqa: PLC0415 (only here)
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 2)
    return Model.from_expressions(
        'cart', x, u, p, ca.vertcat(x[1], u[0] / p[1] - p[0] * x[1]),
        states=[State('s', 'm', 0, 20, 0.0, 10.0, 10), State('v', 'm/s', -10, 10, 0.0, 0.0, 5)],
        controls=[Control('F', 'N', -2, 2, -4, 4, 2)],
        parameters=[Parameter('c', 0.2, 0.1, 0.3, '1/s'), Parameter('mc', 1.0, 0.8, 1.2, 'kg')])


def test_np2_defaults_to_every_corner_and_the_validation_checks_them():
    """With two parameters the default imposes (14), (15) at the four corners of P; with
    ``worst_case: bounds`` (only p_lb, p_ub) the updated controls of case 3 leave their
    bounds and rate limits at the mixed corners, and the validation reports it."""
    from robust_traj_ros.core.evaluation.validation import validate_plan  # noqa: PLC0415
    from robust_traj_ros.core.problem import ValidationSettings  # noqa: PLC0415

    m = cart2()
    w = np.zeros((2, 2))
    w[0] = [1.0, 1.0]
    base = OCPSettings(nodes=80, weights=w, gain_lower=-2, gain_upper=2, tf_lower=0.5,
                       tf_upper=20, tf_guess=6)
    assert base.worst_case is None
    assert len(RobustProblem(m, base, 3).worst_case_deltas()) == 4
    out = {}
    for wc in ('bounds', None):
        plan = RobustOCP(m, base.with_(worst_case=wc), 3).solve()
        val = validate_plan(plan, m, ValidationSettings(monte_carlo_samples=0))
        assert {r.label for r in val.by_label('worst')} == {'worst/lb', 'worst/ub',
                                                            'worst/lu', 'worst/ul'}
        out[wc] = val.update_violations()
    assert out[None]['violated'] == [] and out[None]['rate'] < 1e-6
    assert out['bounds']['rate'] > 0.5 and out['bounds']['bounds'] > 0.1
    assert {lab for lab, *_ in out['bounds']['violated']} <= {'worst/lu', 'worst/ul'}
