"""Problem configuration files: load, validate, convert units.

Every number of the shipped problem (Table 1, Table 2, the final-time limit,
the interval P, the weights w_ij, the gain bounds (30), N) lives in a YAML file
such as ``config/uav_climb.yaml``. Angles are written in degrees (``deg``,
``deg/s``) and converted to radians here. Every field is validated; an error
names the field (as a dotted path) and the allowed range or type.
"""

from __future__ import annotations

import copy
import math
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from robust_traj_ros.core.checks import (
    ConfigError,
    _is_number,
    _mapping,
    _require,
    _unknown_keys,
    check_choice,
    check_int,
    check_number,
    load_yaml_file,
    rate_limits_problem,
)
from robust_traj_ros.core.model.model import Control, Model, ModelError, Parameter, State
from robust_traj_ros.core.model.uav import CONSTANT_NAMES, SI_UNITS, build_fixed_wing_model
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.description import RobustProblem, row_bounds_problem
from robust_traj_ros.core.ocp.expressions import (
    Expressions,
    PathConstraintText,
    constant_names,
    constant_value,
)
from robust_traj_ros.core.ocp.guess import checked_default_guess
from robust_traj_ros.core.ocp.settings import (
    MAX_WEIGHT,
    METHODS,
    STARTS,
    WEIGHT_UNITS,
    WORST_CASES,
    CertificateSettings,
    OCPSettings,
    check_weights,
)

FORMAT = "robust_traj_ros/problem/1"
_ANGLE_UNITS = {"deg": math.pi / 180.0, "deg/s": math.pi / 180.0}






#: what ``validation.estimate_error`` is a fraction of
ESTIMATE_ERROR_OF = ("nominal", "deviation")


@dataclass(frozen=True)
class ValidationSettings:
    """Spec section 6. ``estimate_error``: case 3 is also flown with its estimate off by
    this fraction of |p0| (``estimate_error_of: nominal``), or of the parameter's change
    |p - p0| (``deviation``: an estimator that misses that fraction of the change)."""

    sim_dt: float = 1e-3
    monte_carlo_samples: int = 20
    seed: int = 1
    estimate_error: float = 0.05
    estimate_error_of: str = "nominal"

    def __post_init__(self):
        check_number("validation.sim_dt", self.sim_dt, 1e-6, 1.0)
        check_int("validation.monte_carlo_samples", self.monte_carlo_samples, 0, 10**7)
        check_int("validation.seed", self.seed, 0, 2**32 - 1)
        check_number("validation.estimate_error", self.estimate_error, 0.0, 1.0)
        check_choice("validation.estimate_error_of", self.estimate_error_of,
                     ESTIMATE_ERROR_OF)


@dataclass(frozen=True)
class FlightSettings:
    """The flown system (real actuators): OCP options for the plans that fly, and the loop.

    ``ocp`` of the problem file is the article's formulation (``robust-traj compare``);
    ``flight`` adds what a sampled, saturated, rate-limited loop with the estimator in it
    needs (``robust-traj stress``, ``fly`` and the nodes).
    """

    bounded_updates: bool = True       # (14),(15) on case 2's feedback too
    gain_rate_limit: Optional[float] = 0.5
    update_delay: float = 1.5          # s: no update before the EKF has converged
    rate_hz: float = 50.0              # controller rate
    hold_compensation: bool = True     # reference taken mid-hold
    estimate_weighting: str = "none"   # none | shrink
    terminal_weights: Optional[np.ndarray] = None   # wf_ij on S_ij(tf)^2 (robust end state)
    terminal_trim: bool = False        # the plan ends on a trim (a control it can hold)
    final_time_upper: Optional[float] = None   # s: tf bound of the flown plans (None: the
    #                                            problem's final_time.upper)

    def __post_init__(self):
        if not isinstance(self.bounded_updates, bool):
            raise ConfigError(f"flight.bounded_updates: expected true or false, got "
                              f"{self.bounded_updates!r}")
        if not isinstance(self.terminal_trim, bool):
            raise ConfigError(f"flight.terminal_trim: expected true or false, got "
                              f"{self.terminal_trim!r}")
        if not isinstance(self.hold_compensation, bool):
            raise ConfigError(f"flight.hold_compensation: expected true or false, got "
                              f"{self.hold_compensation!r}")
        if self.gain_rate_limit is not None:
            check_number("flight.gain_rate_limit", self.gain_rate_limit, 1e-9, 1e9)
        check_number("flight.update_delay", self.update_delay, 0.0, 1e3)
        check_number("flight.rate_hz", self.rate_hz, 1.0, 1000.0)
        check_choice("flight.estimate_weighting", self.estimate_weighting, ("none", "shrink"))
        if self.final_time_upper is not None:
            check_number("flight.final_time_upper", self.final_time_upper, 1e-6, 1e9)
        if self.terminal_weights is not None:
            check_weights("flight.terminal_weights", self.terminal_weights)


@dataclass
class Problem:
    """A loaded problem: the model, OCP settings, validation settings, its source."""

    name: str
    model: Model
    ocp: OCPSettings
    validation: ValidationSettings
    source: Optional[str] = None
    raw: dict = field(default_factory=dict)
    flight: FlightSettings = field(default_factory=FlightSettings)

    def with_ocp(self, **changes) -> "Problem":
        return replace(self, ocp=self.ocp.with_(**changes))

    @property
    def flight_ocp(self) -> OCPSettings:
        """OCP settings of the plans that fly: ``ocp`` plus the ``flight`` options."""
        f = self.flight
        tf_upper = self.ocp.tf_upper if f.final_time_upper is None else f.final_time_upper
        return self.ocp.with_(tf_upper=tf_upper, bounded_updates=f.bounded_updates,
                              gain_rate_limit=f.gain_rate_limit, update_delay=f.update_delay,
                              terminal_weights=f.terminal_weights,
                              terminal_trim=f.terminal_trim)


def _units_of(name: str) -> Optional[tuple]:
    """The units a problem file may give variable or constant ``name``: its SI unit, and
    ``deg`` for an angle; None for a name the model does not have (refused later)."""
    si = SI_UNITS.get(name)
    return None if si is None else (si, "deg") if si == "rad" else (si,)


def _unit(path: str, spec: Mapping, name: str) -> str:
    """The ``unit`` of ``spec`` (default: the SI unit), one of :func:`_units_of`."""
    allowed = _units_of(name)
    unit = spec.get("unit", allowed[0] if allowed else "-")
    if not isinstance(unit, str):
        raise ConfigError(f"{path}.unit: expected a string, got {unit!r}")
    if allowed is not None and unit not in allowed:
        raise ConfigError(f"{path}.unit: {unit!r} is not one of {list(allowed)}")
    return unit


def _factor(path: str, spec: Mapping, name: str) -> tuple[str, float]:
    """(unit, factor to SI) of a state's or control's ``spec``."""
    unit = _unit(path, spec, name)
    return unit, _ANGLE_UNITS.get(unit, 1.0)


def _si_unit(unit: str) -> str:
    return {"deg": "rad", "deg/s": "rad/s"}.get(unit, unit)


# ------------------------------------------------------------------ parsing
def _bound(path: str, v, inf_sign: float) -> float:
    return check_number(path, v, allow_inf=True) if v is not None else inf_sign * math.inf


def _parse_states(d: Mapping) -> list[State]:
    states = []
    for name, spec in _mapping("states", d).items():
        path = f"states.{name}"
        spec = _mapping(path, spec)
        _unknown_keys(spec, {"unit", "lower", "upper", "initial", "final", "scale"}, path)
        unit, fac = _factor(path, spec, name)
        lo = _bound(f"{path}.lower", _require(spec, "lower", path), -1)
        hi = _bound(f"{path}.upper", _require(spec, "upper", path), +1)
        if lo > hi:
            raise ConfigError(f"{path}: lower {lo} > upper {hi}")
        bc = {}
        for key in ("initial", "final"):
            v = _require(spec, key, path)
            if v == "free" or v is None:
                bc[key] = None
            else:
                val = check_number(f"{path}.{key}", v, lo, hi)
                bc[key] = val * fac
        scale = check_number(f"{path}.scale", spec.get("scale", 1.0), 1e-12, 1e12)
        states.append(State(name, _si_unit(unit), lo * fac, hi * fac, bc["initial"], bc["final"],
                            scale * fac))
    return states


def _parse_controls(d: Mapping) -> list[Control]:
    controls = []
    for name, spec in _mapping("controls", d).items():
        path = f"controls.{name}"
        spec = _mapping(path, spec)
        _unknown_keys(spec, {"unit", "lower", "upper", "rate", "scale", "fixed"}, path)
        unit, fac = _factor(path, spec, name)
        lo = check_number(f"{path}.lower", _require(spec, "lower", path))
        hi = check_number(f"{path}.upper", _require(spec, "upper", path))
        if lo > hi:
            raise ConfigError(f"{path}: lower {lo} > upper {hi}")
        rate = spec.get("rate", [-math.inf, math.inf])
        if not isinstance(rate, (list, tuple)) or len(rate) != 2:
            raise ConfigError(f"{path}.rate: expected [lower, upper] per second, got {rate!r}")
        rlo = check_number(f"{path}.rate[0]", rate[0], allow_inf=True)
        rhi = check_number(f"{path}.rate[1]", rate[1], allow_inf=True)
        problem = rate_limits_problem(rlo, rhi)      # (the model's rule, in the file's unit)
        if problem is not None:
            raise ConfigError(f"{path}.rate: {problem}")
        fixed = spec.get("fixed")
        if fixed is not None:
            fixed = check_number(f"{path}.fixed", fixed, lo, hi) * fac
        scale = check_number(f"{path}.scale", spec.get("scale", 1.0), 1e-12, 1e12)
        controls.append(Control(name, _si_unit(unit), lo * fac, hi * fac, rlo * fac, rhi * fac,
                                scale * fac, fixed))
    return controls


#: the constants that must be > 0 (the others, CD0 and k, >= 0)
POSITIVE_CONSTANTS = ("m", "g", "rho", "S", "Tmax")
#: the largest value of a model constant
MAX_CONSTANT = 1e9


def constant_range(name: str) -> tuple[float, float, bool]:
    """The physical range of the model constant ``name`` as (lo, hi, lo excluded): (0, 1e9]
    for m, g, rho, S and Tmax, [0, 1e9] for CD0 and k."""
    return 0.0, MAX_CONSTANT, name in POSITIVE_CONSTANTS


def _check_constant(path: str, name: str, val) -> float:
    """A model constant's value (also an uncertain constant's bounds) within
    :func:`constant_range`: m, g, rho, S and Tmax > 0, CD0 and k >= 0, all up to 1e9."""
    lo, hi, open_low = constant_range(name)
    val = check_number(path, val, lo, hi)
    if open_low and val <= lo:
        raise ConfigError(f"{path}: must be > 0 (up to 1e9), got {val}")
    return val


def _parse_uncertain(d: Mapping) -> list[Parameter]:
    params = []
    d = _mapping("uncertain", d)
    if not d:
        raise ConfigError("uncertain: at least one uncertain parameter is required")
    for name, spec in d.items():
        path = f"uncertain.{name}"
        spec = _mapping(path, spec)
        _unknown_keys(spec, {"nominal", "lower", "upper", "unit"}, path)
        lo = check_number(f"{path}.lower", _require(spec, "lower", path))
        hi = check_number(f"{path}.upper", _require(spec, "upper", path))
        if not lo < hi:
            raise ConfigError(f"{path}: lower {lo} must be < upper {hi}")
        nom = check_number(f"{path}.nominal", _require(spec, "nominal", path), lo, hi)
        params.append(Parameter(name, nom, lo, hi, _unit(path, spec, name)))
    return params


def _parse_weights(d, model_states, params, where="ocp.sensitivity_weights") -> np.ndarray:
    w = np.zeros((len(model_states), len(params)))
    if d is None:
        return w
    d = _mapping(where, d)
    snames = [s.name for s in model_states]
    pnames = [q.name for q in params]
    for sname, row in d.items():
        if sname not in snames:
            raise ConfigError(f"{where}.{sname}: unknown state; allowed {snames}")
        for pname, val in _mapping(f"{where}.{sname}", row).items():
            if pname not in pnames:
                raise ConfigError(f"{where}.{sname}.{pname}: unknown uncertain "
                                  f"parameter; allowed {pnames}")
            w[snames.index(sname), pnames.index(pname)] = check_number(
                f"{where}.{sname}.{pname}", val, 0.0, MAX_WEIGHT)
    return w


def _parse_expressions(o: Mapping, model: Model) -> Optional[Expressions]:
    """The cost and constraint expressions of the ``ocp`` section (mayer, lagrange,
    path_constraints, boundary_conditions; :mod:`~.ocp.expressions`), or None."""
    keys = ("mayer", "lagrange", "path_constraints", "boundary_conditions")
    if not any(k in o for k in keys):
        return None
    for k in ("mayer", "lagrange"):
        if k in o and not isinstance(o[k], str):
            raise ConfigError(f"ocp.{k}: expected an expression (a string), got {o[k]!r}")
    consts = constant_names(model)
    rows = []
    for name, spec in _mapping("ocp.path_constraints", o.get("path_constraints", {})).items():
        path = f"ocp.path_constraints.{name}"
        spec = _mapping(path, spec)
        _unknown_keys(spec, {"expr", "lower", "upper"}, path)
        expr = _require(spec, "expr", path)
        if "lower" not in spec and "upper" not in spec:
            raise ConfigError(f"{path}: needs a lower or an upper bound (or both)")
        lo = constant_value(f"{path}.lower", spec.get("lower", -math.inf), consts)
        hi = constant_value(f"{path}.upper", spec.get("upper", math.inf), consts)
        problem = row_bounds_problem(lo, hi)       # (PathConstraints' rule)
        if problem is not None:
            raise ConfigError(f"{path}: {problem}")
        rows.append(PathConstraintText(str(name), expr, lo, hi))
    bcs = tuple((str(k), v) for k, v in _mapping(
        "ocp.boundary_conditions", o.get("boundary_conditions", {})).items())
    ex = Expressions(mayer=o.get("mayer"), lagrange=o.get("lagrange"),
                     path_constraints=tuple(rows), boundary_conditions=bcs)
    ex.functions(model)           # parse now: every error names its field
    return ex


def _parse_feedback_states(v, states) -> Optional[tuple]:
    if v is None:
        return None
    names = [s.name for s in states]
    if not isinstance(v, (list, tuple)):
        raise ConfigError(f"ocp.feedback_states: expected a list of state names from "
                          f"{names}, got {v!r}")
    for s in v:
        if s not in names:
            raise ConfigError(f"ocp.feedback_states: unknown state {s!r}; allowed {names}")
    return tuple(v)
def _parse_by_case(path: str, d, choices, many: bool = False) -> dict:
    """A mapping case (0-3) -> one of ``choices`` (``many``: a list of them). A case may
    be written as a string of digits (a problem that went through JSON)."""
    out = {}
    for case, val in _mapping(path, d).items():
        if isinstance(case, str) and case.isdigit():
            case = int(case)
        c = check_int(f"{path} (case)", case, 0, 3)
        if many:
            if not isinstance(val, (list, tuple)) or not val:
                raise ConfigError(f"{path}.{c}: expected a non-empty list from "
                                  f"{list(choices)}, got {val!r}")
            out[c] = tuple(check_choice(f"{path}.{c}", v, choices) for v in val)
        else:
            out[c] = check_choice(f"{path}.{c}", val, choices)
    return out


def _parse_certificate(d) -> CertificateSettings:
    """The ``certificate`` section (core/ocp/certificate.py): tolerance, floor, substeps."""
    d = _mapping("certificate", d)
    _unknown_keys(d, {"tolerance", "floor", "substeps"}, "certificate")
    return CertificateSettings(**d)       # (its own checks name certificate.<key>)


def problem_from_dict(raw: Mapping, source: Optional[str] = None) -> Problem:
    """Validate a configuration mapping and build the :class:`Problem`."""
    raw = _mapping("<root>", raw)
    _unknown_keys(raw, {"format", "name", "model", "constants", "uncertain", "states", "controls",
                        "final_time", "ocp", "solver", "validation", "flight", "certificate"},
                  "<root>")
    fmt = raw.get("format", FORMAT)
    if fmt != FORMAT:
        raise ConfigError(f"format: {fmt!r} is not supported (expected {FORMAT!r})")
    name = raw.get("name", "problem")
    if not isinstance(name, str):
        raise ConfigError(f"name: expected a string, got {name!r}")
    model_kind = check_choice("model", _require(raw, "model", ""), ("fixed_wing_point_mass",))

    constants = {}
    for cname, val in _mapping("constants", _require(raw, "constants", "")).items():
        if cname not in CONSTANT_NAMES:
            raise ConfigError(f"constants.{cname}: unknown constant; allowed "
                              f"{list(CONSTANT_NAMES)}")
        constants[cname] = _check_constant(f"constants.{cname}", cname, val)
    params = _parse_uncertain(_require(raw, "uncertain", ""))
    for q in params:           # an uncertain constant keeps the constant's physical range
        if q.name in CONSTANT_NAMES:
            for key in ("lower", "upper"):
                _check_constant(f"uncertain.{q.name}.{key}", q.name, getattr(q, key))
    states = _parse_states(_require(raw, "states", ""))
    controls = _parse_controls(_require(raw, "controls", ""))
    try:
        if model_kind == "fixed_wing_point_mass":
            model = build_fixed_wing_model(constants, params, states, controls, name=name)
    except ModelError as e:
        raise ConfigError(str(e)) from e

    ft = _mapping("final_time", _require(raw, "final_time", ""))
    _unknown_keys(ft, {"lower", "upper", "guess"}, "final_time")
    tf_lo = check_number("final_time.lower", _require(ft, "lower", "final_time"), 1e-6, 1e9)
    tf_hi = check_number("final_time.upper", _require(ft, "upper", "final_time"), tf_lo, 1e9)
    tf_guess = ft.get("guess")
    if tf_guess is not None:
        tf_guess = check_number("final_time.guess", tf_guess, tf_lo, tf_hi)

    o = _mapping("ocp", raw.get("ocp", {}))
    _unknown_keys(o, {"nodes", "method", "sensitivity_weights", "gain_bounds", "worst_case",
                      "bounded_updates", "gain_rate_limit", "update_delay", "gain_hold",
                      "gain_regularization", "mayer", "lagrange", "path_constraints",
                      "boundary_conditions", "feedback_states", "weight_units", "starts",
                      "method_by_case"}, "ocp")
    gb = _mapping("ocp.gain_bounds", o.get("gain_bounds", {"lower": -0.5, "upper": 0.5}))
    _unknown_keys(gb, {"lower", "upper"}, "ocp.gain_bounds")
    g_lo = check_number("ocp.gain_bounds.lower", _require(gb, "lower", "ocp.gain_bounds"), -1e6, 0)
    g_hi = check_number("ocp.gain_bounds.upper", _require(gb, "upper", "ocp.gain_bounds"), 0, 1e6)
    solver = raw.get("solver", {})     # (OCPSettings checks it, with IPOPT's own names,
    if isinstance(solver, Mapping):    # types and ranges: check_solver_options)
        solver = dict(solver)
    nodes = check_int("ocp.nodes", o.get("nodes", 100), 2, 100000)
    ocp = OCPSettings(
        nodes=nodes,
        method=check_choice("ocp.method", o.get("method", "trapezoidal"), METHODS),
        weights=_parse_weights(o.get("sensitivity_weights"), states, params),
        gain_lower=g_lo, gain_upper=g_hi,
        worst_case=(None if o.get("worst_case") is None else
                    check_choice("ocp.worst_case", o["worst_case"], WORST_CASES)),
        starts=_parse_by_case("ocp.starts", o.get("starts", {}), STARTS, many=True),
        method_by_case=_parse_by_case("ocp.method_by_case", o.get("method_by_case", {}),
                                      METHODS),
        certificate=_parse_certificate(raw.get("certificate", {})),
        tf_lower=tf_lo, tf_upper=tf_hi, tf_guess=tf_guess, solver=solver,
        bounded_updates=o.get("bounded_updates", False),
        update_delay=check_number("ocp.update_delay", o.get("update_delay", 0.0), 0.0, tf_hi),
        gain_hold=check_int("ocp.gain_hold", o.get("gain_hold", 1), 1, nodes),
        gain_regularization=check_number("ocp.gain_regularization",
                                         o.get("gain_regularization", 0.0), 0.0, 1e3),
        gain_rate_limit=(None if o.get("gain_rate_limit") is None else check_number(
            "ocp.gain_rate_limit", o["gain_rate_limit"], 1e-9, 1e9)),
        feedback_states=_parse_feedback_states(o.get("feedback_states"), states),
        weight_units=check_choice("ocp.weight_units", o.get("weight_units", "sensitivity"),
                                  WEIGHT_UNITS),
        expressions=_parse_expressions(o, model))

    v = _mapping("validation", raw.get("validation", {}))
    _unknown_keys(v, {"sim_dt", "monte_carlo_samples", "seed", "estimate_error",
                      "estimate_error_of"}, "validation")
    val = ValidationSettings(
        sim_dt=check_number("validation.sim_dt", v.get("sim_dt", 1e-3), 1e-6, 1.0),
        monte_carlo_samples=check_int("validation.monte_carlo_samples",
                                      v.get("monte_carlo_samples", 20), 0, 10**7),
        seed=check_int("validation.seed", v.get("seed", 1), 0, 2**32 - 1),
        estimate_error=check_number("validation.estimate_error", v.get("estimate_error", 0.05),
                                    0.0, 1.0),
        estimate_error_of=check_choice("validation.estimate_error_of",
                                       v.get("estimate_error_of", "nominal"),
                                       ESTIMATE_ERROR_OF))
    fl = _mapping("flight", raw.get("flight", {}))
    allowed = {"bounded_updates", "gain_rate_limit", "update_delay", "rate_hz",
               "hold_compensation", "estimate_weighting", "terminal_weights", "terminal_trim",
               "final_time_upper"}
    _unknown_keys(fl, allowed, "flight")
    values = {k: (float(v) if _is_number(v) and k in ("gain_rate_limit", "update_delay",
                                                      "rate_hz", "final_time_upper") else v)
              for k, v in fl.items() if k != "terminal_weights"}
    if "terminal_weights" in fl:
        values["terminal_weights"] = _parse_weights(fl["terminal_weights"], states, params,
                                                    "flight.terminal_weights")
    flight = FlightSettings(**values)
    if flight.final_time_upper is not None:
        floor = max(tf_lo, tf_guess if tf_guess is not None else tf_lo)
        check_number("flight.final_time_upper", flight.final_time_upper, floor, 1e9)
    problem = Problem(name, model, ocp, val, source, copy.deepcopy(dict(raw)), flight)
    RobustProblem(model, problem.flight_ocp, Case.PREDICTED)   # the model-dependent checks
    # the dynamics and the terms where a solve starts (RobustOCP checks the same there)
    checked_default_guess(RobustProblem(model, ocp, Case.NOMINAL))
    return problem




def load_problem(path: os.PathLike | str | None = None) -> Problem:
    """Load and validate a problem file (None or '': the shipped ``uav_climb.yaml``, as the
    nodes' ``config_file`` and the launch files' ``config`` argument say). A bare file name
    that is no file here is a shipped config's (``uav_climb_np3.yaml``: the package's
    ``config/``, as ``ros2 run ... -p config_file:=`` users expect of a package file)."""
    if path in (None, ""):
        return load_yaml_file(find_config("uav_climb.yaml"), problem_from_dict)
    path = Path(path)
    if not path.exists() and path.name == str(path) and path.name not in ("", ".", ".."):
        shipped = [d / path.name for d in config_dirs() if (d / path.name).is_file()]
        if not shipped:
            names = sorted({f.name for d in config_dirs() if d.is_dir()
                            for f in d.glob("*.yaml")})
            raise ConfigError(f"cannot read config file {path}: no such file here, and no "
                              f"shipped config of that name (shipped: {', '.join(names)})")
        path = shipped[0]
    return load_yaml_file(path, problem_from_dict)


def config_dirs() -> list[Path]:
    """Where shipped config files are looked up, in order."""
    dirs = []
    here = Path(__file__).resolve().parents[2] / "config"          # source checkout
    dirs.append(here)
    try:  # an ament install (colcon, apt)
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415
        dirs.append(Path(get_package_share_directory("robust_traj_ros")) / "config")
    except Exception:  # noqa: BLE001 - ament index absent or package not indexed
        pass
    dirs.append(Path(sys.prefix) / "share" / "robust_traj_ros" / "config")  # pip install
    return dirs


def find_config(name: str) -> Path:
    """Resolve a shipped config file name (or return ``name`` if it is a path)."""
    p = Path(name)
    if p.exists():
        return p
    for d in config_dirs():
        if (d / name).exists():
            return d / name
    raise ConfigError(f"config file {name!r} not found in {[str(d) for d in config_dirs()]}")
