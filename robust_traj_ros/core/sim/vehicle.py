"""A ROS-free vehicle simulator: the model ``xdot = f(x, u; p_true)`` under held controls.

:class:`VehicleSim` integrates a :class:`~.model.Model` with fixed-step classical RK4 at a
step ``dt``. A control is *held* (zero-order hold) over each call of :meth:`VehicleSim.step`
and saturated to the model's control bounds first, as real actuators would. Rate limits are
the controller's business (the applied controls it sends already obey them); the simulator
only saturates.

Measurements (:meth:`VehicleSim.measure`) are the true state plus optional, seeded, white
Gaussian noise (one standard deviation per state), so a run is reproducible bit for bit.

The integrator stops at the first non-finite or out-of-domain state (for the UAV: ``V`` at
or below ``v_min``, where eqs. (19), (20) divide by ``V``, or the altitude ``h`` at or below
the ground at h = 0, where the JSBSim vehicle also stops) and reports why in
:attr:`VehicleSim.failure`; further steps keep the last good state. This module imports no
ROS code; :mod:`robust_traj_ros.nodes.sim_uav` wraps it.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import casadi as ca
import numpy as np

from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.model.trim import trim_control  # noqa: F401  (re-exported: the sim holds trim before a command)

__all__ = ["VehicleBase", "VehicleSim", "VehicleError", "check_noise_std", "check_vector",
           "trim_control", "GROUND_H", "PHYSICS_RATE_HZ", "physics_steps", "whole_steps"]

#: a flown loop's physics (RK4) rate is the smallest whole multiple of its control rate at
#: or above this [Hz]: 500 Hz (10 steps of 2 ms) for the shipped 50 Hz
PHYSICS_RATE_HZ = 500.0

#: the ground [m]: a vehicle whose altitude ``h`` reaches it has crashed (as the JSBSim
#: vehicle's, whose ground is its altitude 0); the OCP's own bound on h is a plan's business
GROUND_H = 0.0


def physics_steps(control_rate_hz: float) -> int:
    """RK4 steps per control period of a flown loop (:data:`PHYSICS_RATE_HZ`). A period must
    be whole steps: the vehicle advances whole steps, and a period of 2.5 steps of a fixed
    2 ms would be flown as 2 (the simulated aircraft 20 % behind the controller's clock)."""
    rate = float(control_rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise VehicleError(f"control rate: must be a finite rate > 0 Hz, got {control_rate_hz!r}")
    return max(1, math.ceil(PHYSICS_RATE_HZ / rate - 1e-9))


def whole_steps(period: float, dt: float) -> Optional[int]:
    """The number of steps of ``dt`` in a control ``period`` if it is whole (at least one,
    to 1e-9 relative), else None: the vehicle advances whole steps, so a loop must not
    pass it a fractional period."""
    steps = float(period) / float(dt) if dt > 0 else math.nan
    if not math.isfinite(steps):
        return None
    n = round(steps)
    return n if n >= 1 and abs(steps - n) <= 1e-9 * steps else None


class VehicleError(ValueError):
    """Invalid simulator arguments (shapes, non-finite values, non-positive step)."""


def check_vector(name: str, v, n: int, error: type = VehicleError) -> np.ndarray:
    """``v`` as n finite floats (``noise_std``: one value stands for all); ``error``
    naming ``name`` otherwise."""
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 1 and n > 1 and name == "noise_std":
        a = np.full(n, float(a[0]))
    if a.size != n:
        raise error(f"{name}: expected {n} value(s), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise error(f"{name}: values must be finite, got {a.tolist()}")
    return a



def check_noise_std(noise_std, model: Model, error: type = VehicleError) -> Optional[np.ndarray]:
    """The measurement noise std per state: None, one value for all, one per state, or a
    mapping state name -> std (the others 0); each finite and >= 0."""
    if isinstance(noise_std, Mapping):
        unknown = sorted(set(noise_std) - set(model.state_names))
        if unknown:
            raise error(f"noise_std: unknown state(s) {unknown}; allowed {model.state_names}")
        noise_std = [float(noise_std.get(n, 0.0)) for n in model.state_names]
    out = None if noise_std is None else check_vector("noise_std", noise_std, model.nx, error)
    if out is not None and np.any(out < 0):
        raise error("noise_std: standard deviations must be >= 0")
    return out


class VehicleBase:
    """What every vehicle of the flown loop shares (this module's RK4 point mass, the
    JSBSim aircraft): simulated time, the failure flag, saturation to the model's bounds,
    hold durations in steps and the seeded measurement. A subclass sets ``model``,
    ``dt``, ``t0``, ``steps``, ``x``, ``noise_std``, ``_rng`` and its ``error`` type; a
    failure is recorded by :meth:`fail` (and cleared by setting :attr:`failure_t` and
    :attr:`failure_reason` to None)."""

    error: type = VehicleError
    #: the simulated time [s] and the reason of the failure (None while :attr:`ok`)
    failure_t: Optional[float] = None
    failure_reason: Optional[str] = None

    @property
    def t(self) -> float:
        """Simulated time [s] (``t0 + steps * dt``)."""
        return self.t0 + self.steps * self.dt

    @property
    def failure(self) -> Optional[str]:
        """``"t=... s: reason"`` of the failure, None while :attr:`ok`."""
        if self.failure_reason is None:
            return None
        return f"t={self.failure_t:.4f} s: {self.failure_reason}"

    @property
    def ok(self) -> bool:
        return self.failure_reason is None

    def fail(self, t: float, reason: str) -> None:
        """Stop at a state that cannot be flown (:attr:`failure_t`, :attr:`failure_reason`,
        :attr:`failure`)."""
        self.failure_t, self.failure_reason = float(t), reason

    def saturate(self, u) -> np.ndarray:
        """Clip a command to the model's control bounds (NaN entries raise)."""
        u = np.asarray(u, float).reshape(-1)
        if u.size != self.model.nu:
            raise self.error(f"u: expected {self.model.nu} control(s), got {u.size}")
        if not np.all(np.isfinite(u)):
            raise self.error(f"u: values must be finite, got {u.tolist()}")
        return np.clip(u, self.model.u_lb, self.model.u_ub)

    def steps_for(self, duration: float) -> int:
        if not (math.isfinite(duration) and duration >= 0):
            raise self.error(f"duration: must be finite and >= 0, got {duration!r}")
        return int(round(duration / self.dt))

    def measure(self) -> np.ndarray:
        """The state with the seeded measurement noise added (the true state without noise)."""
        if self.noise_std is None:
            return self.x.copy()
        return self.x + self._rng.normal(0.0, 1.0, self.model.nx) * self.noise_std


class VehicleSim(VehicleBase):
    """Fixed-step RK4 integration of ``model`` at the true parameter ``p_true``.

    >>> sim = VehicleSim(model, p_true=[0.0105], x0=plan.x[0], dt=0.002, noise_std=None)
    >>> sim.step(u, 0.02)         # hold u (saturated) for 20 ms = 10 RK4 steps
    >>> y = sim.measure()         # state + seeded noise

    ``duration`` is rounded to a whole number of steps of ``dt``; the simulated time
    :attr:`t` advances by exactly that many steps (``steps * dt``, no drift: it is kept as
    an integer step count).
    """

    def __init__(self, model: Model, p_true, x0, dt: float,
                 noise_std: Optional[Sequence[float] | float | Mapping[str, float]] = None,
                 seed: int = 0, v_min: float = 0.1, t0: float = 0.0):
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise VehicleError(f"dt: must be a finite number > 0, got {dt!r}")
        self.model = model
        self.dt = float(dt)
        self.p_true = check_vector("p_true", p_true, model.np)
        names = model.state_names
        self._iv = names.index("V") if "V" in names else None
        self._ih = names.index("h") if "h" in names else None
        self.x0 = self._check_x0(x0)
        self.noise_std = check_noise_std(noise_std, model)
        self.seed = int(seed)
        self.v_min = float(v_min)
        self.t0 = float(t0)
        self._rk4 = self._build_step()
        self._multi_cache: dict[int, ca.Function] = {}
        self.reset()

    def _build_step(self) -> ca.Function:
        m, h = self.model, self.dt
        x = ca.SX.sym("x", m.nx)
        u = ca.SX.sym("u", m.nu)
        p = ca.SX.sym("p", m.np)
        k1 = m.f(x, u, p)
        k2 = m.f(x + h / 2 * k1, u, p)
        k3 = m.f(x + h / 2 * k2, u, p)
        k4 = m.f(x + h * k3, u, p)
        return ca.Function("rk4_step", [x, u, p], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])

    def _multi(self, n: int) -> ca.Function:
        fn = self._multi_cache.get(n)
        if fn is None:
            x = ca.SX.sym("x", self.model.nx)
            u = ca.SX.sym("u", self.model.nu)
            p = ca.SX.sym("p", self.model.np)
            xs, states = x, []
            for _ in range(n):
                xs = self._rk4(xs, u, p)
                states.append(xs)
            fn = ca.Function(f"rk4_{n}_steps", [x, u, p], [ca.horzcat(*states)])
            if len(self._multi_cache) > 16:
                self._multi_cache.clear()
            self._multi_cache[n] = fn
        return fn

    # ----------------------------------------------------------------- state
    def reset(self, x0=None) -> None:
        """Back to the initial state (or ``x0``), time ``t0``, the noise generator re-seeded."""
        if x0 is not None:
            self.x0 = self._check_x0(x0)
        self.x = self.x0.copy()
        self.steps = 0
        self.failure_t = self.failure_reason = None
        self.u_applied = np.full(self.model.nu, np.nan)
        self._rng = np.random.default_rng(self.seed)

    def _check_x0(self, x0) -> np.ndarray:
        """``x0`` as n finite floats, not below the ground (:data:`GROUND_H`)."""
        x0 = check_vector("x0", x0, self.model.nx)
        if self._ih is not None and x0[self._ih] < GROUND_H:
            raise VehicleError(f"x0: h={x0[self._ih]:.4g} m is below the ground "
                               f"(h >= {GROUND_H:g} m)")
        return x0

    def step(self, u, duration: float) -> np.ndarray:
        """Hold ``u`` (saturated to the bounds) for ``duration`` seconds; return the state.

        After a failure (see :attr:`failure`) the state is frozen but time still advances.
        """
        n = self.steps_for(duration)
        ua = self.saturate(u)
        self.u_applied = ua
        if self.failure is None and n > 1:
            # fast path: the n steps as one unrolled CasADi call (every step's state, each
            # checked: a state out of the domain in between is a failure however the caller
            # splits the flight); on any problem redo them one by one to locate the step
            xs = np.array(self._multi(n)(self.x, ua, self.p_true))
            if self._in_domain(xs):
                self.x = xs[:, -1].copy()
                self.steps += n
                return self.x.copy()
        for _ in range(n):
            if self.failure is None:
                xn = np.array(self._rk4(self.x, ua, self.p_true)).ravel()
                reason = self._check(xn)
                if reason is None:
                    self.x = xn
                else:
                    self.fail(self.t + self.dt, reason)
            self.steps += 1
        return self.x.copy()

    def hold(self, u, duration: float) -> np.ndarray:
        """Let ``duration`` pass with the vehicle held at its state (e.g. on a launch rail);
        ``u`` (saturated) is recorded as the applied control."""
        n = self.steps_for(duration)
        self.u_applied = self.saturate(u)
        self.steps += n
        return self.x.copy()

    def _in_domain(self, xs: np.ndarray) -> bool:
        """Is every state (the columns of ``xs``) finite and within the model's domain?"""
        return bool(np.all(np.isfinite(xs))
                    and (self._iv is None or np.all(xs[self._iv] > self.v_min))
                    and (self._ih is None or np.all(xs[self._ih] > GROUND_H)))

    def _check(self, xn: np.ndarray) -> Optional[str]:
        """Why the state ``xn`` is out of the domain (:meth:`_in_domain`), or None."""
        if self._in_domain(xn[:, None]):
            return None
        if not np.all(np.isfinite(xn)):
            return f"non-finite state {xn.tolist()}"
        if self._iv is not None and xn[self._iv] <= self.v_min:
            return (f"airspeed V={xn[self._iv]:.4g} m/s <= v_min={self.v_min} m/s "
                    "(stall; the model is singular at V = 0)")
        if self._ih is not None and xn[self._ih] <= GROUND_H:
            return f"ground contact at altitude h={xn[self._ih]:.3g} m"
        return None

