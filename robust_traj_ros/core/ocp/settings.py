"""Settings of the transcription and of the robust terms (model-independent)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Optional

import numpy as np

from robust_traj_ros.core.checks import ConfigError, check_choice, check_int, check_number
from robust_traj_ros.core.ocp.expressions import Expressions
from robust_traj_ros.core.ocp.options import check_solver_options

METHODS = ("trapezoidal", "hermite-simpson")

WORST_CASES = ("bounds", "vertices")

#: units of ``weights`` and ``terminal_weights`` (see OCPSettings.weight_units)
WEIGHT_UNITS = ("sensitivity", "deviation")
#: the starts of a solve (:meth:`RobustOCP.solve_from_starts`): the given guess, the
#: slow climb over the longest flight, a continuation in the sensitivity weight
STARTS = ("guess", "slow_climb", "continuation")
#: the largest weight w_ij, wf_ij (``weights``, ``terminal_weights``; a problem file's
#: ``ocp.sensitivity_weights`` and ``flight.terminal_weights``)
MAX_WEIGHT = 1e12


def check_weights(path: str, w) -> None:
    """Raise :class:`ConfigError` naming ``path`` (and the entry, ``path[i, j]``) unless
    ``w`` is a 2-D array of numbers in [0, :data:`MAX_WEIGHT`] (booleans, strings, NaN and
    inf refused); its shape (nx, np) is checked against the model by
    :class:`~.description.RobustProblem`."""
    a = np.asarray(w, dtype=object)       # (the entries as given: True stays a boolean)
    if a.ndim == 1 and any(isinstance(r, (list, tuple, np.ndarray)) for r in a):
        a = None                           # rows of different lengths
    if a is None or a.ndim != 2:
        got = (f"{w!r} (rows of different lengths)" if a is None else
               f"shape {a.shape}" if a.ndim else f"{w!r}")
        raise ConfigError(f"{path}: expected a 2-D array of shape (nx, np) (row i: state, "
                          f"column j: parameter), got {got}")
    for (i, j), v in np.ndenumerate(a):
        check_number(f"{path}[{i}, {j}]", v.item() if isinstance(v, np.generic) else v,
                     0.0, MAX_WEIGHT)


def _check_by_case(path: str, d) -> dict:
    """A mapping case (0-3) -> value (``starts``, ``method_by_case``), as a dict."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{path}: expected a mapping case (0-3) -> value, got "
                          f"{type(d).__name__} {d!r}")
    for case in d:
        check_int(f"{path} (case)", case, 0, 3)
    return dict(d)


@dataclass(frozen=True)
class CertificateSettings:
    """How a plan's sensitivities are certified (:mod:`.certificate`): the largest
    relative error allowed, the floor under max |S_true| (a fraction of the state's scale
    over the half width of P), and the RK4 steps per interval of the integration."""

    tolerance: float = 0.05
    floor: float = 1e-4
    substeps: int = 20

    def __post_init__(self):
        check_number("certificate.tolerance", self.tolerance, 1e-9, 10.0)
        check_number("certificate.floor", self.floor, 1e-12, 1.0)
        check_int("certificate.substeps", self.substeps, 20, 1000)


@dataclass(frozen=True)
class OCPSettings:
    """Settings of the transcription and the robust terms, model-independent.

    ``weights[i, j]`` is w_ij of cost (1) for state i and parameter j, an (nx, np)
    array (in ``weight_units``).
    """

    nodes: int = 100
    method: str = "trapezoidal"
    weights: Optional[np.ndarray] = None
    gain_lower: float = -0.5
    gain_upper: float = 0.5
    #: where (14), (15) are imposed: ``bounds`` (p_lb, p_ub), ``vertices`` (every corner
    #: of P); None: ``vertices`` when np > 1 (the updated controls are affine in p, so
    #: only the corners guarantee the whole box), which for np = 1 is ``bounds``
    worst_case: Optional[str] = None
    tf_lower: float = 0.1
    tf_upper: float = 100.0
    tf_guess: Optional[float] = None
    solver: Mapping[str, Any] = field(default_factory=dict)
    #: impose the worst-case update constraints (14),(15) on case 2's feedback law too,
    #: with the predicted deviation S (p - p0) at the bounds of P (case 3 always has them)
    bounded_updates: bool = False
    #: element-wise limit on |dK/dt| [gain units per second] for cases 2, 3; None: none
    gain_rate_limit: Optional[float] = None
    #: estimator-aware plan: the gains are zero (no update acts) for t < update_delay [s],
    #: the time the in-flight estimate needs to converge; the sensitivities accrue open loop
    #: until then and the later update is optimized to correct for that
    update_delay: float = 0.0
    #: Mayer-type sensitivity penalty sum_ij wf_ij S_ij(tf)^2 (robust terminal conditions)
    terminal_weights: Optional[np.ndarray] = None
    #: end on a trim: at tf the rates of the states the controls act on directly are zero
    #: at p0 (f_i(x(tf), u(tf); p0) = 0 for the states of ``trim_states``), so the final
    #: control is one the aircraft can hold; without it a minimum-time plan ends in a
    #: push-over (for the UAV C_L 0.12 and gamma falling at 26 deg/s at tf). Cases 0, 1, 3
    #: (see RobustProblem.has_terminal_trim for case 2)
    terminal_trim: bool = False
    #: coarser gain parameterization: one K per block of this many intervals, held over
    #: the block's nodes (K(t) linear between nodes, so it ramps to the next block's K over
    #: the block's last interval; 1: one gain per node, the article's)
    gain_hold: int = 1
    #: rho of the gain regularization rho int ||K(t)||_F^2 dt added to cost (29). For one
    #: uncertain parameter only K S enters (9), (13)-(15), so the rest of K is not
    #: determined by the article's cost: rho > 0 picks the smallest gains that give the
    #: optimal K S (unique, reproducible), i.e. no feedback on deviations the sensitivities
    #: do not predict. 0: the article's cost.
    gain_regularization: float = 0.0
    #: the certificate's tolerance, floor and integration steps (not part of the NLP)
    certificate: CertificateSettings = field(default_factory=CertificateSettings)
    #: case -> the starts tried, the best optimum kept (:data:`STARTS`); a case not
    #: listed starts from the given guess only
    starts: Mapping[int, tuple[str, ...]] = field(default_factory=dict)
    #: case -> transcription of that case (:data:`METHODS`) instead of ``method``
    method_by_case: Mapping[int, str] = field(default_factory=dict)

    # -- the problem's own terms (docs/api.md) --
    #: the states the gains K(t) may use, by name or index (None: every state): the
    #: columns of K of the others are fixed at 0, so the updates (8), (13) ignore them
    #: (an integral or bookkeeping state, an unmeasured one)
    feedback_states: Optional[tuple] = None
    #: units of ``weights`` and ``terminal_weights``: "sensitivity" (w_ij per unit of
    #: S_ij^2 per second, i.e. per (unit x_i / unit p_j)^2 / s; the default) or
    #: "deviation" (w_ij per unit of the squared deviation (S_ij * half-width of p_j)^2
    #: that the interval P produces, per second: comparable across parameters)
    weight_units: str = "sensitivity"
    #: the cost and constraint terms of a problem file as text (mayer, lagrange,
    #: path_constraints, boundary_conditions); RobustOCP's arguments of the same name
    #: replace them
    expressions: Optional[Expressions] = None

    def __post_init__(self):
        check_int("ocp.nodes", self.nodes, 2, 100000)
        check_choice("ocp.method", self.method, METHODS)
        if self.worst_case is not None:
            check_choice("ocp.worst_case", self.worst_case, WORST_CASES)
        for case, method in _check_by_case("ocp.method_by_case", self.method_by_case).items():
            check_choice(f"ocp.method_by_case.{case}", method, METHODS)
        check_number("ocp.gain_bounds.lower", self.gain_lower, -1e6, 0.0)
        check_number("ocp.gain_bounds.upper", self.gain_upper, 0.0, 1e6)
        check_number("final_time.lower", self.tf_lower, 1e-6, 1e9)
        check_number("final_time.upper", self.tf_upper, self.tf_lower, 1e9)
        if self.tf_guess is not None:
            check_number("final_time.guess", self.tf_guess, self.tf_lower, self.tf_upper)
        if not isinstance(self.bounded_updates, bool):
            raise ConfigError(f"ocp.bounded_updates: expected true or false, got "
                              f"{self.bounded_updates!r}")
        if not isinstance(self.terminal_trim, bool):
            raise ConfigError(f"ocp.terminal_trim: expected true or false, got "
                              f"{self.terminal_trim!r}")
        if self.gain_rate_limit is not None:
            check_number("ocp.gain_rate_limit", self.gain_rate_limit, 1e-9, 1e9)
        check_number("ocp.update_delay", self.update_delay, 0.0, self.tf_upper)
        check_int("ocp.gain_hold", self.gain_hold, 1, self.nodes)
        check_number("ocp.gain_regularization", self.gain_regularization, 0.0, 1e3)
        for case, names in _check_by_case("ocp.starts", self.starts).items():
            if not names or not isinstance(names, (tuple, list)):
                raise ConfigError(f"ocp.starts.{case}: expected a non-empty list of starts "
                                  f"from {list(STARTS)}, got {names!r}")
            for n in names:
                check_choice(f"ocp.starts.{case}", n, STARTS)
            if len(set(names)) != len(names):
                raise ConfigError(f"ocp.starts.{case}: a start is listed twice: {list(names)}")
        for name in ("weights", "terminal_weights"):
            if getattr(self, name) is not None:
                check_weights(f"ocp.{name}", getattr(self, name))
        check_solver_options(self.solver, "solver")
        self._own_copies()
        if not isinstance(self.certificate, CertificateSettings):
            raise ConfigError(f"certificate: expected a CertificateSettings(tolerance, floor, "
                              f"substeps), got {type(self.certificate).__name__} "
                              f"{self.certificate!r}")
        self._check_own_terms()

    def _own_copies(self) -> None:
        """Keep copies of the checked containers, so that a later change of the caller's
        array or dict (a weight sweep that edits one array between settings) neither
        reaches these settings nor bypasses their checks: the weights as read-only float
        arrays, the mappings as dicts of their own."""
        for name in ("weights", "terminal_weights"):
            w = getattr(self, name)
            if w is not None:
                w = np.array(w, dtype=float)
                w.flags.writeable = False
                object.__setattr__(self, name, w)
        object.__setattr__(self, "solver", dict(self.solver))
        object.__setattr__(self, "starts", {case: tuple(names)
                                            for case, names in self.starts.items()})
        object.__setattr__(self, "method_by_case", dict(self.method_by_case))

    def _check_own_terms(self) -> None:
        """The fields of the problem's own terms (the model-dependent checks, names and
        shapes, are :class:`~.description.RobustProblem`'s)."""
        check_choice("ocp.weight_units", self.weight_units, WEIGHT_UNITS)
        fs = self.feedback_states
        if fs is not None:
            if isinstance(fs, (str, bytes, int, Mapping)) or not hasattr(fs, "__iter__"):
                raise ConfigError(f"ocp.feedback_states: expected a list of state names or "
                                  f"indices, got {fs!r}")
            fs = tuple(fs)
            for s in fs:
                if not isinstance(s, (str, int, np.integer)) or isinstance(s, bool):
                    raise ConfigError(f"ocp.feedback_states: {s!r} is not a state name or "
                                      f"index")
            if len(set(fs)) != len(fs):
                raise ConfigError(f"ocp.feedback_states: duplicate entries in {list(fs)}")
            object.__setattr__(self, "feedback_states", fs)
        if self.expressions is not None and not isinstance(self.expressions, Expressions):
            raise ConfigError(f"ocp.expressions: expected an Expressions, got "
                              f"{type(self.expressions).__name__}")

    def with_(self, **changes) -> "OCPSettings":
        return replace(self, **changes)

    def method_of(self, case: int) -> str:
        """The transcription of a case: ``method_by_case``, else ``method``."""
        return dict(self.method_by_case).get(int(case), self.method)

    def starts_of(self, case: int) -> tuple[str, ...]:
        """The starts of a case's solve (default: the given guess only)."""
        return tuple(dict(self.starts).get(int(case), ("guess",)))
