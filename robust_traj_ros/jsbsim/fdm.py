"""Opening a JSBSim aircraft and reading the point-mass quantities from it.

Aircraft are found by name: the package's own ``aircraft/<name>/<name>.xml`` first
(:data:`OWN_AIRCRAFT` is the spec's UAV), then the aircraft shipped with the ``jsbsim``
wheel. :func:`open_fdm` returns a loaded ``jsbsim.FGFDMExec``,
without the data logging an aircraft file may declare (its ``<output>`` elements).

What the point mass means, read from the 6-DOF (:func:`read`):

* the non-gravity force F (aerodynamic + propulsive, body axes) in wind axes
  (x along the airspeed, z in the plane of symmetry, Stevens & Lewis eq. 2.3-2):
  ``T_x = Fx_w(propulsion)`` is the thrust along the velocity, ``D = -Fx_w(aero)`` the
  drag, and the effective lift coefficient ``C_L = -Fz_w / (q S) = (L + T sin alpha) / (q S)``
  (thrust along the body x axis, beta = 0);
* the bank of the lift vector about the velocity: ``mu_F``, the direction of the whole
  non-gravity force normal to the velocity (lift, thrust's normal part and the side
  force), from the vertical plane through the velocity (NED sense: positive right wing
  down); the point mass's L at bank mu is that force. ``phi_w``, the wind-axis bank, differs
  from it by the side force's share (about 1 deg in a 30 deg turn with the rudder trimmed
  for the yaw rate);
* course ``psi_v = atan2(v_e, v_n)`` (from north, positive east), flight-path angle
  ``gamma = atan2(-v_d, |v_h|)`` and airspeed ``V`` (no wind).

The manoeuvre frame of the project (x along ``course_origin_deg``, y to its left, h up,
chi counter-clockwise, mu positive toward +y) follows the formulas of
``robust_traj_ros/mavlink/mapping.py`` (``ned_to_map``, ``heading_to_chi``,
``roll_NED = -mu``); ``frame`` is any object with that module's ``FrameConfig``
attributes (``course_origin_deg``, ``origin_north_m``, ``origin_east_m``,
``h_offset_m``), or None for the default (x = north, origin at the reference point).
tests/test_jsbsim.py checks these formulas against that module.

Positions: local NED about a reference latitude/longitude (the vehicle's start), from
JSBSim's geodetic position with the WGS84 radii of curvature at the reference (exact to
second order in distance / earth radius: 1e-9 relative over a 200 m manoeuvre).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

FT = 0.3048                    # m per ft
LBF = 4.4482216152605          # N per lbf
SLUG = 14.593902937206364      # kg per slug
SLUG_FT3 = SLUG / FT**3        # kg/m^3 per slug/ft^3
SLUG_FT2 = SLUG * FT**2        # kg m^2 per slug ft^2
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3

AIRCRAFT_DIR = Path(__file__).resolve().with_name("aircraft")
OWN_AIRCRAFT = "rtr_uav"

#: JSBSim's default integrators (FGPropagate.cpp), restored after a frozen-airframe phase
INTEGRATORS = {"simulation/integrator/rate/rotational": 1,       # rectangular Euler
               "simulation/integrator/rate/translational": 3,    # Adams-Bashforth 2
               "simulation/integrator/position/rotational": 1,
               "simulation/integrator/position/translational": 4}  # Adams-Bashforth 3

#: the airspeeds [m/s] and flight-path angles [rad] a trim takes
#: (:func:`robust_traj_ros.jsbsim.trim.trim`; ``robust-traj jsbsim fit`` checks them first)
V_RANGE = (1.0, 500.0)
GAMMA_RANGE = (-1.2, 1.2)


class JSBSimError(RuntimeError):
    """JSBSim is missing, an aircraft is unknown or does not load, or a trim fails."""


#: the latitudes [deg] of a reference point, the poles excluded (east has no direction
#: there: the local frame, :class:`Reference`, divides by cos(latitude))
LATITUDE_RANGE_DEG = (-90.0, 90.0)


def latitude_rad(latitude_deg, error: type[Exception] = JSBSimError) -> float:
    """``latitude_deg`` [deg] in radians; ``error`` naming ``latitude_deg`` and the range
    (-90, 90) if it is not a finite number strictly inside it (a NaN went on into JSBSim's
    initial conditions and came out as an aircraft that 'makes no lift')."""
    lo, hi = LATITUDE_RANGE_DEG
    if isinstance(latitude_deg, bool) or not isinstance(latitude_deg, (int, float, np.number)) \
            or not (math.isfinite(latitude_deg) and lo < latitude_deg < hi):
        raise error(f"latitude_deg: expected a finite latitude in ({lo:g}, {hi:g}) deg, got "
                    f"{latitude_deg!r}")
    return math.radians(float(latitude_deg))


def _jsbsim():
    os.environ.setdefault("JSBSIM_DEBUG", "0")      # no start-up banner
    try:
        import jsbsim  # noqa: PLC0415 (optional dependency, imported when used)
    except ImportError as e:   # pragma: no cover - the install brings jsbsim
        raise JSBSimError("the jsbsim package is not installed (pip install jsbsim)") from e
    return jsbsim


def jsbsim_root() -> Path:
    """The jsbsim wheel's root directory (its aircraft/, engine/, systems/)."""
    return Path(_jsbsim().get_default_root_dir())


def aircraft_dir(name: str) -> Path:
    """The directory holding ``name/name.xml``: the package's own aircraft first."""
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise JSBSimError(f"aircraft: expected a plain aircraft name, got {name!r}")
    for base in (AIRCRAFT_DIR, jsbsim_root() / "aircraft"):
        if (base / name / f"{name}.xml").is_file():
            return base
    raise JSBSimError(f"aircraft: {name!r} not found; available: {', '.join(list_aircraft())}")


def list_aircraft() -> list[str]:
    """Names of the aircraft that can be opened (own first, then the wheel's)."""
    names = []
    for base in (AIRCRAFT_DIR, jsbsim_root() / "aircraft"):
        if base.is_dir():
            names += sorted(p.name for p in base.iterdir()
                            if (p / f"{p.name}.xml").is_file() and p.name not in names)
    return names


def open_fdm(aircraft: str = OWN_AIRCRAFT, rate_hz: float = 400.0,
             rho: Optional[float] = None):
    """A loaded ``FGFDMExec`` for ``aircraft`` stepping at ``rate_hz``.

    ``rho`` [kg/m^3]: hold the air density at this value (JSBSim's
    ``atmosphere/override/density``), as the point mass does; None: the standard
    atmosphere."""
    if not (isinstance(rate_hz, (int, float)) and 10.0 <= rate_hz <= 10000.0):
        raise JSBSimError(f"rate_hz: expected a rate in [10, 10000] Hz, got {rate_hz!r}")
    jsbsim = _jsbsim()
    base = aircraft_dir(aircraft)
    fdm = jsbsim.FGFDMExec(str(jsbsim_root()), None)
    fdm.set_debug_level(0)
    with _without_logging(base, aircraft) as path:
        fdm.set_aircraft_path(str(path))
        if not fdm.load_model(aircraft):
            raise JSBSimError(f"aircraft: {aircraft!r} did not load from {base}")
    fdm.set_aircraft_path(str(base))
    fdm.set_dt(1.0 / rate_hz)
    if rho is not None:
        if not (isinstance(rho, (int, float)) and 0.01 <= rho <= 3.0):
            raise JSBSimError(f"rho: expected a density in [0.01, 3] kg/m^3, got {rho!r}")
        fdm["atmosphere/override/density"] = rho / SLUG_FT3
    return fdm


@contextlib.contextmanager
def _without_logging(base: Path, name: str) -> Iterator[Path]:
    """An aircraft directory holding ``name`` without its data logging: the wheel's
    aircraft files may declare ``<output>`` elements (c172x, B17, ...: a CSV file next to
    JSBSim's root, reopened at every ``run_ic`` with an error on stdout when that fails).
    If ``name.xml`` has any, it is loaded from a temporary copy without them (the
    aircraft's other files linked); else ``base`` itself."""
    xml = base / name / f"{name}.xml"
    try:
        tree = ET.parse(xml)
    except (ET.ParseError, OSError):        # JSBSim reports what it cannot load
        yield base
        return
    root = tree.getroot()
    outputs = root.findall("output")
    if not outputs:
        yield base
        return
    for el in outputs:
        root.remove(el)
    with tempfile.TemporaryDirectory(prefix="rtr-aircraft-") as tmp:
        copy = Path(tmp) / name
        copy.mkdir()
        for entry in (base / name).iterdir():
            if entry.name != xml.name:
                (copy / entry.name).symlink_to(entry)
        tree.write(copy / xml.name, encoding="utf-8", xml_declaration=True)
        yield Path(tmp)


def set_frozen(fdm, frozen: bool) -> None:
    """Freeze the airframe (no integration of the rigid-body state; forces, moments and
    accelerations are still computed and the engines still run) or release it."""
    for prop, kind in INTEGRATORS.items():
        fdm[prop] = 0 if frozen else kind


# ----------------------------------------------------------------------- frames
def _frame(frame) -> tuple[float, float, float, float]:
    if frame is None:
        return 0.0, 0.0, 0.0, 0.0
    vals = tuple(float(getattr(frame, k)) for k in (
        "course_origin_deg", "origin_north_m", "origin_east_m", "h_offset_m"))
    if not all(math.isfinite(v) for v in vals):
        raise JSBSimError(f"frame: values must be finite, got {vals}")
    return math.radians(vals[0]), vals[1], vals[2], vals[3]


def wrap_pi(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def ned_to_map(n: float, e: float, d: float, frame=None) -> tuple[float, float, float]:
    psi0, n0, e0, h0 = _frame(frame)
    dn, de = n - n0, e - e0
    return (dn * math.cos(psi0) + de * math.sin(psi0),
            dn * math.sin(psi0) - de * math.cos(psi0), -d + h0)


def map_to_ned(x: float, y: float, h: float, frame=None) -> tuple[float, float, float]:
    psi0, n0, e0, h0 = _frame(frame)
    return (n0 + x * math.cos(psi0) + y * math.sin(psi0),
            e0 + x * math.sin(psi0) - y * math.cos(psi0), h0 - h)


def course_to_chi(psi: float, frame=None) -> float:
    return wrap_pi(_frame(frame)[0] - psi)


def chi_to_course(chi: float, frame=None) -> float:
    return wrap_pi(_frame(frame)[0] - chi)


@dataclass(frozen=True)
class Reference:
    """Local NED about a geodetic reference point (WGS84 radii of curvature there)."""

    lat: float          # rad, geodetic
    lon: float          # rad

    @property
    def radii(self) -> tuple[float, float]:
        s2 = math.sin(self.lat) ** 2
        w = math.sqrt(1.0 - WGS84_E2 * s2)
        return WGS84_A * (1.0 - WGS84_E2) / w**3, WGS84_A / w     # meridian, prime vertical

    def to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        rm, rn = self.radii
        return ((lat - self.lat) * (rm + alt),
                wrap_pi(lon - self.lon) * (rn + alt) * math.cos(self.lat), -alt)

    def to_geodetic(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        rm, rn = self.radii
        alt = -d
        return (self.lat + n / (rm + alt),
                self.lon + e / ((rn + alt) * math.cos(self.lat)), alt)


# -------------------------------------------------------------------- reading
def body_to_wind(alpha: float, beta: float, f) -> tuple[float, float, float]:
    """Body-axis vector -> wind axes (Stevens & Lewis eq. 2.3-2)."""
    ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
    fx, fy, fz = f
    return (ca * cb * fx + sb * fy + sa * cb * fz,
            -ca * sb * fx + cb * fy - sa * sb * fz,
            -sa * fx + ca * fz)


def euler_to_ned(phi: float, theta: float, psi: float) -> np.ndarray:
    """Rotation matrix body -> NED of the ZYX Euler angles."""
    cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                              math.cos(psi), math.sin(psi))
    return np.array([[ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
                     [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
                     [-st, sf * ct, cf * ct]])


def wind_bank(alpha: float, beta: float, phi: float, theta: float, psi: float) -> float:
    """Bank angle of the wind axes about the velocity (NED sense, right wing down > 0):
    the rotation about x_w from the vertical plane through the velocity to z_w."""
    cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                              math.cos(psi), math.sin(psi))
    R = ((ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
         (ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
         (-st, sf * ct, cf * ct))
    ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
    xb, zb = (ca * cb, sb, sa * cb), (-sa, 0.0, ca)
    xw = [r[0] * xb[0] + r[1] * xb[1] + r[2] * xb[2] for r in R]
    zw = [r[0] * zb[0] + r[1] * zb[1] + r[2] * zb[2] for r in R]
    nh = math.hypot(xw[0], xw[1])
    if nh < 1e-9:
        return 0.0
    yv = (-xw[1] / nh, xw[0] / nh, 0.0)
    zv = (xw[1] * yv[2] - xw[2] * yv[1], xw[2] * yv[0] - xw[0] * yv[2],
          xw[0] * yv[1] - xw[1] * yv[0])                      # x_w cross y_v
    return math.atan2(-(zw[0] * yv[0] + zw[1] * yv[1]),
                      zw[0] * zv[0] + zw[1] * zv[1] + zw[2] * zv[2])


def read(fdm) -> dict:
    """The 6-DOF quantities in SI units (rad, m, s, N) and what the point mass means."""
    g = fdm.get_property_value
    alpha, beta = g("aero/alpha-rad"), g("aero/beta-rad")
    phi, theta, psi = g("attitude/phi-rad"), g("attitude/theta-rad"), g("attitude/psi-rad")
    vn, ve, vd = (g("velocities/v-north-fps") * FT, g("velocities/v-east-fps") * FT,
                  g("velocities/v-down-fps") * FT)
    V = g("velocities/vt-fps") * FT
    qbar = g("aero/qbar-psf") * LBF / FT**2
    S = g("metrics/Sw-sqft") * FT**2
    m = g("inertia/mass-slugs") * SLUG
    fa = body_to_wind(alpha, beta, (g("forces/fbx-aero-lbs") * LBF, g("forces/fby-aero-lbs")
                                    * LBF, g("forces/fbz-aero-lbs") * LBF))
    fp = body_to_wind(alpha, beta, (g("forces/fbx-prop-lbs") * LBF, g("forces/fby-prop-lbs")
                                    * LBF, g("forces/fbz-prop-lbs") * LBF))
    fw = (fa[0] + fp[0], fa[1] + fp[1], fa[2] + fp[2])
    qS = max(qbar * S, 1e-9)
    phi_w = wind_bank(alpha, beta, phi, theta, psi)
    gamma = math.atan2(-vd, math.hypot(vn, ve))
    # velocity-frame components of the non-gravity force (y: horizontal right, z: down
    # in the vertical plane): the point-mass chi-dot and gamma-dot of this force
    cw, sw = math.cos(phi_w), math.sin(phi_w)
    f_lat = fw[1] * cw - fw[2] * sw
    f_vert = fw[1] * sw + fw[2] * cw
    gacc = g("accelerations/gravity-ft_sec2") * FT
    Vs = max(V, 1e-6)
    return {
        "alpha": alpha, "beta": beta, "phi": phi, "theta": theta, "psi": psi,
        "p": g("velocities/p-rad_sec"), "q": g("velocities/q-rad_sec"),
        "r": g("velocities/r-rad_sec"),
        "pdot": g("accelerations/pdot-rad_sec2"), "qdot": g("accelerations/qdot-rad_sec2"),
        "rdot": g("accelerations/rdot-rad_sec2"), "alphadot": g("aero/alphadot-rad_sec"),
        "udot": g("accelerations/udot-ft_sec2") * FT, "vdot": g("accelerations/vdot-ft_sec2")
        * FT, "wdot": g("accelerations/wdot-ft_sec2") * FT,
        "vn": vn, "ve": ve, "vd": vd, "V": V, "gamma": gamma, "course": math.atan2(ve, vn),
        "lat": g("position/lat-geod-rad"), "lon": g("position/long-gc-rad"),
        "alt": g("position/h-sl-meters"), "qbar": qbar, "S": S, "mass": m,
        "rho": g("atmosphere/rho-slugs_ft3") * SLUG_FT3,
        "thrust": g("propulsion/engine/thrust-lbs") * LBF, "T_x": fp[0], "D": -fa[0],
        "side": fw[1], "L_eff": -fw[2], "C_L": -fw[2] / qS, "phi_w": phi_w,
        "mu_F": math.atan2(f_lat, -f_vert),
        "chi_dot": f_lat / (m * Vs * max(math.cos(gamma), 1e-6)),
        "gamma_dot": -(f_vert / m + gacc * math.cos(gamma)) / Vs,
        "g": gacc,
    }
