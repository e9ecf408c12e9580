"""Tests of the CD0 drag estimator (robust_traj_ros.core.estimation.drag_estimator).

The truth is produced by a self-contained simulator written here (it does
not reuse the package's model): the spec section 7 point-mass dynamics,
integrated with classical RK4 at 2 ms, Table 1 parameters, flown by a simple
pilot whose controls are computed at each 50 Hz sample and held until the
next one (the estimator assumes the same zero-order hold).

Flight: Table 1 gives T/W = 1.2, so any delta_T >= 0.6 means a steep climb.
The pilot schedules delta_T = 0.7 +- 0.1 (period 10 s), a small bank
mu = 0.1 sin(.) rad, and commands C_L to track a flight-path angle chosen to
hold V around 17 +- 1.5 m/s.  Result: V in 15.5..18.6 m/s, C_L in
0.10..0.42, gamma 46..68 deg (a climb), for both ends of P.
"""

import math
import os
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from robust_traj_ros.core.estimation.drag_estimator import (
    DragEstimator,
    EstimateResult,
    EstimatorConfig,
)

# ---------------------------------------------------------------- simulator
M, G, RHO, TMAX, S, K = 6.0, 9.81, 1.225, 70.632, 0.7, 0.02
FS = 50.0  # sample rate fed to the estimator [Hz]
DT_SIM = 0.002
SIGMA_H = 0.05
SIGMA_V = 0.05


def _f(x, u, cd0):
    _, _, _, chi, gam, V = x
    CL, mu, dT = u
    q = 0.5 * RHO * V * V * S
    L = q * CL
    D = q * (cd0 + K * CL * CL)
    T = dT * TMAX
    return np.array([
        V * math.cos(chi) * math.cos(gam),
        V * math.sin(chi) * math.cos(gam),
        V * math.sin(gam),
        L * math.sin(mu) / (M * V * math.cos(gam)),
        (L * math.cos(mu) - M * G * math.cos(gam)) / (M * V),
        (T - D) / M - G * math.sin(gam),
    ])


def _pilot(t, x):
    _, _, _, _, gam, V = x
    dT = 0.7 + 0.1 * math.sin(2 * math.pi * t / 10.0)
    mu = 0.1 * math.sin(2 * math.pi * t / 15.0)
    v_ref = 17.0 + 1.5 * math.sin(2 * math.pi * t / 12.0)
    q = 0.5 * RHO * V * V * S
    # climb angle that balances thrust (pilot's own nominal drag guess), plus speed hold
    s = (dT * TMAX - q * (0.015 + K * 0.09)) / (M * G) + 0.2 * (V - v_ref)
    g_ref = math.asin(min(max(s, -0.95), 0.95))
    lift = M * (G * math.cos(gam) + V * 1.5 * (g_ref - gam)) / math.cos(mu)
    CL = min(max(lift / q, 0.0), 1.2)
    return np.array([CL, mu, dT])


@lru_cache(maxsize=None)
def simulate(cd0, t_end=12.0):
    """Rows (t, x, y, h, chi, gamma, V, C_L, mu, delta_T) at 50 Hz."""
    x = np.array([0.0, 0.0, 100.0, 0.0, math.radians(55.0), 17.0])
    n_sub = int(round(1.0 / FS / DT_SIM))
    rows = []
    for i in range(int(round(t_end * FS)) + 1):
        t = i / FS
        u = _pilot(t, x)
        rows.append((t, *x, *u))
        for _ in range(n_sub):
            k1 = _f(x, u, cd0)
            k2 = _f(x + DT_SIM / 2 * k1, u, cd0)
            k3 = _f(x + DT_SIM / 2 * k2, u, cd0)
            k4 = _f(x + DT_SIM * k3, u, cd0)
            x = x + DT_SIM / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    data = np.array(rows)
    data.setflags(write=False)
    return data


def run(data, config, seed=None, t_stop=8.0, sigma_h=SIGMA_H, sigma_v=SIGMA_V,
        thrust_override=None):
    est = DragEstimator(config)
    rng = np.random.default_rng(seed)
    results = []
    for row in data:
        t = float(row[0])
        if t > t_stop + 1e-9:
            break
        h, V = row[3], row[6]
        if seed is not None:
            h += sigma_h * rng.standard_normal()
            V += sigma_v * rng.standard_normal()
        dT = row[9] if thrust_override is None else thrust_override
        results.append(est.update(t, h, V, row[7], dT, gamma=row[5]))
    return est, results


def test_simulated_flight_is_a_realistic_climb():
    for truth in (0.0105, 0.0195):
        d = simulate(truth)
        V, CL, dT, gam = d[:, 6], d[:, 7], d[:, 9], np.degrees(d[:, 5])
        assert 14.0 <= V.min() and V.max() <= 20.0
        assert 0.6 - 1e-9 <= dT.min() and dT.max() <= 1.0
        assert 0.05 < CL.min() and CL.max() < 0.6
        assert 30.0 < gam.min() and gam.max() < 75.0
        assert d[-1, 3] > d[0, 3] + 100.0  # climbing


# ------------------------------------------------------------- convergence
@pytest.mark.parametrize("truth, guess, max_err, max_rms", [(0.0105, 0.015, 0.03, 0.015),
                                                             (0.0195, 0.010, 0.03, 0.010)])
def test_converges_with_noise_after_8s(truth, guess, max_err, max_rms):
    """Convergence with seeded noise sigma_h = 0.05 m, sigma_V = 0.05 m/s.

    Measured (300 seeds, default config, window 1 s) after 8 s of flight:
      truth 0.0105 from 0.015: RMS error 0.78 %, worst 2.2 %
          (at 4 s: RMS 1.7 %, worst 5.2 %)
      truth 0.0195 from 0.010: RMS error 0.42 %, worst 1.2 %
          (at 4 s: RMS 0.9 %, worst 2.7 %)
    The asserts use 20 fixed seeds: every run within 3 % of truth at 8 s and
    RMS below 1.5 % / 1.0 % -- comfortably inside the 5 % goal, with a margin
    of ~1.4x / 2.5x over the worst case seen in 300 seeds.  The reported
    standard deviation must not be smaller than the actual RMS error
    (the filter is designed to be conservative).
    """
    data = simulate(truth)
    cfg = EstimatorConfig(cd0_initial=guess)
    ungated = EstimatorConfig(cd0_initial=guess, innovation_gate=1e6)
    errors, sds = [], []
    for seed in range(20):
        est, res = run(data, cfg, seed=seed)
        assert res[-1].t == pytest.approx(8.0)
        errors.append((est.cd0 - truth) / truth)
        sds.append(math.sqrt(est.variance) / truth)
        assert est.stats["accepted"] == len(res)
        assert est.stats["updates"] == 7  # 1 s blocks, first one is the reference
        # the innovation gate refuses none of them: the estimate is the ungated filter's
        assert est.stats["gate_rejected"] == 0 and est.last_innovation < cfg.innovation_gate
        assert [r.cd0 for r in res] == [r.cd0 for r in run(data, ungated, seed=seed)[1]]
    errors = np.array(errors)
    rms = float(np.sqrt(np.mean(errors ** 2)))
    assert np.max(np.abs(errors)) < max_err, errors
    assert rms < max_rms
    assert min(sds) >= rms


@pytest.mark.parametrize("truth, guess", [(0.0105, 0.015), (0.0195, 0.010)])
def test_noiseless_is_near_exact(truth, guess):
    """Noise-free samples (estimator told sigma = 1 mm, 1 mm/s): 0.004 % error
    after 8 s in both cases; asserted < 0.1 % (brief asked < 1 %)."""
    cfg = EstimatorConfig(cd0_initial=guess, sigma_h=1e-3, sigma_V=1e-3)
    est, _ = run(simulate(truth), cfg)
    assert abs(est.cd0 - truth) / truth < 1e-3


def test_variance_non_increasing_with_constant_inputs():
    cfg = EstimatorConfig(process_noise_std=0.0)
    est = DragEstimator(cfg)
    V, CL, dT, cd0 = 17.0, 0.3, 0.7, 0.015
    rate = V * (dT * TMAX - 0.5 * RHO * V ** 2 * S * (cd0 + K * CL ** 2)) / M
    variances, learned = [est.variance], []
    for i in range(400):
        t = i / FS
        h = 100.0 + rate * t / G  # energy gained as altitude at constant V
        r = est.update(t, h, V, CL, dT)
        variances.append(r.variance)
        if r.learned:
            learned.append(r.variance)
    assert len(learned) >= 5
    assert all(b <= a for a, b in zip(variances, variances[1:]))
    assert all(b < a for a, b in zip(learned, learned[1:]))
    assert est.cd0 == pytest.approx(cd0, rel=1e-6)

    # with process noise the variance still decreases from one update to the next
    est = DragEstimator(EstimatorConfig(process_noise_std=1e-4))
    learned = [est.update(i / FS, 100.0 + rate * i / FS / G, V, CL, dT) for i in range(400)]
    learned = [r.variance for r in learned if r.learned]
    assert all(b < a for a, b in zip(learned, learned[1:]))


@pytest.mark.parametrize("sigmas", [dict(sigma_h=0.0, sigma_V=0.0, rate_model_sigma=1e-170),
                                    dict(sigma_h=1e-170, sigma_V=1e-170, rate_model_sigma=0.0)])
def test_noise_stds_that_square_to_zero_do_not_raise(sigmas):
    """Accepted noise stds whose squares underflow give a measurement variance R = 0: the
    first update took P to 0 and the next one inverted H P H + R = 0 (numpy LinAlgError out
    of update(), which never raises; in the node, out of its state callback). The innovation
    gate divides by H P H + R too; with P = 0 it refuses the data (an infinite ratio) until
    its run of refusals widens P, and the next block is fused."""
    cfg = EstimatorConfig(process_noise_std=0.0, **sigmas)
    est = DragEstimator(cfg)
    V, CL, dT = 17.0, 0.3, 0.7
    for i in range(800):
        r = est.update(i / FS, 100.0 + 0.3 * i, V, CL, dT)
        assert cfg.cd0_min <= r.cd0 <= cfg.cd0_max and math.isfinite(r.variance)
        assert r.variance >= 0.0
    assert est.stats["updates"] >= 2 and est.stats["gate_widened"] >= 1
    assert est.stats["updates"] + est.stats["gate_rejected"] >= 5


def test_energy_rate_jacobians_match_finite_differences_and_the_model():
    """The CasADi energy rate p = dE/dt and its Jacobians dp/dCD0 (the block sensitivity
    Cs) and dp/dV (the V noise of the predicted integral) against central differences, and
    p against g hdot + V Vdot of the package's own model; H = dh/dCD0 of the block
    measurement against a central difference too."""
    from robust_traj_ros.core.estimation.drag_estimator import estimator_config
    from robust_traj_ros.core.problem import load_problem
    model = load_problem().model
    est = DragEstimator(estimator_config(model))
    g = est.config.g
    ih, iV = model.state_names.index("h"), model.state_names.index("V")
    rng = np.random.default_rng(0)
    for _ in range(20):
        cd0, V = rng.uniform(0.005, 0.03), rng.uniform(8.0, 30.0)
        CL, dT, gam, mu = rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(-1, 1), 0.1
        p, p_cd0, p_v = (float(v) for v in est._rate_fn(cd0, V, CL, dT))

        def rate(c, v):
            return float(est._rate_fn(c, v, CL, dT)[0])
        e_c, e_v = 1e-6, 1e-5
        assert p_cd0 == pytest.approx((rate(cd0 + e_c, V) - rate(cd0 - e_c, V)) / (2 * e_c),
                                      rel=1e-7)
        assert p_v == pytest.approx((rate(cd0, V + e_v) - rate(cd0, V - e_v)) / (2 * e_v),
                                    rel=1e-6)
        x = np.array([0.0, 0.0, 100.0, 0.3, gam, V])
        u = np.zeros(model.nu)
        u[model.control_names.index("C_L")] = CL
        u[model.control_names.index("mu")] = mu
        u[model.control_names.index("delta_T")] = dT
        xdot = np.array(model.f(x, u, [cd0])).ravel()
        assert p == pytest.approx(g * xdot[ih] + V * xdot[iV], rel=1e-9, abs=1e-9)
        d_c0, d_cs = rng.uniform(-50, 50), rng.uniform(-300, -10)
        h_fd = (float(est._meas_fn(cd0 + e_c, d_c0, d_cs)[0])
                - float(est._meas_fn(cd0 - e_c, d_c0, d_cs)[0])) / (2 * e_c)
        assert float(est._meas_fn(cd0, d_c0, d_cs)[1]) == pytest.approx(h_fd, rel=1e-6)


# ------------------------------------------------------------------ gating
def _feed(est, n, t0=0.0, **over):
    data = simulate(0.0105)
    out = []
    for row in data[:n]:
        kw = dict(t=t0 + row[0], h=row[3], V=row[6], C_L=row[7], delta_T=row[9])
        kw.update(over)
        out.append(est.update(**kw))
    return out


def test_nan_and_inf_rejected_and_counted():
    est = DragEstimator(EstimatorConfig())
    _feed(est, 120)  # 2.4 s -> one update done
    cd0, var, stats = est.cd0, est.variance, dict(est.stats)
    assert stats["updates"] >= 1
    bad = [dict(h=math.nan), dict(V=math.inf), dict(C_L=-math.inf), dict(delta_T=math.nan),
           dict(t=math.nan), dict(gamma=math.nan), dict(h="x")]
    for i, b in enumerate(bad):
        kw = dict(t=2.5 + 0.02 * i, h=150.0, V=17.0, C_L=0.3, delta_T=0.7)
        kw.update(b)
        r = est.update(**kw)
        assert isinstance(r, EstimateResult)
        assert not r.learned and not r.clamped
        assert r.reason.startswith("rejected") and "non-finite" in r.reason
        assert r.cd0 == cd0 and r.variance == var
    assert est.stats["rejected_nan"] == len(bad)
    assert est.stats["accepted"] == stats["accepted"]
    assert est.cd0 == cd0 and est.variance == var


def test_out_of_order_time_rejected():
    est = DragEstimator(EstimatorConfig())
    res = _feed(est, 60)
    last_t = res[-1].t
    cd0, var = est.cd0, est.variance
    for t in (last_t, last_t - 0.5):
        r = est.update(t, 150.0, 17.0, 0.3, 0.7)
        assert not r.learned and "out-of-order" in r.reason and r.reason.startswith("rejected")
        assert r.cd0 == cd0 and r.variance == var
    assert est.stats["rejected_out_of_order"] == 2
    # the next in-order sample is accepted again
    r = est.update(last_t + 0.02, 150.0, 17.0, 0.3, 0.7)
    assert not r.reason.startswith("rejected")


def test_below_v_floor_no_learning():
    est = DragEstimator(EstimatorConfig(v_floor=25.0))  # above every V of the flight
    res = _feed(est, 400)
    assert not any(r.learned for r in res)
    assert all("v_floor" in r.reason for r in res)
    assert est.cd0 == EstimatorConfig().cd0_initial
    assert est.stats["skipped_uninformative"] == 400 and est.stats["updates"] == 0
    # variance only grows (prediction) while nothing is learned
    assert res[-1].variance >= EstimatorConfig().cd0_sigma0 ** 2


def test_unknown_thrust_and_gaps_not_learned():
    est = DragEstimator(EstimatorConfig())
    r = est.update(0.0, 100.0, 17.0, 0.3, 1.5)
    assert not r.learned and "delta_T" in r.reason
    # a gap longer than max_dt re-initializes the differencing
    _feed(est, 40, t0=1.0)
    r = est.update(10.0, 300.0, 17.0, 0.3, 0.7)
    assert not r.learned and "max_dt" in r.reason
    assert est.stats["skipped_uninformative"] == 2


@pytest.mark.parametrize("wrong_dT, bound", [(0.0, "cd0_min"), (1.0, "cd0_max")])
def test_clamped_when_thrust_model_badly_wrong(wrong_dT, bound):
    """Sim flew with delta_T 0.6..0.8 but the estimator is told 0 (or 1); the innovation
    gate off (it refuses most of these measurements: test_innovation_gate_*)."""
    cfg = EstimatorConfig(innovation_gate=1e6)
    est, res = run(simulate(0.0105), cfg, seed=1, thrust_override=wrong_dT)
    lo, hi = cfg.cd0_min, cfg.cd0_max
    assert all(lo <= r.cd0 <= hi for r in res)
    assert any(r.clamped for r in res)
    assert all(r.learned for r in res if r.clamped)
    assert est.stats["clamped"] >= 1
    assert est.cd0 == getattr(cfg, bound)
    assert "clamped" in [r for r in res if r.clamped][-1].reason


def _shipped_config(**over):
    from robust_traj_ros.core.estimation.drag_estimator import estimator_config
    from robust_traj_ros.core.problem import load_problem
    return estimator_config(load_problem().model, **over)


def test_innovation_gate_keeps_a_motionless_vehicle_off_the_clamp():
    """A vehicle that does not move (constant h and V: a frozen state feed) fed flight
    controls: no CD0 explains an energy that stays put under 0.8 of thrust. Without the
    gate the filter's first update (after 1 s) put the estimate on cd0_max; with
    it each one is refused (90 sigma, then 32 once the variance is widened), the estimate
    stays the prior and the results say why."""
    cfg = _shipped_config()
    est = DragEstimator(cfg)
    res = [est.update(i / FS, 60.0, 17.0, 0.5, 0.8) for i in range(500)]      # 10 s
    assert not any(r.clamped or r.learned for r in res)
    assert all(r.cd0 == cfg.cd0_initial for r in res)
    gated = [r for r in res if "innovation" in r.reason]
    assert len(gated) == 19 and est.stats["gate_rejected"] == 19
    assert est.stats["updates"] == 0 and est.stats["clamped"] == 0
    assert all(r.reason.startswith("rejected: innovation") for r in gated)
    assert est.last_innovation > 30 and est.gate_rejections == 19
    # the 5th refusal in a row widens the variance to the clamp range's, once
    limit = cfg.gate_rejection_limit
    assert est.stats["gate_widened"] == 1
    assert all("widened" not in r.reason for r in gated[:limit - 1])
    assert all("widened" in r.reason for r in gated[limit - 1:])
    cap = ((cfg.cd0_max - cfg.cd0_min) / 2) ** 2
    assert gated[limit - 2].variance < cap and gated[limit - 1].variance == pytest.approx(cap)
    assert est.variance == pytest.approx(cap)


def _steady_climb(est, cd0_of_t, n, V=17.0, CL=0.3, dT=0.7):
    """Noise-free samples of a climb at constant V whose energy rate is that of
    ``cd0_of_t(t)``."""
    h, out = 100.0, []
    for i in range(n):
        t = i / FS
        if i:
            cd0 = cd0_of_t(t)
            h += V * (dT * TMAX - 0.5 * RHO * V ** 2 * S * (cd0 + K * CL ** 2)) / M / FS / G
        out.append(est.update(t, h, V, CL, dT))
    return out


@pytest.mark.parametrize("limit, learned", [(5, True), (10**6, False)])
def test_innovation_gate_widens_and_relearns_a_cd0_that_changed(limit, learned):
    """CD0 learned (0.0105, the variance small after 20 s) and then changed to 0.0195: the
    first measurements after the change are refused (5.5 sigma); the 5th refusal in a row
    widens the variance and the next block learns the new CD0. With no limit the filter
    stays on the old value, refusing everything."""
    cfg = _shipped_config(cd0_initial=0.0105, gate_rejection_limit=limit)
    est = DragEstimator(cfg)
    res = _steady_climb(est, lambda t: 0.0105 if t < 20.0 else 0.0195, 2000)   # 40 s
    before = [r for r in res if r.t < 20.0]
    assert before[-1].cd0 == pytest.approx(0.0105, rel=1e-6)
    assert not any("innovation" in r.reason for r in before)
    if learned:
        assert est.stats["gate_rejected"] == 5 and est.stats["gate_widened"] == 1
        assert est.cd0 == pytest.approx(0.0195, rel=2e-3) and est.gate_rejections == 0
        first = next(r for r in res if r.learned and r.t > 20.0 and r.cd0 > 0.015)
        assert first.t < 24.0
    else:
        assert est.stats["gate_rejected"] == 39 and est.stats["gate_widened"] == 0
        assert est.cd0 < 0.011 and est.gate_rejections == 39


def test_reset():
    est = DragEstimator(EstimatorConfig())
    _feed(est, 200)
    est.reset(cd0=0.02, sigma=0.001)
    assert est.cd0 == 0.02 and est.variance == pytest.approx(1e-6)
    assert est.stats["accepted"] == 0
    r = est.update(0.0, 100.0, 17.0, 0.3, 0.7)  # time base restarted
    assert not r.reason.startswith("rejected")
    est.reset()
    assert est.cd0 == EstimatorConfig().cd0_initial
    with pytest.raises(ValueError, match="cd0"):
        est.reset(cd0=0.5)
    with pytest.raises(ValueError, match="sigma"):
        est.reset(sigma=0.0)


def test_time_alone_widens_the_variance_at_most_to_the_clamp_range():
    """A clock jump forward (boot time to Unix time: 1.7e9 s) adds process noise for the
    whole gap; the variance stops at the clamp range's half width squared, the widest
    spread an estimate clamped to that range can have (a wider prior is kept)."""
    cfg = EstimatorConfig()
    cap = ((cfg.cd0_max - cfg.cd0_min) / 2) ** 2
    est = DragEstimator(cfg)
    est.update(0.0, 100.0, 17.0, 0.3, 0.7)
    est.update(1.7e9, 100.0, 17.0, 0.3, 0.7)
    assert est.variance == cap
    assert cfg.process_noise_std ** 2 * 1.7e9 > 10 * cap           # what it would have been
    est.reset(sigma=1.0)                                           # a wider prior is kept
    est.update(0.0, 100.0, 17.0, 0.3, 0.7)
    est.update(10.0, 100.0, 17.0, 0.3, 0.7)
    assert est.variance == 1.0


# -------------------------------------------------------------- validation
@pytest.mark.parametrize("field, value", [
    ("m", 0.0), ("m", -6.0), ("g", math.nan), ("rho", math.inf), ("S", -0.7), ("Tmax", 0.0),
    ("k", -0.01), ("cd0_sigma0", 0.0), ("process_noise_std", -1e-5), ("v_floor", 0.0),
    ("max_dt", -0.1), ("sigma_h", -0.05), ("sigma_V", math.nan), ("rate_model_sigma", -1.0),
    ("window", 0.0), ("cd0_min", -0.01), ("cd0_initial", 0.2), ("cd0_initial", math.nan),
    ("m", "6"), ("window", True), ("innovation_gate", 0.0), ("innovation_gate", math.inf),
    ("gate_rejection_limit", 0), ("gate_rejection_limit", 2.5),
    ("gate_rejection_limit", 10**7),
])
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        EstimatorConfig(**{field: value})


def test_config_validation_min_max_and_noise():
    with pytest.raises(ValueError, match="cd0_min") as e:
        EstimatorConfig(cd0_min=0.05, cd0_max=0.05, cd0_initial=0.05)
    assert "cd0_max" in str(e.value)
    with pytest.raises(ValueError, match="cd0_initial"):
        EstimatorConfig(cd0_min=0.0105, cd0_max=0.0195, cd0_initial=0.01)
    with pytest.raises(ValueError, match="sigma_h"):
        EstimatorConfig(sigma_h=0.0, sigma_V=0.0, rate_model_sigma=0.0)
    EstimatorConfig(cd0_min=0.0105, cd0_max=0.0195, cd0_initial=0.0105)  # edges allowed


def test_core_estimator_imports_no_ros():
    code = ("import sys, robust_traj_ros.core.estimation.drag_estimator; "
            "sys.exit(1 if any(m == 'rclpy' or m.startswith('rclpy.') "
            "for m in sys.modules) else 0)")
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [root, os.environ.get("PYTHONPATH")])))
    assert subprocess.run([sys.executable, "-c", code], env=env, cwd=root).returncode == 0
