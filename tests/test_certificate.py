"""The certificate of a plan (core/ocp/certificate.py) against independent checks:
analytic sensitivities of a scalar system, central finite differences of the nonlinear
model flown with the plan's law by an RK4 written here, and the artefact plans it must
flag (the article's case 2 of the UAV, the cart's case 2)."""

import json
import math
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.model.model import Control, Model, Parameter, State
from robust_traj_ros.core.ocp import certificate
from robust_traj_ros.core.ocp.plan import Plan, SolverStats
from robust_traj_ros.core.ocp.robust_ocp import Case, RobustOCP
from robust_traj_ros.core.ocp.settings import CertificateSettings, OCPSettings
from robust_traj_ros.core.problem import load_problem, problem_from_dict

TOL = CertificateSettings().tolerance


# ------------------------------------------------------------ analytic references
def scalar_model():
    """x' = -p x + u, p0 = 1: with u = 1 and x(0) = 1 the nominal state stays at 1."""
    x, u, p = ca.SX.sym('x'), ca.SX.sym('u'), ca.SX.sym('p')
    return Model.from_expressions(
        'scalar', x, u, p, -p * x + u, states=[State('x', '-', -10, 10, 1.0, None, 1.0)],
        controls=[Control('u', '-', -5, 5)], parameters=[Parameter('p', 1.0, 0.8, 1.2)])


def scalar_plan(case, S_of_t, Sdot_of_t, K=None, N=40, tf=4.0):
    """A plan of the scalar system flown at its equilibrium x = 1, u = 1, with the given
    sensitivity (its values and slopes at the nodes) and constant gain K."""
    t = np.linspace(0, tf, N + 1)
    ones = np.ones((N + 1, 1))
    return Plan(case=case, method='trapezoidal', t=t, x=ones, u=ones.copy(),
                xdot=np.zeros((N + 1, 1)), S=S_of_t(t)[:, None, None],
                Sdot=Sdot_of_t(t)[:, None, None],
                K=None if K is None else np.full((N + 1, 1, 1), K), state_names=['x'],
                control_names=['u'], parameter_names=['p'], p0=np.array([1.0]),
                p_lb=np.array([0.8]), p_ub=np.array([1.2]),
                cost={'total': tf, 'mayer': tf, 'sensitivity': 0.0},
                stats=SolverStats('hand-made', 0, 0.0))


def test_open_loop_sensitivity_is_the_analytic_one():
    """(3): S' = -p S - x = -S - 1, S(0) = 0, so S = exp(-t) - 1."""
    m = scalar_model()
    plan = scalar_plan(1, lambda t: np.exp(-t) - 1, lambda t: -np.exp(-t))
    tr = certificate.integrate(plan, m, substeps=20)
    np.testing.assert_allclose(tr.S_true[:, 0, 0], np.exp(-tr.t) - 1, atol=1e-10)
    # the law flown at the corners of P: x = 1/p + (1 - 1/p) exp(-p t)
    for d, xc in zip(tr.offsets, tr.x_corners):
        p = 1.0 + d[0]
        np.testing.assert_allclose(xc[:, 0], 1 / p + (1 - 1 / p) * np.exp(-p * tr.t),
                                   atol=1e-9)
    np.testing.assert_allclose(tr.x_nominal[:, 0], 1.0, atol=1e-12)
    cert = certificate.certify(plan, m, weights=np.array([[2.0]]))
    assert cert['ok'] and cert['sensitivity_error']['x'] < 1e-3, cert['sensitivity_error']
    T = plan.tf      # int_0^T 2 (exp(-t) - 1)^2 dt
    exact = 2 * (T - 2 * (1 - math.exp(-T)) + (1 - math.exp(-2 * T)) / 2)
    assert cert['sensitivity_cost_true'] == pytest.approx(exact, rel=1e-5)


def test_a_wrong_sensitivity_fails_and_says_what_it_means():
    m = scalar_model()
    plan = scalar_plan(1, lambda t: 0.5 * (np.exp(-t) - 1), lambda t: -0.5 * np.exp(-t))
    cert = certificate.certify(plan, m)
    assert not cert['ok']
    assert cert['sensitivity_error']['x'] == pytest.approx(0.5, rel=1e-3)
    assert cert['worst'] == {'state': 'x', 'parameter': 'p',
                             'error': cert['sensitivity_error']['x']}
    assert 'not those of the continuous-time system' in cert['message']
    assert 'certificate failed' in certificate.warning(cert, 'case 1')
    assert certificate.summary(cert).startswith('FAIL')


def test_feedback_sensitivity_is_the_analytic_one():
    """(9) with K = 0.5: S' = (-1 + 0.5) S - 1, so S = 2 (exp(-t/2) - 1)."""
    m = scalar_model()
    plan = scalar_plan(2, lambda t: 2 * (np.exp(-t / 2) - 1), lambda t: -np.exp(-t / 2), K=0.5)
    tr = certificate.integrate(plan, m, substeps=20)
    np.testing.assert_allclose(tr.S_true[:, 0, 0], 2 * (np.exp(-tr.t / 2) - 1), atol=1e-10)
    assert certificate.certify(plan, m)['ok']
    # the same plan certified as open loop disagrees: the law matters
    assert not certificate.certify(scalar_plan(1, lambda t: 2 * (np.exp(-t / 2) - 1),
                                               lambda t: -np.exp(-t / 2)), m)['ok']


def test_predicted_law_certifies_the_flown_update_gain():
    """Case 3 flies u + G(t) (p - p0) with G the linear interpolant of K_k S_k, so the
    sensitivity is S' = -S - 1 + G(t) (scipy's solve_ivp here as the reference)."""
    m = scalar_model()
    plan = scalar_plan(3, lambda t: np.exp(-t) - 1, lambda t: -np.exp(-t), K=0.3)
    tr = certificate.integrate(plan, m, substeps=20)

    def rhs(t, s):
        return -s - 1 + plan.update_gain(t)[0, 0]
    ref = solve_ivp(rhs, (0, plan.tf), [0.0], t_eval=tr.t, rtol=1e-11, atol=1e-12,
                    max_step=plan.tf / plan.N / 4)
    np.testing.assert_allclose(tr.S_true[:, 0, 0], ref.y[0], atol=1e-8)
    # G = 0.3 S != 0 here, so the plan's S (the open-loop one) is not the flown one
    assert not certificate.certify(plan, m)['ok']


def test_settings_are_validated():
    with pytest.raises(ConfigError, match='certificate.substeps'):
        CertificateSettings(substeps=10)
    with pytest.raises(ConfigError, match='certificate.tolerance'):
        CertificateSettings(tolerance=0.0)
    raw = load_problem().raw
    with pytest.raises(ConfigError, match=r'certificate: unknown key\(s\) \[\'tol\'\]'):
        problem_from_dict({**raw, 'certificate': {'tol': 0.1}})
    with pytest.raises(ConfigError, match='certificate.floor'):
        problem_from_dict({**raw, 'certificate': {'floor': 2.0}})
    pb = problem_from_dict({**raw, 'certificate': {'tolerance': 0.2, 'substeps': 40}})
    assert pb.ocp.certificate == CertificateSettings(tolerance=0.2, substeps=40)
    assert pb.flight_ocp.certificate == pb.ocp.certificate


# --------------------------------------------- finite differences of the flown system
def flown(plan, model, ps, dt=2e-3):
    """x(t; p) for each p in ``ps`` of the plan's own law (open loop, (8), (13)) without
    saturation: classical RK4 written here, the law's references taken from the plan's
    interpolants at every stage time. Returns t (T,) and x (len(ps), T, nx)."""
    ps = np.atleast_2d(np.asarray(ps, float))
    n = int(round(plan.tf / dt))
    h = plan.tf / n
    ts = np.linspace(0, plan.tf, 2 * n + 1)            # nodes and midpoints of the steps
    U, K, Xr, G = plan.control(ts), plan.gain(ts), plan.state(ts), plan.update_gain(ts)
    dps = ps - plan.p0
    fmap = model.f.map(len(ps))

    def f(i, X):                                        # X (M, nx) at stage time ts[i]
        u = np.tile(U[i], (len(ps), 1))
        if plan.case == 2:
            u = u + (X - Xr[i]) @ K[i].T                # (8)
        elif plan.case == 3:
            u = u + dps @ G[i].T                        # (13)
        return np.array(fmap(X.T, u.T, ps.T)).T

    X = np.zeros((len(ps), n + 1, model.nx))
    X[:, 0] = plan.x[0]
    for k in range(n):
        x = X[:, k]
        k1 = f(2 * k, x)
        k2 = f(2 * k + 1, x + h / 2 * k1)
        k3 = f(2 * k + 1, x + h / 2 * k2)
        k4 = f(2 * k + 2, x + h * k3)
        X[:, k + 1] = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ts[0::2], X


def fd_error(plan, model, floor=CertificateSettings().floor, rel_step=1e-3, dt=2e-3):
    """Per state and parameter: max |S_plan - S_fd| / max(max |S_fd|, floor), S_fd the
    central finite difference of :func:`flown`."""
    scale = np.array([s.scale for s in model.states])
    out = np.zeros((model.nx, model.np))
    for j, q in enumerate(model.parameters):
        e = np.zeros(model.np)
        e[j] = rel_step * abs(q.nominal)
        t, X = flown(plan, model, [plan.p0 + e, plan.p0 - e], dt)
        S_fd = (X[0] - X[1]) / (2 * e[j])
        S_plan = certificate.plan_sensitivity(plan, model, t)[:, :, j]
        fl = floor * scale / q.half_width
        out[:, j] = np.abs(S_plan - S_fd).max(axis=0) / np.maximum(np.abs(S_fd).max(axis=0), fl)
    return out


@pytest.mark.parametrize('case', [0, 1, 2, 3])
def test_certificate_agrees_with_finite_differences(problem, plans, case):
    """The shipped problem at N = 100 (the article's form): a plan certified ok agrees
    with finite differences of the nonlinear model within the tolerance, and the one it
    flags (case 2) does not."""
    plan = plans[case]
    err = fd_error(plan, problem.model)
    cert = plan.certificate
    assert cert['ok'] == (case != 2), cert['sensitivity_error']
    if cert['ok']:
        assert err.max() <= TOL, err.ravel()
    else:
        assert err.max() > TOL, err.ravel()
        assert err[0, 0] > 0.5 * cert['sensitivity_error']['x']
    # the certificate's own error and the finite differences' differ by less than the
    # tolerance (FD linearize along the flown trajectory, the certificate along the plan's
    # interpolants: both O(h^2) apart; case 3: 1.5 % against 3.6 %)
    got = np.array([cert['sensitivity_error'][s] for s in problem.model.state_names])
    assert np.abs(got - err[:, 0]).max() < TOL


def test_article_case2_sensitivities_are_artefacts(problem, plans):
    """The article's case 2 stores S_x ~ 1e-6 at the nodes after t = 1 s; the flown gains
    give a continuous-time S_x of ~0.55 per unit CD0."""
    cert = plans[2].certificate
    late = plans[2].t > 1.0
    assert np.abs(plans[2].S[late, 0, 0]).max() < 1e-3
    assert 0.4 < cert['S_max_true']['x']['CD0'] < 0.7
    assert cert['sensitivity_cost_true'] > 3 * cert['sensitivity_cost']
    assert cert['worst']['state'] == 'x'


def cart():
    """The README's cart: s' = v, v' = F - c v, friction c uncertain."""
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 1)
    return Model.from_expressions(
        'cart', x, u, p, ca.vertcat(x[1], u[0] - p[0] * x[1]),
        states=[State('s', 'm', 0, 20, initial=0.0, final=10.0),
                State('v', 'm/s', -10, 10, initial=0.0, final=0.0)],
        controls=[Control('F', 'N', -2, 2, rate_lower=-4, rate_upper=4)],
        parameters=[Parameter('c', nominal=0.2, lower=0.1, upper=0.3)])


def test_cart_case2_is_flagged():
    """The README's cart through the article's case 2: flagged, and finite differences
    agree; cases 1 and 3 pass. With wider gain bounds (+-2) the artefact grows: the plan's
    int S_s^2 dt is less than half of the flown system's."""
    m = cart()
    st = OCPSettings(nodes=60, weights=[[1.0], [0.0]], tf_upper=20)
    p0 = RobustOCP(m, st, Case.NOMINAL).solve()
    plans = {c: RobustOCP(m, st, c).solve(p0) for c in (1, 2, 3)}
    assert not plans[2].certificate['ok']
    assert fd_error(plans[2], m, dt=5e-3).max() > TOL
    for c in (1, 3):
        assert plans[c].certificate['ok'], (c, plans[c].certificate['sensitivity_error'])
        assert fd_error(plans[c], m, dt=5e-3).max() <= TOL
    wide = RobustOCP(m, st.with_(gain_lower=-2.0, gain_upper=2.0), 2).solve(p0)
    c2 = wide.certificate
    assert not c2['ok'] and c2['worst']['error'] > 0.5
    assert c2['sensitivity_cost_true'] > 2 * c2['sensitivity_cost']
    assert fd_error(wide, m, dt=5e-3).max() > 0.5


# ------------------------------------------------------------------ the plan file
def test_certificate_is_saved_and_old_files_load(tmp_path, plans):
    plan = plans[3]
    back = Plan.load(plan.save(tmp_path / 'p.npz'))
    assert back.certificate == json.loads(json.dumps(plan.certificate))
    assert back.certificate['ok'] is True
    # a file written before certificates existed: no 'certificate' in its meta
    with np.load(tmp_path / 'p.npz') as d:
        arrays = {k: d[k] for k in d.files}
    meta = json.loads(str(arrays['meta']))
    del meta['certificate']
    arrays['meta'] = np.array(json.dumps(meta))
    np.savez(tmp_path / 'old.npz', **arrays)
    assert Plan.load(tmp_path / 'old.npz').certificate is None


# ----------------------------------------------------------------- command line
def run_cli(*args, timeout=600):
    return subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.cli', *args],
                          capture_output=True, text=True, timeout=timeout)


def test_solve_json_carries_the_certificate_and_warns():
    r = run_cli('solve', '--case', '2', '--nodes', '40', '--json')
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    cert = out['certificate']
    assert cert['ok'] is False and cert['tolerance'] == TOL
    assert set(cert['sensitivity_error']) == {'x', 'y', 'h', 'chi', 'gamma', 'V'}
    assert 'warning: case 2: certificate failed' in r.stderr
    assert 'artefacts of the transcription' in r.stderr
    r = run_cli('solve', '--case', '0', '--nodes', '40', '--json')
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)['certificate']['ok'] is True
    assert 'warning' not in r.stderr


# ---------------------------------------------------------------- the planner node
def body_planner_warns():
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.planner import PlannerNode
    from robust_traj_ros.ros import topics as tp

    rclpy.init()
    ex = SingleThreadedExecutor()
    planner = PlannerNode(parameter_overrides=[Parameter('case', value=2),
                                               Parameter('nodes', value=40),
                                               Parameter('formulation', value='article')])
    ears = rclpy.create_node('ears')
    diags = []
    ears.create_subscription(DiagnosticArray, tp.DIAGNOSTICS_TOPIC,
                             lambda m: diags.extend(m.status), tp.DIAGNOSTICS_QOS)
    for n in (planner, ears):
        ex.add_node(n)
    import time
    end = time.monotonic() + 240
    while time.monotonic() < end and not any('plan published' in s.message for s in diags):
        ex.spin_once(timeout_sec=0.05)
    out = [{'level': s.level[0] if isinstance(s.level, bytes) else int(s.level),
            'message': s.message, 'values': {kv.key: kv.value for kv in s.values}}
           for s in diags if 'plan published' in s.message]
    return out


@pytest.mark.ros
def test_planner_reports_a_failed_certificate_as_warn():
    from ros_harness import run_ros
    published = run_ros('test_certificate:body_planner_warns', timeout=300)
    assert published, 'no plan published'
    d = published[-1]
    assert d['level'] == 1                                 # WARN
    assert 'certificate failed' in d['message']
    assert d['values']['certificate'].startswith('FAIL')
    assert d['values']['certificate_worst'] == 'x/CD0'
    assert float(d['values']['certificate_tolerance']) == TOL


def test_the_true_sensitivity_cost_is_the_same_in_either_weight_unit():
    """One NLP written with its weights per unit of S^2 and again per unit of deviation
    (``weight_units: deviation``, running and terminal weights divided by P's half width
    squared): the same plan, the same certified sensitivity cost. (The certificate took the
    terminal weights as written, not converted, and reported a cost ~6000x too large.)"""
    pb = load_problem()
    m = pb.model
    hw = np.array([q.half_width for q in m.parameters])
    w = pb.ocp.weights
    wf = np.zeros_like(w)
    wf[2, 0], wf[3, 0], wf[4, 0] = 1e-6, 1e-3, 1e-3
    a = pb.ocp.with_(nodes=20, terminal_weights=wf)
    b = pb.ocp.with_(nodes=20, weight_units='deviation', weights=w / hw ** 2,
                     terminal_weights=wf / hw ** 2)
    guess = RobustOCP(m, a, 0).solve()
    pa, pb_ = RobustOCP(m, a, 1).solve(guess), RobustOCP(m, b, 1).solve(guess)
    assert pb_.tf == pytest.approx(pa.tf, rel=1e-8)
    ca_, cb = (p.certificate['sensitivity_cost_true'] for p in (pa, pb_))
    assert cb == pytest.approx(ca_, rel=1e-6)
