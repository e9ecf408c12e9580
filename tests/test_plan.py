"""Plan object: interpolation consistent with the transcription, save/load, bad files."""

import dataclasses
import json
import zipfile

import numpy as np
import pytest

from robust_traj_ros.core.ocp.plan import Plan, PlanFileError
from robust_traj_ros.core.ocp.robust_ocp import HermiteSimpson, RobustOCP
from robust_traj_ros.core.problem import load_problem


def test_interpolation_reproduces_nodes_and_derivatives(plans):
    plan = plans[3]
    np.testing.assert_allclose(plan.state(plan.t), plan.x, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(plan.control(plan.t), plan.u, atol=1e-12)
    # at t = tf the last interval's polynomial is used: exact up to IPOPT's defect tolerance
    np.testing.assert_allclose(plan.sensitivity(plan.t), plan.S, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(plan.gain(plan.t), plan.K, atol=1e-12)
    # the trapezoidal interpolant's slope at the nodes is the collocated f (finite difference)
    eps = 1e-6
    tk = plan.t[10:90]
    slope = (plan.state(tk + eps) - plan.state(tk - eps)) / (2 * eps)
    np.testing.assert_allclose(slope, plan.xdot[10:90], rtol=1e-4, atol=1e-5)
    # and it is continuous across the nodes
    left, right = plan.state(plan.t[1:-1] - 1e-9), plan.state(plan.t[1:-1] + 1e-9)
    assert np.abs(left - right).max() < 1e-6


def test_hermite_simpson_interpolant_hits_the_midpoints(problem, plans):
    hs = RobustOCP(problem.model, problem.ocp.with_(nodes=50), 1,
                   transcription=HermiteSimpson()).solve(plans[0])
    tm = 0.5 * (hs.t[:-1] + hs.t[1:])
    np.testing.assert_allclose(hs.state(tm), hs.x_mid, atol=1e-8)
    np.testing.assert_allclose(hs.sensitivity(tm), hs.S_mid, atol=1e-6)
    np.testing.assert_allclose(hs.state(hs.t), hs.x, atol=1e-10)


def test_save_load_round_trip(tmp_path, plans, problem):
    for case, plan in plans.items():
        plan.config = problem.raw
        path = plan.save(tmp_path / f'case{case}.npz')
        back = Plan.load(path)
        assert back.case == case and back.method == plan.method
        assert back.config['name'] == 'uav_climb'
        assert back.versions['robust_traj_ros'] == plan.versions['robust_traj_ros']
        t = np.linspace(0, plan.tf, 333)
        np.testing.assert_array_equal(back.state(t), plan.state(t))
        np.testing.assert_array_equal(back.sensitivity(t), plan.sensitivity(t))
        assert back.cost == plan.cost and back.stats == plan.stats


def test_bad_plan_files(tmp_path, plans):
    junk = tmp_path / 'junk.npz'
    junk.write_bytes(b'not a zip file at all')
    with pytest.raises(PlanFileError, match='not a readable plan file'):
        Plan.load(junk)
    path = plans[0].save(tmp_path / 'p.npz')
    # another format version
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    meta = json.loads(str(arrays['meta']))
    meta['format'] = 'robust_traj_ros/plan/99'
    arrays['meta'] = np.array(json.dumps(meta))
    np.savez(tmp_path / 'v99.npz', **arrays)
    with pytest.raises(PlanFileError, match='plan/99.*not supported'):
        Plan.load(tmp_path / 'v99.npz')
    # wrong shape
    meta['format'] = 'robust_traj_ros/plan/1'
    arrays['meta'] = np.array(json.dumps(meta))
    arrays['x'] = arrays['x'][:, :4]
    np.savez(tmp_path / 'shape.npz', **arrays)
    with pytest.raises(PlanFileError, match="'x' has shape"):
        Plan.load(tmp_path / 'shape.npz')
    # truncated file
    data = path.read_bytes()
    (tmp_path / 'trunc.npz').write_bytes(data[: len(data) // 2])
    with pytest.raises(PlanFileError):
        Plan.load(tmp_path / 'trunc.npz')
    # NaN inside
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    arrays['u'] = arrays['u'].copy()
    arrays['u'][3, 1] = np.nan
    np.savez(tmp_path / 'nan.npz', **arrays)
    with pytest.raises(PlanFileError, match="'u' contains NaN"):
        Plan.load(tmp_path / 'nan.npz')
    # no meta
    with zipfile.ZipFile(tmp_path / 'nometa.npz', 'w') as z:
        z.writestr('t.npy', b'')
    with pytest.raises(PlanFileError):
        Plan.load(tmp_path / 'nometa.npz')


@pytest.mark.parametrize('method', ['trapezoidal', 'hermite-simpson'])
def test_one_time_interpolants_equal_the_array_path_bit_for_bit(method):
    """A control tick evaluates the plan at one float time (Plan._linear1, _poly1); the
    values are exactly those of the array path, before, inside and after [0, tf]."""
    pb = load_problem()
    st = pb.flight_ocp.with_(nodes=12, method=method)
    plan = RobustOCP(pb.model, st, 3).solve(RobustOCP(pb.model, st, 0).solve())
    ts = np.concatenate([np.random.default_rng(1).uniform(-0.5, plan.tf + 0.5, 300),
                         plan.t, [0.0, plan.tf]])
    for f in (plan.state, plan.control, plan.gain, plan.update_gain):
        vec = f(ts)
        for i, t in enumerate(ts):
            assert np.array_equal(f(float(t)), vec[i]), (f.__name__, t)
            assert np.array_equal(f(np.float64(t)), vec[i]), (f.__name__, t)
        # outside [0, tf] each interpolant holds its end value (docs/api.md, Plan)
        assert np.array_equal(f(-0.5), f(0.0)) and np.array_equal(f(plan.tf + 0.5), f(plan.tf))


@pytest.fixture(scope='module')
def small_plan():
    """A case-0 plan on 10 nodes (cheap)."""
    pb = load_problem()
    return RobustOCP(pb.model, pb.flight_ocp.with_(nodes=10), 0).solve()


def test_npy_file_is_refused_as_a_plan(tmp_path, small_plan):
    """A .npy file (np.load gives one bare array, no archive) is a PlanFileError, for a
    numeric and a text array alike."""
    for name, arr in (('arr.npy', small_plan.x), ('txt.npy', np.array('meta'))):
        np.save(tmp_path / name, arr)
        with pytest.raises(PlanFileError, match=r'not a plan archive \(\.npz\)'):
            Plan.load(tmp_path / name)
    # also under a .npz name (np.load goes by the content, not the suffix)
    (tmp_path / 'arr_as.npz').write_bytes((tmp_path / 'arr.npy').read_bytes())
    with pytest.raises(PlanFileError, match='not a plan archive'):
        Plan.load(tmp_path / 'arr_as.npz')
    # the loader of fly --plan and of the planner's plan_file: a configuration error
    from robust_traj_ros.core.checks import ConfigError
    from robust_traj_ros.core.ocp.plan_file import load_plan_for
    pb = load_problem()
    with pytest.raises(ConfigError, match='plan file: .*not a plan archive'):
        load_plan_for(tmp_path / 'arr.npy', pb.model, pb.raw)


def _rewrite(src, dst, **arrays):
    with np.load(src) as d:
        out = {k: d[k] for k in d.files}
    out.update(arrays)
    np.savez(dst, **out)
    return dst


def test_time_grid_must_be_one_dimensional_and_start_at_zero(tmp_path, small_plan):
    path = small_plan.save(tmp_path / 'p.npz')
    t = small_plan.t
    with pytest.raises(PlanFileError, match=r"'t' must start at 0.*t\[0\] = 5\.0"):
        Plan.load(_rewrite(path, tmp_path / 'shift.npz', t=t + 5.0))
    with pytest.raises(PlanFileError, match="'t' must start at 0"):
        Plan.load(_rewrite(path, tmp_path / 'neg.npz', t=t - t[-1] - 1.0))
    with pytest.raises(PlanFileError, match=r"'t' has shape \(11, 1\), expected a 1-D"):
        Plan.load(_rewrite(path, tmp_path / 't2d.npz', t=t[:, None]))
    # rounding at the start is tolerated (relative to tf)
    back = Plan.load(_rewrite(path, tmp_path / 'eps.npz', t=t + 1e-14 * t[-1]))
    assert back.t[0] > 0
    # the check of an in-memory plan (the controller's, a message's) is the same
    with pytest.raises(PlanFileError, match="'t' must start at 0"):
        dataclasses.replace(small_plan, t=t + 0.5).check()
