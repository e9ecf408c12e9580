"""The robust OCP against independent checks: finite differences of re-simulated
trajectories, a fine-step simulation of the plan, and the method's claims."""

import math

import casadi as ca
import numpy as np
import pytest
from plan_cache import get_plan

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.evaluation.validation import validate_plan
from robust_traj_ros.core.model.model import Control, Model, Parameter, State
from robust_traj_ros.core.ocp.robust_ocp import (
    Case,
    HermiteSimpson,
    RobustOCP,
    SolveError,
    Trapezoidal,
    discrete_sensitivity,
)
from robust_traj_ros.core.ocp.settings import METHODS, OCPSettings
from robust_traj_ros.core.ocp.transcription import TRANSCRIPTIONS, transcription_for
from robust_traj_ros.core.sim.simulate import Actuators, simulate

NO_CLIP = Actuators(saturate=False)


def fd_sensitivity(plan, model, delta_rel=2e-3):
    """Central finite difference of the re-simulated trajectory (same law, no clipping)."""
    p0 = model.p0
    dp = delta_rel * np.abs(p0)
    cols = []
    for j in range(model.np):
        e = np.zeros(model.np)
        e[j] = dp[j]
        sim = simulate(plan, model, np.array([p0 + e, p0 - e]), dt=2e-3, actuators=NO_CLIP)
        cols.append((sim.x[0] - sim.x[1]) / (2 * dp[j]))
    return sim.t, np.stack(cols, axis=-1)            # (T, nx, np)


@pytest.mark.parametrize('case', [1, 2, 3])
def test_sensitivities_match_finite_differences(problem, plans, case):
    """S from the OCP (open loop (3) for case 1, closed loop (9) for 2 and 3) equals dx/dp
    of the nonlinear simulation with the case's own control law, to discretization error."""
    plan = plans[case]
    t, S_fd = fd_sensitivity(plan, problem.model)
    S_ocp = plan.sensitivity(t)
    err = np.abs(S_ocp - S_fd).max(axis=0)[:, 0]                 # per state, over the flight
    big = np.abs(S_fd).max(axis=0)[:, 0]
    # where a sensitivity is sizeable (>= 50 units per unit CD0, i.e. a predicted deviation
    # of >= 0.22 units over P): relative error < 3 %
    rel = err / np.maximum(big, 1e-12)
    assert np.all(rel[big >= 50] < 0.03), f'case {case}: relative error {rel}'
    # everywhere: the error in the predicted deviation S dp over P is negligible,
    # < 1 cm in x, y, h, < 0.02 deg in chi, gamma, < 5 mm/s in V. (Case 2's x sensitivity is
    # ~0.6 m per unit CD0 in simulation; the discrete OCP drives it to ~1e-6 at the nodes.)
    half = problem.model.parameters[0].half_width
    tol = np.array([0.01, 0.01, 0.01, math.radians(0.02), math.radians(0.02), 0.005])
    assert np.all(err * half < tol), f'case {case}: predicted-deviation error {err * half}'


def test_case0_open_loop_sensitivity_recursion_matches_fd(problem, plans):
    plan = plans[0]
    t, S_fd = fd_sensitivity(plan, problem.model)
    S = discrete_sensitivity(problem.model, plan.t, plan.x, plan.u)
    Si = np.stack([np.interp(t, plan.t, S[:, i, 0]) for i in range(6)], axis=1)
    scale = np.maximum(np.abs(S_fd[:, :, 0]).max(axis=0), 1.0)
    assert (np.abs(Si - S_fd[:, :, 0]).max(axis=0) / scale).max() < 0.03


@pytest.mark.parametrize('case', [0, 1, 2, 3])
def test_plan_feasible_on_a_fine_grid(problem, plans, case):
    """Bounds, boundary conditions and rate limits hold between the nodes too."""
    m, plan = problem.model, plans[case]
    # the plan's own controls (piecewise linear) on a fine grid
    t = np.linspace(0, plan.tf, 5001)
    u = plan.control(t)
    assert np.all(u >= m.u_lb - 1e-9) and np.all(u <= m.u_ub + 1e-9)
    rate = np.diff(u, axis=0) / np.diff(t)[:, None]
    # (IPOPT's constraint tolerance: 1e-8 on the scaled increments, ~1e-7 on rates)
    assert np.all(rate <= m.rate_ub + 1e-6) and np.all(rate >= m.rate_lb - 1e-6)
    # the independent fine-step simulation at the nominal parameter, the case's own law
    sim = simulate(plan, m, m.p0[None], dt=1e-3)
    x = sim.x[0]
    # state bounds hold up to the transcription's error between nodes: 1 mm, 0.1 deg, 1 cm/s
    tol = np.array([1e-3, 1e-3, 1e-3, math.radians(0.1), math.radians(0.1), 0.01])
    assert np.all(x >= m.x_lb - tol), (x.min(axis=0), m.x_lb)
    assert np.all(x <= m.x_ub + tol), (x.max(axis=0), m.x_ub)
    xf = x[-1]
    assert abs(xf[2] - 100.0) < 0.05          # h(tf) = 100 m
    assert abs(xf[3]) < math.radians(0.2)     # chi(tf) = 0
    assert abs(xf[4]) < math.radians(0.2)     # gamma(tf) = 0
    assert abs(xf[5] - 17.0) < 0.02           # V(tf) = 17 m/s
    np.testing.assert_allclose(x[0], [0, 0, 30, 0, 0, 17])
    assert plan.tf <= 10.0 + 1e-9
    if case == 3:   # (14),(15): updated controls at the bounds of P within bounds at the nodes
        for p in (m.p_lb, m.p_ub):
            up = plan.u + plan.predicted_update(plan.t, p)
            assert np.all(up >= m.u_lb - 1e-7) and np.all(up <= m.u_ub + 1e-7)
            r = np.diff(up, axis=0) / np.diff(plan.t)[:, None]
            assert np.all(r <= m.rate_ub + 1e-6) and np.all(r >= m.rate_lb - 1e-6)
    if plan.K is not None:
        assert np.all(np.abs(plan.K) <= 0.5 + 1e-9)   # (30)


def test_method_claims_on_shipped_config(problem, plans):
    """Spec section 6: the closed loop reduces the penalized sensitivity by orders of
    magnitude, cases 1 and 3 reduce the worst-case x deviation, closed-loop tf ~ nominal."""
    m = problem.model
    int_sx2 = {}
    for c in (0, 1, 2, 3):
        plan = plans[c]
        S = plan.S if plan.S is not None else discrete_sensitivity(m, plan.t, plan.x, plan.u)
        int_sx2[c] = np.trapezoid(S[:, 0, 0]**2, plan.t)
    for closed in (2, 3):
        assert int_sx2[closed] < 1e-2 * int_sx2[1], int_sx2
        assert int_sx2[closed] < 1e-2 * int_sx2[0], int_sx2
        assert abs(plans[closed].S[-1, 0, 0]) < 1e-2 * abs(plans[1].S[-1, 0, 0])
        assert plans[closed].tf < plans[0].tf * 1.005
    assert int_sx2[1] < int_sx2[0]
    assert plans[1].tf >= plans[0].tf - 1e-6     # robustness costs time, never saves it
    vals = {c: validate_plan(plans[c], m, problem.validation, monte_carlo=False) for c in plans}
    x0 = vals[0].worst('x')
    assert vals[1].worst('x') < 0.5 * x0
    assert vals[3].worst('x') < 0.05 * x0
    # the article's case 2 and 3 give similar (tiny) x sensitivities
    assert vals[2].worst('x') < 0.05 * x0


def test_case2_feedback_saturates_and_says_so(problem, plans):
    """The optimized gains of case 2 push the bank angle into its bound at both ends of P:
    the simulation clips it and reports the time; x is still held, h (unpenalized) is not."""
    val = validate_plan(plans[2], problem.model, problem.validation, monte_carlo=False)
    for r in val.by_label('worst'):
        assert r.saturation_s['mu'] > 0.5, r.saturation_s
        assert max(r.control_bound_violation.values()) == 0.0   # applied controls clipped
        assert r.dev_max['x'] < 0.2
    assert val.worst('h') > 1.0


def test_hermite_simpson_agrees_with_trapezoidal(problem, plans):
    for case in (0, 3):
        hs = RobustOCP(problem.model, problem.ocp.with_(method='hermite-simpson', nodes=50),
                       case).solve(plans[0])
        assert hs.method == 'hermite-simpson'
        assert hs.tf == pytest.approx(plans[case].tf, rel=5e-3)
        sim = simulate(hs, problem.model, problem.model.p0[None], dt=1e-3)
        # HS is higher order: the simulated flight stays closer to its plan
        err_hs = np.abs(sim.x[0] - hs.state(sim.t)).max(axis=0)
        assert err_hs[2] < 0.02 and err_hs[0] < 0.02


def test_infeasible_problem_raises_with_status(problem):
    with pytest.raises(SolveError) as exc:
        RobustOCP(problem.model, problem.ocp.with_(tf_upper=3.0, tf_guess=None), 0).solve()
    assert exc.value.status in ('Infeasible_Problem_Detected', 'Restoration_Failed',
                                'Maximum_Iterations_Exceeded', 'Local_Infeasibility')
    assert exc.value.iterations > 0
    assert 'status' in str(exc.value)


def test_iteration_limit_reports_status(problem):
    ocp = RobustOCP(problem.model, problem.ocp, 0, solver_options={'max_iter': 2})
    with pytest.raises(SolveError) as exc:
        ocp.solve()
    assert exc.value.status == 'Maximum_Iterations_Exceeded' and exc.value.iterations == 2


def test_solver_options_ipopt_refuses_when_it_starts_are_refused_at_construction(problem):
    """linear_solver ma27 is a valid setting, but IPOPT loads HSL's library only when it
    starts: without it every solve stopped with Invalid_Option (and a garbage iteration
    count). The OCP refuses it when it is made, naming the option and IPOPT's reason."""
    import ctypes.util
    if ctypes.util.find_library('hsl'):
        pytest.skip('HSL is installed here: ma27 is a solver IPOPT can load')
    with pytest.raises(ConfigError, match=r'solver_options\.linear_solver: refused by IPOPT '
                                          r'when it starts: libhsl'):
        RobustOCP(problem.model, problem.ocp, 0, solver_options={'linear_solver': 'ma27'})


def test_an_integer_option_beyond_ipopts_range_is_refused_by_name(problem):
    """max_iter 2^40: IPOPT's integers are 32-bit and the value wrapped to 0, so the
    creation check passed it and every solve stopped at once. It is refused, named."""
    from robust_traj_ros.core.ocp.options import check_solver_options
    with pytest.raises(ConfigError, match=r"solver\.max_iter: 1099511627776 is outside "
                                          r"IPOPT's integer range"):
        check_solver_options({'max_iter': 2 ** 40})
    with pytest.raises(ConfigError, match=r"solver\.case3\.max_iter"):
        check_solver_options({'case3.max_iter': 2 ** 31})
    check_solver_options({'max_iter': 2 ** 31 - 1})


# ------------------------------------------------------------------ genericity
def cart_model():
    """A different model: a cart with uncertain viscous friction c and mass mc,
    moved 0 -> 10 m and stopped in minimum time with a bounded, rate-limited force."""
    x, u, p = ca.SX.sym('x', 2), ca.SX.sym('u', 1), ca.SX.sym('p', 2)
    xdot = ca.vertcat(x[1], u[0] / p[1] - p[0] * x[1])
    return Model.from_expressions(
        'cart', x, u, p, xdot,
        states=[State('s', 'm', 0, 20, 0.0, 10.0, 10), State('v', 'm/s', -10, 10, 0.0, 0.0, 5)],
        controls=[Control('F', 'N', -2, 2, -4, 4, 2)],
        parameters=[Parameter('c', 0.2, 0.1, 0.3, '1/s'), Parameter('mc', 1.0, 0.8, 1.2, 'kg')])


@pytest.mark.parametrize('worst_case', ['bounds', 'vertices'])
def test_another_model_goes_through_all_cases(worst_case):
    m = cart_model()
    w = np.zeros((2, 2))
    w[0] = [1.0, 1.0]          # penalize ds/dc and ds/dmc
    st = OCPSettings(nodes=80, weights=w, gain_lower=-2, gain_upper=2, worst_case=worst_case,
                     tf_lower=0.5, tf_upper=20, tf_guess=6)
    plans = {}
    for case in Case:
        plans[case] = RobustOCP(m, st, case).solve(plans.get(Case.NOMINAL))
        assert plans[case].stats.success
    if worst_case == 'vertices':
        assert len(RobustOCP(m, st, 3).worst_case_deltas()) == 4
    # the closed loop reduces the penalized sensitivity here as well, and S matches FD
    s_ol = np.trapezoid((plans[Case.OPEN_LOOP].S[:, 0, :]**2).sum(axis=1), plans[1].t)
    s_cl = np.trapezoid((plans[Case.CLOSED_LOOP].S[:, 0, :]**2).sum(axis=1), plans[2].t)
    assert s_cl < 0.1 * s_ol
    t, S_fd = fd_sensitivity(plans[Case.PREDICTED], m)
    S = plans[Case.PREDICTED].sensitivity(t)
    assert np.abs(S - S_fd).max() < 0.05 * max(np.abs(S_fd).max(), 1e-3)


# ------------------------------------------- the plan against the equations it cites
def _jacobians(model):
    """(x, u, p) -> (f, f_x, f_u, f_p), built here from the model's f by CasADi AD."""
    x, u, p = (ca.SX.sym(n, k) for n, k in (('x', model.nx), ('u', model.nu), ('p', model.np)))
    f = model.f(x, u, p)
    return ca.Function('f_jacobians', [x, u, p], [f, ca.jacobian(f, x), ca.jacobian(f, u),
                                          ca.jacobian(f, p)])


def _rates_of(jac, model, X, U, S, K=None, G=None, closed=True):
    """Sdot at each point: open loop (3), closed loop (9) with K, or with the flown
    update gain G (case 3 between the nodes)."""
    out = []
    for k in range(len(X)):
        _, fx, fu, fp = (np.array(v) for v in jac(X[k], U[k], model.p0))
        if G is not None:
            out.append(fx @ S[k] + fu @ G[k] + fp)
        elif K is not None and closed:
            out.append((fx + fu @ K[k]) @ S[k] + fp)
        else:
            out.append(fx @ S[k] + fp)
    return np.array(out)


def _defects(plan, Sd, Sd_mid):
    h = plan.tf / plan.N
    if plan.method == 'trapezoidal':
        return [plan.S[1:] - plan.S[:-1] - h / 2 * (Sd[:-1] + Sd[1:])]
    return [plan.S_mid - (plan.S[:-1] + plan.S[1:]) / 2 - h / 8 * (Sd[:-1] - Sd[1:]),
            plan.S[1:] - plan.S[:-1] - h / 6 * (Sd[:-1] + 4 * Sd_mid + Sd[1:])]


@pytest.mark.parametrize('formulation', ['ocp', 'flight'])
@pytest.mark.parametrize('method', ['trapezoidal', 'hermite-simpson'])
def test_plan_sensitivities_and_costs_are_the_cited_equations(problem, method, formulation):
    """Recomputed from the plan's own arrays, with Jacobians of f built here by CasADi:
    S of case 1 satisfies the transcription's defects of the open-loop ODE (3), S of cases 2
    and 3 those of the closed-loop ODE (9), Sdot = (f_x + f_u K) S + f_p, and not those of
    (3) (at Hermite-Simpson midpoints case 3 takes the flown update gain, the mean of the
    node products K S, docs/method.md 7.3); the sensitivity cost is the transcription's
    quadrature of sum_ij w_ij S_ij^2 (1), (29) plus the terminal penalty, the gain
    regularization the trapezoidal rule of rho ||K||_F^2 over the nodes; the worst-case
    updated controls u + K S d of case 3 are within their bounds and rate limits (14),
    (15) at the nodes and, G = K S interpolated linearly, on a fine grid."""
    m = problem.model
    N = 12 if method == 'hermite-simpson' else 20
    st = (problem.ocp if formulation == 'ocp' else problem.flight_ocp).with_(
        nodes=N, method=method)
    jac = _jacobians(m)
    w = problem.ocp.weights
    wf = st.terminal_weights
    guess = RobustOCP(m, st, 0).solve()
    for case in (1, 2, 3):
        rho = 1e-4 if case == 3 else 0.0
        plan = RobustOCP(m, st.with_(gain_regularization=rho), case).solve(guess)
        h = plan.tf / plan.N
        Sd = _rates_of(jac, m, plan.x, plan.u, plan.S, plan.K)
        np.testing.assert_allclose(plan.Sdot, Sd, rtol=1e-9, atol=1e-9 * np.abs(Sd).max())
        Sd_mid = Sd_mid_open = None
        if method == 'hermite-simpson':
            Um = (plan.u[:-1] + plan.u[1:]) / 2
            Km = None if plan.K is None else (plan.K[:-1] + plan.K[1:]) / 2
            Gm = None
            if case == 3:
                G = plan.node_update_gains()
                Gm = (G[:-1] + G[1:]) / 2
            Sd_mid = _rates_of(jac, m, plan.x_mid, Um, plan.S_mid, Km, Gm)
            Sd_mid_open = _rates_of(jac, m, plan.x_mid, Um, plan.S_mid)
        s_scale = 0.1 * np.array([s.scale for s in m.states])[:, None] / \
            np.array([q.half_width for q in m.parameters])[None, :]
        for d in _defects(plan, Sd, Sd_mid):
            assert np.abs(d / s_scale).max() < 1e-6, (case, np.abs(d / s_scale).max())
        if case >= 2:   # the gains act: the open-loop ODE (3) is not what was collocated
            Sd_open = _rates_of(jac, m, plan.x, plan.u, plan.S)
            worst = max(np.abs(d / s_scale).max() for d in _defects(plan, Sd_open, Sd_mid_open))
            assert worst > 1e-2, (case, worst)
        # the sensitivity cost (1): the transcription's quadrature of the node values
        def phi(S):
            return np.einsum('ij,...ij->...', w, S ** 2)
        if method == 'trapezoidal':
            quad = np.sum(h / 2 * (phi(plan.S[:-1]) + phi(plan.S[1:])))
        else:
            quad = np.sum(h / 6 * (phi(plan.S[:-1]) + 4 * phi(plan.S_mid) + phi(plan.S[1:])))
        if wf is not None:
            quad += np.sum(wf * plan.S[-1] ** 2)
        assert plan.cost['sensitivity'] == pytest.approx(quad, rel=1e-10)
        reg = 0.0
        if rho:
            kn = np.sum(plan.K ** 2, axis=(1, 2))
            reg = rho * h * (kn.sum() - 0.5 * (kn[0] + kn[-1]))
            assert plan.cost['gain_regularization'] == pytest.approx(reg, rel=1e-10)
        assert plan.cost['total'] == pytest.approx(plan.tf + quad + reg, rel=1e-10)
        if plan.K is not None:
            assert np.all(np.abs(plan.K) <= 0.5 + 1e-9)                 # (11), (30)
        if case == 3 or (case == 2 and st.bounded_updates):
            t = np.linspace(0.0, plan.tf, 40 * N + 1)
            for p in (m.p_lb, m.p_ub):
                for tt in (plan.t, t):
                    up = plan.control(tt) + plan.predicted_update(tt, p)
                    assert np.all(up >= m.u_lb - 1e-7) and np.all(up <= m.u_ub + 1e-7)
                    rate = np.diff(up, axis=0) / np.diff(tt)[:, None]
                    assert np.all(rate <= m.rate_ub + 1e-6) and np.all(rate >= m.rate_lb - 1e-6)


# ------------------------------------------------------------- transcriptions
def test_transcriptions_are_exact_for_their_polynomial_degree():
    """Independent of any OCP: the trapezoidal defect vanishes for quadratic y (linear y')
    and its quadrature is exact for linear integrands; Hermite-Simpson's two defects vanish
    for cubic y and Simpson's rule is exact for cubic integrands."""
    h, t0 = 0.7, 1.3
    t1, tm = t0 + h, t0 + h / 2
    quad = (lambda t: 2 - t + 3 * t**2, lambda t: -1 + 6 * t)
    cubic = (lambda t: 1 + 2 * t - t**2 + 0.5 * t**3, lambda t: 2 - 2 * t + 1.5 * t**2)
    tr, hs = Trapezoidal(), HermiteSimpson()
    y, dy = quad
    assert tr.defects(h, y(t0), y(t1), dy(t0), dy(t1)) == [pytest.approx(0, abs=1e-12)]
    assert tr.quadrature(h, dy(t0), dy(t1)) == pytest.approx(y(t1) - y(t0), rel=1e-14)
    y, dy = cubic
    for d in hs.defects(h, y(t0), y(t1), dy(t0), dy(t1), [(y(tm), dy(tm))]):
        assert d == pytest.approx(0, abs=1e-12)
    # Simpson on the cubic integrand y: its antiderivative, exactly
    Y = lambda t: t + t**2 - t**3 / 3 + t**4 / 8                   # noqa: E731
    assert hs.quadrature(h, y(t0), y(t1), [y(tm)]) == pytest.approx(Y(t1) - Y(t0), rel=1e-14)
    # and neither is exact one degree higher
    assert abs(tr.defects(h, *(f(t) for f in cubic for t in (t0, t1)))[0]) > 1e-3


def test_transcription_object_or_method_name_build_the_same_nlp(problem):
    st = problem.ocp.with_(nodes=6)
    by_name = RobustOCP(problem.model, st.with_(method='hermite-simpson'), 3)
    by_object = RobustOCP(problem.model, st, 3, transcription=HermiteSimpson())
    assert by_object.method == 'hermite-simpson'
    assert by_object._built.shared is by_name._built.shared        # same structure, one NLP
    assert 'x_mid' in by_object._built.vars.slices
    with pytest.raises(ConfigError, match='ocp.method.*euler.*hermite-simpson'):
        transcription_for('euler')
    assert set(TRANSCRIPTIONS) == set(METHODS)      # every ocp.method has its class


# ----------------------------------------------------------------- NLP structure
#: At N = 6, shipped config, settings ``ocp`` and ``flight``: number of variables,
#: constraints, equality rows, nonzeros of the constraint Jacobian and of the Lagrangian's
#: Hessian (both triangles), and f and sum_i g_i cos(i) at z_i = 0.7 + 0.5 sin(i) (scaled
#: variables, the instance's NLP parameters). A change here is a change of the NLP's
#: expression graph, row order or scaling, and IPOPT then takes another path. (Case 3 of
#: Hermite-Simpson: the midpoint's sensitivity ODE takes the flown update gain G, the
#: mean of the node products K S, RobustProblem.flies_update_gain. ``flight``:
#: cases 0, 1, 3 end on a trim, three equality rows more than ``ocp`` at the final node;
#: its tf bound is flight.final_time_upper, 12 s, which scales tf.)
STRUCTURE = {
    ("ocp", "trapezoidal", 0): (64, 72, 36, 432, 231, 5.603677462019741, -9.316064607129006),
    ("ocp", "trapezoidal", 1): (106, 108, 72, 912, 476, 76.0222580682403, 4.470340632539359),
    ("ocp", "trapezoidal", 2): (232, 108, 72, 1476, 1876, 76.0222580682403, 206.38070532264646),
    ("ocp", "trapezoidal", 3): (232, 222, 72, 3966, 1876, 76.0222580682403, 192.81056269899372),
    ("ocp", "hermite-simpson", 0): (100, 108, 72, 876, 465, 5.603677462019741,
                                    1.2004127614301232),
    ("ocp", "hermite-simpson", 1): (178, 180, 144, 2040, 968, 16.97818643937748,
                                    1.4302781175077413),
    ("ocp", "hermite-simpson", 2): (304, 180, 144, 3240, 4240, 16.97818643937748,
                                    90.39965673445091),
    ("ocp", "hermite-simpson", 3): (304, 294, 144, 5658, 4096, 16.97818643937748,
                                    159.88787833977236),
    ("flight", "trapezoidal", 0): (64, 75, 39, 444, 231, 6.724412954423689, -11.225695910233235),
    ("flight", "trapezoidal", 1): (106, 111, 75, 924, 479, 96.32476035380613,
                                   7.5212152500157),
    ("flight", "trapezoidal", 2): (232, 438, 72, 4614, 1879, 96.32476035380613,
                                   251.40912968246766),
    ("flight", "trapezoidal", 3): (232, 441, 75, 4626, 1879, 96.32476035380613,
                                   248.72819519108273),
    ("flight", "hermite-simpson", 0): (100, 111, 75, 888, 465, 6.724412954423689,
                                       4.054340671783224),
    ("flight", "hermite-simpson", 1): (178, 183, 147, 2052, 971, 26.094940664851702,
                                       -0.6738457197829636),
    ("flight", "hermite-simpson", 2): (304, 510, 144, 6378, 4243, 26.094940664851702,
                                       114.49264698366383),
    ("flight", "hermite-simpson", 3): (304, 513, 147, 6318, 4099, 26.094940664851702,
                                       189.97519407443866),
}


@pytest.mark.parametrize('key', sorted(STRUCTURE), ids=lambda k: '-'.join(map(str, k)))
def test_nlp_structure_is_pinned(problem, key):
    label, method, case = key
    st = (problem.ocp if label == 'ocp' else problem.flight_ocp).with_(nodes=6, method=method)
    b = RobustOCP(problem.model, st, case)._built
    nlp = b.shared.nlp
    z, p, f, g = nlp['x'], nlp['p'], nlp['f'], nlp['g']
    lam = ca.SX.sym('lam', g.numel())
    hess = ca.jacobian_sparsity(ca.gradient(f + ca.dot(lam, g), z), z).nnz()
    n, ng, neq, njac, nhess, fv, gw = STRUCTURE[key]
    assert (z.numel(), g.numel(), int(np.sum(b.lbg == b.ubg))) == (n, ng, neq)
    assert (ca.jacobian_sparsity(g, z).nnz(), hess) == (njac, nhess)
    F = ca.Function('F', [z, p], [f, g])
    fz, gz = (np.array(v).ravel() for v in F(np.sin(np.arange(1, n + 1)) * 0.5 + 0.7,
                                                 b.params))
    assert fz[0] == pytest.approx(fv, rel=1e-12)
    assert gz @ np.cos(np.arange(1, ng + 1)) == pytest.approx(gw, rel=1e-12)


#: The test grids' plans (tests/plan_cache.py: trapezoidal N = 30, Hermite-Simpson N = 12):
#: tf, total and sensitivity cost, IPOPT iterations, sum |x|, sum |u|, sum |S| (IPOPT's
#: path on these grids; another BLAS or MUMPS build may change the iteration counts).
PLANS = {
    # case 0's own plan (case0.mu_init 1e-2): on these grids a faster optimum than the
    # robust cases' start (start.mu_init 1e-3: tf 8.968308 and 8.990093, 35 and 39 it)
    ("trapezoidal", 0): (8.888712830431615, 8.888712830431615, 0.0, 25, 5561.824446612296,
                         32.84969380165905, 0.0),
    ("trapezoidal", 1): (9.908924541826583, 10.387551212016472, 0.47862667018988914, 23,
                         5190.66649644495, 34.72976722721994, 11545.172000890838),
    ("trapezoidal", 2): (8.968308414710751, 8.968308437811297, 2.310054516264032e-08, 49,
                         5124.317987662336, 29.73795398987094, 54329.318470264116),
    ("trapezoidal", 3): (8.968309270839171, 8.968458672767209, 0.00014940192803706683, 34,
                         5124.2502552900605, 29.747224410932358, 33544.68673316587),
    ("hermite-simpson", 0): (8.990065525264985, 8.990065525264985, 0.0, 37, 2149.4309147900776,
                             13.040230180745674, 0.0),
    ("hermite-simpson", 1): (9.941013910260583, 10.380381600491189, 0.43936769023060507, 21,
                             2209.8783279330155, 14.326047948688512, 4614.52090412409),
    ("hermite-simpson", 2): (8.990092939582874, 8.99009293963299, 5.0116066946323134e-11, 113,
                             2148.2464741247463, 12.97182148316764, 11963.699983731794),
    ("hermite-simpson", 3): (8.990093797885404, 8.990191636232517, 9.783834711358211e-05, 26,
                             2148.6169496188386, 12.975982036891295, 23076.490954837405),
}


@pytest.mark.parametrize('key', sorted(PLANS), ids=lambda k: '-'.join(map(str, k)))
def test_plans_on_the_test_grids_are_pinned(key):
    method, case = key
    p = get_plan(case, method)
    tf, total, sens, iters, sx, su, sS = PLANS[key]
    assert p.stats.iterations == iters
    got = (p.tf, p.cost['total'], p.cost['sensitivity'], np.abs(p.x).sum(), np.abs(p.u).sum(),
           0.0 if p.S is None else np.abs(p.S).sum())
    np.testing.assert_allclose(got, (tf, total, sens, sx, su, sS), rtol=1e-9, atol=1e-15)


# --------------------------------------------------------------- the build thread
def test_the_nlp_builds_in_its_own_thread_and_its_error_surfaces_at_first_use(
        problem, monkeypatch):
    import threading

    from robust_traj_ros.core.ocp import robust_ocp
    from robust_traj_ros.core.ocp.cache import clear_build_cache

    builder_threads = []

    class Broken(robust_ocp.NLPBuilder):
        def build(self):
            builder_threads.append(threading.current_thread().name)
            raise RuntimeError('no NLP today')

    monkeypatch.setattr(robust_ocp, 'NLPBuilder', Broken)
    clear_build_cache()
    try:
        ocp = RobustOCP(problem.model, problem.ocp.with_(nodes=7), 0)   # returns at once
        with pytest.raises(RuntimeError, match='no NLP today'):
            ocp.solve()
        with pytest.raises(RuntimeError, match='no NLP today'):            # every use
            ocp.build_time_s
    finally:
        clear_build_cache()
    assert builder_threads == ['ocp-build-case0']


def test_a_robust_case_builds_while_its_case0_start_solves(problem, monkeypatch):
    """The default start (a case-0 solve) runs before the robust case's NLP is waited for:
    its IPOPT call happens while the robust build is still under way."""
    import threading

    from robust_traj_ros.core.ocp import robust_ocp
    from robust_traj_ros.core.ocp.cache import clear_build_cache

    release, seen = threading.Event(), []
    real_build = robust_ocp.NLPBuilder.build

    def build(self):
        if self.problem.case != Case.NOMINAL:
            assert release.wait(60), 'the case-0 start did not solve during the build'
        return real_build(self)

    real_run = robust_ocp.run_ipopt

    def run_ipopt(solver, args, lock, case):
        seen.append(int(case))
        if int(case) == 0:
            release.set()                  # a case-0 solve while case 3 still builds
        return real_run(solver, args, lock, case)

    monkeypatch.setattr(robust_ocp.NLPBuilder, 'build', build)
    monkeypatch.setattr(robust_ocp, 'run_ipopt', run_ipopt)
    clear_build_cache()
    try:
        ocp = RobustOCP(problem.model, problem.ocp.with_(nodes=12), 3)
        plan = ocp.solve()
    finally:
        clear_build_cache()
    assert seen[0] == 0 and seen[-1] == 3 and plan.stats.success
    assert ocp.build_time_s > 0


def test_pipelined_starts_the_next_build_before_handing_out_the_current():
    from robust_traj_ros.core.ocp.robust_ocp import pipelined

    events = []

    def maker(i):
        def make():
            events.append(f'make {i}')
            return i
        return make

    for i in pipelined([maker(i) for i in range(3)]):
        events.append(f'solve {i}')
    assert events == ['make 0', 'make 1', 'solve 0', 'make 2', 'solve 1', 'solve 2']
    assert list(pipelined([])) == []


def test_a_later_start_wins_only_if_lower_by_the_tie_also_for_negative_costs(problem):
    """The several-starts rule (docs/method.md): a later start replaces the best only if its
    cost is lower by more than TIE of the best's magnitude. With a negative cost (a Mayer
    term such as -h(tf)) a slightly higher later cost won before."""
    from types import SimpleNamespace as NS

    from robust_traj_ros.core.ocp.robust_ocp import TIE
    o = RobustOCP(problem.model, problem.ocp.with_(nodes=5), 1)
    for costs, kept in (({'guess': -10.0, 'slow_climb': -9.999995, 'continuation': -9.99999},
                         'guess'),
                        ({'guess': -10.0, 'slow_climb': -10.0 * (1 + 0.5 * TIE),
                          'continuation': -10.1}, 'continuation'),
                        ({'guess': 10.0, 'slow_climb': 10.0 * (1 - 0.5 * TIE),
                          'continuation': 9.9}, 'continuation')):
        o._solve_start = lambda name, g, c=costs: NS(
            tf=1.0, cost={'total': c[name]},
            stats=NS(status='ok', iterations=1, solve_time_s=0.0, start=None, starts=None))
        p = o.solve_from_starts(('guess', 'slow_climb', 'continuation'), guess={})
        assert p.stats.start == kept and p.cost['total'] == costs[kept], costs


@pytest.mark.parametrize('case', [0, 3])
def test_a_one_sided_rate_limit_is_imposed_on_its_side_alone(tmp_path, case):
    """C_L's rate limited from above only (``rate: [-.inf, 0.1]``): the plans solve, the
    upper limit holds between the nodes of the plan (case 3: with the worst-case updated
    controls' rows beside). (Before, h * inf in the lower row stopped IPOPT at its first
    evaluation: Invalid_Number_Detected.)"""
    from pathlib import Path

    from robust_traj_ros.core.problem import load_problem
    text = (Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml').read_text()
    assert 'rate: [-0.1, 0.1], scale: 1}' in text
    path = tmp_path / 'one_sided.yaml'
    path.write_text(text.replace('rate: [-0.1, 0.1], scale: 1}', 'rate: [-.inf, 0.1], scale: 1}',
                                 1))
    pb = load_problem(path)
    assert pb.model.rate_lb[0] == -np.inf and pb.model.rate_ub[0] == 0.1
    st = pb.ocp.with_(nodes=20)
    plan = RobustOCP(pb.model, st, 0).solve()
    if case:
        plan = RobustOCP(pb.model, st, case).solve(plan)
    rate = np.diff(plan.u[:, 0]) / np.diff(plan.t)
    assert rate.max() <= 0.1 + 1e-6
    assert plan.stats.status == 'Solve_Succeeded'


def test_no_update_acts_before_the_delay_without_a_final_time_guess(problem):
    """update_delay 1.5 s and no final_time.guess: the zero gains were placed with
    tf_upper (10 s), and the plan's faster tf (~9 s) put the first free gain's interval at
    1.35 s. The OCP now holds the blocks the solved tf needs and solves again: every gain
    whose interval starts before 1.5 s is zero, and so is the update K S there."""
    st = problem.ocp.with_(nodes=20, update_delay=1.5, tf_guess=None)
    ocp = RobustOCP(problem.model, st, 3)
    plan = ocp.solve()
    G = np.abs(plan.node_update_gains()).reshape(plan.N + 1, -1).max(axis=1)
    K = np.abs(plan.K).reshape(plan.N + 1, -1).max(axis=1)
    first = int(np.flatnonzero(K > 0)[0])
    assert plan.t[first - 1] >= 1.5 - 1e-9, (first, plan.t[first - 1])
    assert not G[:first].any()
    assert plan.stats.status == 'Solve_Succeeded'


def test_a_path_row_in_x_and_p_holds_at_the_worst_case_parameter(problem):
    """Spec (14), (15): the path constraints at the worst-case p. A row in x and p alone, the
    zero-lift drag 0.5 rho V^2 S CD0 <= 2.6 N (V <= 17.6 m/s at p_ub; at p0 it would allow
    more than the 20 m/s bound), is imposed at p_ub as well in case 3. It held at p0 only,
    and the climb's V of up to 20 m/s gave 3.3 N at p_ub."""
    m = problem.model
    c = m.constants

    def drag0(x, u, p):
        return 0.5 * c['rho'] * x[5] ** 2 * c['S'] * p[0]

    st = problem.ocp.with_(nodes=20)
    guess = RobustOCP(m, st, 0).solve()
    ocp = RobustOCP(m, st, 3, path_constraints=(drag0, -np.inf, 2.6))
    assert ocp.problem.path.worst_rows.tolist() == [0]
    plan = ocp.solve(guess)
    V = plan.x[:, 5]
    at = {name: 0.5 * c['rho'] * V ** 2 * c['S'] * p for name, p in
          (('p0', m.p0[0]), ('p_ub', m.p_ub[0]))}
    assert at['p_ub'].max() <= 2.6 + 1e-6 and at['p0'].max() < 2.6
