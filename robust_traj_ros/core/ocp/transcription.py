"""Transcriptions: how the continuous OCP of :mod:`.description` becomes finite.

A transcription is an object passed to :class:`~.robust_ocp.RobustOCP`; each one says,
for a uniform grid t_k = k h, h = tf / N, with piecewise-linear controls and gains:

* which collocation points an interval has besides its two nodes (variables
  ``x_mid``, ``S_mid`` for Hermite-Simpson);
* the defects that tie a differential variable y (the state x with y' = f, (2), and
  the sensitivity S with y' = Sdot, (3) or (9)) to its derivative across an interval;
* the quadrature of an integrand over an interval (the sensitivity cost and the
  Lagrange term of (1));
* the initial guess of its interior points and the data its plans carry for the
  interpolation of x(t) and S(t) between nodes (:class:`~.plan.Plan`).

The rest of the NLP (bounds, rate limits, gain bounds, worst-case constraints, path
constraints and boundary conditions at the nodes, the Mayer term) is the same for every
transcription (:mod:`.nlp`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, ClassVar, Optional, Sequence

import casadi as ca
import numpy as np

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.ocp.description import RobustProblem


@dataclass
class Point:
    """The symbols at one collocation point: state, control, sensitivity and gain (None
    where the case has none) and the right-hand sides f (2) and Sdot (3)/(9) there."""

    x: ca.SX
    u: ca.SX
    S: Optional[ca.SX]
    K: Optional[ca.SX]
    f: ca.SX
    Sdot: Optional[ca.SX]


#: (x, u, S, K, G) -> (f, Sdot), see :meth:`RobustProblem.rhs`
RhsFn = Callable[..., tuple]


@dataclass(frozen=True)
class Transcription:
    """Base of the transcriptions; a subclass defines the interval's collocation."""

    #: the name in ``ocp.method`` and in plan files (:attr:`Plan.method`)
    name: ClassVar[str] = ""
    #: one interior collocation point per interval, its variables ``x_mid``, ``S_mid``
    has_midpoints: ClassVar[bool] = False

    # ----------------------------------------------------------- symbolic (NLP)
    def interior(self, a: Point, b: Point, x_mid: Optional[ca.SX], S_mid: Optional[ca.SX],
                 rhs: RhsFn) -> list[Point]:
        """The interval's interior collocation points between nodes a and b."""
        return []

    def defects(self, h, y0, y1, dy0, dy1, interior: Sequence[tuple]) -> list[ca.SX]:
        """Defects (= 0) of a differential variable y over one interval from its values
        y0, y1 and derivatives dy0, dy1 at the nodes and (y, dy) at the interior points."""
        raise NotImplementedError

    def quadrature(self, h, l0, l1, interior: Sequence[ca.SX]) -> ca.SX:
        """int over one interval of an integrand with values l0, l1 at the nodes and
        ``interior`` at the interior points."""
        raise NotImplementedError

    # ------------------------------------------------------------ numeric (guess, plan)
    def interior_times(self, t: np.ndarray) -> Optional[np.ndarray]:
        """Times of the interior points of the grid t (None: there are none)."""
        return None

    def interior_guess(self, Y: np.ndarray) -> Optional[np.ndarray]:
        """Interior-point guess from node values Y (None: there are none)."""
        return None

    def plan_data(self, problem: RobustProblem, vals: dict, K: Optional[np.ndarray]) -> dict:
        """The plan's fields for interpolating between nodes beyond x, xdot, S, Sdot at
        the nodes (``K``: the gains per node)."""
        return {}


@dataclass(frozen=True)
class Trapezoidal(Transcription):
    """Trapezoidal collocation (the article's): per interval

        y_{k+1} - y_k - h/2 (y'_k + y'_{k+1}) = 0,
        int l dt ~ h/2 (l_k + l_{k+1});

    the plan interpolates x and S quadratically with the collocated derivatives at the
    nodes."""

    name: ClassVar[str] = "trapezoidal"

    def defects(self, h, y0, y1, dy0, dy1, interior=()):
        return [y1 - y0 - h / 2 * (dy0 + dy1)]

    def quadrature(self, h, l0, l1, interior=()):
        return h / 2 * (l0 + l1)


@dataclass(frozen=True)
class HermiteSimpson(Transcription):
    """Hermite-Simpson collocation in separated form (Betts, Practical Methods for
    Optimal Control, sec. 4.6): a midpoint y_m per interval with

        y_m - (y_k + y_{k+1}) / 2 - h/8 (y'_k - y'_{k+1}) = 0,
        y_{k+1} - y_k - h/6 (y'_k + 4 y'_m + y'_{k+1}) = 0,
        int l dt ~ h/6 (l_k + 4 l_m + l_{k+1}) (Simpson);

    the controls and gains at the midpoint are the mean of the nodes' (piecewise
    linear), and so is the update gain G = K S of case 3 (:meth:`Plan.update_gain`, the
    flown (13); :attr:`RobustProblem.flies_update_gain`); the plan interpolates x and S by
    cubics through the nodes with the derivatives at nodes and midpoint."""

    name: ClassVar[str] = "hermite-simpson"
    has_midpoints: ClassVar[bool] = True

    def interior(self, a, b, x_mid, S_mid, rhs):
        um = (a.u + b.u) / 2                        # piecewise-linear controls
        Km = (a.K + b.K) / 2 if a.K is not None else None
        Gm = (a.K @ a.S + b.K @ b.S) / 2 if a.K is not None else None
        fm, Sdm = rhs(x_mid, um, S_mid, Km, Gm)
        return [Point(x_mid, um, S_mid, Km, fm, Sdm)]

    def defects(self, h, y0, y1, dy0, dy1, interior):
        (ym, dym), = interior
        return [ym - (y0 + y1) / 2 - h / 8 * (dy0 - dy1),
                y1 - y0 - h / 6 * (dy0 + 4 * dym + dy1)]

    def quadrature(self, h, l0, l1, interior):
        lm, = interior
        return h / 6 * (l0 + 4 * lm + l1)

    def interior_times(self, t):
        return 0.5 * (t[:-1] + t[1:])

    def interior_guess(self, Y):
        return 0.5 * (Y[:-1] + Y[1:])

    def plan_data(self, problem, vals, K):
        m, N = problem.model, problem.N
        U, Xm = vals["u"], vals["x_mid"]
        Um = 0.5 * (U[:-1] + U[1:])
        d = m.derivatives_along(Xm, Um, m.p0)     # f and its Jacobians, one mapped call
        out = {"x_mid": Xm, "xdot_mid": d[0]}
        if "S_mid" in vals:
            Sm = vals["S_mid"]
            Km = 0.5 * (K[:-1] + K[1:]) if K is not None else None
            Gm = None
            if K is not None and problem.flies_update_gain:
                G = np.einsum("kij,kjl->kil", K, vals["S"])
                Gm = 0.5 * (G[:-1] + G[1:])
            out["S_mid"] = Sm
            out["Sdot_mid"] = np.array([
                problem.rates([v[k] for v in d], Sm[k], None if Km is None else Km[k],
                              None if Gm is None else Gm[k])[1] for k in range(N)])
        return out


#: the transcriptions by name (``ocp.method``)
TRANSCRIPTIONS: dict[str, type[Transcription]] = {
    Trapezoidal.name: Trapezoidal, HermiteSimpson.name: HermiteSimpson}


def transcription_for(method: str) -> Transcription:
    """The transcription object of an ``ocp.method`` name."""
    try:
        return TRANSCRIPTIONS[method]()
    except KeyError:
        raise ConfigError(f"ocp.method: {method!r} is not a transcription; expected one of "
                          f"{sorted(TRANSCRIPTIONS)}") from None
