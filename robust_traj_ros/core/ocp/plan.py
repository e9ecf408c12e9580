"""The solution of a robust OCP: trajectory, sensitivities, gains, statistics.

Interpolation is consistent with the transcription that produced the plan:

* controls u(t) and gains K(t) are piecewise linear (both transcriptions);
* trapezoidal: states and sensitivities are piecewise quadratic with the
  collocated derivatives at the nodes, y(t_k + s) = y_k + s f_k + s^2/(2h) (f_{k+1} - f_k);
* Hermite-Simpson: piecewise cubic through y_k, y_{k+1} with derivatives f_k,
  f_mid, f_{k+1} (Betts, Practical Methods for Optimal Control, sec. 4.6).

File format (``.npz``): one array per field plus ``meta``, a JSON document with
``format`` (``robust_traj_ros/plan/1``), the case, transcription, names,
cost terms, solver statistics, the certificate (:mod:`.certificate`; absent in files
written before it existed, which load with ``certificate = None``), the config it came
from and library versions.
"""

from __future__ import annotations

import bisect
import json
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import casadi
import numpy as np

from robust_traj_ros.core.atomic import atomic_open
from robust_traj_ros.version import __version__

#: a single time (a control tick) takes the one-row interpolants of :class:`Plan`
_SCALARS = (float, int, np.floating, np.integer)

PLAN_FORMAT = "robust_traj_ros/plan/1"
_ARRAYS = ("t", "x", "u", "xdot", "S", "Sdot", "K", "x_mid", "xdot_mid", "S_mid", "Sdot_mid",
           "p0", "p_lb", "p_ub")
_METHODS = ("trapezoidal", "hermite-simpson")


class PlanFileError(ValueError):
    """A plan file is corrupt, of another format version, or inconsistent."""


@dataclass
class SolverStats:
    """IPOPT's outcome. With several starts (``ocp.starts``): the winner's status and
    iterations, the wall time of all of them, the winning ``start`` and, per start tried,
    its tf, total cost, status and iterations (``starts``)."""

    status: str
    iterations: int
    solve_time_s: float
    success: bool = True
    start: Optional[str] = None
    starts: Optional[dict[str, dict[str, Any]]] = None


def _versions() -> dict[str, str]:

    return {"robust_traj_ros": __version__, "casadi": casadi.__version__, "numpy": np.__version__}


@dataclass
class Plan:
    case: int
    method: str
    t: np.ndarray                  # (N+1,)
    x: np.ndarray                  # (N+1, nx)
    u: np.ndarray                  # (N+1, nu)
    xdot: np.ndarray               # (N+1, nx), f at the nodes
    S: Optional[np.ndarray]        # (N+1, nx, np) or None (case 0)
    Sdot: Optional[np.ndarray]
    K: Optional[np.ndarray]        # (N+1, nu, nx) or None (cases 0, 1)
    state_names: list[str]
    control_names: list[str]
    parameter_names: list[str]
    p0: np.ndarray
    p_lb: np.ndarray
    p_ub: np.ndarray
    cost: dict[str, float]
    stats: SolverStats
    x_mid: Optional[np.ndarray] = None      # Hermite-Simpson midpoints
    xdot_mid: Optional[np.ndarray] = None
    S_mid: Optional[np.ndarray] = None
    Sdot_mid: Optional[np.ndarray] = None
    config: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=_versions)
    #: the certificate of the plan's sensitivities (:func:`.certificate.certify`, JSON
    #: form: ``ok``, ``tolerance``, ``sensitivity_error``, ...); None: not certified
    certificate: Optional[dict[str, Any]] = None

    # ------------------------------------------------------------ properties
    @property
    def tf(self) -> float:
        return float(self.t[-1])

    @property
    def N(self) -> int:
        return len(self.t) - 1

    @property
    def control_law(self) -> str:
        return {0: "open_loop", 1: "open_loop", 2: "feedback", 3: "predicted"}[self.case]

    # --------------------------------------------------------- interpolation
    def _locate(self, t):
        # np.minimum/np.maximum: np.clip's values without its argument handling (a control
        # tick calls this several times)
        t = np.minimum(np.maximum(np.asarray(t, float), self.t[0]), self.t[-1])
        k = np.minimum(np.maximum(np.searchsorted(self.t, t, side="right") - 1, 0), self.N - 1)
        h = self.t[k + 1] - self.t[k]
        return t, k, t - self.t[k], h

    def _poly(self, t, y, yd, yd_mid):
        """Evaluate the state-type interpolant of node values y with derivatives yd."""
        t, k, s, h = self._locate(t)
        shape = (-1,) + (1,) * (y.ndim - 1)
        s, h = s.reshape(shape), h.reshape(shape)
        y0, f0, f1 = y[k], yd[k], yd[k + 1]
        if self.method == "hermite-simpson":
            fm = yd_mid[k]
            return (y0 + f0 * s + 0.5 * (-3 * f0 + 4 * fm - f1) * s**2 / h
                    + (2 * f0 - 4 * fm + 2 * f1) * s**3 / (3 * h**2))
        return y0 + f0 * s + (f1 - f0) * s**2 / (2 * h)

    def _linear(self, t, y):
        t, k, s, h = self._locate(t)
        shape = (-1,) + (1,) * (y.ndim - 1)
        w = (s / h).reshape(shape)
        return (1 - w) * y[k] + w * y[k + 1]

    def _eval(self, fn, t):
        scalar = np.ndim(t) == 0
        out = fn(np.atleast_1d(t))
        return out[0] if scalar else out

    # One time (a control tick): the same floating-point operations as the array path
    # above, on one node's rows, without the array machinery (a tick calls three of
    # these; 20-40 us each through the array path).
    def _locate1(self, t: float):
        cached = self.__dict__.get("_tlist")
        if cached is None or cached[0] is not self.t:
            cached = (self.t, self.t.tolist())
            self.__dict__["_tlist"] = cached
        ts = cached[1]
        t = min(max(t, ts[0]), ts[-1])
        k = min(max(bisect.bisect_right(ts, t) - 1, 0), self.N - 1)
        return k, t - ts[k], ts[k + 1] - ts[k]

    def _linear1(self, t: float, y):
        k, s, h = self._locate1(t)
        w = s / h
        return (1 - w) * y[k] + w * y[k + 1]

    def _poly1(self, t: float, y, yd, yd_mid):
        k, s, h = self._locate1(t)
        y0, f0, f1 = y[k], yd[k], yd[k + 1]
        if self.method == "hermite-simpson":
            fm = yd_mid[k]
            return (y0 + f0 * s + 0.5 * (-3 * f0 + 4 * fm - f1) * (s * s) / h
                    + (2 * f0 - 4 * fm + 2 * f1) * s**3 / (3 * (h * h)))
        return y0 + f0 * s + (f1 - f0) * (s * s) / (2 * h)

    def state(self, t) -> np.ndarray:
        """Nominal state x(t; p0), shape (..., nx)."""
        if isinstance(t, _SCALARS):
            return self._poly1(float(t), self.x, self.xdot, self.xdot_mid)
        return self._eval(lambda tt: self._poly(tt, self.x, self.xdot, self.xdot_mid), t)

    def control(self, t) -> np.ndarray:
        """Nominal control u(t; p0), piecewise linear."""
        if isinstance(t, _SCALARS):
            return self._linear1(float(t), self.u)
        return self._eval(lambda tt: self._linear(tt, self.u), t)

    def control_rate(self, t) -> np.ndarray:
        """du/dt of the piecewise-linear nominal control (right derivative)."""
        def fn(tt):
            _, k, _, h = self._locate(tt)
            return (self.u[k + 1] - self.u[k]) / h[:, None]
        return self._eval(fn, t)

    def sensitivity(self, t) -> np.ndarray:
        """S(t) = dx/dp, shape (..., nx, np). Zero for case 0 (not computed)."""
        if self.S is None:
            return self._eval(lambda tt: np.zeros((len(tt), len(self.state_names),
                                                   len(self.parameter_names))), t)
        return self._eval(lambda tt: self._poly(tt, self.S, self.Sdot, self.Sdot_mid), t)

    def gain(self, t) -> np.ndarray:
        """K(t) = du/dx, shape (..., nu, nx), piecewise linear. Zero for cases 0, 1."""
        if self.K is None:
            return self._eval(lambda tt: np.zeros((len(tt), len(self.control_names),
                                                   len(self.state_names))), t)
        if isinstance(t, _SCALARS):
            return self._linear1(float(t), self.K)
        return self._eval(lambda tt: self._linear(tt, self.K), t)

    def update_gain(self, t) -> np.ndarray:
        """G(t) = K(t) S(t) of the predicted update (13), shape (..., nu, np).

        G is the piecewise-linear interpolant of the node products K_k S_k, like the
        controls: the worst-case constraints (14),(15) imposed on u_k + K_k S_k dp at the
        nodes then hold at every instant of the updated controls, bounds and rate limits
        alike. (The product of the interpolants K(t) S(t) would leave the rate limits
        between nodes.) Zero for cases 0, 1.
        """
        if self.K is None or self.S is None:
            return self._eval(lambda tt: np.zeros((len(tt), len(self.control_names),
                                                   len(self.parameter_names))), t)
        G = self.node_update_gains()
        if isinstance(t, _SCALARS):
            return self._linear1(float(t), G)
        return self._eval(lambda tt: self._linear(tt, G), t)

    def node_update_gains(self) -> np.ndarray:
        """The node products G_k = K_k S_k (N + 1, nu, np) that :meth:`update_gain`
        interpolates; computed once per (K, S) and kept until either array is replaced."""
        cached = self.__dict__.get("_node_G")
        if cached is None or cached[0] is not self.K or cached[1] is not self.S:
            cached = (self.K, self.S, np.einsum("kij,kjl->kil", self.K, self.S))
            self.__dict__["_node_G"] = cached
        return cached[2]

    def predicted_update(self, t, p) -> np.ndarray:
        """G(t) (p - p0), the update of (13), shape (..., nu)."""
        dp = np.asarray(p, float) - self.p0
        return np.einsum("...ij,j->...i", self.update_gain(t), dp)

    # -------------------------------------------------------------- file I/O
    def meta(self) -> dict[str, Any]:
        return {
            "format": PLAN_FORMAT, "case": self.case, "method": self.method,
            "state_names": list(self.state_names), "control_names": list(self.control_names),
            "parameter_names": list(self.parameter_names),
            "cost": {k: float(v) for k, v in self.cost.items()},
            "stats": asdict(self.stats), "config": self.config, "versions": self.versions,
            **({"certificate": self.certificate} if self.certificate is not None else {}),
        }

    def save(self, path: str | Path) -> Path:
        """Write the plan as ``.npz`` (arrays + a JSON ``meta`` entry), atomically (a
        temporary file renamed onto ``path``)."""
        path = Path(path)
        arrays = {k: getattr(self, k) for k in _ARRAYS if getattr(self, k) is not None}
        arrays["meta"] = np.array(json.dumps(self.meta(), default=_json_default))
        with atomic_open(path) as fh:            # complete or absent, never half a plan
            np.savez_compressed(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        """Read a plan written by :meth:`save`; raise :class:`PlanFileError` if unusable."""
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            # numpy takes what is neither .npz nor .npy for a pickle, and says to load it
            # "unsafely": a plan file is never a pickle, so that is not worth repeating
            why = "neither a .npz archive nor a .npy array" if "pickle" in str(e) else e
            raise PlanFileError(f"{path}: not a readable plan file ({why})") from e
        if not isinstance(data, np.lib.npyio.NpzFile):     # a .npy file: one bare array
            raise PlanFileError(f"{path}: not a plan archive (.npz); the file holds a single "
                                f"array of shape {getattr(data, 'shape', '?')}")
        try:
            with data:
                contents = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise PlanFileError(f"{path}: not a readable plan file ({e})") from e
        if "meta" not in contents:
            raise PlanFileError(f"{path}: no 'meta' entry; not a robust_traj_ros plan")
        try:
            meta = json.loads(str(contents.pop("meta")))
        except (json.JSONDecodeError, ValueError, RecursionError) as e:
            raise PlanFileError(f"{path}: corrupt meta data ({e})") from e
        if not isinstance(meta, dict):
            raise PlanFileError(f"{path}: meta is a JSON {type(meta).__name__}, expected an "
                                "object")
        if meta.get("format") != PLAN_FORMAT:
            raise PlanFileError(f"{path}: plan format {meta.get('format')!r} is not supported "
                                f"(this version reads {PLAN_FORMAT!r})")
        for req in ("t", "x", "u", "xdot", "p0", "p_lb", "p_ub"):
            if req not in contents:
                raise PlanFileError(f"{path}: missing array {req!r}")
        for key in _ARRAYS:
            arr = contents.get(key)
            if arr is not None and (arr.dtype.kind not in "fiu" or arr.ndim == 0):
                raise PlanFileError(f"{path}: array {key!r} has dtype {arr.dtype} and shape "
                                    f"{arr.shape}, expected real numbers")
        fields = _meta_fields(meta, path)
        try:
            plan = cls(**fields, **{k: None if contents.get(k) is None
                                    else contents[k].astype(float) for k in _ARRAYS})
        except (TypeError, ValueError) as e:       # a case the checks above did not foresee
            raise PlanFileError(f"{path}: inconsistent plan ({e})") from e
        try:
            plan.check()
        except PlanFileError as e:
            raise PlanFileError(f"{path}: {e}") from None
        return plan

    def check(self) -> None:
        """Raise :class:`PlanFileError` if array shapes disagree with the names, or the
        time grid is not a 1-D, strictly increasing grid from t = 0."""
        t = np.asarray(self.t)
        if t.ndim != 1:
            raise PlanFileError(f"plan field 't' has shape {t.shape}, expected a 1-D time grid")
        n1, nx, nu, npar = len(self.t), len(self.state_names), len(self.control_names), \
            len(self.parameter_names)
        expect = {"x": (n1, nx), "u": (n1, nu), "xdot": (n1, nx), "S": (n1, nx, npar),
                  "Sdot": (n1, nx, npar), "K": (n1, nu, nx), "p0": (npar,), "p_lb": (npar,),
                  "p_ub": (npar,), "x_mid": (n1 - 1, nx), "xdot_mid": (n1 - 1, nx),
                  "S_mid": (n1 - 1, nx, npar), "Sdot_mid": (n1 - 1, nx, npar)}
        for key, shape in expect.items():
            arr = getattr(self, key)
            if arr is not None and arr.shape != shape:
                raise PlanFileError(f"plan field {key!r} has shape {arr.shape}, expected {shape}")
        if self.method not in _METHODS:
            raise PlanFileError(f"plan method {self.method!r} is not trapezoidal|hermite-simpson")
        if self.case not in (0, 1, 2, 3):
            raise PlanFileError(f"plan case {self.case} is not one of 0-3")
        required = {"S": self.case >= 1, "Sdot": self.case >= 1, "K": self.case >= 2}
        if self.method == "hermite-simpson":
            required.update({"x_mid": True, "xdot_mid": True, "S_mid": self.case >= 1,
                             "Sdot_mid": self.case >= 1})
        for key, needed in required.items():
            if needed and getattr(self, key) is None:
                raise PlanFileError(f"plan of case {self.case} ({self.method}) lacks {key!r}")
        if n1 < 2 or np.any(np.diff(self.t) <= 0):
            raise PlanFileError("plan time grid must be strictly increasing with >= 2 nodes")
        for key in _ARRAYS:
            arr = getattr(self, key)
            if arr is not None and not np.all(np.isfinite(arr)):
                raise PlanFileError(f"plan field {key!r} contains NaN or inf")
        if abs(t[0]) > 1e-12 * max(1.0, abs(t[-1])):
            raise PlanFileError(f"plan field 't' must start at 0 (times are relative to the "
                                f"start of the plan), got t[0] = {float(t[0])!r}")
        if any(v is None for v in (self.p0, self.p_lb, self.p_ub)):
            return
        if np.any(self.p_lb >= self.p_ub) or np.any(self.p0 < self.p_lb) or \
                np.any(self.p0 > self.p_ub):
            raise PlanFileError(f"plan parameter interval inconsistent: need p_lb < p_ub and "
                                f"p_lb <= p0 <= p_ub, got p_lb={self.p_lb.tolist()}, "
                                f"p0={self.p0.tolist()}, p_ub={self.p_ub.tolist()}")


def _names(meta: dict, key: str, path) -> list[str]:
    v = meta.get(key)
    if not (isinstance(v, list) and all(isinstance(n, str) and n for n in v)):
        raise PlanFileError(f"{path}: meta {key!r} must be a list of names, got {v!r:.80}")
    if len(set(v)) != len(v):
        raise PlanFileError(f"{path}: meta {key!r} has duplicate names {v}")
    return list(v)


def _meta_fields(meta: dict, path) -> dict[str, Any]:
    """The :class:`Plan` fields of a file's meta document, each checked (type, range);
    :class:`PlanFileError` naming the entry otherwise."""
    case = meta.get("case")
    if not (isinstance(case, int) and not isinstance(case, bool) and 0 <= case <= 3):
        raise PlanFileError(f"{path}: meta 'case' must be an integer 0-3, got {case!r:.80}")
    method = meta.get("method")
    if method not in _METHODS:
        raise PlanFileError(f"{path}: meta 'method' must be one of {list(_METHODS)}, got "
                            f"{method!r:.80}")
    cost = meta.get("cost")
    if not (isinstance(cost, dict) and all(
            isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
            and np.isfinite(v) for k, v in cost.items())):
        raise PlanFileError(f"{path}: meta 'cost' must map names to finite numbers, got "
                            f"{cost!r:.80}")
    st = meta.get("stats")
    if not isinstance(st, dict):
        raise PlanFileError(f"{path}: meta 'stats' must be an object with status, "
                            f"iterations, solve_time_s, got {st!r:.80}")
    unknown = set(st) - {"status", "iterations", "solve_time_s", "success", "start", "starts"}
    if unknown:
        raise PlanFileError(f"{path}: meta 'stats' has unknown entries {sorted(unknown)}")
    status, it, wall = st.get("status"), st.get("iterations"), st.get("solve_time_s")
    success = st.get("success", True)
    if not (isinstance(status, str) and isinstance(it, int) and not isinstance(it, bool)
            and isinstance(wall, (int, float)) and not isinstance(wall, bool)
            and isinstance(success, bool)):
        raise PlanFileError(f"{path}: meta 'stats' must hold status (text), iterations "
                            f"(integer), solve_time_s (number), success (true/false), got "
                            f"{st!r:.120}")
    extra = {}
    for key in ("config", "versions"):
        v = meta.get(key, {})
        if not isinstance(v, dict):
            raise PlanFileError(f"{path}: meta {key!r} must be an object, got {v!r:.80}")
        extra[key] = v
    start, starts = st.get("start"), st.get("starts")
    if not (start is None or isinstance(start, str)) or not (
            starts is None or isinstance(starts, dict)):
        raise PlanFileError(f"{path}: meta 'stats': start must be a name and starts an "
                            f"object, got {start!r:.40}, {starts!r:.80}")
    cert = meta.get("certificate")
    if cert is not None and not (isinstance(cert, dict) and isinstance(cert.get("ok"), bool)):
        raise PlanFileError(f"{path}: meta 'certificate' must be an object with 'ok' "
                            f"(true/false), got {cert!r:.80}")
    return dict(case=case, method=method, state_names=_names(meta, "state_names", path),
                control_names=_names(meta, "control_names", path),
                parameter_names=_names(meta, "parameter_names", path),
                cost={k: float(v) for k, v in cost.items()},
                stats=SolverStats(status=status, iterations=it, solve_time_s=float(wall),
                                  success=success, start=start, starts=starts),
                certificate=cert, **extra)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)
