"""The fixed-wing UAV point-mass model of spec section 4, eqs. (16)-(24).

State x = (x, y, h, chi, gamma, V), control u = (C_L, mu, delta_T).
Any of the Table 1 constants (m, g, rho, Tmax, S, CD0, k) can be declared
uncertain; they then become entries of the parameter vector p, the others are
numeric constants folded into the expression graph.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import casadi as ca

from robust_traj_ros.core.model.model import Control, Model, ModelError, Parameter, State

STATE_NAMES = ("x", "y", "h", "chi", "gamma", "V")
CONTROL_NAMES = ("C_L", "mu", "delta_T")
CONSTANT_NAMES = ("m", "g", "rho", "Tmax", "S", "CD0", "k")
#: the SI unit of every state, control and constant of the model (a problem file may write
#: angles in degrees instead: ``deg``, rates ``deg/s``)
SI_UNITS = {"x": "m", "y": "m", "h": "m", "chi": "rad", "gamma": "rad", "V": "m/s",
            "C_L": "-", "mu": "rad", "delta_T": "-",
            "m": "kg", "g": "m/s^2", "rho": "kg/m^3", "Tmax": "N", "S": "m^2", "CD0": "-",
            "k": "-"}


def fixed_wing_dynamics(x, u, c: Mapping):
    """Right-hand side (16)-(21) with forces (22)-(24); c maps constant names to values/symbols."""
    _, _, _, chi, gamma, V = (x[i] for i in range(6))
    C_L, mu, delta_T = (u[i] for i in range(3))
    qS = 0.5 * c["rho"] * V**2 * c["S"]
    T = delta_T * c["Tmax"]                       # (22)
    L = qS * C_L                                  # (23)
    D = qS * (c["CD0"] + c["k"] * C_L**2)         # (24)
    m, g = c["m"], c["g"]
    return ca.vertcat(
        V * ca.cos(chi) * ca.cos(gamma),          # (16) xdot
        V * ca.sin(chi) * ca.cos(gamma),          # (17) ydot
        V * ca.sin(gamma),                        # (18) hdot
        L * ca.sin(mu) / (m * V * ca.cos(gamma)),  # (19) chidot
        (L * ca.cos(mu) - m * g * ca.cos(gamma)) / (m * V),  # (20) gammadot
        (T - D) / m - g * ca.sin(gamma),          # (21) Vdot
    )


def build_fixed_wing_model(
    constants: Mapping[str, float],
    uncertain: Sequence[Parameter],
    states: Sequence[State],
    controls: Sequence[Control],
    name: str = "fixed_wing_point_mass",
) -> Model:
    """Assemble the UAV model; ``uncertain`` parameters override ``constants``.

    A constant that is also uncertain may be left out of ``constants``; if it is given, it
    must be the parameter's nominal value (p0: one value of it everywhere). The model's
    ``constants`` hold every constant, the uncertain ones at their nominal values."""
    missing = [n for n in CONSTANT_NAMES
               if n not in constants and n not in {q.name for q in uncertain}]
    if missing:
        raise ModelError(f"constants: missing {missing} (required: {list(CONSTANT_NAMES)})")
    for q in uncertain:
        if q.name in constants and float(constants[q.name]) != float(q.nominal):
            raise ModelError(f"constants.{q.name} = {constants[q.name]} differs from "
                             f"uncertain.{q.name}.nominal = {q.nominal}: the nominal value "
                             f"is p0; give one value (or leave constants.{q.name} out)")
    unknown = [q.name for q in uncertain if q.name not in CONSTANT_NAMES]
    if unknown:
        raise ModelError(f"uncertain: unknown parameter(s) {unknown}; "
                         f"allowed {list(CONSTANT_NAMES)}")
    if [s.name for s in states] != list(STATE_NAMES):
        raise ModelError(f"states: expected exactly {list(STATE_NAMES)} in this order")
    if [c.name for c in controls] != list(CONTROL_NAMES):
        raise ModelError(f"controls: expected exactly {list(CONTROL_NAMES)} in this order")
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u", 3)
    p = ca.SX.sym("p", len(uncertain))
    values = {n: float(constants[n]) for n in CONSTANT_NAMES if n in constants}
    for j, q in enumerate(uncertain):
        values[q.name] = p[j]
    xdot = fixed_wing_dynamics(x, u, values)
    return Model.from_expressions(
        name, x, u, p, xdot, states, controls, uncertain,
        description="Fixed-wing UAV point-mass model, spec eqs. (16)-(24)",
        constants={**{n: float(constants[n]) for n in constants},
                   **{q.name: float(q.nominal) for q in uncertain
                      if q.name in CONSTANT_NAMES}})
