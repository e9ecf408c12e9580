"""A plan file of ``robust-traj solve --out`` checked against the problem it is to fly.

:func:`load_plan_for` reads a plan (:meth:`Plan.load`: format, array shapes, finite
values) and refuses, with a :class:`~robust_traj_ros.core.checks.ConfigError` naming
what differs, one that does not belong to the problem: another package version, other
state, control or parameter names, another nominal parameter or interval P, another
model (the constants, states, controls and uncertain parameters of the problem file it
was solved from; the error names the first entry that differs, ``constants.m``), another
initial state, a final state off its targets, states and controls outside their bounds
and rate limits, or node derivatives ``xdot`` that are not the problem's dynamics f(x, u,
p0) (a plan of another model, also one saved by :meth:`Plan.save` without a problem
file). ``robust-traj fly --plan`` and the planner node's ``plan_file`` parameter fly such
a plan without solving.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.plan import Plan, PlanFileError
from robust_traj_ros.version import __version__

#: the sections of the problem file that define the model and its boundary conditions
MODEL_SECTIONS = ("model", "constants", "uncertain", "states", "controls")
#: relative tolerance of the checks on boundary values, bounds and rate limits
TOL = 1e-6


def load_plan_for(path: str | Path, model: Model,
                  config: Optional[Mapping] = None) -> Plan:
    """The plan in ``path`` if it fits the problem's ``model`` and problem file ``config``
    (``Problem.model``, ``Problem.raw``; module docstring); ConfigError if not."""
    try:
        plan = Plan.load(path)
    except PlanFileError as e:
        raise ConfigError(f"plan file: {e}") from e
    try:
        check_plan_for(plan, model, config)
    except ConfigError as e:
        raise ConfigError(f"plan file {path}: {e}") from e
    return plan


def check_plan_for(plan: Plan, model: Model, config: Optional[Mapping] = None) -> None:
    """Raise ConfigError if ``plan`` does not belong to the problem of ``model`` and
    ``config`` (module docstring)."""
    solved_by = plan.versions.get("robust_traj_ros")
    if solved_by != __version__:
        raise ConfigError(f"solved by robust_traj_ros {solved_by}, this is {__version__}: "
                          "solve it again (robust-traj solve --out)")
    m = model
    for what, got, want in (("state", plan.state_names, m.state_names),
                            ("control", plan.control_names, m.control_names),
                            ("parameter", plan.parameter_names, m.parameter_names)):
        if list(got) != list(want):
            raise ConfigError(f"{what} names {list(got)} are not the problem's {list(want)}")
    for key, want in (("p0", m.p0), ("p_lb", m.p_lb), ("p_ub", m.p_ub)):
        got = getattr(plan, key)
        if not np.allclose(got, want, rtol=1e-12, atol=0.0):
            raise ConfigError(f"{key} = {got.tolist()} is not the problem's {want.tolist()}")
    raw = config or {}
    for section in MODEL_SECTIONS:
        if plan.config and section in raw and plan.config.get(section) != raw.get(section):
            where, got, want = _difference(section, plan.config.get(section), raw[section])
            raise ConfigError(f"solved for another '{section}' section than the problem "
                              f"file's: {where} is {got!r:.60} in the plan, {want!r:.60} in "
                              "the problem file")
    _check_states(plan, m)
    _check_controls(plan, m)
    _check_dynamics(plan, m)


def _difference(where: str, got, want) -> tuple[str, object, object]:
    """The first entry (dotted path) where two parts of a problem file differ, with both
    values (``None``: absent)."""
    if isinstance(got, dict) and isinstance(want, dict):
        for key in [*want, *(k for k in got if k not in want)]:
            if got.get(key) != want.get(key):
                return _difference(f"{where}.{key}", got.get(key), want.get(key))
    if isinstance(got, list) and isinstance(want, list) and len(got) == len(want):
        for i, (a, b) in enumerate(zip(got, want)):
            if a != b:
                return _difference(f"{where}[{i}]", a, b)
    return where, got, want


def _close(a, b, scale) -> bool:
    return abs(a - b) <= TOL * max(1.0, abs(scale))


def _check_states(plan: Plan, m: Model) -> None:
    for i, s in enumerate(m.states):
        if s.initial is not None and not _close(plan.x[0, i], s.initial, s.scale):
            raise ConfigError(f"initial {s.name} = {plan.x[0, i]:.6g} {s.unit}, the problem "
                              f"starts at {s.initial:.6g}")
        if s.final is not None and not _close(plan.x[-1, i], s.final, s.scale):
            raise ConfigError(f"final {s.name} = {plan.x[-1, i]:.6g} {s.unit}, the problem's "
                              f"target is {s.final:.6g}")
        tol = TOL * max(1.0, s.scale)
        if np.any(plan.x[:, i] < s.lower - tol) or np.any(plan.x[:, i] > s.upper + tol):
            raise ConfigError(f"{s.name} leaves its bounds [{s.lower:.6g}, {s.upper:.6g}] "
                              f"{s.unit}")


def _check_controls(plan: Plan, m: Model) -> None:
    rate = np.diff(plan.u, axis=0) / np.diff(plan.t)[:, None]
    for j, c in enumerate(m.controls):
        tol = TOL * max(1.0, c.scale)
        if np.any(plan.u[:, j] < c.lower - tol) or np.any(plan.u[:, j] > c.upper + tol):
            raise ConfigError(f"{c.name} leaves its bounds [{c.lower:.6g}, {c.upper:.6g}] "
                              f"{c.unit}")
        if np.any(rate[:, j] < c.rate_lower - tol) or np.any(rate[:, j] > c.rate_upper + tol):
            raise ConfigError(f"{c.name} exceeds its rate limits [{c.rate_lower:.6g}, "
                              f"{c.rate_upper:.6g}] {c.unit}/s")


def _check_dynamics(plan: Plan, m: Model) -> None:
    """The plan's xdot is f(x, u, p0) of the model that solved it, node by node: another
    model's plan (other constants or dynamics, with the same names and bounds) is refused
    even when the plan carries no problem file to compare."""
    f = m.derivatives_along(plan.x, plan.u, m.p0)[0]
    for i, s in enumerate(m.states):
        err = np.abs(plan.xdot[:, i] - f[:, i])
        k = int(np.argmax(err))
        if err[k] > TOL * max(1.0, float(np.max(np.abs(f[:, i])))):
            raise ConfigError(f"xdot: d{s.name}/dt = {plan.xdot[k, i]:.6g} {s.unit}/s at node "
                              f"{k} (t = {plan.t[k]:.6g} s), the problem's dynamics f(x, u, "
                              f"p0) give {f[k, i]:.6g} there: solved for another model")
