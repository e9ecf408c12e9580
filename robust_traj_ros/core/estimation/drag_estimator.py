"""Online estimator of the zero-lift drag coefficient ``CD0``.

A one-state extended Kalman filter modelled on ArduPilot's
``AP_Soaring/ExtendedKalmanFilter`` / ``EKF_Polar``: it learns a drag-polar
parameter from the specific-energy balance, only when the data are
informative, and clamps its estimate to a physical range.

Physics (point-mass fixed-wing model, spec section 7)
-----------------------------------------------------
Specific total energy ``E = g h + V^2/2`` obeys::

    dE/dt = p(CD0; V, C_L, delta_T) = V (T - D) / m,
    T = delta_T Tmax,   D = 0.5 rho V^2 S (CD0 + k C_L^2).

Lift does no work, so neither the bank angle ``mu`` nor the flight-path
angle ``gamma`` enter; ``CD0`` is observable whenever ``V > 0`` (the
sensitivity ``dp/dCD0 = -0.5 rho V^3 S / m`` grows with ``V^3``).

Measurement design (why block averages)
---------------------------------------
Differentiating noisy ``h``/``V`` samples sample-by-sample is hopeless: at
50 Hz with ``sigma_h = sigma_V = 0.05`` the per-sample energy noise is about
1 m^2/s^2, while a 5 % change of ``CD0 = 0.0105`` changes ``E`` by only
~0.003 m^2/s^2 per 20 ms sample.  Consecutive differences also share a sample
(MA(1) noise), so all they carry is the endpoint information.

Instead the samples are grouped in consecutive, contiguous blocks of
``window`` seconds.  For each block we average (i) the measured energy ``E``
and (ii) the model-predicted *cumulative* energy change ``C(t)`` obtained by
integrating ``p`` (trapezoidal rule, controls held from the previous sample)
from the start of the current contiguous chain of samples.  Because ``p`` is
affine in ``CD0`` (checked symbolically with CasADi at construction),
``C(t) = C0(t) + CD0 * Cs(t)`` where ``C0`` integrates ``p(CD0=0)`` and ``Cs``
integrates ``dp/dCD0``; both come from one CasADi function (value and
Jacobian).  When block ``j`` is complete the EKF is updated with::

    z        = mean_j(E)  - mean_{j-1}(E)
    h(CD0)   = [mean_j(C0) - mean_{j-1}(C0)] + CD0 [mean_j(Cs) - mean_{j-1}(Cs)]
    H        = dh/dCD0   (CasADi jacobian of the symbolic h)

Averaging over a block divides the sample energy noise variance by the
number of samples (50 at 50 Hz with the default ``window = 1 s``), and the
long baseline between block centroids gives a large sensitivity.  With
``sigma_h = sigma_V = 0.05`` at 50 Hz in a 15-19 m/s climb this reaches
~0.8 % RMS error (0.0105) / ~0.4 % (0.0195) after 8 s; 0.5 s blocks gave
~1 % / 0.55 %, 0.25 s blocks ~1.4 % / 1.1 % (tests/test_estimator.py).  ``R`` is the
propagated noise of the two block means (``sum(g^2 sigma_h^2 + V^2 sigma_V^2)/n^2`` each), plus
the effect of the ``V`` noise on the predicted integral, plus a white model
term ``(rate_model_sigma * baseline)^2``.

Consecutive block differences share a block, so their noise is MA(1) with
a negative lag-one correlation.  The filter treats it as white.  For the
same-sign gains produced here this makes the reported variance an *upper
bound* (conservative) of the real error variance: the errors of neighbouring
differences partly cancel (they telescope), so the actual accuracy is better
than ``sqrt(variance)`` suggests.

Gating
------
* Non-finite inputs and non-increasing time stamps are rejected (nothing
  changes, counted in ``stats``). With the caller's clock ``now``, a sample stamped more
  than ``future_tolerance`` ahead of it is rejected too (``rejected_future``), so it never
  becomes the time base that would make every later sample "out of order"; a time base
  already ahead of ``now`` by more than that (a clock reset, or samples given without
  ``now``) is dropped (``time_base_resets``) and the next sample starts a new chain.
* Every other sample advances time: ``P += process_noise_std^2 * dt``, at most
  ``((cd0_max - cd0_min) / 2)^2`` or the prior's variance if that is larger (the estimate
  is clamped to that range; a long gap or a clock jump forward would otherwise report a
  spread of the order of CD0 itself).
* The sample is learned from only if ``V >= v_floor``, ``delta_T`` lies in
  ``[0, 1]`` and the gap to the previous sample is ``<= max_dt``.  A
  non-informative sample breaks the chain of contiguous blocks (the partial
  block and the reference block are dropped); after a long gap the new sample
  seeds a fresh chain.
* A block measurement is fused only if it passes the innovation gate (below).
* After each update the estimate is clamped to ``[cd0_min, cd0_max]``.

Innovation gate
---------------
Before a block measurement is fused, its innovation ``y = z - h(CD0)`` is compared with
its predicted spread ``S = H P H + R`` (the innovation consistency test of PX4's EKF2 and
ArduPilot's navigation EKFs; ArduPilot's soaring filter, the model of this one, fuses every
measurement): a measurement whose normalized innovation squared
``y^2 / S`` exceeds ``innovation_gate^2`` is not fused. The estimate and its variance stay
as they are, the result says ``rejected: innovation ... sigma > innovation_gate``, and
``stats`` counts it (``gate_rejected``); :attr:`DragEstimator.last_innovation` is the latest
normalized innovation and :attr:`DragEstimator.gate_rejections` the current run of
refusals. Without the gate, energy data that no CD0 explains -- a vehicle that does not
move (a frozen state feed, a vehicle on the ground) fed flight controls, a thrust model
far off -- drag the estimate to the clamp ``cd0_max`` or ``cd0_min`` (a motionless
vehicle: at the first update).

Default 5 standard deviations (the usual gate of those filters). Measured without a gate
(the largest normalized innovation): the shipped flights (``fly_loop``, case 3 flight
plan, 5 s of hold, noise 0.05 m / 0.05 m/s, CD0 = 0.0105, 0.015, 0.0195, 200 seeds each,
28 measurements per flight) 3.7 sigma; noise-free 1.0 sigma; the same on the JSBSim
aircraft (30 seeds each) 4.3 sigma; the climbs of tests/test_estimator.py (300 seeds,
1 / 0.5 / 0.25 s blocks, the prior 30-50 % off) 3.4 / 4.1 / 4.3 sigma. The Monte Carlo
campaign (unmodelled mass and thrust errors) flies the same with and without the gate.
A motionless vehicle gives 90 sigma.

After ``gate_rejection_limit`` (default 5, 2.5 s of 0.5 s blocks) consecutive refusals the
variance is widened to the largest one time alone gives (the clamp range's half width
squared, or the prior's variance if larger; EKF2 likewise resets a state whose innovation
test keeps failing), and stays
there while the refusals go on (``gate_widened`` counts the runs). A run of refusals means
either the data fit no CD0 at all (the cases above) or the estimate is wrong and
overconfident (CD0 itself changed: icing, damage, a payload released). Keeping the estimate
and its variance would lock the second case out for good; widening lets it back in,
without letting the first one move the estimate: with the variance at the clamp range's
half width squared, a CD0 anywhere in the clamp range explains a measurement within about
2 sigma and is fused on the next block, while data that would need a CD0 more than
``innovation_gate`` of those wide standard deviations away are still refused (a motionless
vehicle: 32 sigma), the estimate kept. The widened variance is
what the estimate is then worth, and what is published (a controller that weights the
estimate by its confidence falls back towards p0). A gate below about 2 sigma would refuse
the widened filter's good data too.

Caveat: drag is a small part of the force balance of this aircraft (with
``delta_T >= 0.6``, ``T`` is ~40-70 N against ~1-3 N of drag), so any bias of
the thrust model maps almost directly into ``CD0`` (a 1 % thrust error is
roughly a 30-50 % ``CD0`` error).  The filter cannot separate the two.

This module imports no ROS code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Dict, Optional

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from robust_traj_ros.core.checks import FUTURE_TOLERANCE_S
from robust_traj_ros.core.model.model import Model

__all__ = ["EstimatorConfig", "EstimateResult", "DragEstimator", "ESTIMATED", "estimated_index"]

#: the uncertain parameter this EKF estimates (the others of a model stay at p0)
ESTIMATED = "CD0"
#: the smallest measurement variance R of an update (the smallest normal double): the
#: innovation variance H P H + R stays invertible when P has reached 0
_MIN_VARIANCE = float(np.finfo(float).tiny)
#: the innovation gate's default [standard deviations] (module docstring, Innovation gate)
INNOVATION_GATE = 5.0
#: consecutive gate rejections after which the variance is widened to the clamp range
GATE_REJECTION_LIMIT = 5
#: the largest ``gate_rejection_limit`` accepted
GATE_REJECTION_LIMIT_MAX = 1_000_000


def estimated_index(parameter_names) -> int:
    """The index of :data:`ESTIMATED` among a model's uncertain parameters."""
    names = list(parameter_names)
    if ESTIMATED not in names:
        raise ValueError(f"the problem has no uncertain parameter {ESTIMATED!r} (its "
                         f"uncertain parameters are {names})")
    return names.index(ESTIMATED)


@dataclass(frozen=True)
class EstimatorConfig:
    """Parameters of :class:`DragEstimator` (SI units).

    Airframe (spec Table 1): ``m, g, rho, S, k, Tmax``.
    Filter: ``cd0_initial`` (prior mean), ``cd0_sigma0`` (prior std),
    ``cd0_min``/``cd0_max`` (clamp range), ``process_noise_std`` (random walk
    std of ``CD0`` per sqrt(s)), ``v_floor`` (m/s, no learning below),
    ``max_dt`` (s, longer gaps restart the energy differencing), ``sigma_h``
    (m) and ``sigma_V`` (m/s) measurement noise stds of the state samples,
    ``rate_model_sigma`` (m^2/s^3, white model error of ``dE/dt``),
    ``window`` (s, averaging block length), ``future_tolerance`` (s: a sample stamped
    further ahead of the caller's clock ``now`` is refused, see :meth:`DragEstimator.update`),
    ``innovation_gate`` (standard deviations: a block measurement whose innovation is
    larger is not fused) and ``gate_rejection_limit`` (that many consecutive gate rejections
    widen the variance to the clamp range; see the module docstring, Innovation gate).
    """

    m: float = 6.0
    g: float = 9.81
    rho: float = 1.225
    S: float = 0.7
    k: float = 0.02
    Tmax: float = 70.632
    cd0_initial: float = 0.015
    cd0_sigma0: float = 0.005
    cd0_min: float = 0.0
    cd0_max: float = 0.1
    process_noise_std: float = 1e-5
    v_floor: float = 8.0
    max_dt: float = 0.1
    sigma_h: float = 0.05
    sigma_V: float = 0.05
    rate_model_sigma: float = 0.05
    window: float = 1.0
    future_tolerance: float = FUTURE_TOLERANCE_S
    innovation_gate: float = INNOVATION_GATE
    gate_rejection_limit: int = GATE_REJECTION_LIMIT

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                                 np.floating)):
                raise ValueError(f"{f.name} must be a finite real number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"{f.name} must be finite, got {value!r}")

        positive = ("m", "g", "rho", "S", "Tmax", "cd0_sigma0", "v_floor", "max_dt", "window",
                    "future_tolerance", "innovation_gate")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0 (allowed range (0, inf)), got "
                                 f"{getattr(self, name)!r}")
        non_negative = ("k", "process_noise_std", "sigma_h", "sigma_V", "rate_model_sigma",
                        "cd0_min")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0 (allowed range [0, inf)), got "
                                 f"{getattr(self, name)!r}")
        limit = self.gate_rejection_limit
        if not (isinstance(limit, (int, np.integer)) and 1 <= limit <= GATE_REJECTION_LIMIT_MAX):
            raise ValueError(f"gate_rejection_limit must be an integer in [1, "
                             f"{GATE_REJECTION_LIMIT_MAX}], got {limit!r}")
        if not self.cd0_min < self.cd0_max:
            raise ValueError(
                f"cd0_min must be < cd0_max (allowed cd0_min in [0, cd0_max)), "
                f"got cd0_min={self.cd0_min!r}, cd0_max={self.cd0_max!r}"
            )
        if not self.cd0_min <= self.cd0_initial <= self.cd0_max:
            raise ValueError(
                f"cd0_initial must lie in [cd0_min, cd0_max] = [{self.cd0_min}, {self.cd0_max}], "
                f"got {self.cd0_initial!r}"
            )
        if self.sigma_h == 0.0 and self.sigma_V == 0.0 and self.rate_model_sigma == 0.0:
            raise ValueError(
                "sigma_h, sigma_V, rate_model_sigma: at least one must be > 0 "
                "(measurement noise variance must be positive)"
            )


@dataclass(frozen=True)
class EstimateResult:
    """Outcome of one :meth:`DragEstimator.update` call.

    ``learned`` is True only when an EKF measurement update happened in this
    call; ``reason`` explains what happened ("updated", "rejected: ..." -- a bad sample, or
    a block measurement refused by the innovation gate --, "skipped: ...", "accumulating");
    ``clamped`` is True when the updated estimate had to be clamped to
    ``[cd0_min, cd0_max]``.
    """

    t: float
    cd0: float
    variance: float
    learned: bool
    reason: str
    clamped: bool


class _Block:
    """Running sums of one averaging block."""

    __slots__ = ("n", "t0", "t_sum", "e_sum", "c0_sum", "cs_sum", "e_var_sum", "pred_var_sum")

    def __init__(self, t0: float) -> None:
        self.n = 0
        self.t0 = t0
        self.t_sum = 0.0
        self.e_sum = 0.0
        self.c0_sum = 0.0
        self.cs_sum = 0.0
        self.e_var_sum = 0.0
        self.pred_var_sum = 0.0

    def add(self, t: float, e: float, c0: float, cs: float, e_var: float, pred_var: float) -> None:
        self.n += 1
        self.t_sum += t
        self.e_sum += e
        self.c0_sum += c0
        self.cs_sum += cs
        self.e_var_sum += e_var
        self.pred_var_sum += pred_var

    def mean_t(self) -> float:
        return self.t_sum / self.n

    def mean_e(self) -> float:
        return self.e_sum / self.n

    def mean_c0(self) -> float:
        return self.c0_sum / self.n

    def mean_cs(self) -> float:
        return self.cs_sum / self.n

    def var_mean_e(self) -> float:
        return self.e_var_sum / (self.n * self.n)

    def var_pred(self) -> float:
        # Each integrand sample enters the difference of block means with a
        # triangular weight (r/n) dt; the mean of the squared weights is ~1/3.
        return self.pred_var_sum / 3.0


class DragEstimator:
    """One-state EKF estimating ``CD0`` from the specific-energy balance.

    Call :meth:`update` at every state sample with the controls applied from
    that sample on (zero-order hold until the next sample).

    ``stats`` counts samples: ``accepted`` (chained for learning),
    ``rejected_nan`` (non-finite or implausible input), ``rejected_out_of_order``,
    ``rejected_future`` (stamped ahead of ``now``), ``skipped_uninformative``
    (low ``V``, unknown thrust, or a gap > ``max_dt`` -- that sample seeds a
    new chain), plus ``time_base_resets``, ``updates`` (EKF measurement updates),
    ``clamped``, ``gate_rejected`` (block measurements refused by the innovation gate) and
    ``gate_widened`` (runs of ``gate_rejection_limit`` refusals that widened the variance).
    """

    def __init__(self, config: Optional[EstimatorConfig] = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        c = self.config

        # --- CasADi model, built once -----------------------------------
        cd0 = ca.SX.sym("cd0")
        V = ca.SX.sym("V")
        CL = ca.SX.sym("C_L")
        dT = ca.SX.sym("delta_T")
        thrust = dT * c.Tmax
        drag = 0.5 * c.rho * V**2 * c.S * (cd0 + c.k * CL**2)
        rate = V * (thrust - drag) / c.m  # dE/dt
        rate_cd0 = ca.jacobian(rate, cd0)
        if ca.depends_on(rate_cd0, cd0):  # pragma: no cover - model invariant
            raise RuntimeError("energy rate is not affine in CD0; block decomposition invalid")
        self._rate_fn = ca.Function(
            "energy_rate",
            [cd0, V, CL, dT],
            [rate, rate_cd0, ca.jacobian(rate, V)],
            ["cd0", "V", "C_L", "delta_T"],
            ["p", "dp_dcd0", "dp_dV"],
        )
        # Block measurement h(CD0) = dC0 + CD0 * dCs and its Jacobian.
        dC0 = ca.SX.sym("dC0")
        dCs = ca.SX.sym("dCs")
        h_expr = dC0 + cd0 * dCs
        self._meas_fn = ca.Function(
            "block_energy_change",
            [cd0, dC0, dCs],
            [h_expr, ca.jacobian(h_expr, cd0)],
            ["cd0", "dC0", "dCs"],
            ["h", "H"],
        )

        self._ekf = ExtendedKalmanFilter(dim_x=1, dim_z=1)
        self._ekf.F = np.eye(1)
        self.stats: Dict[str, int] = {}
        self.reset()

    # ------------------------------------------------------------------ API
    @property
    def cd0(self) -> float:
        """Current estimate of ``CD0``."""
        return float(self._ekf.x[0, 0])

    @property
    def variance(self) -> float:
        """Current (conservative) variance of the ``CD0`` estimate."""
        return float(self._ekf.P[0, 0])

    @property
    def gate_rejections(self) -> int:
        """How many block measurements in a row the innovation gate has refused (0 after
        a fused one)."""
        return self._gate_run

    @property
    def last_innovation(self) -> Optional[float]:
        """The normalized innovation |y| / sqrt(H P H + R) of the latest block measurement
        [standard deviations] (None before the first): what the gate compares."""
        return self._last_innovation

    def reset(self, cd0: Optional[float] = None, sigma: Optional[float] = None) -> None:
        """Re-initialize the estimate (default: config prior), the time base
        and the energy chain.  ``stats`` are reset too."""
        c = self.config
        cd0 = c.cd0_initial if cd0 is None else cd0
        sigma = c.cd0_sigma0 if sigma is None else sigma
        if not (isinstance(cd0, (int, float, np.integer, np.floating)) and math.isfinite(cd0)
                and c.cd0_min <= cd0 <= c.cd0_max):
            raise ValueError(f"cd0 must be finite and in [cd0_min, cd0_max] = [{c.cd0_min}, "
                             f"{c.cd0_max}], got {cd0!r}")
        if not (isinstance(sigma, (int, float, np.integer, np.floating)) and math.isfinite(sigma)
                and sigma > 0):
            raise ValueError(f"sigma must be finite and > 0 (allowed range (0, inf)), got "
                             f"{sigma!r}")
        self._ekf.x = np.array([[float(cd0)]])
        self._ekf.P = np.array([[float(sigma) ** 2]])
        self._ekf.Q = np.zeros((1, 1))
        #: the largest variance time alone gives: the clamp range's half width squared
        #: (or the prior's, if wider)
        self._variance_cap = max(((c.cd0_max - c.cd0_min) / 2) ** 2, float(sigma) ** 2)
        self._last_t: Optional[float] = None
        self._reset_chain()
        self.stats = {
            "accepted": 0,
            "rejected_nan": 0,
            "rejected_out_of_order": 0,
            "rejected_future": 0,
            "time_base_resets": 0,
            "skipped_uninformative": 0,
            "updates": 0,
            "clamped": 0,
            "gate_rejected": 0,
            "gate_widened": 0,
        }
        self._gate_run = 0
        self._last_innovation: Optional[float] = None

    def update(self, t: float, h: float, V: float, C_L: float, delta_T: float,
               gamma: Optional[float] = None, now: Optional[float] = None) -> EstimateResult:
        """Process one state sample (time ``t`` [s], altitude ``h`` [m], airspeed
        ``V`` [m/s]) with the controls ``C_L``, ``delta_T`` applied from ``t``
        on.  ``gamma`` is optional and unused by the energy balance (it is only
        checked for finiteness).  ``now``: the caller's clock [s] (same time base as
        ``t``), if it has one: samples stamped more than ``future_tolerance`` ahead are
        rejected (see Gating).  Never raises on bad data; always returns an
        :class:`EstimateResult`."""
        values = {"t": t, "h": h, "V": V, "C_L": C_L, "delta_T": delta_T}
        if gamma is not None:
            values["gamma"] = gamma
        for name, value in values.items():
            try:
                ok = math.isfinite(float(value))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                self.stats["rejected_nan"] += 1
                return self._result(t, False, f"rejected: non-finite input {name}={value!r}",
                                    False)
        t, h, V, C_L, delta_T = (float(values[n]) for n in ("t", "h", "V", "C_L", "delta_T"))
        # finite but physically absurd values would overflow the filter's squares
        for name, value, bound in (("h", h, 1e6), ("V", V, 1e4), ("C_L", C_L, 1e3),
                                   ("delta_T", delta_T, 1e3)):
            if abs(value) > bound:
                self.stats["rejected_nan"] += 1
                return self._result(t, False, f"rejected: implausible input {name}={value!r} "
                                    f"(|{name}| <= {bound:g})", False)

        try:
            now = None if now is None else float(now)
        except (TypeError, ValueError):
            now = None
        if now is not None and math.isfinite(now):
            tol = self.config.future_tolerance
            if t > now + tol:
                self.stats["rejected_future"] += 1
                return self._result(t, False, f"rejected: time t={t} is more than {tol:g} s "
                                    f"ahead of now={now}", False)
            if self._last_t is not None and self._last_t > now + tol:
                self._last_t = None            # a time base in the future: start afresh
                self._reset_chain()
                self.stats["time_base_resets"] += 1
        if self._last_t is not None and t <= self._last_t:
            self.stats["rejected_out_of_order"] += 1
            return self._result(t, False, f"rejected: out-of-order time t={t} <= last "
                                f"t={self._last_t}", False)

        c = self.config
        dt = None if self._last_t is None else t - self._last_t
        if dt is not None:
            self._ekf.Q = np.array([[c.process_noise_std ** 2 * dt]])
            self._ekf.predict()
            if self._ekf.P[0, 0] > self._variance_cap:   # a long gap, a clock jump forward
                self._ekf.P = np.array([[self._variance_cap]])
        self._last_t = t

        if V < c.v_floor:
            self._reset_chain()
            self.stats["skipped_uninformative"] += 1
            return self._result(t, False, f"skipped: V={V:.3g} < v_floor={c.v_floor:.3g}", False)
        if not 0.0 <= delta_T <= 1.0:
            self._reset_chain()
            self.stats["skipped_uninformative"] += 1
            return self._result(t, False, f"skipped: delta_T={delta_T!r} outside [0, 1] "
                                "(thrust unknown)", False)
        if dt is not None and dt > c.max_dt and self._prev is not None:
            self._reset_chain()
            self._add_sample(t, h, V, C_L, delta_T)
            self.stats["skipped_uninformative"] += 1
            return self._result(
                t, False, f"skipped: gap dt={dt:.3g} > max_dt={c.max_dt:.3g}, energy "
                "differencing re-initialized", False
            )

        self.stats["accepted"] += 1
        block = self._add_sample(t, h, V, C_L, delta_T)
        if block is None:
            return self._result(t, False, "accumulating", False)
        if self._ref_block is None:
            self._ref_block = block
            return self._result(t, False, "accumulating (first reference block)", False)
        ref, self._ref_block = self._ref_block, block
        return self._measurement_update(t, ref, block)

    # ------------------------------------------------------------ internals
    def _result(self, t: float, learned: bool, reason: str, clamped: bool) -> EstimateResult:
        try:
            t = float(t)
        except (TypeError, ValueError):
            t = float("nan")
        return EstimateResult(t=t, cd0=self.cd0, variance=self.variance, learned=learned,
                              reason=reason, clamped=clamped)

    def _reset_chain(self) -> None:
        self._prev = None  # (t, V, C_L, delta_T) of the previous chained sample
        self._c0 = 0.0
        self._cs = 0.0
        self._block: Optional[_Block] = None
        self._ref_block: Optional[_Block] = None

    def _rate(self, V: float, C_L: float, delta_T: float):
        p0, p_cd0, p_v = self._rate_fn(0.0, V, C_L, delta_T)
        return float(p0), float(p_cd0), float(p_v)

    def _add_sample(self, t: float, h: float, V: float, C_L: float,
                    delta_T: float) -> Optional[_Block]:
        """Chain the sample; return the block it completed, if any."""
        c = self.config
        pred_var = 0.0
        if self._prev is not None:
            t_p, V_p, CL_p, dT_p = self._prev
            dt = t - t_p
            # controls held from the previous sample over [t_p, t]
            a0, as_, av = self._rate(V_p, CL_p, dT_p)
            b0, bs, bv = self._rate(V, CL_p, dT_p)
            self._c0 += 0.5 * dt * (a0 + b0)
            self._cs += 0.5 * dt * (as_ + bs)
            pred_var = (0.5 * dt * (abs(av) + abs(bv)) * c.sigma_V) ** 2
        self._prev = (t, V, C_L, delta_T)

        if self._block is None:
            self._block = _Block(t)
        e = c.g * h + 0.5 * V * V
        e_var = (c.g * c.sigma_h) ** 2 + (V * c.sigma_V) ** 2
        self._block.add(t, e, self._c0, self._cs, e_var, pred_var)
        typical_dt = 0.0 if self._block.n < 2 else (t - self._block.t0) / (self._block.n - 1)
        if self._block.n >= 2 and (t - self._block.t0) + typical_dt >= c.window * (1.0 - 1e-9):
            done, self._block = self._block, None
            return done
        return None

    def _measurement_update(self, t: float, ref: _Block, cur: _Block) -> EstimateResult:
        c = self.config
        z = cur.mean_e() - ref.mean_e()
        d_c0 = cur.mean_c0() - ref.mean_c0()
        d_cs = cur.mean_cs() - ref.mean_cs()
        baseline = cur.mean_t() - ref.mean_t()
        R = (ref.var_mean_e() + cur.var_mean_e() + ref.var_pred() + cur.var_pred()
             + (c.rate_model_sigma * baseline) ** 2)
        # noise stds whose squares underflow (1e-170) give R = 0: the first update then
        # takes P to 0 and the next one would invert H P H + R = 0 (LinAlgError)
        R = max(R, _MIN_VARIANCE)

        meas = self._meas_fn

        def hx(x):
            return np.array([[float(meas(x[0, 0], d_c0, d_cs)[0])]])

        def h_jac(x):
            return np.array([[float(meas(x[0, 0], d_c0, d_cs)[1])]])

        # innovation test before fusing (EKF2's style): y = z - h(x), S = H P H + R
        h0, H = (float(v) for v in meas(self.cd0, d_c0, d_cs))
        y = z - h0
        nis = y * y / (H * H * self.variance + R)
        self._last_innovation = math.sqrt(nis)
        gate = c.innovation_gate
        if not nis <= gate * gate:                   # (a NaN ratio is not fused either)
            return self._gate_rejection(t, self._last_innovation)
        self._gate_run = 0

        self._ekf.update(np.array([[z]]), h_jac, hx, R=np.array([[R]]))
        self.stats["updates"] += 1

        x = self.cd0
        clamped = False
        if x < c.cd0_min or x > c.cd0_max:
            self._ekf.x = np.array([[min(max(x, c.cd0_min), c.cd0_max)]])
            clamped = True
            self.stats["clamped"] += 1
        reason = "updated" + (f" (clamped from {x:.5g})" if clamped else "")
        return self._result(t, True, reason, clamped)


    def _gate_rejection(self, t: float, sigmas: float) -> EstimateResult:
        """A block measurement refused by the innovation gate: the estimate is kept; the
        ``gate_rejection_limit``-th consecutive one (and every one after it) widens the
        variance to the clamp range (module docstring, Innovation gate)."""
        c = self.config
        self._gate_run += 1
        self.stats["gate_rejected"] += 1
        reason = (f"rejected: innovation {sigmas:.3g} sigma > innovation_gate = "
                  f"{c.innovation_gate:g} sigma, not fused ({self._gate_run} in a row)")
        if self._gate_run >= c.gate_rejection_limit:
            if self._gate_run == c.gate_rejection_limit:
                self.stats["gate_widened"] += 1
            self._ekf.P = np.array([[max(self.variance, self._variance_cap)]])
            reason += ": estimate kept, variance widened to the clamp range"
        else:
            reason += ": estimate kept"
        return self._result(t, False, reason, False)


def estimator_config(model: Model, **overrides) -> EstimatorConfig:
    """EKF settings from a UAV model: Table 1 constants (an uncertain one at its nominal
    value, p0: the energy balance takes m and Tmax at their nominal values, docs/method.md
    section 10), prior = p0 with sigma = P's half width, clamp range P widened by its width
    on each side, 0.5 s energy blocks."""
    q = model.parameters[estimated_index(model.parameter_names)]
    c = {**model.constants, **{p.name: p.nominal for p in model.parameters}}
    width = q.upper - q.lower
    values = dict(m=c["m"], g=c["g"], rho=c["rho"], S=c["S"], k=c["k"], Tmax=c["Tmax"],
                  cd0_initial=q.nominal, cd0_sigma0=q.half_width,
                  cd0_min=max(0.0, q.lower - width), cd0_max=q.upper + width, window=0.5)
    values.update(overrides)
    return EstimatorConfig(**values)
