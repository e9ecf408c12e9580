"""robust_traj_ros: robust trajectory planning and tracking for a fixed-wing UAV (ROS 2).

The planner optimizes a trajectory *and* time-varying feedback gains K(t) together, by
adding the state sensitivities S = dx/dp to the uncertain parameters p (here the drag
coefficient CD0) to the optimal control problem and penalizing them (docs/method.md).
In flight the loop closes like this::

        problem file ──> planner ── reference (x_nom, u_nom, S, K) ──┐
                                                                     v
     ┌──> drag estimator ── estimate p̂ ──────────────────────> controller
     │     (energy EKF)                                     u = u_nom + K S (p̂ - p0)  (13)
     │                                                      u = u_nom + K (x - x_nom) (8)
     │                                                                │ controls
     └───────── state x <──── vehicle (simulated, JSBSim or MAVLink) <┘

The folders mirror it, library below, applications above (imports only point down):

* :mod:`robust_traj_ros.core` -- the method, free of ROS: ``model`` (the symbolic
  model), ``ocp`` (the robust OCP, its transcriptions and the plan), ``control`` (the
  control laws and the tracking controller), ``estimation`` (the drag EKF), ``sim``
  (the vehicle and the independent simulation), ``evaluation`` (the flown loop,
  validation, metrics) and ``problem`` (problem files);
* :mod:`robust_traj_ros.mavlink` -- MAVLink mapping, link, offboard handshake and the
  simulated vehicle behind a MAVLink endpoint; :mod:`robust_traj_ros.campaign` --
  Monte Carlo and sweep campaigns;
* :mod:`robust_traj_ros.ros` -- topics, QoS, message conversions, recording, lockstep;
* :mod:`robust_traj_ros.nodes` -- the ROS 2 nodes, thin shells over the core;
* :mod:`robust_traj_ros.apps` -- the ``robust-traj`` command line and its jobs.

The public API, importable from the package root whatever the layout below it::

    from robust_traj_ros import Model, State, Control, Parameter, OCPSettings, RobustOCP, \\
        Case, Plan

with :class:`PathConstraints` (``RobustOCP(..., path_constraints=...)``), the
transcriptions :class:`Trapezoidal` and :class:`HermiteSimpson`, :func:`simulate` (the
independent simulation of a plan's control law), :func:`load_problem`, and the errors
:class:`ConfigError` (invalid input; the message names the field), :class:`ModelError`
(an invalid model), :class:`PlanFileError` (a plan file that cannot be read or a plan
whose fields disagree) and :class:`SolveError` (IPOPT failed). docs/api.md documents
them. The names are resolved on first use, so that importing a light submodule does not
load CasADi.
"""

from robust_traj_ros.version import __version__

_PUBLIC = {
    "Model": "robust_traj_ros.core.model.model",
    "State": "robust_traj_ros.core.model.model",
    "Control": "robust_traj_ros.core.model.model",
    "Parameter": "robust_traj_ros.core.model.model",
    "OCPSettings": "robust_traj_ros.core.ocp.settings",
    "RobustOCP": "robust_traj_ros.core.ocp.robust_ocp",
    "Case": "robust_traj_ros.core.ocp.case",
    "SolveError": "robust_traj_ros.core.ocp.solve",
    "Plan": "robust_traj_ros.core.ocp.plan",
    "load_problem": "robust_traj_ros.core.problem",
    "PathConstraints": "robust_traj_ros.core.ocp.description",
    "Trapezoidal": "robust_traj_ros.core.ocp.transcription",
    "HermiteSimpson": "robust_traj_ros.core.ocp.transcription",
    "simulate": "robust_traj_ros.core.sim.simulate",
    "ConfigError": "robust_traj_ros.core.checks",
    "ModelError": "robust_traj_ros.core.model.model",
    "PlanFileError": "robust_traj_ros.core.ocp.plan",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name):
    if name in _PUBLIC:
        import importlib  # noqa: PLC0415 (the public API is resolved lazily, PEP 562)

        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'robust_traj_ros' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_PUBLIC})
