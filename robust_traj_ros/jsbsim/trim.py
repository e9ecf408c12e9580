"""Trim of a JSBSim aircraft at a speed, flight-path angle and bank (any aircraft by name).

JSBSim's own trim fails for a small propeller aircraft: it marches the propeller with a
0.5 s step, and the engine torque P / omega is singular at rest. Here:

1. the airframe is frozen (:func:`~.fdm.set_frozen`: no rigid-body integration; forces,
   moments, accelerations and the engines are still computed) and the propeller is spun
   up at the current throttle and airflow until its speed is stationary;
2. bounded least squares (scipy, trust-region reflective) on the body accelerations
   (udot, vdot, wdot, pdot, qdot, rdot) and the side-force coefficient (coordinated
   flight: the lift vector is the whole force normal to the velocity, as in the point
   mass) over the unknowns (alpha, phi, elevator, aileron, rudder, throttle, beta), with
   the turn rate of the point mass at the
   requested bank, psi_dot = g tan(bank) / V (eqs. (19), (20) with gamma_dot = 0). Every
   residual evaluation re-initializes JSBSim at the candidate state (``run_ic``) with the
   propeller spun up to that state.

The trim also measures, on the frozen trimmed airframe, what the inner loops need: the
control effectiveness ``B = d(pdot, qdot, rdot) / d(aileron, elevator, rudder)`` (per unit
normalized command), the slope of the effective lift coefficient ``dC_L / d alpha`` and of
the side-force coefficient ``dC_Y / d beta``, by central differences of JSBSim's own
accelerations and forces.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from scipy.optimize import least_squares

from robust_traj_ros.jsbsim.fdm import (
    FT,
    GAMMA_RANGE,
    OWN_AIRCRAFT,
    V_RANGE,
    JSBSimError,
    open_fdm,
    read,
    set_frozen,
)

CONTROLS = ("fcs/elevator-cmd-norm", "fcs/aileron-cmd-norm", "fcs/rudder-cmd-norm")
RESIDUALS = ("udot", "vdot", "wdot", "pdot", "qdot", "rdot")
UNKNOWNS = ("alpha", "phi", "elevator", "aileron", "rudder", "throttle", "beta")
#: a trim whose largest residual (m/s^2, rad/s^2) exceeds this raises (the package's
#: aircraft trims to ~1e-12; the wheel's piston aircraft to ~1e-4: their engines' thermal
#: states drift while the propeller is spun up, so no two evaluations are the same)
ACCEPT = 2e-4


@dataclass
class TrimResult:
    """A trimmed flight condition; ``fdm`` is left initialized there (propeller spun up)."""

    aircraft: str
    V: float                    # m/s airspeed
    gamma: float                # rad flight-path angle
    bank: float                 # rad requested bank of the lift vector (NED: right > 0)
    psi: float                  # rad course (from north, positive east)
    alt: float                  # m
    turn_rate: float            # rad/s about the vertical (NED)
    alpha: float
    beta: float
    phi: float
    theta: float
    elevator: float             # normalized commands
    aileron: float
    rudder: float
    throttle: float
    residuals: dict             # body accelerations at the solution (m/s^2, rad/s^2)
    quantities: dict            # fdm.read() at the solution
    effectiveness: np.ndarray   # (3, 3) d(pdot, qdot, rdot) / d(aileron, elevator, rudder)
    lift_slope: float           # dC_L / d alpha of the effective C_L [1/rad]
    side_slope: float           # dC_Y / d beta of the side-force coefficient [1/rad]
    rpm: float
    seconds: float              # wall time of the trim
    nfev: int
    fdm: object = field(repr=False, default=None)
    #: body rates (p, q, r) [rad/s] if not those of the steady turn (``trim_to_controls``)
    rates: Optional[tuple] = None

    @property
    def max_residual(self) -> float:
        return max(abs(v) for v in self.residuals.values())

    @property
    def C_L(self) -> float:
        return self.quantities["C_L"]

    @property
    def controls(self) -> dict:
        return {"elevator": self.elevator, "aileron": self.aileron, "rudder": self.rudder,
                "throttle": self.throttle}


def engines(fdm) -> int:
    try:
        return int(fdm.get_propulsion().get_num_engines())
    except AttributeError:       # pragma: no cover - older bindings
        return 1


def set_throttle(fdm, value: float) -> None:
    for i in range(engines(fdm)):
        fdm[f"fcs/throttle-cmd-norm[{i}]"] = value


def rpm(fdm) -> float:
    try:
        return float(fdm["propulsion/engine/propeller-rpm"])
    except Exception:   # noqa: BLE001 - an aircraft without a propeller
        return 0.0


def spin_up(fdm, max_seconds: float = 20.0, tol: float = 1e-14) -> float:
    """Run the engines with the airframe frozen until the propeller speed is stationary
    (relative change per step < ``tol``, or below 1e-9 and no longer shrinking: an engine
    with slow states of its own); return the propeller rpm. The airframe's state is
    re-initialized afterwards (``run_ic``), so it is exactly the IC's."""
    dt0 = fdm.get_delta_t()
    set_frozen(fdm, True)
    try:
        # from rest the Euler-integrated propeller needs small steps (P / omega is
        # singular at omega = 0); near its equilibrium 40 ms steps converge fast (stable
        # below twice the propeller's time constant, 0.15-0.5 s on the own aircraft)
        prev = rpm(fdm)
        big = 0.04
        t, dt = 0.0, (0.001 if prev < 100.0 else big)
        fdm.set_dt(dt)
        last = math.inf
        while t < max_seconds:
            fdm.run()
            t += dt
            now = rpm(fdm)
            if now > 100.0 and dt < big and t > 0.2:
                dt = big
                fdm.set_dt(dt)
            change = abs(now - prev) / max(now, 1.0)
            if now > 100.0 and dt >= big and (change <= tol or (change < 1e-9
                                                                and change >= last)):
                break
            prev, last = now, change
    finally:
        fdm.set_dt(dt0)
        set_frozen(fdm, False)
    settle_ic(fdm)
    return rpm(fdm)


def settle_ic(fdm, max_iter: int = 50) -> None:
    """``run_ic`` until the accelerations are stationary: aircraft whose forces depend on
    the accelerations (alpha_dot terms, from the previous udot, wdot) need the fixed point
    of that loop; for the others the first run is it."""
    prev = None
    for _ in range(max_iter):
        fdm.run_ic()
        now = _residuals(fdm)
        if prev is not None and np.all(np.abs(now - prev) <= 1e-13 * (1.0 + np.abs(now))):
            return
        prev = now


def thermal_engines(fdm) -> bool:
    """Whether the aircraft's engines have thermal states (piston engines: cylinder head
    and oil temperatures) that drift while the propeller is spun up."""
    return "propulsion/engine/cht-degF" in fdm.query_property_catalog("propulsion/engine/")


#: properties that JSBSim's reset would put back to their declared values
KEEP_ON_RESET = ("aero/cd0-scale", "atmosphere/override/density")


def restart_engines(fdm) -> None:
    """Reset the whole model to its initial conditions (engines cold, propellers at rest)
    and start the engines: every trim evaluation of a piston aircraft, and every restore
    of a trimmed state, then begins from the same engine state, so it is a function of the
    unknowns alone. The CD0 scale and the density override are kept."""
    kept = {}
    for prop in KEEP_ON_RESET:
        try:
            kept[prop] = fdm[prop]
        except Exception:   # noqa: BLE001 - the aircraft has no such property
            pass
    fdm.reset_to_initial_conditions(0)
    for prop, v in kept.items():
        fdm[prop] = v
    try:
        fdm["propulsion/set-running"] = -1
    except Exception:   # noqa: BLE001 - no such property on some aircraft
        pass


def set_state(fdm, V: float, gamma: float, alpha: float, phi: float, psi: float,
              alt: float, turn_rate: float, beta: float = 0.0,
              lat: Optional[float] = None, lon: Optional[float] = None) -> None:
    """Set JSBSim's initial conditions to a steady (turning) flight state.

    JSBSim's initial condition keeps some of what was set before (setting one angle
    re-derives others from the current values), so the angles are set twice: the second
    pass starts from the first's consistent state and the result no longer depends on the
    previous initial condition."""
    for _ in range(2):
        _set_state_once(fdm, V, gamma, alpha, phi, psi, alt, turn_rate, beta, lat, lon)


def _set_state_once(fdm, V, gamma, alpha, phi, psi, alt, turn_rate, beta, lat, lon):
    if lat is not None:
        fdm["ic/lat-geod-rad"] = lat
    if lon is not None:
        fdm["ic/long-gc-rad"] = lon
    fdm["ic/h-sl-ft"] = alt / FT
    fdm["ic/psi-true-rad"] = psi
    fdm["ic/vt-fps"] = V / FT
    fdm["ic/alpha-rad"] = alpha
    fdm["ic/beta-rad"] = beta
    fdm["ic/phi-rad"] = phi
    fdm["ic/gamma-rad"] = gamma
    theta = fdm["ic/theta-rad"]
    # body rates of a steady turn at psi_dot about the vertical (Euler kinematics)
    fdm["ic/p-rad_sec"] = -turn_rate * math.sin(theta)
    fdm["ic/q-rad_sec"] = turn_rate * math.sin(phi) * math.cos(theta)
    fdm["ic/r-rad_sec"] = turn_rate * math.cos(phi) * math.cos(theta)


def set_controls(fdm, elevator: float, aileron: float, rudder: float, throttle: float):
    for prop, v in zip(CONTROLS, (elevator, aileron, rudder)):
        fdm[prop] = v
    set_throttle(fdm, throttle)


LOWER = np.array([-0.35, -1.4, -1.0, -1.0, -1.0, 0.0, -0.3])
UPPER = np.array([0.45, 1.4, 1.0, 1.0, 1.0, 1.0, 0.3])


def _side_coefficient(fdm) -> float:
    """The side-force coefficient of the non-gravity force (wind axes): zero in
    coordinated flight, where the lift vector is the whole force normal to the velocity."""
    q = read(fdm)
    return q["side"] / max(q["qbar"] * q["S"], 1e-9)


def _residuals(fdm) -> np.ndarray:
    g = fdm.get_property_value
    return np.array([g("accelerations/udot-ft_sec2") * FT, g("accelerations/vdot-ft_sec2") * FT,
                     g("accelerations/wdot-ft_sec2") * FT, g("accelerations/pdot-rad_sec2"),
                     g("accelerations/qdot-rad_sec2"), g("accelerations/rdot-rad_sec2")])


def effectiveness(fdm, delta: float = 0.01) -> np.ndarray:
    """``d(pdot, qdot, rdot) / d(aileron, elevator, rudder)`` at the current IC and
    controls (central differences; the controls are restored)."""
    props = ("fcs/aileron-cmd-norm", "fcs/elevator-cmd-norm", "fcs/rudder-cmd-norm")
    B = np.zeros((3, 3))
    for j, prop in enumerate(props):
        u0 = fdm[prop]
        col = []
        for s in (+1, -1):
            fdm[prop] = u0 + s * delta
            fdm.run_ic()
            col.append(_residuals(fdm)[3:])
        fdm[prop] = u0
        B[:, j] = (col[0] - col[1]) / (2 * delta)
    fdm.run_ic()
    return B


def trim(aircraft: str | object = OWN_AIRCRAFT, V: float = 17.0, gamma: float = 0.0,
         bank: float = 0.0, psi: float = 0.0, alt: float = 100.0,
         lat: Optional[float] = None, lon: Optional[float] = None,
         rho: Optional[float] = 1.225, rate_hz: float = 400.0, guess: Optional[dict] = None,
         tol: float = 1e-10) -> TrimResult:
    """Trim ``aircraft`` (a name, or an already loaded ``FGFDMExec``) at airspeed ``V``
    [m/s], flight-path angle ``gamma`` and bank of the lift vector ``bank`` [rad, NED
    sense], course ``psi``, altitude ``alt`` [m]. ``rho``: air density held constant
    (None: standard atmosphere; ignored when an fdm is passed). Raises
    :class:`~.fdm.JSBSimError` when no trim with residuals below ``tol`` x (1 m/s^2,
    1 rad/s^2) is found."""
    for name, v, lo, hi in (("V", V, *V_RANGE), ("gamma", gamma, *GAMMA_RANGE),
                            ("bank", bank, -1.3, 1.3), ("alt", alt, -100.0, 3e4)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
            raise JSBSimError(f"trim {name}: expected a value in [{lo}, {hi}], got {v!r}")
    t0 = time.perf_counter()
    if isinstance(aircraft, str):
        name = aircraft
        fdm = open_fdm(aircraft, rate_hz=rate_hz, rho=rho)
    else:
        fdm = aircraft
        name = fdm.get_model_name()
    try:
        fdm["propulsion/set-running"] = -1       # piston/turbine engines running
    except Exception:   # noqa: BLE001 - no such property on some aircraft
        pass
    g0 = 9.80665
    # first pass at the requested state to know the local gravity
    set_state(fdm, V, gamma, 0.0, 0.0, psi, alt, 0.0, lat=lat, lon=lon)
    fdm.run_ic()
    grav = fdm["accelerations/gravity-ft_sec2"] * FT or g0
    omega = grav * math.tan(bank) / V
    z0 = np.array([0.05, bank, 0.0, 0.0, 0.0, 0.3, 0.0])
    if guess:
        for i, k in enumerate(UNKNOWNS):
            if k in guess:
                z0[i] = float(guess[k])
    lb, ub = LOWER, UPPER
    z0 = np.clip(z0, lb + 1e-9, ub - 1e-9)

    cold = thermal_engines(fdm)

    def apply(z):
        alpha, phi, de, da, dr, thr, beta = z
        set_state(fdm, V, gamma, alpha, phi, heading[0], alt, omega, beta=beta)
        if cold:
            restart_engines(fdm)
        set_controls(fdm, de, da, dr, thr)
        fdm.run_ic()

    def fun(z):
        apply(z)
        spin_up(fdm)
        return np.append(_residuals(fdm), _side_coefficient(fdm))

    # psi is the course of the velocity; the heading differs by the sideslip (and the
    # bank's share of alpha)
    heading = [psi]
    best = _solve_on_course(fdm, fun, apply, z0, lb, ub, tol, heading, psi)
    z = best.x
    apply(z)
    rev = spin_up(fdm)
    r = _residuals(fdm)
    if not np.all(np.abs(np.append(r, _side_coefficient(fdm))) < max(tol, ACCEPT)):
        raise JSBSimError(f"trim of {name} at V={V} m/s, gamma={math.degrees(gamma):.2f} deg, "
                          f"bank={math.degrees(bank):.2f} deg failed: residuals "
                          f"{dict(zip(RESIDUALS, np.round(r, 9).tolist()))} at "
                          f"{dict(zip(UNKNOWNS, np.round(z, 5).tolist()))}")
    return _result(fdm, name, V, gamma, bank, heading[0], alt, omega, z, r, rev, best.nfev,
                   t0)


def _solve_on_course(fdm, fun, apply, z0, lb, ub, tol, heading: list, psi: float):
    """Solve for ``z``, turn the heading (``heading[0]``, which ``fun`` and ``apply`` read)
    by the error of the velocity's course against ``psi``, and solve again, up to four
    times; the last solver result, its solution applied to ``fdm``."""
    for _ in range(4):
        best = _solve(fun, z0, lb, ub, tol)
        apply(best.x)
        err = math.atan2(math.sin(read(fdm)["course"] - psi), math.cos(read(fdm)["course"] - psi))
        if abs(err) < 1e-12:
            break
        heading[0] -= err
        z0 = best.x
    return best


def _solve(fun, z0, lb, ub, tol):
    """Bounded least squares with restarts: central differences of 1e-6 first; then, from
    the best point, steps of 1e-4 (aircraft with slow engine or system states that the
    spin-up leaves slightly different each time: residual noise near 1e-6); then from a
    perturbed point (a trim on a bound or a poor local minimum)."""
    best = None
    for attempt, step in enumerate((1e-6, 1e-4, 1e-4)):
        res = least_squares(fun, z0, bounds=(lb, ub), method="trf", x_scale=1.0,
                            jac="3-point", diff_step=step, xtol=1e-15, ftol=1e-15,
                            gtol=1e-15, max_nfev=200)
        if best is None or res.cost < best.cost:
            best = res
        if np.max(np.abs(res.fun)) < tol:
            break
        z0 = np.clip(best.x + (0.0 if attempt == 0 else 1.0)
                     * np.array([0.02, 0.0, 0.05, 0.0, 0.0, 0.1, 0.0]), lb + 1e-9, ub - 1e-9)
    return best


def _result(fdm, name, V, gamma, bank, psi, alt, omega, z, r, rev, nfev, t0,
            rates=None) -> TrimResult:
    """Measure B and the lift slope at the solution ``z``; the fdm is left there."""
    tr = TrimResult(
        aircraft=name, V=V, gamma=gamma, bank=bank, psi=psi, alt=alt, turn_rate=omega,
        alpha=z[0], beta=z[6], phi=z[1], theta=0.0, elevator=z[2], aileron=z[3],
        rudder=z[4], throttle=z[5], residuals=dict(zip(RESIDUALS, np.asarray(r).tolist())),
        quantities={}, effectiveness=np.zeros((3, 3)), lift_slope=0.0, side_slope=0.0,
        rpm=rev,
        seconds=0.0, nfev=int(nfev), fdm=fdm, rates=rates)
    B = effectiveness(fdm)
    # slope of the effective lift coefficient: perturb alpha at the same state
    cl = []
    for sgn in (+1, -1):
        apply_state(fdm, tr, dalpha=sgn * 1e-3)
        fdm.run_ic()
        cl.append(read(fdm)["C_L"])
    cy = []
    for sgn in (+1, -1):
        apply_state(fdm, tr, dbeta=sgn * 1e-3)
        fdm.run_ic()
        cy.append(_side_coefficient(fdm))
    apply_state(fdm, tr)
    fdm.run_ic()
    q = read(fdm)
    tr.theta, tr.quantities, tr.effectiveness = q["theta"], q, B
    tr.lift_slope = (cl[0] - cl[1]) / 2e-3
    tr.side_slope = (cy[0] - cy[1]) / 2e-3
    tr.seconds = time.perf_counter() - t0
    return tr


def apply_state(fdm, tr: TrimResult, dalpha: float = 0.0, dbeta: float = 0.0) -> None:
    """Set the initial conditions (state only, not the controls) of a trim result."""
    set_state(fdm, tr.V, tr.gamma, tr.alpha + dalpha, tr.phi, tr.psi, tr.alt, tr.turn_rate,
              beta=tr.beta + dbeta)
    if tr.rates is not None:
        set_rates(fdm, *tr.rates)


def set_rates(fdm, p: float, q: float, r: float) -> None:
    fdm["ic/p-rad_sec"], fdm["ic/q-rad_sec"], fdm["ic/r-rad_sec"] = p, q, r


def point_mass_rates(V: float, gamma: float, alpha: float, C_L: float, bank: float,
                     qS: float, mass: float, grav: float) -> tuple[float, float, float]:
    """Body rates (beta = 0, alpha_dot = 0, bank rate 0) of an aircraft whose velocity
    turns as the point mass's does under (C_L, bank): gamma_dot and psi_dot of eqs. (19),
    (20) (NED sense), the wind-axis angular velocity of the Euler angles (psi, gamma,
    bank), rotated into body axes."""
    L = C_L * qS
    gd = (L * math.cos(bank) - mass * grav * math.cos(gamma)) / (mass * V)
    pd = L * math.sin(bank) / (mass * V * math.cos(gamma))
    wx = -pd * math.sin(gamma)
    wy = gd * math.cos(bank) + pd * math.cos(gamma) * math.sin(bank)
    wz = -gd * math.sin(bank) + pd * math.cos(gamma) * math.cos(bank)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return ca * wx - sa * wz, wy, sa * wx + ca * wz


def trim_to_controls(fdm, V: float, gamma: float, psi: float, alt: float, C_L: float,
                     bank: float, thrust: float, guess: Optional[TrimResult] = None,
                     tol: float = 1e-10) -> TrimResult:
    """The aircraft at a point-mass state *with given point-mass controls in effect*: the
    effective lift coefficient ``C_L``, the force bank ``bank`` (``mu_F``) [rad, NED], the thrust
    along the velocity ``thrust`` [N], the propeller spun up, the moments balanced
    (pdot = qdot = rdot = 0), no side force, and the body rates of the point mass's turning
    velocity (:func:`point_mass_rates`). The translational accelerations are what the
    aircraft makes of it (not zero: the point mass is not in equilibrium either). This is
    how a sampled flight starts: the aircraft held at the initial state while its first
    command takes effect (a launch at the commanded power and attitude)."""
    t0 = time.perf_counter()
    name = fdm.get_model_name()
    set_state(fdm, V, gamma, 0.0, 0.0, psi, alt, 0.0)
    fdm.run_ic()
    grav = fdm["accelerations/gravity-ft_sec2"] * FT
    q0 = read(fdm)
    qS, mass = q0["qbar"] * q0["S"], q0["mass"]
    z0 = np.array([0.05, bank, 0.0, 0.0, 0.0, 0.3, 0.0])
    if guess is not None:
        z0 = np.array([guess.alpha, guess.phi, guess.elevator, guess.aileron, guess.rudder,
                       guess.throttle, guess.beta])
    lb, ub = LOWER, UPPER
    z0 = np.clip(z0, lb + 1e-9, ub - 1e-9)
    scale = np.array([1.0, 1.0, 1.0 / max(mass * grav, 1e-9), 1.0, 1.0, 1.0, 1.0])

    def apply(z):
        alpha, phi, de, da, dr, thr, beta = z
        set_state(fdm, V, gamma, alpha, phi, heading[0], alt, 0.0, beta=beta)
        set_rates(fdm, *point_mass_rates(V, gamma, alpha, C_L, bank, qS, mass, grav))
        set_controls(fdm, de, da, dr, thr)
        fdm.run_ic()

    def fun(z):
        apply(z)
        spin_up(fdm)
        q = read(fdm)
        return scale * np.array([q["C_L"] - C_L, math.atan2(math.sin(q["mu_F"] - bank),
                                                            math.cos(q["mu_F"] - bank)),
                                 q["T_x"] - thrust, q["pdot"], q["qdot"], q["rdot"],
                                 q["side"] / (q["qbar"] * q["S"])])

    heading = [psi if guess is None else guess.psi]
    best = _solve_on_course(fdm, fun, apply, z0, lb, ub, tol, heading, psi)
    z = best.x
    f = fun(z)
    if not np.all(np.abs(f) < max(tol, ACCEPT)):
        raise JSBSimError(f"{name}: no attitude and controls give C_L={C_L:.4g}, bank="
                          f"{math.degrees(bank):.3g} deg, thrust={thrust:.4g} N at V={V} m/s, "
                          f"gamma={math.degrees(gamma):.3g} deg (residuals "
                          f"{np.round(f, 9).tolist()} "
                          f"at {dict(zip(UNKNOWNS, np.round(z, 5).tolist()))})")
    rates = point_mass_rates(V, gamma, z[0], C_L, bank, qS, mass, grav)
    rev = rpm(fdm)
    return _result(fdm, name, V, gamma, bank, heading[0], alt, 0.0, z, _residuals(fdm), rev,
                   best.nfev, t0, rates=rates)
