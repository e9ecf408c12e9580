"""Compiled CasADi functions (core/codegen.py): the virtual machine's numbers bit for
bit, built once and loaded after, and a fallback that says why."""

from __future__ import annotations

import re
import subprocess
from collections import OrderedDict

import casadi as ca
import numpy as np
import pytest

from robust_traj_ros.core import codegen
from robust_traj_ros.core.model import model as model_module
from robust_traj_ros.core.ocp import certificate


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """An empty cache directory, nothing loaded, compilation on."""
    monkeypatch.setenv("ROBUST_TRAJ_CODEGEN_DIR", str(tmp_path / "cg"))
    monkeypatch.delenv("ROBUST_TRAJ_CODEGEN", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(codegen, "_loaded", {})
    monkeypatch.setattr(codegen, "_warned", set())
    return tmp_path / "cg"


def _step(model):
    """The certificate's RK4 step of the predicted law (trig, Jacobians, corners)."""
    return certificate._make_step_function(model, "predicted", 2)


def _inputs(fn, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1.0, 1.0, fn.size_in(i)) for i in range(fn.n_in())]


def test_compiled_gives_the_virtual_machines_numbers_bit_for_bit(fresh, problem):
    vm = _step(problem.model)
    ext = codegen.compiled(vm)
    assert ext.class_name() == "External"
    assert list(fresh.glob("certificate_rk4_*.so"))
    for seed in range(5):
        args = _inputs(vm, seed)
        a, b = np.array(vm(*args)), np.array(ext(*args))
        assert np.array_equal(a, b), np.abs(a - b).max()
    # mapped over many steps, as the certificate uses it
    acc_vm, acc_ext = vm.mapaccum("a", 50), ext.mapaccum("a", 50)
    z0, refs, dt, p0, d = _inputs(vm, 9)
    refs = np.tile(refs, (1, 50))
    dt = np.full((1, 50), 0.01)
    assert np.array_equal(np.array(acc_vm(z0, refs, dt, p0, d)),
                          np.array(acc_ext(z0, refs, dt, p0, d)))


def test_a_compiled_library_is_loaded_not_rebuilt(fresh, problem, monkeypatch):
    codegen.compiled(_step(problem.model))
    built = sorted(fresh.glob("*.so"))
    monkeypatch.setattr(codegen, "_loaded", {})           # another process, same machine

    def no_compiler(*a, **k):
        raise AssertionError("the compiler ran again")
    monkeypatch.setattr(subprocess, "run", no_compiler)
    ext = codegen.compiled(_step(problem.model))
    assert ext.class_name() == "External"
    assert sorted(fresh.glob("*.so")) == built
    assert not [p for p in fresh.iterdir() if p.name.startswith(".")]  # no temporary left


def test_the_cache_keeps_the_most_recently_used_libraries(fresh, problem, monkeypatch):
    """A build removes the least recently used libraries beyond MAX_LIBRARIES; a load
    marks its library used, so it is kept."""
    import os
    monkeypatch.setattr(codegen, "MAX_LIBRARIES", 3)
    fresh.mkdir(parents=True)
    for i in range(5):                                   # older and older
        old = fresh / f"old_{i:020x}.so"
        old.write_bytes(b"")
        os.utime(old, (1e9 - i, 1e9 - i))
    foreign = fresh / "libother.so"                      # not a name compiled() gives
    foreign.write_bytes(b"")
    os.utime(foreign, (1.0, 1.0))
    codegen.compiled(_step(problem.model))
    assert sorted(p.name for p in fresh.glob("old_*.so")) == [f"old_{0:020x}.so",
                                                              f"old_{1:020x}.so"]
    assert foreign.exists()
    (lib,) = fresh.glob("certificate_rk4_*.so")
    os.utime(lib, (1.0, 1.0))                            # as if long unused
    monkeypatch.setattr(codegen, "_loaded", {})          # another process: loads it
    codegen.compiled(_step(problem.model))
    assert lib.stat().st_mtime > 1e9                     # marked used
    assert len([p for p in fresh.glob("*.so") if p != foreign]) == 3


def test_a_library_that_does_not_load_is_built_again(fresh, problem, monkeypatch):
    """(Its load is made to fail once: a damaged file cannot be written over a library
    this process has mapped, and dlopen would hand back the mapped one by its path.)"""
    vm = _step(problem.model)
    codegen.compiled(vm)
    (library,) = fresh.glob("*.so")
    before = library.stat().st_ino
    real, calls = codegen.ca.external, []

    def fails_once(name, path):
        calls.append(path)
        if len(calls) == 1:
            raise RuntimeError("invalid ELF header")
        return real(name, path)
    monkeypatch.setattr(codegen.ca, "external", fails_once)
    monkeypatch.setattr(codegen, "_loaded", {})
    ext = codegen.compiled(vm)
    assert ext.class_name() == "External" and len(calls) == 2
    assert library.stat().st_ino != before                 # built again, renamed into place
    args = _inputs(vm, 3)
    assert np.array_equal(np.array(vm(*args)), np.array(ext(*args)))


def test_a_library_that_never_loads_falls_back(fresh, problem, monkeypatch):
    def refuse(name, path):
        raise RuntimeError("cannot load")
    monkeypatch.setattr(codegen.ca, "external", refuse)
    vm = _step(problem.model)
    with pytest.warns(RuntimeWarning, match="cannot load .*certificate_rk4_"):
        assert codegen.compiled(vm) is vm


def test_off_returns_the_function_itself(fresh, problem, monkeypatch):
    monkeypatch.setenv("ROBUST_TRAJ_CODEGEN", "0")
    vm = _step(problem.model)
    assert codegen.compiled(vm) is vm
    assert not fresh.exists()


@pytest.mark.parametrize("cc, why", [("/nonexistent/cc", "no C compiler"),
                                     ("false", "failed (exit 1)")])
def test_without_a_working_compiler_it_falls_back_and_says_why(fresh, problem,
                                                                monkeypatch, cc, why):
    monkeypatch.setenv("CC", cc)
    x = ca.SX.sym("x", 2)
    fn = ca.Function("fallback_probe", [x], [ca.sin(x) * x])
    with pytest.warns(RuntimeWarning, match="fallback_probe runs in CasADi's virtual "
                                           "machine.*" + re.escape(why)):
        assert codegen.compiled(fn) is fn
    assert not list(fresh.glob("*.so"))


def test_an_unwritable_cache_directory_falls_back(tmp_path, problem, monkeypatch, fresh):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("ROBUST_TRAJ_CODEGEN_DIR", str(blocker / "cg"))
    vm = _step(problem.model)
    with pytest.warns(RuntimeWarning, match="cannot write the cache directory"):
        assert codegen.compiled(vm) is vm


def test_the_certificate_is_the_same_compiled_or_not(fresh, problem, monkeypatch):
    """End to end: the certificate of a case-3 plan from the compiled integrator is the
    one of the virtual machine, every number of it."""
    from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
    plan = RobustOCP(problem.model, problem.ocp.with_(nodes=20), 3).solve()
    made = {}
    for on in ("1", "0"):
        monkeypatch.setenv("ROBUST_TRAJ_CODEGEN", on)
        monkeypatch.setattr(model_module, "_FUNCTIONS", OrderedDict())   # made anew
        made[on] = certificate.certify(plan, problem.model)
    assert made["1"] == made["0"]
    assert made["1"]["law"] == "predicted"


@pytest.mark.parametrize('actuators', [dict(), dict(rate_limit=True, hold_period=0.02)],
                         ids=['continuous', 'rate-limited, held'])
def test_the_validation_simulation_is_the_same_compiled_or_not(fresh, problem, monkeypatch,
                                                              actuators):
    """The closed-loop RK4 of the validation (core/sim/simulate.py), compiled and in the
    virtual machine: the same trajectories, commands and saturation times, every bit."""
    from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
    from robust_traj_ros.core.sim.simulate import Actuators, simulate
    plan = RobustOCP(problem.model, problem.ocp.with_(nodes=20), 3).solve()
    P = np.array([[0.0105], [0.0195]])
    runs = {}
    for on in ("1", "0"):
        monkeypatch.setenv("ROBUST_TRAJ_CODEGEN", on)
        monkeypatch.setattr(model_module, "_FUNCTIONS", OrderedDict())   # made anew
        r = simulate(plan, problem.model, P, p_est=P * 1.05, actuators=Actuators(**actuators))
        runs[on] = (r.x, r.u, r.u_cmd, r.saturation_time)
    assert any(f.name.startswith("closed_loop_rk4_") for f in fresh.iterdir())
    for a, b in zip(runs["1"], runs["0"]):
        assert np.array_equal(a, b)
