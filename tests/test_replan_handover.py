"""The hand-over to a re-plan in the flown loop (core/evaluation/flight.py): the state the
new plan starts from is where the sampled controller takes the aircraft, and its fixed
initial control is the law at t_go, each checked against a flight of its own (the
tracking controller with the mid-hold lead on VehicleSim's RK4, no noise)."""

from types import SimpleNamespace

import numpy as np
import pytest
from plan_cache import get_plan, problem

from robust_traj_ros.core.control.law import command
from robust_traj_ros.core.control.tracking import TrackingController
from robust_traj_ros.core.evaluation import flight
from robust_traj_ros.core.evaluation.flight import LoopSettings, predict_state
from robust_traj_ros.core.sim.vehicle import VehicleSim

T = 0.02                         # the shipped 50 Hz
P = np.array([0.0185])


def _flown(m, plan, t, t_go, lead, p_est=P, var=None, weighting='none'):
    """The state at t_go from plan.state(t): ticks every T, each command held for T (the
    vehicle at the estimate ``p_est``, the controller fed it with ``var``)."""
    ctl = TrackingController(m, mode='predicted', lead=lead, estimate_weighting=weighting)
    ctl.set_reference(plan, 0.0)
    sim = VehicleSim(m, p_est, plan.state(t), dt=T / 20)
    for k in range(int(round((t_go - t) / T))):
        tk = t + k * T
        sim.step(ctl.step(tk, estimate=p_est, estimate_stamp=tk, estimate_variance=var).u, T)
    return sim.x


@pytest.mark.parametrize('t', [1.0, 5.0])
@pytest.mark.parametrize('lead', [0.0, T / 2], ids=['no-compensation', 'mid-hold'])
def test_the_predicted_state_is_the_sampled_flight(t, lead):
    """With the controller's period the prediction is its flight (observed 2e-8 m at most,
    the 5 ms RK4 steps; the continuous law: 8e-5 m); the continuous law with the lead on
    top of the hold was 1-8 mm and up to 6 mm/s off over the shipped 0.5 s latency."""
    m, plan = problem().model, get_plan(3)
    x = predict_state(m, plan, t, plan.state(t), t + 0.5, P, lead, T)
    assert np.abs(x - _flown(m, plan, t, t + 0.5, lead)).max() < 2e-5
    # the continuous law is the mid-hold flight to O(T^2), with lead 0
    x0 = predict_state(m, plan, t, plan.state(t), t + 0.5, P)
    assert np.abs(x0 - _flown(m, plan, t, t + 0.5, T / 2)).max() < 5e-4
    with pytest.raises(ValueError, match='lead: .* needs its period'):
        predict_state(m, plan, t, plan.state(t), t + 0.5, P, T / 2)


def test_the_replan_starts_from_the_flown_state_and_the_law_at_t_go(monkeypatch):
    """The re-plan hook hands replan_remaining the state predicted with the controller's
    lead and period, and the continuation control u(t_go) + G(t_go) (p - p0): the law at
    t_go itself, so that a re-plan equal to the rest of the old plan flies on unchanged
    (with the lead, the new plan started half a period ahead of the old one)."""
    m, plan = problem().model, get_plan(3)
    got = {}

    def fake_replan(model, settings, case, old, t_go, x_go, p, sigma, **kw):
        got.update(t_go=t_go, x_go=x_go, u_now=kw['u_now'])
        raise flight.SolveError('stop here', 'Stopped', 0)

    monkeypatch.setattr(flight, 'replan_remaining', fake_replan)
    settings = LoopSettings(replan=True)
    ctl = TrackingController(m, mode='predicted', lead=T / 2)
    ctl.set_reference(plan, 0.0)
    loop = SimpleNamespace(settings=settings, plan=plan, model=m, law='predicted',
                           ekf=object(), ctl=ctl, T=T,
                           estimate=(2.0, P, np.array([1e-12])))
    hook = flight._Replan(object())
    hook.segments.append((0.0, plan))
    hook.before_tick(loop, 2.0, plan.state(2.0))
    t_go = 2.0 + settings.replan_latency
    assert got['t_go'] == pytest.approx(t_go)
    assert np.abs(got['x_go'] - _flown(m, plan, 2.0, t_go, T / 2)).max() < 2e-5
    assert np.allclose(got['u_now'], command(plan, 'predicted', t_go, p_est=P), rtol=0,
                       atol=1e-12)


@pytest.mark.parametrize('weighting, p_est', [('shrink', np.array([0.0188])),
                                              ('none', np.array([0.0205]))],
                         ids=['weighted', 'outside-P'])
def test_the_handover_flies_the_parameter_the_controller_uses(monkeypatch, weighting, p_est):
    """The prediction and the continuation control take the law at the value the
    controller flies (weighted under shrink, clamped to P), not the raw estimate: the
    state is the controller's own flight and u(t_go) its law there. (The re-plan's p0
    stays the estimate, clipped into P by replan_remaining.)"""
    m, plan = problem().model, get_plan(3)
    half = (plan.p_ub - plan.p_lb) / 2
    var = (0.09 * half) ** 2                 # sigma below replan_sigma (0.1) x half width
    if weighting == 'shrink':
        lam = half ** 2 / 3 / (half ** 2 / 3 + var)
        p_law = plan.p0 + lam * (p_est - plan.p0)
    else:
        assert p_est[0] > plan.p_ub[0]
        p_law = plan.p_ub.copy()
    got = {}

    def fake_replan(model, settings, case, old, t_go, x_go, p, sigma, **kw):
        got.update(x_go=x_go, u_now=kw['u_now'], p=p)
        raise flight.SolveError('stop here', 'Stopped', 0)

    monkeypatch.setattr(flight, 'replan_remaining', fake_replan)
    settings = LoopSettings(replan=True)
    ctl = TrackingController(m, mode='predicted', lead=T / 2, estimate_weighting=weighting)
    ctl.set_reference(plan, 0.0)
    loop = SimpleNamespace(settings=settings, plan=plan, model=m, law='predicted',
                           ekf=object(), ctl=ctl, T=T, estimate=(2.0, p_est, var))
    hook = flight._Replan(object())
    hook.segments.append((0.0, plan))
    hook.before_tick(loop, 2.0, plan.state(2.0))
    t_go = 2.0 + settings.replan_latency
    assert np.array_equal(got['p'], p_est)
    u_law = command(plan, 'predicted', t_go, p_est=p_law)
    assert np.abs(u_law - command(plan, 'predicted', t_go, p_est=p_est)).max() > 1e-4
    assert np.allclose(got['u_now'], u_law, rtol=0, atol=1e-12)
    assert np.abs(got['x_go'] - _flown(m, plan, 2.0, t_go, T / 2, p_est, var,
                                       weighting)).max() < 2e-5
