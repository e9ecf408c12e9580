"""Campaign specification: parse, validate, expand (sweep points, draws, batches).

A campaign spec (YAML, ``format: robust_traj_ros/campaign/1``) says which problem
file is planned, which cases are flown, what is dispersed in the *true* vehicle
(:class:`Dispersion`), which plan settings are swept (:class:`SweepPoint`), how the
loop is flown (:class:`LoopSpec`) and how the work is cut (``execution``). The whole
spec is validated before any work starts: every sweep point's problem file is
built (no solve), and every error is a :class:`~robust_traj_ros.core.checks.ConfigError`
naming the field as a dotted path and the reason. See ``docs/campaign.md``.

Two parameter sets are kept apart on purpose:

* **the plan's uncertainty model** (p0, the interval P, the weights, ...) comes from
  the problem file and the sweep point; it is what the OCP is solved with;
* **a draw** sets only the TRUE values flown. A dispersed name is either an uncertain
  parameter of the problem file (the draw becomes its entry of ``p_true``) or any other
  constant of the model (m, g, rho, Tmax, S, CD0, k), which the plan and the in-loop
  estimator keep at the problem file's value while the simulated vehicle flies the
  drawn one ("truth-only" dispersion: model error the plan does not know about).

Draws are shared by every sweep point and case (common random numbers): draw ``d``
flies the same true parameters and the same measurement-noise realization wherever it
appears, so differences between cases and sweep points are not sampling noise.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Optional

import numpy as np
import yaml

from robust_traj_ros.core.checks import (
    ConfigError,
    check_choice,
    check_int,
    check_number,
    load_yaml_file,
    yaml_load,
)
from robust_traj_ros.core.evaluation.flight import LoopSettings
from robust_traj_ros.core.model.uav import CONSTANT_NAMES
from robust_traj_ros.core.ocp.options import is_start_key, per_case
from robust_traj_ros.core.problem import FlightSettings, Problem, find_config, problem_from_dict
from robust_traj_ros.core.sim.simulate import Actuators
from robust_traj_ros.core.sim.vehicles import vehicle_factory, vehicle_options
from robust_traj_ros.version import __version__

SPEC_FORMAT = "robust_traj_ros/campaign/1"
DISTRIBUTIONS = ("uniform", "normal", "grid")
SIMULATORS = ("flown", "ideal")
PLAN_OPTIONS = ("flight", "article")
SWEEP_MODES = ("product", "zip")
FAULT_ACTIONS = ("exit", "raise")
#: problem-file sections a sweep or an override may change
SWEEPABLE_SECTIONS = ("constants", "uncertain", "states", "controls", "final_time", "ocp",
                      "solver", "flight")
#: constants that must stay > 0 (CD0 >= 0; k is free)
_POSITIVE = ("m", "g", "rho", "Tmax", "S")
#: result columns that depend on where and when a run was executed, not on what was run
VOLATILE_COLUMNS = ("worker", "hostname", "pid", "sim_time_s", "sim_cpu_s", "solve_time_s")
#: ``flight`` fields that set how the loop is flown, not the plan: the loop takes them once
#: for the whole campaign (``loop.<field>``, default the problem file's ``flight.<field>``)
LOOP_FLIGHT_FIELDS = ("rate_hz", "hold_compensation", "estimate_weighting")
#: ocp options that only the robust cases see -> the cases that do (case 0 has no S, K;
#: only cases 2 and 3 have gains; case 3 always bounds its updates, case 2 only with
#: ``bounded_updates``; ``worst_case`` picks where the bounded updates are imposed)
ROBUST_OCP_FIELDS = {"sensitivity_weights": (1, 2, 3), "weight_units": (1, 2, 3),
                     "gain_bounds": (2, 3), "gain_hold": (2, 3), "gain_regularization": (2, 3),
                     "feedback_states": (2, 3), "worst_case": (2, 3),
                     "bounded_updates": (2,), "gain_rate_limit": (2, 3), "update_delay": (2, 3)}
#: ocp options whose ``flight`` namesakes replace them in the plans of cases 2 and 3 with
#: ``plan_options: flight`` (:attr:`~robust_traj_ros.core.problem.Problem.flight_ocp`)
FLIGHT_REPLACED_OCP_FIELDS = ("bounded_updates", "gain_rate_limit", "update_delay")
#: ``flight`` plan options that shape fewer plans than those of cases 2 and 3 -> the cases
#: that do (case 3 always bounds its updates; case 2 never ends on a trim). The others
#: shape both.
FLIGHT_FIELD_CASES = {"bounded_updates": (2,), "terminal_trim": (3,)}
_FLIGHT_FIELD_WHY = {"bounded_updates": "case 3 always bounds its updates",
                     "terminal_trim": "case 2 never ends on a trim; cases 0 and 1 are solved "
                                      "with the ocp section"}
#: the campaign name is the default output directory: at most this many bytes (NAME_MAX)
MAX_NAME_BYTES = 255
MAX_POINTS = 100_000
MAX_RUNS = 100_000_000

_TOP_KEYS = {"format", "name", "description", "problem", "cases", "plan_options",
             "dispersions", "samples", "seed", "sweep", "loop", "execution", "report",
             "fault_injection"}


# ----------------------------------------------------------------- helpers
def _mapping(path: str, v) -> Mapping:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{path}: expected a mapping, got {type(v).__name__} ({v!r})")
    return v


def _unknown(d: Mapping, allowed, path: str) -> None:
    extra = sorted(set(map(str, d)) - set(allowed))
    if extra:
        raise ConfigError(f"{path}: unknown key(s) {extra}; allowed {sorted(allowed)}")


def _bool(path: str, v) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{path}: expected true or false, got {v!r}")
    return v


def _string(path: str, v) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{path}: expected a non-empty string, got {v!r}")
    return v


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _same_value(obj):
    """``obj`` with every number as a float, so that values a problem file reads alike
    (0, 0.0 and -0.0; 100 and 100.0) compare equal; booleans and text as they are."""
    if isinstance(obj, bool) or not isinstance(obj, (int, float, list, tuple, dict)):
        return obj
    if isinstance(obj, (int, float)):
        return float(obj) + 0.0             # (-0.0 reads as 0.0)
    if isinstance(obj, dict):
        return {k: _same_value(v) for k, v in obj.items()}
    return [_same_value(v) for v in obj]


def problem_json(raw: Mapping) -> str:
    """A problem file as JSON, key order kept (states and controls are ordered)."""
    return json.dumps(raw, separators=(",", ":"), default=_json_default)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def _path_keys(dotted: str) -> list[str]:
    keys = dotted.split(".")
    return keys[:1] + [".".join(keys[1:])] if keys[0] == "solver" and len(keys) > 2 else keys


def set_path(raw: dict, dotted: str, value, where: str) -> None:
    """Set ``raw[a][b][c] = value`` for ``dotted = "a.b.c"``, creating mappings on the way.
    The ``solver`` section's option names are flat and may hold dots themselves
    (``case1.mu_init``, ``start.mu_init``, ``ipopt.tol``): ``solver.<rest>`` sets the
    option named ``<rest>``."""
    keys = _path_keys(dotted)
    if not all(keys):
        raise ConfigError(f"{where}: {dotted!r} is not a dotted path like 'ocp.nodes'")
    if keys[0] not in SWEEPABLE_SECTIONS:
        raise ConfigError(f"{where}: {dotted!r} must start with one of the problem-file "
                          f"sections {list(SWEEPABLE_SECTIONS)}")
    d = raw
    for i, k in enumerate(keys[:-1]):
        nxt = d.get(k)
        if nxt is None:
            nxt = d[k] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"{where}: {'.'.join(keys[:i + 1])} is not a mapping in the "
                              f"problem file, cannot set {dotted!r}")
        d = nxt
    d[keys[-1]] = copy.deepcopy(value)


# ------------------------------------------------------------ dispersions
@dataclass(frozen=True)
class Dispersion:
    """How the TRUE value of one model constant is drawn.

    ``uniform``: U[lower, upper]; ``normal``: N(mean, sigma), clamped to [lower, upper]
    when ``clip`` (values beyond a bound are set to the bound, not redrawn: the bounds,
    the plan's worst cases, keep their probability mass); ``grid``: the listed values,
    crossed with the other grid dimensions (a grid is not random).
    """

    name: str
    dist: str
    in_plan: bool                 # an uncertain parameter of the problem file
    nominal: float                # the problem file's value (p0 or the constant)
    lower: Optional[float] = None
    upper: Optional[float] = None
    mean: Optional[float] = None
    sigma: Optional[float] = None
    clip: bool = False
    values: tuple = ()

    @property
    def random(self) -> bool:
        return self.dist != "grid"

    def support(self) -> tuple[float, float]:
        """Smallest interval holding every possible draw (+-inf: unbounded)."""
        if self.dist == "grid":
            return min(self.values), max(self.values)
        if self.dist == "uniform" or self.clip:
            return self.lower, self.upper
        return -math.inf, math.inf

    def sample(self, rng: np.random.Generator) -> float:
        if self.dist == "uniform":
            return float(rng.uniform(self.lower, self.upper))
        v = float(rng.normal(self.mean, self.sigma))
        return float(min(max(v, self.lower), self.upper)) if self.clip else v


def _parse_dispersion(name: str, d, base: Problem) -> Dispersion:
    path = f"dispersions.{name}"
    d = _mapping(path, d)
    m = base.model
    in_plan = name in m.parameter_names
    if not in_plan and name not in m.constants:
        raise ConfigError(f"{path}: unknown parameter; allowed the uncertain parameters "
                          f"{m.parameter_names} or the model constants "
                          f"{sorted(set(m.constants) & set(CONSTANT_NAMES))}")
    if in_plan:
        q = m.parameters[m.parameter_names.index(name)]
        nominal, P = q.nominal, (q.lower, q.upper)
    else:
        nominal, P = float(m.constants[name]), None
    dist = check_choice(f"{path}.dist", d.get("dist"), DISTRIBUTIONS)
    why_no_P = (f" ({name} is not an uncertain parameter of the problem file, so it has no "
                f"interval P to default to)")

    def bounds(required_why: str):
        out = []
        for i, key in enumerate(("lower", "upper")):
            if key in d:
                out.append(check_number(f"{path}.{key}", d[key]))
            elif P is not None:
                out.append(P[i])
            else:
                raise ConfigError(f"{path}.{key}: missing required key{required_why}")
        if not out[0] < out[1]:
            raise ConfigError(f"{path}: lower {out[0]} must be < upper {out[1]}")
        return out

    if dist == "uniform":
        _unknown(d, {"dist", "lower", "upper"}, path)
        lo, hi = bounds(why_no_P)
        disp = Dispersion(name, dist, in_plan, nominal, lower=lo, upper=hi)
    elif dist == "normal":
        _unknown(d, {"dist", "mean", "sigma", "sigma_rel", "clip", "lower", "upper"}, path)
        mean = check_number(f"{path}.mean", d.get("mean", nominal))
        if ("sigma" in d) == ("sigma_rel" in d):
            raise ConfigError(f"{path}: give exactly one of sigma (absolute) or sigma_rel "
                              f"(relative to the mean)")
        if "sigma" in d:
            sigma = check_number(f"{path}.sigma", d["sigma"], 0.0, 1e12)
        else:
            sigma = check_number(f"{path}.sigma_rel", d["sigma_rel"], 0.0, 100.0) * abs(mean)
        if not sigma > 0:
            raise ConfigError(f"{path}: sigma must be > 0 (use a one-value grid for a fixed "
                              f"true value)")
        clip = _bool(f"{path}.clip", d.get("clip", False))
        if clip:
            lo, hi = bounds(why_no_P)
            check_number(f"{path}.mean", mean, lo, hi)
        else:
            if "lower" in d or "upper" in d:
                raise ConfigError(f"{path}: lower/upper only apply with clip: true")
            lo = hi = None
        disp = Dispersion(name, dist, in_plan, nominal, lower=lo, upper=hi, mean=mean,
                          sigma=sigma, clip=clip)
    else:
        _unknown(d, {"dist", "values", "lower", "upper", "points"}, path)
        if "values" in d:
            if any(k in d for k in ("lower", "upper", "points")):
                raise ConfigError(f"{path}: give either values or lower/upper/points")
            vals = d["values"]
            if not isinstance(vals, (list, tuple)) or not vals:
                raise ConfigError(f"{path}.values: expected a non-empty list of numbers, "
                                  f"got {vals!r}")
            values = tuple(check_number(f"{path}.values[{i}]", v) for i, v in enumerate(vals))
        else:
            n = check_int(f"{path}.points", d.get("points"), 1, 100000) if "points" in d \
                else None
            if n is None:
                raise ConfigError(f"{path}: a grid needs values: [...] or points: n "
                                  f"(with lower/upper, default P)")
            if n == 1:
                given = [k for k in ("lower", "upper") if k in d]
                if given:
                    raise ConfigError(f"{path}.points: 1 grid point is the nominal value "
                                      f"{nominal:g}, so {'/'.join(given)} would be ignored; "
                                      f"for one fixed true value write values: [v]")
                values = (nominal,)
            else:
                lo, hi = bounds(why_no_P)
                values = tuple(float(v) for v in np.linspace(lo, hi, n))
        if len(set(values)) != len(values):
            raise ConfigError(f"{path}.values: duplicate values {list(values)}")
        disp = Dispersion(name, dist, in_plan, nominal, values=values)
    # physical range of the drawn truth
    lo, hi = disp.support()
    if disp.dist == "normal" and not disp.clip:
        lo, hi = disp.mean - 6 * disp.sigma, disp.mean + 6 * disp.sigma
    floor = 0.0 if name in _POSITIVE or name == "CD0" else -math.inf
    strict = name in _POSITIVE
    if (lo <= floor) if strict else (lo < floor):
        detail = ("mean - 6 sigma" if disp.dist == "normal" and not disp.clip else "the lowest "
                  "possible draw")
        raise ConfigError(f"{path}: {detail} is {lo:g}, but {name} must be "
                          f"{'> 0' if strict else '>= 0'}"
                          f"{'; use clip: true with lower > 0' if disp.dist == 'normal' else ''}")
    return disp


# --------------------------------------------------------------- sweeps
@dataclass(frozen=True)
class SweepPoint:
    index: int
    values: dict            # dotted path -> value (problem-file units)
    label: str
    raw: dict               # the problem file of this point (validated)
    #: the states with a required final value at this point (its ``terminal_<s>`` columns)
    terminal: tuple = ()

    @property
    def raw_json(self) -> str:
        return problem_json(self.raw)


def _fmt_value(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def point_label(values: Mapping) -> str:
    if not values:
        return "base"
    def short(k):
        parts = _path_keys(k)             # (a solver option by its whole name)
        return ".".join(parts[-2:]) if len(parts) >= 3 else parts[-1]
    return ", ".join(f"{short(k)}={_fmt_value(v)}" for k, v in values.items())


# ----------------------------------------------------------------- loop
@dataclass(frozen=True)
class LoopSpec:
    """How each draw is flown.

    ``flown``: :func:`robust_traj_ros.core.evaluation.flight.fly_loop` (sampled controller, the
    actuators always saturate and rate-limit, seeded measurement noise, the EKF in the
    loop or the true parameter); ``ideal``: :func:`robust_traj_ros.core.sim.simulate.simulate`
    (fine-step RK4, :class:`~robust_traj_ros.core.sim.simulate.Actuators` with saturation and
    rate limits on or off, optional sample and hold, no noise, the law fed the truth).

    ``vehicle`` (flown only): the registered vehicle flown
    (:func:`~robust_traj_ros.core.sim.vehicles.vehicle_factory`), ``point_mass`` or
    ``jsbsim`` (the 6-DOF JSBSim aircraft ``aircraft``, default the package's own).
    """

    simulator: str = "flown"
    #: None (ideal only): continuous-time law; the parsed spec's default is the problem's
    rate_hz: Optional[float] = FlightSettings.rate_hz
    saturation: bool = True
    rate_limits: bool = True
    estimator: bool = True
    hold_compensation: bool = FlightSettings.hold_compensation
    estimate_weighting: str = FlightSettings.estimate_weighting
    noise_std: dict = field(default_factory=lambda: {"h": 0.05, "V": 0.05})
    physics_dt: float = 0.002
    sim_dt: float = 0.001
    extra_time: float = 0.0
    vehicle: str = "point_mass"
    aircraft: Optional[str] = None

    def fingerprint(self) -> dict:
        """The fields for the spec hash (the vehicle's only when it is not the point mass,
        so the hash of a point-mass campaign is what it was before the field existed)."""
        d = asdict(self)
        if self.vehicle == "point_mass":
            d.pop("vehicle")
            d.pop("aircraft")
        return d

    def vehicle_options(self) -> dict:
        """The vehicle's options (``aircraft`` for jsbsim)."""
        return {"aircraft": self.aircraft} if self.aircraft is not None else {}

    def factory(self):
        """The vehicle factory for :func:`~robust_traj_ros.core.evaluation.flight.fly_loop`
        (None: the point mass, its default)."""
        if self.vehicle == "point_mass":
            return None
        return vehicle_factory(self.vehicle, self.vehicle_options(), prefix="loop.")

    def loop_settings(self):
        """The :class:`~robust_traj_ros.core.evaluation.flight.LoopSettings` of the flown loop."""
        return LoopSettings(rate_hz=float(self.rate_hz), hold_compensation=self.hold_compensation,
                            estimator=self.estimator, estimate_weighting=self.estimate_weighting,
                            noise_std=dict(self.noise_std), physics_dt=self.physics_dt,
                            extra_time=self.extra_time)

    def actuators(self):
        """The :class:`~robust_traj_ros.core.sim.simulate.Actuators` of the ideal simulation."""
        return Actuators(saturate=self.saturation, rate_limit=self.rate_limits,
                         hold_period=None if self.rate_hz is None else 1.0 / self.rate_hz)


def _parse_loop(d, base: Problem) -> LoopSpec:
    d = _mapping("loop", d if d is not None else {})
    _unknown(d, {f for f in LoopSpec.__dataclass_fields__}, "loop")
    sim = check_choice("loop.simulator", d.get("simulator", "flown"), SIMULATORS)
    fl = base.flight
    flown = sim == "flown"
    if "rate_hz" in d and d["rate_hz"] is None:
        if flown:
            raise ConfigError("loop.rate_hz: null (continuous-time law) needs "
                              "loop.simulator: ideal; the flown loop is sampled")
        rate = None
    else:
        rate = check_number("loop.rate_hz", d.get("rate_hz", fl.rate_hz), 1.0, 1000.0)
    sat = _bool("loop.saturation", d.get("saturation", True))
    rl = _bool("loop.rate_limits", d.get("rate_limits", True))
    est = _bool("loop.estimator", d.get("estimator", flown))
    if flown and not sat:
        raise ConfigError("loop.saturation: false needs loop.simulator: ideal (the flown "
                          "loop's actuators always saturate)")
    if flown and not rl:
        raise ConfigError("loop.rate_limits: false needs loop.simulator: ideal (the flown "
                          "loop's controller always rate-limits)")
    if not flown and est:
        raise ConfigError("loop.estimator: true needs loop.simulator: flown (the ideal "
                          "simulation feeds the law the true parameter)")
    if est and base.model.parameter_names != ["CD0"]:
        raise ConfigError(f"loop.estimator: the in-loop EKF estimates CD0 only, so the "
                          f"problem's uncertain parameters must be exactly ['CD0'], got "
                          f"{base.model.parameter_names}; set loop.estimator: false")
    hold = _bool("loop.hold_compensation", d.get("hold_compensation", fl.hold_compensation))
    if rate is None and "hold_compensation" in d:
        raise ConfigError("loop.hold_compensation: only applies with a hold period; with "
                          "loop.rate_hz: null the law is continuous and has no hold")
    wt = check_choice("loop.estimate_weighting", d.get("estimate_weighting",
                                                       fl.estimate_weighting), ("none", "shrink"))
    noise = d.get("noise_std", LoopSpec().noise_std if flown else {})
    noise = dict(_mapping("loop.noise_std", noise if noise is not None else {}))
    for k, v in noise.items():
        if k not in base.model.state_names:
            raise ConfigError(f"loop.noise_std.{k}: unknown state; allowed "
                              f"{base.model.state_names}")
        noise[k] = check_number(f"loop.noise_std.{k}", v, 0.0, 1e6)
    if not flown:
        for key in ("noise_std", "physics_dt", "estimate_weighting", "extra_time"):
            if key in d and not (key == "noise_std" and not noise):
                raise ConfigError(f"loop.{key}: only applies to loop.simulator: flown")
    phys = check_number("loop.physics_dt", d.get("physics_dt", 0.002), 1e-5, 0.1)
    if flown and rate is not None:
        steps = (1.0 / rate) / phys
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ConfigError(f"loop.physics_dt: the control period 1/rate_hz = {1 / rate:g} s "
                              f"must be a whole number of physics steps ({phys:g} s)")
    sim_dt = check_number("loop.sim_dt", d.get("sim_dt", base.validation.sim_dt), 1e-6, 0.1)
    if flown and "sim_dt" in d:
        raise ConfigError("loop.sim_dt: only applies to loop.simulator: ideal (the flown "
                          "loop steps at loop.physics_dt)")
    extra = check_number("loop.extra_time", d.get("extra_time", 0.0), 0.0, 1e3)
    vehicle = _string("loop.vehicle", d.get("vehicle", "point_mass"))
    options = {"aircraft": _string("loop.aircraft", d["aircraft"])} if "aircraft" in d else {}
    options = vehicle_options(vehicle, options, prefix="loop.")    # registered, options ok
    aircraft = options.get("aircraft")
    if vehicle != "point_mass":
        if not flown:
            raise ConfigError(f"loop.vehicle: {vehicle} needs loop.simulator: flown (the "
                              "ideal simulation is the point mass's RK4)")
        if base.model.parameter_names not in ([], ["CD0"]):
            raise ConfigError(f"loop.vehicle: {vehicle} can scale CD0 only, so the "
                              f"problem's uncertain parameters must be ['CD0'] (or none), got "
                              f"{base.model.parameter_names}")
        if not 1e-4 <= phys <= 0.02:
            raise ConfigError(f"loop.physics_dt: {phys:g} s is outside the {vehicle} "
                              "vehicle's step range [0.0001, 0.02] s")
    return LoopSpec(sim, rate, sat, rl, est, hold, wt, noise, phys, sim_dt, extra, vehicle,
                    aircraft)


# -------------------------------------------------------------- execution
@dataclass(frozen=True)
class FaultSpec:
    """TEST ONLY: make batch ``batch`` fail on its first ``times`` executions, after
    ``after_runs`` runs: ``exit`` kills the worker process (``os._exit``), ``raise``
    raises. Executions are counted with marker files in ``marker_dir``."""

    batch: int
    action: str
    times: int = 1
    after_runs: int = 0


@dataclass(frozen=True)
class FaultInjection:
    marker_dir: str
    faults: tuple = ()

    def for_batch(self, batch: int) -> Optional[FaultSpec]:
        for f in self.faults:
            if f.batch == batch:
                return f
        return None


def _parse_faults(d, n_batches: int) -> Optional[FaultInjection]:
    if d is None:
        return None
    d = _mapping("fault_injection", d)
    _unknown(d, {"marker_dir", "batches"}, "fault_injection")
    marker = _string("fault_injection.marker_dir", d.get("marker_dir"))
    items = d.get("batches", [])
    if not isinstance(items, list):
        raise ConfigError(f"fault_injection.batches: expected a list, got {items!r}")
    faults = []
    for i, it in enumerate(items):
        p = f"fault_injection.batches[{i}]"
        it = _mapping(p, it)
        _unknown(it, {"batch", "action", "times", "after_runs"}, p)
        faults.append(FaultSpec(
            batch=check_int(f"{p}.batch", it.get("batch"), 0, max(0, n_batches - 1)),
            action=check_choice(f"{p}.action", it.get("action"), FAULT_ACTIONS),
            times=check_int(f"{p}.times", it.get("times", 1), 1, 100),
            after_runs=check_int(f"{p}.after_runs", it.get("after_runs", 0), 0, 10**6)))
    return FaultInjection(marker, tuple(faults))


@dataclass(frozen=True)
class Batch:
    """A work unit: draws [start, stop) of one sweep point and case."""

    id: int
    point: int
    case: int
    start: int
    stop: int

    @property
    def size(self) -> int:
        return self.stop - self.start


# ----------------------------------------------------------------- spec
@dataclass
class CampaignSpec:
    name: str
    source: Optional[str]
    config_path: str
    config_text_sha256: str
    base_raw: dict                  # problem file after problem.overrides
    overrides: dict
    cases: tuple
    plan_options: str
    dispersions: tuple              # Dispersion, sorted by name
    samples: int
    seed: int
    sweep_mode: str
    sweep_paths: tuple
    points: list                    # SweepPoint
    loop: LoopSpec
    batch_size: int
    retries: int
    figures: bool
    ellipse: tuple
    parameter_names: tuple = ()     # the plan's uncertain parameters (problem file)
    state_names: tuple = ()
    fault_injection: Optional[FaultInjection] = None
    description: str = ""
    raw: dict = field(default_factory=dict)

    # ------------------------------------------------------------- sizes
    @property
    def grid(self) -> list[Dispersion]:
        return [d for d in self.dispersions if d.dist == "grid"]

    @property
    def grid_nodes(self) -> int:
        # (Python integers: numpy's product wraps around past 2^63, and a spec of four
        # 60 000-point grids passed the run limit as a negative campaign)
        return math.prod(len(d.values) for d in self.grid)

    @property
    def draws(self) -> int:
        """Draws per sweep point and case: grid nodes x samples."""
        return self.grid_nodes * self.samples

    @property
    def draw_plan(self) -> DrawPlan:
        return DrawPlan(self.seed, self.samples, self.dispersions)

    @property
    def total_runs(self) -> int:
        return len(self.points) * len(self.cases) * self.draws

    def batches(self) -> list[Batch]:
        out = []
        for p in self.points:
            for c in self.cases:
                for start in range(0, self.draws, self.batch_size):
                    out.append(Batch(len(out), p.index, c, start,
                                     min(start + self.batch_size, self.draws)))
        return out

    @property
    def truth_names(self) -> list[str]:
        """Columns of true values: the plan's uncertain parameters and every dispersed name."""
        return sorted(set(self.parameter_names) | {d.name for d in self.dispersions})

    # ------------------------------------------------------------- hash
    def fingerprint(self) -> dict:
        """Everything the results depend on (not fault injection, not retries)."""
        return {"format": SPEC_FORMAT, "name": self.name, "problem": self.base_raw,
                "config_sha256": self.config_text_sha256,
                "cases": list(self.cases), "plan_options": self.plan_options,
                "dispersions": [asdict(d) for d in self.dispersions],
                "samples": self.samples, "seed": self.seed, "sweep_mode": self.sweep_mode,
                "points": [p.values for p in self.points], "loop": self.loop.fingerprint(),
                "batch_size": self.batch_size, "software_version": __version__}

    @property
    def hash(self) -> str:
        return hashlib.sha256(_canonical(self.fingerprint()).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ draws
@dataclass(frozen=True)
class DrawPlan:
    """What a draw needs (small: it travels with every batch task)."""

    seed: int
    samples: int
    dispersions: tuple

    @property
    def grid(self) -> list[Dispersion]:
        return [d for d in self.dispersions if d.dist == "grid"]

    @property
    def draws(self) -> int:
        return math.prod(len(d.values) for d in self.grid) * self.samples


def draw_values(spec, d: int) -> tuple[dict, int, int]:
    """True values of draw ``d``, its measurement-noise seed and its grid node.

    Reproducible from (seed, d) alone, whatever the worker or the order: the noise seed
    comes from ``SeedSequence([seed, d, 0])``, each random dispersion ``name`` from its
    own ``SeedSequence([seed, d, 1, crc32(name)])`` (adding a dispersion does not change
    the others' draws). Draw ``d`` sits on grid node ``d // samples``.
    ``spec``: a :class:`CampaignSpec` or its :attr:`~CampaignSpec.draw_plan`.
    """
    if not 0 <= d < spec.draws:
        raise IndexError(f"draw {d} outside [0, {spec.draws})")
    node = d // spec.samples
    values = {}
    grid = spec.grid
    if grid:
        idx = np.unravel_index(node, [len(g.values) for g in grid])
        for g, i in zip(grid, idx):
            values[g.name] = float(g.values[int(i)])
    for disp in spec.dispersions:
        if disp.random:
            ss = np.random.SeedSequence([spec.seed, d, 1, zlib.crc32(disp.name.encode())])
            values[disp.name] = disp.sample(np.random.default_rng(ss))
    noise = int(np.random.SeedSequence([spec.seed, d, 0]).generate_state(1, np.uint32)[0])
    return values, noise, int(node)


# ----------------------------------------------------------------- parse
def _resolve_config(name: str, spec_dir: Optional[Path]) -> Path:
    p = Path(name).expanduser()
    if not p.is_absolute() and spec_dir is not None and (spec_dir / p).exists():
        return spec_dir / p
    if p.exists():
        return p
    try:
        return find_config(name)
    except ConfigError as e:
        raise ConfigError(f"problem.config: {e}") from e


def _varying_keys(values: list) -> list[str]:
    """The keys of a swept mapping (a whole section, one mapping per point) whose value is
    not the same in every point (missing in some counts as varying)."""
    keys = sorted({str(k) for v in values if isinstance(v, Mapping) for k in v})
    return [k for k in keys if len({_canonical(_same_value(v.get(k))) if isinstance(v, Mapping)
                                    else None for v in values}) > 1]


def _cases_text(seen) -> str:
    return f"case{'s' if len(seen) > 1 else ''} {', '.join(map(str, seen))}"


def _check_sweep_has_effect(path: str, values: list, cases: tuple, plan_options: str,
                            n_params: int = 1) -> None:
    """A sweep must change what is flown (``flight``, robust-only ``ocp`` and per-case or
    start ``solver`` options are checked).

    ``flight.rate_hz``, ``hold_compensation`` and ``estimate_weighting`` are loop settings:
    the loop takes them once, from ``loop.*`` (default: the base problem's ``flight``), so a
    sweep of them would give points that differ in their label only. The other ``flight``
    options shape the plans of cases 2 and 3 with ``plan_options: flight`` only
    (``bounded_updates`` case 2's, ``terminal_trim`` case 3's:
    :data:`FLIGHT_FIELD_CASES`). The ``ocp`` options of :data:`ROBUST_OCP_FIELDS` shape the
    cases listed there, except that with ``plan_options: flight`` cases 2 and 3 take those
    of :data:`FLIGHT_REPLACED_OCP_FIELDS` from ``flight``. A ``solver.case<N>.<option>``
    shapes case N only and a ``solver.start.<option>`` the robust cases' start only. A
    whole ``ocp`` or ``flight`` mapping is judged by the keys that differ between its
    values. ``ocp.worst_case`` with ``n_params`` = 1 uncertain parameter: the bounds of P
    are its vertices."""
    keys = path.split(".")
    if keys[0] == "solver" and len(keys) >= 3:
        option = ".".join(keys[1:])
        pc = per_case(option)
        # (case0.<option> is also the start's, unless a start.<option> replaces it)
        seen = ((pc[0],) if pc[0] else None) if pc is not None else (
            (1, 2, 3) if is_start_key(option) else None)
        if seen is not None and not set(cases) & set(seen):
            what = (f"case {pc[0]}'s own solve" if pc is not None
                    else "the case-0 solve that the robust cases 1-3 start from")
            raise ConfigError(
                f"sweep.points.{path}: solver.{option} is an option of {what}, "
                f"but this campaign has cases {list(cases)}, so every sweep point would fly "
                f"the same plans")
        return
    if keys[0] == "ocp":
        fields = [keys[1]] if len(keys) >= 2 else _varying_keys(values)
        if not fields or any(f not in ROBUST_OCP_FIELDS for f in fields):
            return                      # (an option every case sees)
        if fields == ["worst_case"] and n_params == 1:
            raise ConfigError(
                f"sweep.points.{path}: with one uncertain parameter the bounds of P are the "
                f"vertices of the box, so ocp.worst_case bounds and vertices impose the same "
                f"updates and every sweep point would fly the same plans")
        seen = set()
        for f in fields:
            reach = set(ROBUST_OCP_FIELDS[f])
            if plan_options == "flight" and f in FLIGHT_REPLACED_OCP_FIELDS:
                reach -= {2, 3}         # (Problem.flight_ocp: flight.<f> instead)
            seen |= reach
        if not set(cases) & seen:
            f = fields[0]
            why = (f"; with plan_options: flight they take flight.{f} instead (sweep "
                   f"flight.{f}, or set plan_options: article)"
                   if plan_options == "flight" and f in FLIGHT_REPLACED_OCP_FIELDS else "")
            raise ConfigError(
                f"sweep.points.{path}: ocp.{f} shapes only the plans of "
                f"{_cases_text(ROBUST_OCP_FIELDS[f])}{why}, but this campaign has cases "
                f"{list(cases)} and plan_options: {plan_options}, so every sweep point would "
                f"fly the same plans")
        return
    if keys[0] != "flight":
        return
    if len(keys) >= 2:
        loop_keys = [keys[1]] if keys[1] in LOOP_FLIGHT_FIELDS else []
    else:       # the whole section, one mapping per point
        loop_keys = sorted({k for v in values if isinstance(v, Mapping) for k in v
                            if k in LOOP_FLIGHT_FIELDS})
    if loop_keys:
        f = loop_keys[0]
        raise ConfigError(
            f"sweep.points.{path}: flight.{f} is not a plan option but a loop setting, "
            f"taken once for the whole campaign from loop.{f} (default: the problem file's "
            f"flight.{f}), so every sweep point would fly the same loop; set loop.{f} (or "
            f"problem.overrides) and run one campaign per value")
    if plan_options != "flight" or not set(cases) & {2, 3}:
        raise ConfigError(
            f"sweep.points.{path}: the flight options shape only the plans of cases 2 and 3 "
            f"with plan_options: flight, but this campaign has cases {list(cases)} and "
            f"plan_options: {plan_options}, so every sweep point would fly the same plans")
    fields = [keys[1]] if len(keys) >= 2 else _varying_keys(values)
    reach = {c for f in fields for c in FLIGHT_FIELD_CASES.get(f, (2, 3))}
    if fields and not set(cases) & reach:
        f = fields[0]
        raise ConfigError(
            f"sweep.points.{path}: flight.{f} shapes only the plans of "
            f"{_cases_text(FLIGHT_FIELD_CASES[f])} ({_FLIGHT_FIELD_WHY[f]}), but this "
            f"campaign has cases {list(cases)}, so every sweep point would fly the same plans")


def spec_from_dict(raw: Mapping, source: Optional[str] = None) -> CampaignSpec:
    """Validate a campaign mapping (see the module doc) and build the :class:`CampaignSpec`."""
    raw = _mapping("<root>", raw)
    _unknown(raw, _TOP_KEYS, "<root>")
    fmt = raw.get("format", SPEC_FORMAT)
    if fmt != SPEC_FORMAT:
        raise ConfigError(f"format: {fmt!r} is not supported (expected {SPEC_FORMAT!r})")
    name = _string("name", raw.get("name", "campaign"))
    if any(c in name for c in "/\\\0") or name.startswith("."):
        raise ConfigError(f"name: {name!r} must be usable as a directory name")
    if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        raise ConfigError(f"name: {len(name.encode('utf-8', 'surrogateescape'))} bytes long; "
                          f"the name is the default output directory out/campaign/<name> "
                          f"and must be at most {MAX_NAME_BYTES} bytes")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError(f"description: expected a string, got {desc!r}")

    # --- problem file and overrides
    pr = _mapping("problem", raw.get("problem"))
    _unknown(pr, {"config", "overrides"}, "problem")
    spec_dir = Path(source).resolve().parent if source else None
    cfg_path = _resolve_config(_string("problem.config", pr.get("config")), spec_dir)
    try:
        text = cfg_path.read_text()
        cfg = yaml_load(text)
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"problem.config: cannot read {cfg_path}: {e}") from e
    if not isinstance(cfg, dict):
        raise ConfigError(f"problem.config: {cfg_path} is not a problem file (a mapping)")
    overrides = dict(_mapping("problem.overrides", pr.get("overrides") or {}))
    base_raw = copy.deepcopy(cfg)
    for k, v in overrides.items():
        set_path(base_raw, _string("problem.overrides", k), v, f"problem.overrides.{k}")
    try:
        base = problem_from_dict(base_raw, source=str(cfg_path))
    except ConfigError as e:
        where = "problem.overrides" if overrides else "problem.config"
        raise ConfigError(f"{where}: {cfg_path}: {e}") from e

    # --- cases
    cases = raw.get("cases", [0, 1, 2, 3])
    if not isinstance(cases, list) or not cases:
        raise ConfigError(f"cases: expected a non-empty list of cases 0-3, got {cases!r}")
    cases = [check_int(f"cases[{i}]", c, 0, 3) for i, c in enumerate(cases)]
    if len(set(cases)) != len(cases):
        raise ConfigError(f"cases: duplicate case in {cases}")
    cases = tuple(sorted(cases))
    plan_options = check_choice("plan_options", raw.get("plan_options", "flight"), PLAN_OPTIONS)

    # --- dispersions, draws
    disp_raw = _mapping("dispersions", raw.get("dispersions") or {})
    dispersions = tuple(_parse_dispersion(str(k), v, base) for k, v in sorted(disp_raw.items()))
    if "samples" not in raw and any(d.random for d in dispersions):
        raise ConfigError("samples: missing required key (random draws per grid node; "
                          "the dispersions include a random distribution)")
    samples = check_int("samples", raw.get("samples", 1), 1, 10**7)
    seed = check_int("seed", raw.get("seed", 0), 0, 2**32 - 1)

    # --- sweep
    sw = raw.get("sweep")
    sweep_mode, sweep_paths, combos = "product", (), [{}]
    if sw is not None:
        sw = _mapping("sweep", sw)
        _unknown(sw, {"mode", "points"}, "sweep")
        sweep_mode = check_choice("sweep.mode", sw.get("mode", "product"), SWEEP_MODES)
        pts = _mapping("sweep.points", sw.get("points"))
        if not pts:
            raise ConfigError("sweep.points: expected at least one path: [values]")
        lists = []
        for k, vals in pts.items():
            k = _string("sweep.points", k)
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"sweep.points.{k}: expected a non-empty list of values, "
                                  f"got {vals!r}")
            if len({_canonical(_same_value(v)) for v in vals}) != len(vals):
                raise ConfigError(f"sweep.points.{k}: duplicate values in {vals} (numbers "
                                  f"compare by value: 0 and 0.0 are one point)")
            lists.append((k, vals))
        sweep_paths = tuple(k for k, _ in lists)
        for k, vals in lists:
            _check_sweep_has_effect(k, vals, cases, plan_options, base.model.np)
        for a in sweep_paths:             # one path inside another: set in key order, the
            for b in sweep_paths:         # outer one would overwrite the inner one's values
                ka, kb = _path_keys(a), _path_keys(b)
                if a != b and kb[:len(ka)] == ka:
                    raise ConfigError(f"sweep.points: {b!r} is inside the swept {a!r}; sweep "
                                      "one of them (its values would be overwritten, and the "
                                      "labels name values that are not flown)")
        if sweep_mode == "zip":
            n = {len(v) for _, v in lists}
            if len(n) != 1:
                raise ConfigError(f"sweep.points: mode zip needs lists of equal length, got "
                                  f"{ {k: len(v) for k, v in lists} }")
            if n.pop() > MAX_POINTS:
                raise ConfigError(f"sweep.points: {len(lists[0][1])} points exceed the limit "
                                  f"{MAX_POINTS}")
            combos = [dict(zip(sweep_paths, row)) for row in zip(*[v for _, v in lists])]
        else:
            n = math.prod(len(v) for _, v in lists)
            if n > MAX_POINTS:
                raise ConfigError(f"sweep.points: {n} points exceed the limit {MAX_POINTS}")
            combos = [dict(zip(sweep_paths, row)) for row in
                      itertools.product(*[v for _, v in lists])]
    points = []
    for i, values in enumerate(combos):
        praw = copy.deepcopy(base_raw)
        for k, v in values.items():
            set_path(praw, k, v, f"sweep.points.{k}")
        try:
            pp = problem_from_dict(praw, source=str(cfg_path))
        except ConfigError as e:
            raise ConfigError(f"sweep point {i} ({point_label(values)}): {e}") from e
        if pp.model.parameter_names != base.model.parameter_names:
            raise ConfigError(f"sweep point {i} ({point_label(values)}): the sweep must not "
                              f"change which parameters are uncertain "
                              f"({base.model.parameter_names} -> {pp.model.parameter_names})")
        points.append(SweepPoint(i, values, point_label(values), praw, tuple(
            st.name for st in pp.model.states if st.final is not None)))

    # --- loop
    loop = _parse_loop(raw.get("loop"), base)
    if samples > 1 and not any(d.random for d in dispersions) and (
            loop.simulator == "ideal" or (loop.vehicle == "point_mass"
                                          and not any(loop.noise_std.values()))):
        why = ("loop.simulator: ideal has no measurement noise" if loop.simulator == "ideal"
               else "loop.noise_std is zero")
        raise ConfigError(f"samples: {samples} samples per grid node would fly {samples} "
                          f"identical runs: no dispersion is random and {why}; use samples: "
                          f"1, a random dispersion or measurement noise")
    if loop.vehicle != "point_mass":
        own = [d.name for d in dispersions if not d.in_plan]
        if own:
            raise ConfigError(f"dispersions.{own[0]}: the {loop.vehicle} vehicle flies its "
                              f"own aircraft's constants; only the problem's uncertain "
                              f"parameters {base.model.parameter_names} can be dispersed "
                              f"with loop.vehicle: {loop.vehicle}")
    if not loop.estimator and loop.simulator == "flown":
        # the flown controller is handed the true parameter and accepts it inside P only
        for disp in dispersions:
            if not disp.in_plan:
                continue
            lo, hi = disp.support()
            for p in points:
                q = problem_from_dict(p.raw).model.parameters[
                    base.model.parameter_names.index(disp.name)]
                if lo < q.lower or hi > q.upper:
                    raise ConfigError(
                        f"dispersions.{disp.name}: with loop.estimator: false the flown "
                        f"controller is given the true value, which must lie in the plan's "
                        f"P = [{q.lower:g}, {q.upper:g}] (sweep point {p.index}); the draws "
                        f"span [{lo:g}, {hi:g}]: use bounds inside P (normal: clip: true)")

    # --- execution, report
    ex = _mapping("execution", raw.get("execution") or {})
    _unknown(ex, {"batch_size", "retries"}, "execution")
    batch_size = check_int("execution.batch_size", ex.get("batch_size", 50), 1, 100000)
    retries = check_int("execution.retries", ex.get("retries", 1), 0, 10)
    rep = _mapping("report", raw.get("report") or {})
    _unknown(rep, {"figures", "ellipse"}, "report")
    figures = _bool("report.figures", rep.get("figures", True))
    ellipse = rep.get("ellipse", ["x", "h"])
    if not (isinstance(ellipse, list) and len(ellipse) == 2 and len(set(map(str, ellipse))) == 2):
        raise ConfigError(f"report.ellipse: expected two different state names, got {ellipse!r}")
    for i, s in enumerate(ellipse):
        check_choice(f"report.ellipse[{i}]", s, base.model.state_names)

    spec = CampaignSpec(
        name=name, source=source, config_path=str(cfg_path),
        config_text_sha256=hashlib.sha256(text.encode()).hexdigest(), base_raw=base_raw,
        overrides=overrides, cases=cases, plan_options=plan_options, dispersions=dispersions,
        samples=samples, seed=seed, sweep_mode=sweep_mode, sweep_paths=sweep_paths,
        points=points, loop=loop, batch_size=batch_size, retries=retries, figures=figures,
        ellipse=tuple(ellipse), parameter_names=tuple(base.model.parameter_names),
        state_names=tuple(base.model.state_names), description=desc,
        raw=copy.deepcopy(dict(raw)))
    if spec.total_runs > MAX_RUNS:
        raise ConfigError(f"samples: {spec.total_runs} runs ({len(spec.points)} sweep "
                          f"point(s) x {len(spec.cases)} case(s) x {spec.draws} draws, the "
                          f"draws {spec.grid_nodes} grid node(s) x {spec.samples} sample(s)) "
                          f"exceed the limit {MAX_RUNS}")
    spec.fault_injection = _parse_faults(raw.get("fault_injection"), len(spec.batches()))
    return spec


def load_spec(path) -> CampaignSpec:
    """Read and validate a campaign spec file; errors name the file and the field."""
    return load_yaml_file(path, spec_from_dict, "campaign spec")
