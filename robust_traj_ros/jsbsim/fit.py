"""Fit the point-mass constants to any JSBSim aircraft and write a problem file.

:func:`fit_aircraft` trims the aircraft (:func:`~.trim.trim`, wings level) over a grid of
airspeeds and flight-path angles. At each trim it takes what the point mass means
(:func:`~.fdm.read`): the effective lift coefficient C_L = -Fz_w / (q S) and the drag
coefficient C_D = D / (q S) (D the aerodynamic force against the velocity), and fits the
polar of spec eq. (24), ``C_D = CD0 + k C_L^2``, by linear least squares. The residuals of
the fit (and of every trim) are reported.

The thrust model of eq. (22), ``T = delta_T Tmax``, is what the inner loops' thrust loop
makes of the throttle (:mod:`.inner_loops`); ``Tmax`` is the largest propulsive force
along the velocity that full throttle gives at every speed of the grid (the smallest of
the full-throttle thrusts, measured at the level trim's attitude), so that any delta_T in
[0, 1] can be flown. The C_L range: the largest effective C_L of an angle-of-attack sweep
at the middle speed (frozen airframe); the problem's C_L upper bound is kept below 90 %
of it.

:func:`write_problem` writes the fitted constants into a problem file of the format of
``config/uav_climb.yaml`` (the template's states, controls and settings; the uncertain
CD0 keeps the template's relative interval around the fitted value), loadable by
:func:`robust_traj_ros.core.problem.load_problem`, with the fit and its residuals in the
header comment.
"""

from __future__ import annotations

import datetime
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import yaml

from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import ConfigError, yaml_load
from robust_traj_ros.core.problem import find_config, problem_from_dict
from robust_traj_ros.jsbsim.fdm import (
    OWN_AIRCRAFT,
    JSBSimError,
    latitude_rad,
    open_fdm,
    read,
    set_frozen,
)
from robust_traj_ros.jsbsim.trim import (
    LOWER,
    UPPER,
    engines,
    set_state,
    set_throttle,
    spin_up,
    trim,
)
from robust_traj_ros.jsbsim.vehicle import LATITUDE_DEG, LONGITUDE_DEG


@dataclass
class FitResult:
    aircraft: str
    CD0: float
    k: float
    Tmax: float                  # N
    C_L_max: float
    mass: float                  # kg
    S: float                     # m^2
    rho: float                   # kg/m^3
    g: float                     # m/s^2, effective (lift of the level trims / mass)
    rms_residual: float          # of C_D
    max_residual: float
    max_trim_residual: float     # largest body acceleration left by the trims
    points: list = field(default_factory=list)        # one dict per trim
    full_throttle: list = field(default_factory=list)  # (V, T_x at throttle 1)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def fit_aircraft(aircraft: str = OWN_AIRCRAFT,
                 speeds: Sequence[float] = (14.0, 15.5, 17.0, 18.5, 20.0),
                 gammas_deg: Sequence[float] = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0),
                 rho: Optional[float] = 1.225, alt: float = 100.0,
                 latitude_deg: float = LATITUDE_DEG) -> FitResult:
    """Trim ``aircraft`` over ``speeds`` [m/s] x ``gammas_deg`` and fit CD0, k, Tmax and
    the C_L range (see the module docstring). ``rho``: the air density held constant
    (None: the standard atmosphere at ``alt``); ``latitude_deg`` in (-90, 90) (JSBSimError
    naming it otherwise)."""
    lat = latitude_rad(latitude_deg)
    speeds = sorted({float(v) for v in speeds})
    gammas = [math.radians(g) for g in sorted({float(g) for g in gammas_deg})]
    if len(speeds) < 1 or len(speeds) * len(gammas) < 3:
        raise JSBSimError("fit: need at least 3 distinct trim points (distinct speeds x "
                          f"distinct gammas), got {len(speeds)} x {len(gammas)}")
    t0 = time.perf_counter()
    fdm = _open_powered(aircraft, rho)
    lon = math.radians(LONGITUDE_DEG)
    points, failures, level = [], [], {}
    guess = None
    for V in speeds:
        row_guess = None
        for gam in gammas:
            try:
                tr = trim(fdm, V=V, gamma=gam, alt=alt, lat=lat, lon=lon, guess=guess)
            except JSBSimError as e:
                failures.append(str(e))
                continue
            guess = {"alpha": tr.alpha, "phi": tr.phi, "elevator": tr.elevator,
                     "aileron": tr.aileron, "rudder": tr.rudder, "throttle": tr.throttle}
            row_guess = row_guess or guess
            q = tr.quantities
            qS = q["qbar"] * q["S"]
            points.append({"V": V, "gamma_deg": math.degrees(gam), "C_L": q["C_L"],
                           "C_D": q["D"] / qS, "T_x": q["T_x"], "throttle": tr.throttle,
                           "alpha_deg": math.degrees(tr.alpha),
                           "elevator": tr.elevator, "max_trim_residual": tr.max_residual})
            if abs(gam) < 1e-12:
                level[V] = tr
        guess = row_guess
    if len(points) < 3:
        raise JSBSimError(f"fit of {aircraft}: only {len(points)} of "
                          f"{len(speeds) * len(gammas)} trims succeeded: {failures[:3]}")
    CL = np.array([p["C_L"] for p in points])
    CD = np.array([p["C_D"] for p in points])
    A = np.column_stack([np.ones_like(CL), CL**2])
    (cd0, k), *_ = np.linalg.lstsq(A, CD, rcond=None)
    res = CD - A @ np.array([cd0, k])
    for p, r in zip(points, res):
        p["C_D_residual"] = float(r)
    q = read(fdm)
    mass, S = q["mass"], q["S"]
    # effective gravity: lift of a level trim / mass (earth's rotation included)
    ref = level.get(min(level, key=lambda v: abs(v - np.median(speeds)))) if level else None
    g_eff = ref.quantities["L_eff"] / mass if ref is not None else float("nan")
    # thrust at full throttle along the velocity, at each speed's level attitude
    full = []
    for V in speeds:
        tr = level.get(V)
        alpha, phi = (tr.alpha, tr.phi) if tr is not None else (points[0]["alpha_deg"]
                                                                * math.pi / 180, 0.0)
        set_state(fdm, V, 0.0, alpha, phi, 0.0, alt, 0.0)
        set_throttle(fdm, 1.0)
        fdm.run_ic()
        spin_up(fdm, tol=1e-9)
        full.append((V, read(fdm)["T_x"]))
    Tmax = min(t for _, t in full)
    # C_L range: alpha sweep at the middle speed (frozen airframe, level trim's controls)
    Vm = speeds[len(speeds) // 2]
    trm = level.get(Vm) or next(iter(level.values()), None)
    clmax = float("nan")
    if trm is not None:
        set_throttle(fdm, trm.throttle)
        for prop, v in (("fcs/elevator-cmd-norm", trm.elevator),
                        ("fcs/aileron-cmd-norm", trm.aileron),
                        ("fcs/rudder-cmd-norm", trm.rudder)):
            fdm[prop] = v
        cls = []
        for a_deg in np.arange(-5.0, 30.01, 0.5):
            set_state(fdm, Vm, 0.0, math.radians(a_deg), 0.0, 0.0, alt, 0.0)
            fdm.run_ic()
            cls.append(read(fdm)["C_L"])
        clmax = float(max(cls))
    set_frozen(fdm, False)
    return FitResult(
        aircraft=aircraft, CD0=float(cd0), k=float(k), Tmax=float(Tmax), C_L_max=clmax,
        mass=float(mass), S=float(S), rho=float(q["rho"]), g=float(g_eff),
        rms_residual=float(np.sqrt(np.mean(res**2))), max_residual=float(np.max(np.abs(res))),
        max_trim_residual=float(max(p["max_trim_residual"] for p in points)),
        points=points, full_throttle=full, seconds=time.perf_counter() - t0)


def _open_powered(aircraft: str, rho: Optional[float]):
    """The aircraft opened (:func:`~.fdm.open_fdm`); JSBSimError naming ``aircraft`` if it
    has no engine (a glider, a ball): the point mass's thrust cannot be fitted to it."""
    fdm = open_fdm(aircraft, rho=rho)
    if engines(fdm) == 0:
        raise JSBSimError(f"aircraft: {aircraft!r} has no engine, so the point mass's thrust "
                          "(Tmax) cannot be fitted to it")
    return fdm


#: the share of the weight the thrust's normal component may carry near the stall
#: (T sin alpha): :func:`lowest_speed` refuses only speeds that cannot trim with it
THRUST_LIFT_MARGIN = 1.2


def lowest_speed(aircraft: str = OWN_AIRCRAFT, gammas_deg: Sequence[float] = (0.0,),
                 V: float = 20.0, rho: Optional[float] = 1.225, alt: float = 100.0,
                 latitude_deg: float = LATITUDE_DEG) -> tuple[float, float, float]:
    """``(V_min, V_stall, C_L_max)``: the stall speed of ``aircraft`` at the grid's steepest
    flight-path angle, V_stall = sqrt(2 m g cos(gamma) / (rho S C_L_max)) with C_L_max the
    largest lift coefficient of an alpha sweep over the trim's alpha range at ``V`` (controls
    neutral, engine off), and V_min = V_stall / sqrt(:data:`THRUST_LIFT_MARGIN`), below which
    no trim can succeed; a fit over such speeds would spend seconds per failed trim (the
    wheel's aircraft: minutes) to find that out. ``rho``, ``latitude_deg``: as
    :func:`fit_aircraft`."""
    lat = latitude_rad(latitude_deg)
    fdm = _open_powered(aircraft, rho)
    lon = math.radians(LONGITUDE_DEG)
    cls, q = [], None
    for a in np.linspace(LOWER[0], UPPER[0], 65):
        set_state(fdm, V, 0.0, float(a), 0.0, 0.0, alt, 0.0, lat=lat, lon=lon)
        fdm.run_ic()
        q = read(fdm)
        cls.append(q["C_L"])
    clmax = float(max(cls))
    if not clmax > 0:
        raise JSBSimError(f"aircraft: {aircraft!r} makes no lift over alpha in "
                          f"[{LOWER[0]}, {UPPER[0]}] rad (largest C_L {clmax:.3g})")
    cos_g = math.cos(math.radians(max(abs(g) for g in gammas_deg)))
    v_stall = math.sqrt(2 * q["mass"] * q["g"] * cos_g / (q["rho"] * q["S"] * clmax))
    return v_stall / math.sqrt(THRUST_LIFT_MARGIN), v_stall, clmax


def problem_dict(fit: FitResult, template: str | Path = "uav_climb.yaml") -> dict:
    """The template problem with the fitted constants (a plain mapping)."""
    path = Path(template)
    if not path.is_file():
        path = find_config(str(template))
    raw = yaml_load(path.read_text())
    c = raw["constants"]
    c.update(m=round(fit.mass, 6), rho=round(fit.rho, 6), Tmax=round(fit.Tmax, 4),
             S=round(fit.S, 6), CD0=round(fit.CD0, 7), k=round(fit.k, 7))
    unc = raw.get("uncertain") or {}
    for name, u in unc.items():       # an uncertain constant: its interval moves with it,
        if name in c and u.get("nominal"):     # the same fractions of the fitted nominal
            lo, hi = u["lower"] / u["nominal"], u["upper"] / u["nominal"]
            digits = 7 if name in ("CD0", "k") else 6
            unc[name] = {**u, "nominal": c[name], "lower": round(c[name] * lo, digits),
                         "upper": round(c[name] * hi, digits)}
    cl = raw["controls"]["C_L"]
    if math.isfinite(fit.C_L_max):
        cl["upper"] = float(min(cl["upper"], round(0.9 * fit.C_L_max, 4)))
    raw["name"] = f"{raw.get('name', 'problem')}_{fit.aircraft}"
    return raw


def write_problem(fit: FitResult, out: str | Path, template: str | Path = "uav_climb.yaml"
                  ) -> Path:
    """Write the fitted problem file (see the module docstring), atomically
    (:func:`robust_traj_ros.core.atomic.write_text`: complete or absent) into the existing
    directory of ``out``; the text is validated as a problem file before it is written
    (ConfigError, nothing written, if it is not one)."""
    raw = problem_dict(fit, template)
    out = Path(out)
    head = [f"# Point-mass problem fitted to the JSBSim aircraft {fit.aircraft!r}",
            f"# (robust_traj_ros.jsbsim.fit, {datetime.date.today().isoformat()}; "
            f"template {Path(str(template)).name}).",
            f"# {len(fit.points)} wings-level trims, V = "
            f"{sorted({p['V'] for p in fit.points})} m/s, gamma = "
            f"{sorted({round(p['gamma_deg'], 6) for p in fit.points})} deg, "
            f"rho = {fit.rho:.4f} kg/m^3.",
            f"# Polar C_D = CD0 + k C_L^2 (C_L effective): CD0 = {fit.CD0:.6g}, "
            f"k = {fit.k:.6g};",
            f"#   C_D residuals rms {fit.rms_residual:.3g}, max {fit.max_residual:.3g} "
            f"({100 * fit.max_residual / max(fit.CD0, 1e-12):.2f} % of CD0);",
            f"#   trims: largest body acceleration left {fit.max_trim_residual:.2g}.",
            f"# Tmax = {fit.Tmax:.4f} N (smallest full-throttle thrust along the velocity: "
            + ", ".join(f"{v:g} m/s {t:.1f} N" for v, t in fit.full_throttle) + ").",
            f"# C_L max (alpha sweep) {fit.C_L_max:.4f}; mass {fit.mass:.4f} kg, "
            f"S {fit.S:.4f} m^2, effective g {fit.g:.4f} m/s^2 (not used: g is the "
            "template's).", ""]
    text = "\n".join(head) + yaml.safe_dump(raw, sort_keys=False)
    try:
        problem_from_dict(yaml.safe_load(text), source=str(out))
    except ConfigError as e:
        raise ConfigError(f"{out}: the fitted problem is not valid, not written: {e}") from e
    atomic.write_text(out, text)
    return out
