"""The public API and the problem's own terms (docs/api.md): the package root, the Mayer
and Lagrange terms, path constraints, boundary conditions, the feedback mask, weights in
deviation units, the same in problem files, and a clear error for every misuse.

Checked against analytic optima (minimum effort and minimum time of a double integrator),
exact integrals of the plans' own controls and hand evaluations of the constraints."""

import copy
import math
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

import robust_traj_ros as rt
from robust_traj_ros import (
    Case,
    ConfigError,
    Control,
    HermiteSimpson,
    Model,
    OCPSettings,
    Parameter,
    PathConstraints,
    Plan,
    RobustOCP,
    State,
)
from robust_traj_ros.core.control import law
from robust_traj_ros.core.model.model import ModelError
from robust_traj_ros.core.ocp.description import RobustProblem
from robust_traj_ros.core.ocp.expressions import Expressions, PathConstraintText
from robust_traj_ros.core.problem import problem_from_dict

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml'
INF = math.inf


# ------------------------------------------------------------------ the package root
def test_public_api_from_the_package_root():
    """The names of docs/api.md come from the package root and are the defining classes."""
    from robust_traj_ros.core.model import model as model_mod
    from robust_traj_ros.core.ocp import case, description, plan, robust_ocp, settings
    expected = {'Model': model_mod.Model, 'State': model_mod.State,
                'Control': model_mod.Control, 'Parameter': model_mod.Parameter,
                'OCPSettings': settings.OCPSettings, 'RobustOCP': robust_ocp.RobustOCP,
                'Case': case.Case, 'Plan': plan.Plan,
                'PathConstraints': description.PathConstraints,
                # the errors docs/api.md says are raised, to be caught by their names
                'ModelError': model_mod.ModelError, 'PlanFileError': plan.PlanFileError}
    for name, obj in expected.items():
        assert getattr(rt, name) is obj, name
        assert name in rt.__all__ and name in dir(rt)
    fields = set(Plan.__dataclass_fields__)
    assert {'t', 'x', 'u', 'S', 'K', 'cost', 'stats'} <= fields
    assert isinstance(Plan.tf, property)
    with pytest.raises(AttributeError, match='no attribute'):
        rt.NoSuchThing  # noqa: B018


def test_package_root_loads_casadi_only_when_a_name_is_used():
    code = ('import sys, robust_traj_ros as r; assert "casadi" not in sys.modules; '
            'r.RobustOCP; assert "casadi" in sys.modules; print("ok")')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.stdout.strip() == 'ok', out.stderr


# ----------------------------------------------------------------------- test models
def double_integrator(final=(None, None), c=(0.0, -0.1, 0.1)):
    """s' = v, v' = a - c v with an uncertain friction c (nominal 0: s'' = a)."""
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 1)
    return Model.from_expressions(
        'double_integrator', x, u, p, ca.vertcat(x[1], u[0] - p[0] * x[1]),
        states=[State('s', 'm', -20, 20, 0.0, final[0], 5),
                State('v', 'm/s', -10, 10, 0.0, final[1], 2)],
        controls=[Control('a', 'm/s^2', -1, 1)],
        parameters=[Parameter('c', *c, unit='1/s')])


def effort(x, u, p):
    return u[0] ** 2


def no_mayer(x0, xf, tf):
    return 0


def rest_at_one(x0, xf, p):
    return ca.vertcat(xf[0] - 1.0, xf[1])


def fixed_tf(T, **kw):
    return OCPSettings(tf_lower=T, tf_upper=T, **kw)


# ------------------------------------------------------- Lagrange term, boundary conditions
@pytest.mark.parametrize('method, rel', [('trapezoidal', 1e-2), ('hermite-simpson', 1e-6)])
def test_minimum_effort_matches_the_analytic_optimum(method, rel):
    """min int a^2 dt, s: 0 -> 1 at rest in T = 3 s (boundary conditions psi = 0, no final
    values on the states): a*(t) = 6/T^2 (1 - 2t/T), J* = 12/T^3. Hermite-Simpson is exact
    for this cubic s(t); the trapezoidal rule to O(h^2)."""
    m = double_integrator()
    T = 3.0
    plan = RobustOCP(m, fixed_tf(T, nodes=40, method=method), Case.NOMINAL, mayer=no_mayer,
                     lagrange=effort, boundary_conditions=rest_at_one).solve()
    assert plan.tf == T
    assert plan.cost['lagrange'] == pytest.approx(12 / T**3, rel=rel)
    assert plan.cost['total'] == pytest.approx(plan.cost['lagrange'], rel=1e-14)
    np.testing.assert_allclose(plan.u[:, 0], 6 / T**2 * (1 - 2 * plan.t / T),
                               atol=50 * rel)
    np.testing.assert_allclose(plan.x[-1], [1.0, 0.0], atol=1e-9)


def test_lagrange_term_is_the_transcriptions_quadrature():
    """The reported Lagrange cost is the trapezoidal sum over the nodes of l(x, u, p0)
    (here l = a^2 + 0.1 v^2, evaluated by hand on the plan)."""
    m = double_integrator()
    plan = RobustOCP(m, fixed_tf(3.0, nodes=20), 0, mayer=no_mayer,
                     lagrange=lambda x, u, p: u[0] ** 2 + 0.1 * x[1] ** 2,
                     boundary_conditions=rest_at_one).solve()
    ell = plan.u[:, 0] ** 2 + 0.1 * plan.x[:, 1] ** 2
    assert plan.cost['lagrange'] == pytest.approx(np.trapezoid(ell, plan.t), rel=1e-12)


# ------------------------------------------------------------------- path constraints
def test_speed_limit_gives_the_analytic_minimum_time():
    """s: 0 -> 10 m at rest, |a| <= 1, and |v| <= 2 as a path constraint g = v: accelerate,
    cruise, brake: tf* = d / vmax + vmax / amax = 7 s (6.32 s without the limit)."""
    m = double_integrator(final=(10.0, 0.0))
    st = OCPSettings(nodes=60, tf_lower=1, tf_upper=20, tf_guess=8)
    free = RobustOCP(m, st, 0).solve()
    plan = RobustOCP(m, st, 0, path_constraints=(lambda x, u, p: x[1], -INF, 2.0)).solve()
    assert free.tf == pytest.approx(2 * math.sqrt(10), rel=2e-2)
    assert plan.tf == pytest.approx(7.0, rel=5e-3)
    assert plan.x[:, 1].max() <= 2.0 + 1e-7


def test_case3_imposes_the_rows_with_u_on_the_worst_case_updated_controls():
    """g = a (1 + 10 c) <= 0.8 involves u and p: in case 3 it holds at every node for the
    updated control a + G dp at the worst-case parameter p0 + dp, and is active there;
    g = v (no u) is imposed on the nominal only. Row counts: N + 1 per nominal row, N + 1
    more per worst-case offset for a row with u."""
    m = double_integrator(final=(10.0, 0.0))
    st = OCPSettings(nodes=40, weights=[[1.0], [0.0]], gain_lower=-2, gain_upper=2,
                     gain_rate_limit=2.0, tf_lower=1, tf_upper=30, tf_guess=12)
    g = PathConstraints(lambda x, u, p: ca.vertcat(u[0] * (1 + 10 * p[0]), x[1]),
                        [-INF, -INF], [0.8, 2.0])
    plan = RobustOCP(m, st, 3, path_constraints=g).solve()
    worst = []
    for p in (m.p_lb, m.p_ub):
        up = plan.u[:, 0] + plan.predicted_update(plan.t, p)[:, 0]
        worst.append(np.max(up * (1 + 10 * p[0])))
    assert max(worst) <= 0.8 + 1e-7 and max(worst) > 0.8 - 1e-4
    assert plan.x[:, 1].max() <= 2.0 + 1e-7
    small = st.with_(nodes=6)
    rows = {k: RobustOCP(m, small, 3, path_constraints=v)._built.shared.nlp['g'].numel()
            for k, v in (('none', None), ('u', g))}
    assert rows['u'] - rows['none'] == 7 * 2 + 7 * 2      # 2 nominal rows, 1 row x 2 offsets


# ------------------------------------------------------------------------ feedback mask
def test_feedback_mask_fixes_the_gain_columns_at_zero_and_the_laws_ignore_them():
    m = double_integrator(final=(10.0, 0.0))
    st = OCPSettings(nodes=30, weights=[[1.0], [0.0]], gain_lower=-2, gain_upper=2,
                     gain_rate_limit=2.0, tf_lower=1, tf_upper=30, tf_guess=8)
    p0 = RobustOCP(m, st, 0).solve()
    by_name = RobustOCP(m, st.with_(feedback_states=['s']), 2)
    by_index = RobustOCP(m, st.with_(feedback_states=(0,)), 2)
    np.testing.assert_array_equal(by_name._built.lbz, by_index._built.lbz)
    plan = by_name.solve(p0)
    assert np.all(plan.K[:, :, 1] == 0.0) and np.abs(plan.K[:, :, 0]).max() > 1e-3
    x = plan.state(2.0)
    dv = x + np.array([0.0, 0.3])               # a deviation of the masked state only
    np.testing.assert_array_equal(law.command(plan, 'feedback', 2.0, x=dv),
                                  law.command(plan, 'feedback', 2.0, x=x))
    every = RobustOCP(m, st.with_(feedback_states=['s', 'v']), 2)._built
    default = RobustOCP(m, st, 2)._built
    np.testing.assert_array_equal(every.lbz, default.lbz)
    assert every.shared is default.shared


# --------------------------------------------------------------- weights in deviation units
def test_deviation_weights_are_sensitivity_weights_times_the_squared_half_width():
    """w_ij per unit of (S_ij * half-width_j)^2 is w_ij half-width_j^2 per unit of S_ij^2:
    the same NLP (one cached solver), for the integrand and the terminal penalty."""
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 2)
    m = Model.from_expressions(
        'cart2', x, u, p, ca.vertcat(x[1], u[0] / p[1] - p[0] * x[1]),
        states=[State('s', 'm', 0, 20, 0.0, 10.0, 10), State('v', 'm/s', -10, 10, 0.0, 0.0)],
        controls=[Control('F', 'N', -2, 2)],
        parameters=[Parameter('c', 0.2, 0.1, 0.3), Parameter('M', 1.0, 0.5, 1.5)])
    w = np.array([[1.0, 2.0], [0.0, 0.5]])
    hw = np.array([0.1, 0.5])
    dev = OCPSettings(nodes=6, weights=w, terminal_weights=w, weight_units='deviation')
    pb = RobustProblem(m, dev, 3)
    np.testing.assert_allclose(pb.weights, w * hw**2, rtol=1e-15)
    np.testing.assert_allclose(pb.terminal_weights, w * hw**2, rtol=1e-15)
    sens = dev.with_(weights=pb.weights, terminal_weights=pb.terminal_weights,
                     weight_units='sensitivity')
    assert RobustOCP(m, dev, 3)._built.shared is RobustOCP(m, sens, 3)._built.shared
    # the default stays per unit of S^2
    assert np.array_equal(RobustProblem(m, dev.with_(weight_units='sensitivity'), 3).weights,
                          w)


def test_continuation_start_scales_the_converted_weights_and_keeps_the_terms():
    """The ``continuation`` start's first solve has the weights x CONTINUATION_FACTOR in
    the units the NLP uses (converted once, not twice) and the problem's own terms: with
    deviation units it gives the plan of the same weights per unit of S^2."""
    m = Model.from_expressions(
        'cart1', *(lambda x, u, p: (x, u, p, ca.vertcat(x[1], u[0] - p[0] * x[1])))(
            ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 1)),
        states=[State('s', 'm', 0, 20, 0.0, 10.0, 10), State('v', 'm/s', -10, 10, 0.0, 0.0)],
        controls=[Control('F', 'N', -2, 2)], parameters=[Parameter('c', 0.2, 0.1, 0.3)])
    w = np.array([[1.0], [0.5]])
    dev = OCPSettings(nodes=10, weights=w, weight_units='deviation', tf_lower=1.0,
                      tf_upper=30.0, starts={1: ('continuation',)})
    sens = dev.with_(weights=w * 0.1**2, weight_units='sensitivity')
    a, b = (RobustOCP(m, st, 1, lagrange=effort).solve() for st in (dev, sens))
    assert a.stats.start == b.stats.start == 'continuation'
    np.testing.assert_allclose(a.x, b.x, rtol=1e-6, atol=1e-8)
    assert a.cost['lagrange'] == pytest.approx(b.cost['lagrange'], rel=1e-6)


# ------------------------------------------------------------- unchanged without them
def test_without_the_new_arguments_the_nlp_is_the_same(problem):
    """No new argument, or each one at its default: one structure, one cached NLP (the
    expression graph and the plans are pinned by tests/test_ocp.py)."""
    st = problem.ocp.with_(nodes=6)
    base = RobustOCP(problem.model, st, 3)._built
    explicit = RobustOCP(problem.model, st.with_(feedback_states=None, expressions=None,
                                                 weight_units='sensitivity'), 3,
                         mayer=None, lagrange=None, path_constraints=None,
                         boundary_conditions=None)._built
    assert explicit.shared is base.shared and explicit.key == base.key
    np.testing.assert_array_equal(explicit.lbz, base.lbz)


# ------------------------------------------------------------------------------ misuse
def _cases():
    """(what, keyword arguments of RobustOCP or OCPSettings changes, expected message)."""
    m = double_integrator()
    other = ca.SX.sym('x', 2)          # a symbol that is not an argument
    return m, [
        ('non-scalar mayer', {'mayer': lambda x0, xf, tf: xf},
         r'mayer\(x0, xf, tf\): expected a scalar \(1 x 1\).*got 2 x 1'),
        ('mayer not callable', {'mayer': 3.0}, r'mayer.*expected a function'),
        ('mayer of other symbols', {'mayer': lambda x0, xf, tf: other[0]},
         r'mayer.*depends on symbols \[.x_0.\] that are not its arguments'),
        ('mayer raising', {'mayer': lambda x0, xf, tf: tf if tf > 1 else 1},
         r'mayer\(x0, xf, tf\): calling it with CasADi SX symbols failed \(RuntimeError'),
        ('math on a symbol', {'mayer': lambda x0, xf, tf: math.sqrt(tf)},
         r'mayer.*entry 0 is the constant nan; use CasADi operations'),
        ('mayer returning text', {'mayer': lambda x0, xf, tf: 'tf'},
         r'mayer.*returned str; expected a CasADi SX'),
        ('mayer in MX', {'mayer': lambda x0, xf, tf: ca.MX.sym('t')},
         r'mayer.*returned an MX expression'),
        ('non-scalar lagrange', {'lagrange': lambda x, u, p: ca.vertcat(u, u)},
         r'lagrange\(x, u, p\): expected a scalar.*got 2 x 1'),
        ('lagrange of model symbols', {'lagrange': lambda x, u, p: other[1] ** 2},
         r'lagrange\(x, u, p\): depends on symbols \[.x_1.\]'),
        ('path not a triple', {'path_constraints': (lambda x, u, p: x[0], 1.0)},
         r'path_constraints: expected \(g, lower, upper\)'),
        ('path row vector', {'path_constraints': (lambda x, u, p: ca.horzcat(x[0], u[0]),
                                                  0, 1)},
         r'g\(x, u, p\): expected a column vector.*got 1 x 2'),
        ('path bounds length', {'path_constraints': (lambda x, u, p: ca.vertcat(x[0], u[0]),
                                                     [0, 0, 0], 1)},
         r'path_constraints: lower: expected one number or 2 numbers.*shape \(3,\)'),
        ('path lower > upper', {'path_constraints': (lambda x, u, p: x[0], 2, 1)},
         r'^path_constraints: row 0 \(g\[0\] = s\): lower bound 2\.0 > upper bound 1\.0$'),
        ('path without a bound', {'path_constraints': (lambda x, u, p: x[0], -INF, INF)},
         r'^path_constraints: row 0 \(g\[0\] = s\): has no finite bound \(lower -inf, '
         r'upper inf\); give a finite lower or upper bound, or both$'),
        # a bound on the wrong side of infinity: the row and the bound named (it was "row 0
        # has no finite bound", which named neither)
        ('path lower inf', {'path_constraints': (lambda x, u, p: ca.vertcat(x[0], x[1] + u[0]),
                                                 [-1, INF], INF)},
         r'^path_constraints: row 1 \(g\[1\] = \(v\+a\)\): bounds \[inf, inf\] admit no '
         r'finite value: the lower bound is inf \(a lower bound may be -inf, an upper '
         r'bound inf, not the other way round\)$'),
        ('path upper -inf', {'path_constraints': (lambda x, u, p: x[0], -INF, -INF)},
         r'^path_constraints: row 0 \(g\[0\] = s\): bounds \[-inf, -inf\] admit no finite '
         r'value: the upper bound is -inf'),
        ('path NaN bound', {'path_constraints': (lambda x, u, p: x[0], math.nan, 1)},
         r'path_constraints: lower: NaN'),
        ('path bound a string', {'path_constraints': (lambda x, u, p: x[0], '0', 1)},
         r"path_constraints: lower: expected one number or 1 numbers .*got '0'"),
        ('path bound a boolean', {'path_constraints': (lambda x, u, p: x[0], -1, True)},
         r'path_constraints: upper: expected one number or 1 numbers .*got True'),
        ('mayer with 1/0 in it', {'mayer': lambda x0, xf, tf: tf + 1 / ca.SX(0)},
         r'mayer\(x0, xf, tf\): entry 0 has the constant inf in it; every constant of it '
         r'must be finite'),
        ('lagrange with log(0) in it', {'lagrange': lambda x, u, p: u[0] ** 2 + ca.log(0)},
         r'lagrange\(x, u, p\): entry 0 has the constant -inf in it'),
        ('bc with sqrt(-1) in it', {'boundary_conditions': lambda x0, xf, p: ca.vertcat(
            xf[0] - 1, xf[1] + ca.sqrt(-1))},
         r'boundary_conditions\(x0, xf, p\): entry 1 has the constant nan in it'),
        ('path of p only', {'path_constraints': (lambda x, u, p: ca.vertcat(x[0], p[0]),
                                                 -1, 1)},
         r'g\(x, u, p\): row 1 depends on neither x nor u'),
        ('path of model symbols', {'path_constraints': (lambda x, u, p: other[0], -1, 1)},
         r'g\(x, u, p\): depends on symbols'),
        ('bc not a vector', {'boundary_conditions': lambda x0, xf, p: ca.horzcat(xf[0],
                                                                                xf[1])},
         r'boundary_conditions\(x0, xf, p\): expected a column vector.*got 1 x 2'),
        ('bc of p only', {'boundary_conditions': lambda x0, xf, p: ca.vertcat(xf[0], p[0])},
         r'boundary_conditions\(x0, xf, p\): row 1 depends on neither x0 nor xf'),
        ('bc of model symbols', {'boundary_conditions': lambda x0, xf, p: other},
         r'boundary_conditions.*depends on symbols'),
        ('transposed weights', {'settings': {'weights': [[1.0, 0.0]]}},
         r'^ocp\.weights: expected shape \(nx, np\) = \(2, 1\).*got \(1, 2\); '
         r'transposed'),
        ('wrong weights shape', {'settings': {'weights': np.ones((3, 1))}},
         r'^ocp\.weights: expected shape \(nx, np\) = \(2, 1\).*got \(3, 1\)'),
        ('flat weights', {'settings': {'weights': [1.0, 0.0]}},
         r'ocp.weights: expected a 2-D array of shape \(nx, np\).*got shape \(2,\)'),
        ('transposed terminal weights', {'settings': {'terminal_weights': [[1.0, 0.0]]}},
         r'^ocp\.terminal_weights: expected shape \(nx, np\) = \(2, 1\).*transposed'),
        ('unknown feedback state', {'settings': {'feedback_states': ['s', 'w']}},
         r"ocp.feedback_states: unknown state 'w'; allowed \['s', 'v'\]"),
        ('feedback index', {'settings': {'feedback_states': [2]}},
         r'ocp.feedback_states: state index 2 is outside \[0, 1\]'),
        ('feedback duplicate', {'settings': {'feedback_states': ['s', 's']}},
         r'ocp.feedback_states: duplicate'),
        ('feedback name and index of one state', {'settings': {'feedback_states': ['s', 0]}},
         r"ocp.feedback_states: \['s', 0\] names the state 's' twice"),
        ('feedback a string', {'settings': {'feedback_states': 's'}},
         r'ocp.feedback_states: expected a list of state names'),
        ('weight units', {'settings': {'weight_units': 'percent'}},
         r"ocp.weight_units: 'percent' is not one of \['sensitivity', 'deviation'\]"),
    ]


MODEL, MISUSE = _cases()


@pytest.mark.parametrize('what, kw, message', MISUSE, ids=[c[0] for c in MISUSE])
def test_every_misuse_gives_a_clear_error(what, kw, message):
    kw = dict(kw)
    with pytest.raises(ConfigError, match=message):
        st = OCPSettings(nodes=6, tf_upper=20, **kw.pop('settings', {}))
        RobustOCP(MODEL, st, Case.PREDICTED, **kw)


SETTINGS_MISUSE = [
    # solver: the check of a problem file's `solver` section (an int was kept and broke the
    # first solve; a list of pairs, a boolean or None were taken)
    ({'solver': 5}, r'^solver: expected a mapping of IPOPT option names to values \(numbers '
                    r'or strings\), got int 5$'),
    ({'solver': [('max_iter', 10)]}, r'^solver: expected a mapping of IPOPT option names'),
    ({'solver': {1: 2}}, r'^solver: an option name must be a non-empty string, got 1$'),
    ({'solver': {'max_iter': True}}, r"^solver\.max_iter: expected an IPOPT option value "
                                     r"\(number or string\), got the boolean True"),
    ({'solver': {'tol': math.nan}}, r'^solver\.tol: expected an IPOPT option value .*nan$'),
    ({'solver': {'tol': None}}, r'^solver\.tol: expected an IPOPT option value .*None$'),
    ({'solver': {'max_iter': 2.5}}, r'^solver\.max_iter: 2\.5 is not an integer'),
    ({'solver': {'nosuch_option': 1}}, r'^solver\.nosuch_option: not an IPOPT option'),
    # weights: numbers in [0, 1e12], the entry named (a string, a boolean and ragged rows
    # were a ValueError or taken)
    ({'weights': 'abc'}, r"^ocp\.weights: expected a 2-D array of shape \(nx, np\) .*got "
                         r"'abc'$"),
    ({'weights': [[1.0, 2.0], [3.0]]}, r'^ocp\.weights: expected a 2-D array .*rows of '
                                       r'different lengths'),
    ({'weights': [[True], [0.0]]}, r'^ocp\.weights\[0, 0\]: expected a number in \[0\.0, '
                                   r'1000000000000\.0\], got True \(bool\)$'),
    ({'weights': [['1'], ['0']]}, r"^ocp\.weights\[0, 0\]: expected a number .*got '1'"),
    ({'weights': [[1.0], [-1.0]]}, r'^ocp\.weights\[1, 0\]: -1\.0 is outside the allowed '
                                   r'range \[0\.0, 1000000000000\.0\]$'),
    ({'terminal_weights': [[0.0], [math.inf]]}, r'^ocp\.terminal_weights\[1, 0\]: must be '
                                                r'finite'),
    ({'terminal_weights': [[1j], [0.0]]}, r'^ocp\.terminal_weights\[0, 0\]: expected a '
                                          r'number'),
    # mappings of a case (an int was a TypeError), the certificate's settings
    ({'starts': 5}, r'^ocp\.starts: expected a mapping case \(0-3\) -> value, got int 5$'),
    ({'method_by_case': [(2, 'hermite-simpson')]},
     r'^ocp\.method_by_case: expected a mapping case \(0-3\) -> value, got list'),
    ({'starts': {True: ('guess',)}}, r'^ocp\.starts \(case\): expected an integer in '
                                     r'\[0, 3\], got True$'),
    ({'certificate': {'tolerance': 0.1}},
     r'^certificate: expected a CertificateSettings\(tolerance, floor, substeps\), got dict'),
    ({'certificate': 5}, r'^certificate: expected a CertificateSettings.*got int 5$'),
    # a mapping of feedback states was its keys, silently
    ({'feedback_states': {'s': 1}}, r"^ocp\.feedback_states: expected a list of state names "
                                    r"or indices, got \{'s': 1\}$"),
]


@pytest.mark.parametrize('kw, message', SETTINGS_MISUSE,
                         ids=[repr(k)[:40] for k, _ in SETTINGS_MISUSE])
def test_settings_refuse_a_wrong_field_when_they_are_made(kw, message):
    with pytest.raises(ConfigError, match=message):
        OCPSettings(**kw)
    with pytest.raises(ConfigError, match=message):        # and so does with_()
        OCPSettings().with_(**kw)


def test_settings_keep_their_own_copies_of_the_checked_containers():
    """A change of the caller's weights array or solver dict after the settings were made
    (a sweep editing one array) neither reaches them nor bypasses their checks: a weight
    of -5 solved to a cost of -4252 without an error."""
    w, solver = np.array([[1.0], [0.0]]), {'max_iter': 50}
    starts, by_case = {1: ['guess']}, {1: 'trapezoidal'}
    st = OCPSettings(nodes=8, tf_upper=20, weights=w, terminal_weights=w, solver=solver,
                     starts=starts, method_by_case=by_case)
    w[0, 0], solver['max_iter'] = -5.0, 'x'
    starts[1].append('guess')
    by_case[1] = 'rk4'
    assert st.weights[0, 0] == st.terminal_weights[0, 0] == 1.0
    assert st.solver == {'max_iter': 50} and st.starts_of(1) == ('guess',)
    assert st.method_of(1) == 'trapezoidal'
    with pytest.raises(ValueError, match='read-only'):
        st.weights[0, 0] = -5.0
    plan = RobustOCP(double_integrator(), st, Case.OPEN_LOOP).solve()
    assert plan.stats.success and plan.cost['sensitivity'] >= 0


def test_the_solver_options_have_one_check_for_files_settings_and_solves(raw):
    """A problem file's ``solver`` section, ``OCPSettings.solver`` and ``RobustOCP``'s
    ``solver_options`` refuse the same values with the same words."""
    for bad, why in (({'max_iter': True}, r"expected an IPOPT option value \(number or "
                                         r"string\), got the boolean True"),
                     ({'max_iter': 2.5}, r'2\.5 is not an integer'),
                     ({'tol': math.nan}, r'expected an IPOPT option value .*nan')):
        key = next(iter(bad))
        with pytest.raises(ConfigError, match=rf'^solver\.{key}: {why}'):
            problem_from_dict({**raw, 'solver': {**raw['solver'], **bad}})
        with pytest.raises(ConfigError, match=rf'^solver\.{key}: {why}'):
            OCPSettings(solver=bad)
        with pytest.raises(ConfigError, match=rf'^solver_options\.{key}: {why}'):
            RobustOCP(MODEL, OCPSettings(nodes=6, tf_upper=20), 0, solver_options=bad)
    assert OCPSettings(solver={'max_iter': np.int64(50), 'tol': np.float64(1e-8),
                               'linear_solver': 'mumps'}).solver['max_iter'] == 50


def test_a_case_that_is_none_of_the_four_is_a_config_error():
    for bad in (4, -1, 2.5, 'three', True, None):
        with pytest.raises(ConfigError, match=r"^case: .* is not one of 0, 1, 2, 3"):
            RobustOCP(MODEL, OCPSettings(nodes=6, tf_upper=20), bad)
    assert RobustOCP(MODEL, OCPSettings(nodes=6, tf_upper=20), 2.0).case == Case.CLOSED_LOOP


def test_model_misuse_gives_a_clear_error():
    x, u, p = ca.SX.sym('x', 1), ca.SX.sym('u', 1), ca.SX.sym('p', 1)
    other = ca.SX.sym('q')
    meta = dict(states=[State('s')], controls=[Control('a')],
                parameters=[Parameter('c', 0.0, -1, 1)])
    with pytest.raises(ModelError, match=r"xdot depends on symbols \['q'\] that are not in"):
        Model.from_expressions('m', x, u, p, u - other * x, **meta)
    with pytest.raises(ModelError, match=r'states: expected a column vector of CasADi symbols'):
        Model.from_expressions('m', 2 * x, u, p, u - p * x, **meta)
    # a scale divides the variable in the NLP: > 0 and finite (IPOPT died on LBX = nan);
    # P is a box with finite corners
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ModelError, match=r'states\.s\.scale = .* outside \[1e-12, 1e12\]'):
            Model.from_expressions('m', x, u, p, u - p * x,
                                   **{**meta, 'states': [State('s', scale=bad)]})
    with pytest.raises(ModelError, match=r'controls\.a\.scale = 0 outside'):
        Model.from_expressions('m', x, u, p, u - p * x,
                               **{**meta, 'controls': [Control('a', scale=0)]})
    with pytest.raises(ModelError, match=r'parameters\.c: interval \[0\.0, inf\] must be finite'):
        Model.from_expressions('m', x, u, p, u - p * x,
                               **{**meta, 'parameters': [Parameter('c', 0.0, 0.0, math.inf)]})
    # a constant that is not finite anywhere in xdot (CasADi folds 1/0 to inf, math.sqrt of
    # a symbol is nan): the model was built, and IPOPT stopped at its first evaluation
    for xdot, const in ((u - p * x + 1 / ca.SX(0), 'inf'), (u * ca.log(ca.SX(0)), '-inf'),
                        (u + ca.sqrt(ca.SX(-1)) * x, 'nan'), (ca.SX(math.nan), 'nan')):
        with pytest.raises(ModelError, match=rf'^xdot\[0\] \(ds/dt\): has the constant '
                                             rf'{const} in it; every constant of the dynamics '
                                             rf'must be finite'):
            Model.from_expressions('m', x, u, p, xdot, **meta)
    # fixed values are finite, bounds numbers with a finite value between them, and the
    # constants (the names of a problem file's expressions) finite numbers
    for kw, message in (
            ({'states': [State('s', initial=math.inf)]},
             r'^states\.s\.initial = inf: expected a finite number \(or None: free\)$'),
            ({'states': [State('s', final=True)]}, r'^states\.s\.final = True: expected a '
                                                   r'finite number'),
            ({'controls': [Control('a', fixed=-math.inf)]},
             r'^controls\.a\.fixed = -inf: expected a finite number'),
            ({'states': [State('s', lower=math.inf)]},
             r'^states\.s: bounds \[inf, inf\] admit no finite value'),
            ({'controls': [Control('a', rate_upper=-math.inf)]},
             r'^controls\.a\.rate: .*admit no finite value'),
            ({'states': [State('s', lower='0')]},
             r"^states\.s: bounds must be numbers \(-inf / inf for none\), got \['0', inf\]$"),
            ({'parameters': [Parameter('c', True, -1, 2)]},
             r'^parameters\.c\.nominal = True: expected a number$'),
            ({'constants': {'k': math.nan}}, r'^constants\.k: expected a finite number, got '
                                             r'nan$'),
            ({'constants': {'k': '1'}}, r"^constants\.k: expected a finite number, got '1'$"),
            # rate limits that do not admit holding the control (a problem file's rate:
            # [lower, upper] is refused by the same rule)
            ({'controls': [Control('a', rate_lower=1.0)]},
             r'^controls\.a\.rate: rate limits \[1\.0, inf\] must admit 0: the lower limit '
             r'1\.0 is > 0 \(a lower limit is in \[-inf, 0\], an upper limit in \[0, inf\]'),
            ({'controls': [Control('a', rate_lower=-2.0, rate_upper=-1.0)]},
             r'^controls\.a\.rate: rate limits \[-2\.0, -1\.0\] must admit 0: the upper '
             r'limit -1\.0 is < 0'),
            # names: the terms of a problem file (Expressions) use them as identifiers
            ({'states': [State('')]}, r"^states\[0\]\.name: '' is not a valid name; a name "
                                      r"is a Python identifier and not a keyword \(letters, "
                                      r"digits and _, not starting with a digit: 'V', 'C_L'\)"),
            ({'states': [State('  ')]}, r"^states\[0\]\.name: '  ' is not a valid name"),
            ({'controls': [Control('a b')]}, r"^controls\[0\]\.name: 'a b' is not a valid"),
            ({'controls': [Control('1a')]}, r"^controls\[0\]\.name: '1a' is not a valid"),
            ({'parameters': [Parameter('', 0.0, -1, 1)]},
             r"^parameters\[0\]\.name: '' is not a valid name"),
            ({'parameters': [Parameter('lambda', 0.0, -1, 1)]},
             r"^parameters\[0\]\.name: 'lambda' is not a valid name"),
            ({'parameters': [Parameter(None, 0.0, -1, 1)]},
             r"^parameters\[0\]\.name: None \(NoneType\) is not a valid name"),
            ({'constants': {'': 1.0}}, r"^constants: '' is not a valid name; a name is a "
                                       r"Python identifier"),
            ({'constants': {'k-1': 1.0}}, r"^constants: 'k-1' is not a valid name"),
            ({'constants': {3: 1.0}}, r"^constants: 3 \(int\) is not a valid name")):
        with pytest.raises(ModelError, match=message):
            Model.from_expressions('m', x, u, p, u - p * x, **{**meta, **kw})


# ------------------------------------------------------ the start of a solve, checked
def _nan_at_the_default_guess():
    """(what, keyword arguments of RobustOCP, message): terms of the double integrator
    (s(0) = v(0) = 0, a mid-range 0 at the default guess) that are NaN or inf where a solve
    from the default initial guess starts; each stopped IPOPT at iteration 0
    (Invalid_Number_Detected) instead of being refused."""
    at = r' of the default initial guess, where the solve starts '
    return [
        ('lagrange', {'lagrange': lambda x, u, p: ca.log(x[1])},
         rf'^lagrange\(x, u, p\) is -inf at node 0 \(t = 0 s\){at}\(v = 0\); it must be '
         rf'finite there$'),
        ('mayer', {'mayer': lambda x0, xf, tf: tf + 1 / x0[0]},
         rf'^mayer\(x0, xf, tf\) is inf at the ends{at}\(initial\.s = 0, tf = 10\.05\); it '
         rf'must be finite there$'),
        ('path row', {'path_constraints': (lambda x, u, p: ca.vertcat(x[1], u[0] / x[0]),
                                           -5, 5)},
         rf'^path_constraints: row 1 \(g\[1\] = \(a/s\)\) is nan at node 0 \(t = 0 s\)'
         rf'{at}\(s = 0, a = 0\); it must be finite there$'),
        ('boundary condition', {'boundary_conditions': lambda x0, xf, p: ca.vertcat(
            xf[0] - 1, ca.log(x0[1]))},
         rf'^boundary_conditions\(x0, xf, p\): row 1 is -inf at the ends{at}'
         rf'\(initial\.v = 0\)'),
    ]


START = _nan_at_the_default_guess()


@pytest.mark.parametrize('case', [Case.NOMINAL, Case.PREDICTED])
@pytest.mark.parametrize('what, kw, message', START, ids=[c[0] for c in START])
def test_a_term_nan_at_the_default_guess_is_refused_before_ipopt(what, kw, message, case):
    """solve() without a guess checks where it starts, in every case (the robust cases
    start from a case-0 solve from the default guess), as a problem file is checked."""
    ocp = RobustOCP(double_integrator(), OCPSettings(nodes=8, tf_upper=20), case, **kw)
    with pytest.raises(ConfigError, match=message):
        ocp.solve()


def test_dynamics_nan_at_the_default_guess_are_refused_before_ipopt():
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 1)
    m = Model.from_expressions(
        'singular', x, u, p, ca.vertcat(x[1], u[0] - p[0] * x[1] + 1e-3 / x[1]),
        states=[State('s', 'm', -20, 20, 0.0, None, 5), State('v', 'm/s', -10, 10, 0.0,
                                                             None, 2)],
        controls=[Control('a', 'm/s^2', -1, 1)], parameters=[Parameter('c', 0.0, -0.1, 0.1)])
    with pytest.raises(ConfigError, match=r'^model: the dynamics dv/dt is inf at node 0 '
                                          r'\(t = 0 s\) of the default initial guess, where '
                                          r'the solve starts \(v = 0, a = 0, c = 0\); it must '
                                          r'be finite there \(the states'):
        RobustOCP(m, OCPSettings(nodes=8, tf_upper=20), Case.OPEN_LOOP).solve()


def test_the_start_check_is_the_problem_files_and_only_of_the_default_guess(raw):
    """One check: the file's terms given as OCPSettings.expressions to RobustOCP are
    refused at solve() with the words the file is refused with at load. It is of the
    default initial guess (the ``slow_climb`` start's too): a guess given to solve() is
    the caller's, and a term singular at the default guess solves from one that avoids
    the singularity."""
    bad = with_ocp(raw, nodes=10, lagrange='1 / mu')
    with pytest.raises(ConfigError) as loaded:
        problem_from_dict(bad)
    assert str(loaded.value).startswith("ocp.lagrange: '1 / mu' is inf at node 0 (t = 0 s)")
    pb = problem_from_dict(with_ocp(raw, nodes=10))
    st = pb.ocp.with_(expressions=Expressions(lagrange='1 / mu'))
    with pytest.raises(ConfigError) as solved:
        RobustOCP(pb.model, st, Case.NOMINAL).solve()
    assert str(solved.value) == str(loaded.value)
    # -log(a^2) keeps a off 0, where the default guess puts it: refused from the default
    # guess (and from the slow_climb start), solved from a guess with a = 0.5
    barrier = {'lagrange': lambda x, u, p: -1e-3 * ca.log(u[0] ** 2)}
    st = OCPSettings(nodes=8, tf_upper=20)
    ocp = RobustOCP(double_integrator(), st, Case.NOMINAL, **barrier)
    with pytest.raises(ConfigError, match=r'^lagrange\(x, u, p\) is inf at node 0 .*\(a = 0\)'):
        ocp.solve()
    slow = RobustOCP(double_integrator(), st.with_(starts={0: ('slow_climb',)}),
                     Case.NOMINAL, **barrier)
    with pytest.raises(ConfigError, match=r'^lagrange\(x, u, p\) is inf at node 0'):
        slow.solve()
    guess = ocp.default_guess()              # (the method only makes it)
    guess['u'][:] = 0.5
    plan = ocp.solve(guess)
    assert plan.stats.status == 'Solve_Succeeded' and np.all(plan.u > 0)


def test_a_guess_of_another_shape_model_or_with_nan_is_a_config_error():
    """A given guess is checked before IPOPT, naming the entry: a plan of other states was
    taken by position (the states in another order: Infeasible_Problem_Detected; another
    nx: a numpy broadcast error), a dict of another shape, an unknown or missing block, or
    not a dict was a ValueError, KeyError or TypeError, and NaN Invalid_Number_Detected."""
    model, st = double_integrator(final=(1.0, 0.0)), OCPSettings(nodes=8, tf_upper=20)
    ocp = RobustOCP(model, st, Case.OPEN_LOOP)
    plan = ocp.solve()
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 1)
    swapped = Model.from_expressions(
        'swapped', x, u, p, ca.vertcat(u[0] - p[0] * x[0], x[0]),
        states=[State('v', 'm/s', -10, 10, 0.0, 0.0, 2), State('s', 'm', -20, 20, 0.0, 1.0, 5)],
        controls=[Control('a', 'm/s^2', -1, 1)], parameters=[Parameter('c', 0.0, -0.1, 0.1)])
    with pytest.raises(ConfigError, match=r"^guess: the plan's states \['s', 'v'\] are not "
                                          r"the model's \['v', 's'\]"):
        RobustOCP(swapped, st, Case.NOMINAL).solve(plan)
    other_p = Model.from_expressions(
        'other_p', x, u, p, ca.vertcat(x[1], u[0] - p[0] * x[1]), states=model.states,
        controls=model.controls, parameters=[Parameter('k', 0.0, -0.1, 0.1)])
    with pytest.raises(ConfigError, match=r"^guess: the plan's parameters \['c'\]"):
        RobustOCP(other_p, st, Case.OPEN_LOOP).solve(plan)
    assert RobustOCP(other_p, st, Case.NOMINAL).solve(plan).stats.success   # (no S used)
    nan = copy.deepcopy(plan)
    nan.x[3, 1] = math.nan
    with pytest.raises(ConfigError, match=r"^guess \(the plan\)\['x'\]\[3, 1\] is nan; every "
                                          r"value of a guess must be finite$"):
        ocp.solve(nan)
    good = ocp.default_guess()
    for bad, message in (
            ({**good, 'x': good['x'][:5]}, r"^guess\['x'\]: expected shape \(9, 2\) .*got "
                                           r"\(5, 2\)$"),
            ({**good, 'tf': math.inf}, r"^guess\['tf'\] is inf; every value"),
            ({**good, 'K': np.zeros((9, 1, 2))}, None),        # (case 1 has no K: ignored)
            ({**good, 'X': good['x']}, r"^guess: unknown entries \['X'\]"),
            ({'tf': 5.0, 'x': good['x']}, r"^guess: lacks \['u'\]"),
            ({**good, 'u': 'abc'}, r"^guess\['u'\]: expected numbers, got str$"),
            ('abc', r'^guess: expected a Plan or a dict of node values .*got str$')):
        if message is None:
            assert ocp.solve(bad).stats.success
            continue
        with pytest.raises(ConfigError, match=message):
            ocp.solve(bad)
        with pytest.raises(ConfigError, match=message):
            ocp.resolve(guess=bad)
    assert ocp.solve({**good, 'tf': 5.0}).tf == pytest.approx(plan.tf, rel=1e-6)


def test_the_start_is_checked_once_per_problem(monkeypatch):
    """A re-solve from the default guess takes the guess checked before (the check is ~2x
    the guess's own cost); a problem of another model (resolve with other parameters, no
    solve before) is checked anew: here its nominal c = -0.1 makes log(1 + 10 c) -inf."""
    from robust_traj_ros.core.ocp import robust_ocp
    real, calls = robust_ocp.checked_default_guess, []

    def counted(problem, *a, **kw):
        calls.append(problem)
        return real(problem, *a, **kw)

    monkeypatch.setattr(robust_ocp, 'checked_default_guess', counted)
    st = OCPSettings(nodes=8, tf_upper=20)
    lagrange = {'lagrange': lambda x, u, p: ca.log(1 + 10 * p[0]) + u[0] ** 2}
    ocp = RobustOCP(double_integrator(), st, Case.NOMINAL, **lagrange)
    first, again = ocp.solve(), ocp.solve()
    assert len(calls) == 1
    assert first.tf == again.tf and np.array_equal(first.x, again.x)
    other = RobustOCP(double_integrator(), st, Case.NOMINAL, **lagrange)
    with pytest.raises(ConfigError, match=r'^lagrange\(x, u, p\) is -inf at node 0 .*'
                                          r'\(a = 0, c = -0\.1\)'):
        other.resolve(parameters=[Parameter('c', -0.1, -0.2, 0.0, unit='1/s')])
    assert len(calls) == 2 and calls[1] is other.problem


# ----------------------------------------------------------------------- problem files
@pytest.fixture(scope='module')
def raw():
    return yaml.safe_load(CONFIG.read_text())


def with_ocp(raw, **keys):
    r = copy.deepcopy(raw)
    r['ocp'].update(keys)
    return r


LOAD_FACTOR = '0.5 * rho * V**2 * S * C_L / (m * g)'


def test_problem_file_terms_equal_the_same_python_functions(raw):
    """A load-factor limit, a Lagrange term on the bank angle and a boundary condition in
    the file give the plan of the same functions written in Python, and the file's plan
    holds them (evaluated by hand)."""
    pb = problem_from_dict(with_ocp(
        raw, nodes=20, path_constraints={'load_factor': {'expr': LOAD_FACTOR, 'upper': 1.4}},
        lagrange='0.5 * (mu / (30 * deg))**2',
        boundary_conditions={'offset': 'final.y - initial.y - 5'}))
    ex = pb.ocp.expressions
    assert ex.path_constraints == (PathConstraintText('load_factor', LOAD_FACTOR, -INF, 1.4),)
    file_plan = RobustOCP(pb.model, pb.ocp, 0).solve()
    c = pb.model.constants

    def n_load(x, u, p):
        return 0.5 * c['rho'] * x[5] ** 2 * c['S'] * u[0] / (c['m'] * c['g'])

    py_plan = RobustOCP(pb.model, pb.ocp.with_(expressions=None), 0,
                        path_constraints=(n_load, -INF, 1.4),
                        lagrange=lambda x, u, p: 0.5 * (u[1] / math.radians(30)) ** 2,
                        boundary_conditions=lambda x0, xf, p: xf[1] - x0[1] - 5).solve()
    assert file_plan.tf == pytest.approx(py_plan.tf, rel=1e-9)
    np.testing.assert_allclose(file_plan.x, py_plan.x, rtol=1e-7, atol=1e-7)
    n = 0.5 * c['rho'] * file_plan.x[:, 5] ** 2 * c['S'] * file_plan.u[:, 0] / (c['m'] * c['g'])
    assert n.max() <= 1.4 + 1e-7 and n.max() > 1.4 - 1e-4            # active
    assert abs(file_plan.x[-1, 1] - file_plan.x[0, 1] - 5) < 1e-7
    ell = 0.5 * (file_plan.u[:, 1] / math.radians(30)) ** 2
    assert file_plan.cost['lagrange'] == pytest.approx(np.trapezoid(ell, file_plan.t),
                                                       rel=1e-10)


def test_problem_file_mask_units_mayer_and_bounds_as_constants(raw):
    pb = problem_from_dict(with_ocp(
        raw, feedback_states=['x', 'h', 'V'], weight_units='deviation',
        mayer='tf - final.x / 1000',
        path_constraints={'climb': {'expr': 'gamma', 'lower': '-20 * deg', 'upper': 0.5}}))
    assert pb.ocp.feedback_states == ('x', 'h', 'V') and pb.ocp.weight_units == 'deviation'
    assert pb.flight_ocp.expressions is pb.ocp.expressions      # flown plans carry them
    prob = RobustProblem(pb.model, pb.ocp, 3)
    np.testing.assert_array_equal(prob.feedback, [True, False, True, False, False, True])
    np.testing.assert_allclose(prob.path.lower, [math.radians(-20)], rtol=1e-15)
    x0, xf, tf = ca.SX.sym('x0', 6), ca.SX.sym('xf', 6), ca.SX.sym('tf')
    J = ca.Function('J', [x0, xf, tf], [prob.mayer(x0, xf, tf)])
    assert float(J(np.zeros(6), np.r_[500.0, np.zeros(5)], 9.0)) == pytest.approx(8.5)


BAD_FILES = [
    ({'lagrange': 'mu**2 + foo'}, r"ocp.lagrange: unknown name 'foo' in 'mu\*\*2 \+ foo'; "
                                  r"allowed names \[.*'C_L'.*\]"),
    ({'lagrange': "__import__('os').system('true')"},
     r'ocp.lagrange: Call .*__import__.* is not allowed'),
    ({'lagrange': 'V.__class__'}, r"ocp.lagrange: unknown name 'V.__class__'"),
    ({'lagrange': '(lambda: 1)()'}, r'ocp.lagrange: Call .* is not allowed'),
    ({'lagrange': '[V, h][0]'}, r'ocp.lagrange: Subscript .* is not allowed'),
    ({'lagrange': 'V if h else 1'}, r'ocp.lagrange: IfExp .* is not allowed'),
    ({'lagrange': 'V < 3'}, r'ocp.lagrange: Compare .* is not allowed'),
    ({'lagrange': 'sin(V, h)'}, r'ocp.lagrange: sin\(\) takes 1 positional argument'),
    ({'lagrange': 'V +'}, r"ocp.lagrange: 'V \+' is not a valid expression"),
    ({'lagrange': 'V * 1e999'}, r'ocp.lagrange: constant inf .* is not finite'),
    ({'lagrange': ''}, r'ocp.lagrange: expected an expression'),
    ({'lagrange': 3}, r'ocp.lagrange: expected an expression \(a string\)'),
    ({'lagrange': 'V' + ' + V' * 700}, r'ocp.lagrange: expression longer than 2000'),
    ({'mayer': 'tf + CD0'}, r"ocp.mayer: unknown name 'CD0'"),
    ({'mayer': 'tf + h'}, r"ocp.mayer: unknown name 'h'.*'final.h'"),
    ({'path_constraints': {'n': {'upper': 2}}}, r'ocp.path_constraints.n.expr: missing'),
    ({'path_constraints': {'n': {'expr': 'C_L'}}},
     r'ocp.path_constraints.n: needs a lower or an upper bound'),
    ({'path_constraints': {'n': {'expr': 'C_L', 'lower': 2, 'upper': 1}}},
     r'^ocp\.path_constraints\.n: lower bound 2\.0 > upper bound 1\.0$'),
    # a bound of infinity on the wrong side, or none at all: the row named, and the bound
    # (it was "path_constraints: row 0 has no finite bound", without the row's name)
    ({'path_constraints': {'n': {'expr': 'C_L', 'lower': INF}}},
     r'^ocp\.path_constraints\.n: bounds \[inf, inf\] admit no finite value: the lower '
     r'bound is inf \(a lower bound may be -inf, an upper bound inf'),
    ({'path_constraints': {'n': {'expr': 'C_L', 'lower': -1, 'upper': -INF}}},
     r'^ocp\.path_constraints\.n: lower bound -1\.0 > upper bound -inf$'),
    ({'path_constraints': {'n': {'expr': 'C_L', 'lower': -INF}}},
     r'^ocp\.path_constraints\.n: has no finite bound \(lower -inf, upper inf\); give a '
     r'finite lower or upper bound, or both$'),
    ({'path_constraints': {'n': {'expr': 'CD0 * 2', 'upper': 1}}},
     r'ocp.path_constraints.n.expr: .* depends on no state or control'),
    ({'path_constraints': {'n': {'expr': 'C_L', 'upper': 'V'}}},
     r"ocp.path_constraints.n.upper: unknown name 'V'"),
    ({'path_constraints': {'n': {'expr': 'C_L', 'upper': 1, 'scale': 2}}},
     r"ocp.path_constraints.n: unknown key\(s\) \['scale'\]"),
    ({'boundary_conditions': {'b': 'CD0 - 1'}},
     r"ocp.boundary_conditions.b: 'CD0 - 1' depends on no initial.<state> or final.<state>"),
    ({'boundary_conditions': {'b': 'final.w'}},
     r"ocp.boundary_conditions.b: unknown name 'final.w'"),
    ({'feedback_states': ['x', 'q']}, r"ocp.feedback_states: unknown state 'q'"),
    ({'feedback_states': 'x'}, r'ocp.feedback_states: expected a list of state names'),
    ({'weight_units': 'si'}, r"ocp.weight_units: 'si' is not one of"),
    # a constant part that is not finite, wherever it sits (loaded; IPOPT stopped at once)
    ({'lagrange': 'V + 1/0'}, r"^ocp\.lagrange: '1/0' in 'V \+ 1/0' is inf; an expression "
                              r"and every constant part of it must be finite$"),
    ({'lagrange': 'sqrt(-1) * V'}, r"^ocp\.lagrange: 'sqrt\(-1\)' in .* is nan"),
    ({'lagrange': '1e308 * 10 * V'}, r"^ocp\.lagrange: '1e308 \* 10' in .* is inf"),
    ({'lagrange': 'mu**2 / (V - V)'}, r"^ocp\.lagrange: 'mu\*\*2 / \(V - V\)' in .* is inf"),
    ({'mayer': 'tf * (0/0)'}, r"^ocp\.mayer: '0/0' in 'tf \* \(0/0\)' is (inf|nan)"),
    ({'path_constraints': {'n': {'expr': 'C_L + acos(2)', 'upper': 1}}},
     r"^ocp\.path_constraints\.n\.expr: 'acos\(2\)' in 'C_L \+ acos\(2\)' is nan"),
    ({'path_constraints': {'n': {'expr': 'C_L', 'upper': '1/0'}}},
     r"^ocp\.path_constraints\.n\.upper: '1/0' in '1/0' is inf"),
    ({'boundary_conditions': {'b': 'final.h + log(0)'}},
     r"^ocp\.boundary_conditions\.b: 'log\(0\)' in 'final\.h \+ log\(0\)' is -inf"),
    # finite constants, but NaN or inf where every solve starts (the default initial guess)
    ({'lagrange': 'log(V - 17)'},
     r"^ocp\.lagrange: 'log\(V - 17\)' is -inf at node 0 \(t = 0 s\) of the default "
     r"initial guess, where the solve starts \(V = 17\); it must be finite there$"),
    ({'lagrange': '1 / mu'}, r"^ocp\.lagrange: '1 / mu' is inf at node 0 .*\(mu = 0\)"),
    ({'mayer': 'tf + 1 / initial.x'},
     r"^ocp\.mayer: 'tf \+ 1 / initial\.x' is inf at the ends of the default initial guess, "
     r"where the solve starts \(initial\.x = 0, tf = 9\); it must be finite there$"),
    ({'path_constraints': {'n': {'expr': 'C_L + log(x)', 'upper': 5}}},
     r"^ocp\.path_constraints\.n\.expr: 'C_L \+ log\(x\)' is -inf at node 0 .*\(x = 0, "
     r"C_L = 0\.5\)"),
    ({'boundary_conditions': {'b': 'log(final.h - 100)'}},
     r"^ocp\.boundary_conditions\.b: 'log\(final\.h - 100\)' is -inf at the ends .*"
     r"\(final\.h = 100\)"),
]


@pytest.mark.parametrize('keys, message', BAD_FILES, ids=[str(k)[:40] for k, _ in BAD_FILES])
def test_every_bad_problem_file_entry_names_its_field(raw, keys, message):
    with pytest.raises(ConfigError, match=message):
        problem_from_dict(with_ocp(raw, **keys))


def test_a_term_singular_on_a_bound_that_ipopt_leaves_still_loads(raw):
    """The guess puts a free initial y on its lower bound 0, where log(y) is -inf; IPOPT
    moves it inside first (bound_push), so the file loads. Fixed at 0 (the shipped
    initial y), log(y) is -inf at every start and refused."""
    r = with_ocp(raw, lagrange='1e-3 * log(y)')
    with pytest.raises(ConfigError, match=r"^ocp\.lagrange: '1e-3 \* log\(y\)' is -inf at "
                                          r"node 0 .*\(y = 0\)"):
        problem_from_dict(r)
    r['states']['y']['initial'] = 'free'
    assert problem_from_dict(r).ocp.expressions.lagrange == '1e-3 * log(y)'


def test_expressions_travel_as_text():
    """Settings with expressions pickle (campaign workers) and keep the text."""
    import pickle
    ex = Expressions(lagrange='mu**2', path_constraints=(PathConstraintText('n', 'C_L', 0, 1),))
    st = OCPSettings(expressions=ex)
    assert pickle.loads(pickle.dumps(st)).expressions == ex


def test_hermite_simpson_takes_the_terms_too():
    """The interior points enter the Lagrange quadrature (Simpson's rule)."""
    m = double_integrator()
    plan = RobustOCP(m, fixed_tf(3.0, nodes=10), 1, mayer=no_mayer, lagrange=effort,
                     boundary_conditions=rest_at_one, transcription=HermiteSimpson()).solve()
    F_, h = plan.u[:, 0], np.diff(plan.t)
    Fm = 0.5 * (F_[:-1] + F_[1:])
    simpson = np.sum(h / 6 * (F_[:-1] ** 2 + 4 * Fm ** 2 + F_[1:] ** 2))
    assert plan.cost['lagrange'] == pytest.approx(simpson, rel=1e-12)


def test_the_readme_snippet_runs(tmp_path):
    """README.md's API snippet, as a user would paste it."""
    text = (Path(__file__).resolve().parents[1] / 'README.md').read_text()
    code = text.split('## Using the library', 1)[1].split('```python', 1)[1].split('```', 1)[0]
    assert 'path_constraints=' in code and 'boundary_conditions=' in code
    (tmp_path / 'snippet.py').write_text(code)
    out = subprocess.run([sys.executable, 'snippet.py'], capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr
    assert 'Solve_Succeeded' in out.stdout and (tmp_path / 'cart_plan.npz').exists()
    plan = Plan.load(tmp_path / 'cart_plan.npz')
    assert plan.case == 3 and abs(plan.x[-1, 0] - 10.0) < 1e-6
