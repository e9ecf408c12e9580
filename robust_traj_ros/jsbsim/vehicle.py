"""A 6-DOF JSBSim aircraft behind the interface of ``core.sim.vehicle.VehicleSim``.

:class:`JSBSimVehicle` takes the point-mass model (for its state and control names,
bounds and constants), the true parameter, the initial point-mass state and a step, like
``VehicleSim``, and flies the held point-mass controls (C_L, mu, delta_T) on a JSBSim
aircraft through :class:`~.inner_loops.InnerLoops`:

* JSBSim steps at ``dt``; the inner loops run every ``round(1 / (loop_hz dt))`` steps;
* the state it reports (:attr:`x`, :meth:`measure`) is the point mass's
  (x, y, h, chi, gamma, V) in the manoeuvre frame (``frame``, see :mod:`.fdm`);
* ``p_true`` (CD0) sets the aircraft's ``aero/cd0-scale`` so that its parasite drag
  coefficient is p_true (``scale = p_true / cd0_base``, ``cd0_base`` the CD0 of the drag
  function at scale 1: 0.015 for the package's own aircraft); a change of ``p_true[0]``
  in flight (the simulator node's ``true_cd0``) takes effect at the next step;
* the rates of the held commands are fed forward to the inner loops: a new command's
  change over the time the previous one was held (the sampled controller's staircase
  slope), for as long again; how the holds are cut into :meth:`step` calls does not
  matter (a simulator node steps between its publications, a MAVLink vehicle between its
  telemetry messages);
* it starts trimmed (:func:`~.trim.trim`) at the initial state, wings level, with the
  true CD0; the air density is held at the model's ``rho`` (``density="model"``) or
  JSBSim's standard atmosphere (``density="standard"``);
* the aircraft flies at the reference latitude :data:`LATITUDE_DEG`, where JSBSim's
  gravity (WGS84 with J2) less the centrifugal acceleration of the earth's rotation is
  the spec's g = 9.81 m/s^2 (measured: the level-flight trim's effective lift / mass).

Failures (non-finite state, airspeed at or below ``v_min``, ground contact, a first
command the aircraft cannot take on at launch) stop the vehicle like ``VehicleSim``:
:attr:`failure` says why, the state is frozen, time still advances. An initial state the
aircraft cannot trim is an argument error (``x0``), as a non-finite one is.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import numpy as np

from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.sim.vehicle import VehicleBase, check_noise_std, check_vector
from robust_traj_ros.jsbsim.fdm import (
    OWN_AIRCRAFT,
    JSBSimError,
    Reference,
    chi_to_course,
    course_to_chi,
    latitude_rad,
    map_to_ned,
    ned_to_map,
    open_fdm,
    read,
    wrap_pi,
)
from robust_traj_ros.jsbsim.inner_loops import (
    InnerLoops,
    LoopGains,
    ThrustMap,
    restore_trim,
    thrust_map,
)
from robust_traj_ros.jsbsim.trim import TrimResult, trim, trim_to_controls

#: reference latitude [deg]: JSBSim's effective gravity is 9.810 m/s^2 there
LATITUDE_DEG = 49.5
LONGITUDE_DEG = 8.0
#: CD0 of the drag function at aero/cd0-scale = 1, per aircraft having that property
CD0_BASE = {OWN_AIRCRAFT: 0.015}
STATE_NAMES = ("x", "y", "h", "chi", "gamma", "V")
CONTROL_NAMES = ("C_L", "mu", "delta_T")

_MAP_CACHE: dict = {}


class JSBSimVehicleError(ValueError):
    """Invalid vehicle arguments."""


def _vector(name: str, v, n: int) -> np.ndarray:
    return check_vector(name, v, n, JSBSimVehicleError)


class JSBSimVehicle(VehicleBase):
    """The point-mass controls flown on a JSBSim aircraft (see the module docstring).

    >>> sim = JSBSimVehicle(model, p_true=[0.0195], x0=plan.x[0], dt=0.0025)
    >>> sim.step(u, 0.02)         # hold u (saturated) for 20 ms
    >>> y = sim.measure()         # (x, y, h, chi, gamma, V) + seeded noise
    """

    error = JSBSimVehicleError

    def __init__(self, model: Model, p_true, x0, dt: float = 0.0025,
                 noise_std: Optional[Sequence[float] | float | Mapping[str, float]] = None,
                 seed: int = 0, v_min: float = 0.1, t0: float = 0.0,
                 aircraft: str = OWN_AIRCRAFT, frame=None, loop_hz: float = 200.0,
                 density: str = "model", cd0_base: Optional[float] = None,
                 gains: LoopGains = LoopGains(), latitude_deg: float = LATITUDE_DEG,
                 feed_forward: bool = True, launch: bool = True):
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and 1e-4 <= dt <= 0.02):
            raise JSBSimVehicleError(f"dt: JSBSim step must be in [1e-4, 0.02] s, got {dt!r}")
        if tuple(model.state_names) != STATE_NAMES or \
                tuple(model.control_names) != CONTROL_NAMES:
            raise JSBSimVehicleError(
                f"model: expected the fixed-wing point mass (states {STATE_NAMES}, controls "
                f"{CONTROL_NAMES}), got {model.state_names} / {model.control_names}")
        if not (isinstance(loop_hz, (int, float)) and 10.0 <= loop_hz <= 1.0 / dt + 1e-9):
            raise JSBSimVehicleError(f"loop_hz: expected [10, 1/dt = {1 / dt:.4g}] Hz, "
                                     f"got {loop_hz!r}")
        if density not in ("model", "standard"):
            raise JSBSimVehicleError(f"density: expected 'model' or 'standard', got {density!r}")
        lat = latitude_rad(latitude_deg, JSBSimVehicleError)
        self.model = model
        self.dt = float(dt)
        self.aircraft = aircraft
        self.frame = frame
        self.gains = gains
        self.feed_forward = bool(feed_forward)
        self.launch = bool(launch)
        self.density = density
        self.p_true = _vector("p_true", p_true, model.np)
        if list(model.parameter_names) not in ([], ["CD0"]):
            raise JSBSimVehicleError(f"p_true: only CD0 can be uncertain on the JSBSim vehicle, "
                                     f"got parameters {model.parameter_names}")
        if cd0_base is not None and not (isinstance(cd0_base, (int, float))
                                         and math.isfinite(cd0_base) and cd0_base > 0):
            raise JSBSimVehicleError(f"cd0_base: expected the finite CD0 > 0 of the drag "
                                     f"function at aero/cd0-scale 1, got {cd0_base!r}")
        self.cd0_base = cd0_base if cd0_base is not None else CD0_BASE.get(aircraft)
        self.x0 = _vector("x0", x0, model.nx)
        self.noise_std = check_noise_std(noise_std, model, JSBSimVehicleError)
        self.seed = int(seed)
        self.v_min = float(v_min)
        self.t0 = float(t0)
        c = dict(model.constants)
        if model.np:
            c["CD0"] = float(self.p_true[0])
        self.constants = c
        self.Tmax = float(c["Tmax"])
        self.k_loop = max(1, int(round(1.0 / (loop_hz * self.dt))))
        self.loop_period = self.k_loop * self.dt
        rho = float(c["rho"]) if density == "model" else None
        self.fdm = open_fdm(aircraft, rate_hz=1.0 / self.dt, rho=rho)
        self.cd0_scale: Optional[float] = None
        self._set_cd0(self._cd0_true())
        self.reference = Reference(lat, math.radians(LONGITUDE_DEG))
        self._trims: dict = {}
        self.trim_result: Optional[TrimResult] = None
        self.loops: Optional[InnerLoops] = None
        self.reset()

    # ------------------------------------------------------------------ setup
    def _cd0_true(self) -> Optional[float]:
        return float(self.p_true[0]) if self.model.np else None

    def _set_cd0(self, cd0: Optional[float]) -> None:
        if cd0 is None:
            return
        if not (math.isfinite(cd0) and cd0 >= 0):
            raise JSBSimVehicleError(f"p_true: CD0 must be finite and >= 0, got {cd0!r}")
        if self.cd0_base is None:
            raise JSBSimVehicleError(
                f"aircraft {self.aircraft!r}: no CD0 scale known; pass cd0_base (the CD0 of "
                "its drag function, e.g. from jsbsim.fit) to fly another CD0")
        try:
            self.fdm["aero/cd0-scale"] = cd0 / self.cd0_base
        except Exception as e:   # noqa: BLE001 - JSBSim raises its own types
            raise JSBSimVehicleError(f"aircraft {self.aircraft!r} has no aero/cd0-scale "
                                     "property") from e
        self.cd0_scale = cd0 / self.cd0_base
        self._cd0_applied = cd0

    def _trim_at(self, x0: np.ndarray) -> TrimResult:
        key = (tuple(np.round(x0, 12)), self.cd0_scale)
        if key not in self._trims:
            n, e, d = map_to_ned(x0[0], x0[1], x0[2], self.frame)
            lat, lon, alt = self.reference.to_geodetic(n, e, d)
            if alt < 1.0:
                raise JSBSimVehicleError(f"x0: the aircraft would start at altitude {alt:.3g} m "
                                         "(< 1 m above the ground)")
            psi = chi_to_course(float(x0[3]), self.frame)
            try:
                self._trims[key] = trim(self.fdm, V=float(x0[5]), gamma=float(x0[4]),
                                        bank=0.0, psi=psi, alt=alt, lat=lat, lon=lon)
            except JSBSimError as e:     # the aircraft cannot fly the initial state
                raise JSBSimVehicleError(f"x0: {e}") from e
        return self._trims[key]

    def _thrust_map(self, tr: TrimResult) -> ThrustMap:
        key = (self.aircraft, self.density, self.constants["rho"], round(tr.V, 6),
               round(tr.alpha, 4), round(self.dt, 9))
        if key not in _MAP_CACHE:
            _MAP_CACHE[key] = thrust_map(self.fdm, tr)
        return _MAP_CACHE[key]

    # ----------------------------------------------------------------- state
    def reset(self, x0=None) -> None:
        """Back to the initial state (or ``x0``), trimmed, time ``t0``, the noise generator
        re-seeded. An ``x0`` it cannot trim at raises (:class:`JSBSimVehicleError`) and is
        not kept: ``reset()`` then starts from the previous initial state."""
        x0 = self.x0 if x0 is None else _vector("x0", x0, self.model.nx)
        self._apply_p_true()
        tr = self._trim_at(x0)
        self.x0 = x0
        tm = self._thrust_map(tr)
        restore_trim(self.fdm, tr)
        self.trim_result = tr
        self.launch_result: Optional[TrimResult] = None
        self._launched: Optional[np.ndarray] = None     # the command launched with
        self.loops = InnerLoops(tr, tm, self.loop_period, self.gains)
        self._ticks = 0
        self._hold_start()
        self.steps = 0
        self.failure_t = self.failure_reason = None
        self.u_applied = np.full(self.model.nu, np.nan)
        self._rng = np.random.default_rng(self.seed)
        self.quantities = read(self.fdm)
        self.x = self._state(self.quantities)
        # the point-mass controls the trim corresponds to
        self.u_trim = np.array([tr.quantities["C_L"], -tr.quantities["mu_F"],
                                tr.quantities["T_x"] / self.Tmax])

    def _apply_p_true(self) -> None:
        """The aircraft's CD0 scale from ``p_true`` (which a caller may change)."""
        cd0 = self._cd0_true()
        if cd0 is not None and (self.cd0_scale is None or cd0 != self._cd0_applied):
            self._set_cd0(cd0)

    def _hold_start(self) -> None:
        """Forget the held command (its rate is not fed forward into the next one)."""
        self._cmd: Optional[np.ndarray] = None     # (C_L, phi, T) held since _t_cmd
        self._t_cmd = 0.0
        self._rates = np.zeros(3)
        self._rates_until = -math.inf

    def _feed_forward(self, cmd: np.ndarray) -> tuple:
        """The rates of ``cmd`` (C_L, phi, T) fed forward over the coming step: on a new
        command, its change over the time the previous one was held, for as long again
        (see the module docstring)."""
        t = self.t
        if self._cmd is None or np.any(cmd != self._cmd):
            held = t - self._t_cmd
            if self.feed_forward and self._cmd is not None and held > 0.5 * self.dt:
                self._rates = (cmd - self._cmd) / held
                self._rates_until = t + held
            else:
                self._rates_until = -math.inf
            self._cmd, self._t_cmd = cmd, t
        if t < self._rates_until - 0.5 * self.dt:
            return tuple(self._rates)
        return (0.0, 0.0, 0.0)

    def _state(self, q: dict) -> np.ndarray:
        n, e, d = self.reference.to_ned(q["lat"], q["lon"], q["alt"])
        x, y, h = ned_to_map(n, e, d, self.frame)
        return np.array([x, y, h, course_to_chi(q["course"], self.frame), q["gamma"], q["V"]])

    def step(self, u, duration: float) -> np.ndarray:
        """Hold the point-mass command ``u`` (saturated to the bounds) for ``duration``
        seconds; return the point-mass state. After a failure the state is frozen but time
        still advances.

        With ``launch`` (default), the first command after :meth:`reset` (or a
        :meth:`hold` before it) is in effect from the start: the aircraft is
        re-initialized at the same point-mass state with it
        (:func:`~.trim.trim_to_controls`: effective C_L, bank and thrust as commanded, the
        propeller spun up, the moments balanced), as the point mass applies its first
        command at once. Without, it starts trimmed in level flight and its inner loops
        take the first command from there."""
        n = self.steps_for(duration)
        ua = self.saturate(u)
        self.u_applied = ua
        if self.failure is None:
            self._apply_p_true()
            self._launch_with(ua)
        C_L, phi, T = float(ua[0]), -float(ua[1]), float(ua[2]) * self.Tmax
        # the commands' rate fed forward by the inner loops (a sampled controller's
        # commands step every hold; the point mass applies each at once)
        rates = self._feed_forward(np.array([C_L, phi, T]))
        fdm, loops = self.fdm, self.loops
        for i in range(n):
            if self.failure is None:
                if self._ticks % self.k_loop == 0:
                    loops.step(fdm, C_L, phi, T, rates=rates)
                self._ticks += 1
                fdm.run()
            self.steps += 1
        if self.failure is None:
            q = read(fdm)
            x = self._state(q)
            reason = self._check(x, q)
            if reason is None:
                self.quantities, self.x = q, x
            else:
                self.fail(self.t, reason)
        return self.x.copy()

    def hold(self, u, duration: float) -> np.ndarray:
        """Let ``duration`` pass with the vehicle held at its state (e.g. on a launch rail);
        ``u`` (saturated) is recorded as the applied control.

        Held before it has flown (since :meth:`reset`) and with ``launch``, the aircraft
        takes the held command on (see :meth:`step`; a different first command given to
        :meth:`step` later re-launches it with that one). Held later, it only keeps its
        state (and the held command's rate is not fed forward)."""
        n = self.steps_for(duration)
        ua = self.saturate(u)
        self.u_applied = ua
        if self.failure is None:
            self._apply_p_true()
            self._launch_with(ua)
        self._hold_start()
        self.steps += n
        return self.x.copy()

    def _launch_with(self, ua: np.ndarray) -> None:
        """Launch with the first command ``ua`` (see :meth:`step`) if it is one; a command
        the aircraft cannot take on at the initial state (no attitude and controls give
        it: too little thrust, an elevator at its stop) is a :attr:`failure`, as a state
        it cannot fly would be."""
        if self._ticks == 0 and self.launch and (
                self._launched is None or np.any(ua != self._launched)):
            try:
                self._launch(ua)
            except JSBSimError as e:
                self.fail(self.t, f"the first command cannot be flown: {e}")

    def _launch(self, ua: np.ndarray) -> None:
        key = (tuple(np.round(self.x0, 12)), tuple(np.round(ua, 12)), self.cd0_scale)
        tr = self._trims.get(key)
        if tr is None:
            base = self.trim_result
            course = chi_to_course(float(self.x0[3]), self.frame)
            tr = trim_to_controls(self.fdm, base.V, base.gamma, course, base.alt,
                                  C_L=float(ua[0]), bank=-float(ua[1]),
                                  thrust=float(ua[2]) * self.Tmax, guess=base)
            self._trims[key] = tr
        restore_trim(self.fdm, tr)
        self.loops = InnerLoops(tr, self._thrust_map(self.trim_result), self.loop_period,
                                self.gains)
        self.launch_result = tr
        self._launched = ua.copy()
        self._hold_start()
        self.quantities = read(self.fdm)
        self.x = self._state(self.quantities)

    def _check(self, x: np.ndarray, q: dict) -> Optional[str]:
        if not np.all(np.isfinite(x)):
            return f"non-finite state {x.tolist()}"
        if x[5] <= self.v_min:
            return f"airspeed V={x[5]:.4g} m/s <= v_min={self.v_min} m/s (stall)"
        if q["alt"] <= 0.0:
            return f"ground contact at altitude {q['alt']:.3g} m"
        return None

    def body_attitude(self) -> tuple[float, float, float]:
        """The airframe's attitude as an autopilot reports it: roll, pitch [rad, FRD body
        axes, NED] and the crab angle heading - course [rad] (add it to the course of the
        velocity, in any frame, for the heading)."""
        q = self.quantities
        return q["phi"], q["theta"], wrap_pi(q["psi"] - q["course"])


__all__ = ["JSBSimVehicle", "JSBSimVehicleError", "JSBSimError", "LATITUDE_DEG"]
