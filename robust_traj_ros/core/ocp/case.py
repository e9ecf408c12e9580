"""The four cases of the robust OCP (spec section 5, Table 3)."""

from __future__ import annotations

from enum import IntEnum

from robust_traj_ros.core.checks import ConfigError


class Case(IntEnum):
    """The four cases of spec Table 3: which sensitivity ODE, which cost, which update.

    ==========  =====================  ===================  =====================
    case        sensitivity ODE        cost                 update in flight
    ==========  =====================  ===================  =====================
    NOMINAL     none                   min tf (27)          none
    OPEN_LOOP   open loop (3)          tf + int S^2 (29)    none
    CLOSED_LOOP closed loop (9), (10)  (29), gains (11)     feedback (8)
    PREDICTED   closed loop (9), (10)  (29), gains (11)     predicted (13),
                                                            constraints (14), (15)
    ==========  =====================  ===================  =====================
    """

    NOMINAL = 0       # min tf (27)
    OPEN_LOOP = 1     # tf + int S_x^2 dt, open-loop sensitivities (3)
    CLOSED_LOOP = 2   # closed-loop sensitivities (9) with gains (11); update (8)
    PREDICTED = 3     # as case 2 plus worst-case update constraints (14),(15); update (13)

    @property
    def has_sensitivity(self) -> bool:
        """S = dx/dp is a decision variable (cases 1-3)."""
        return self != Case.NOMINAL

    @property
    def has_gains(self) -> bool:
        """The gains K = du/dx are decision variables (cases 2, 3)."""
        return self in (Case.CLOSED_LOOP, Case.PREDICTED)

    @property
    def control_law(self) -> str:
        """The control update flown with the plan: open loop, (8) or (13)."""
        return {0: "open_loop", 1: "open_loop", 2: "feedback", 3: "predicted"}[int(self)]

    @property
    def laws(self) -> tuple[str, ...]:
        """The control laws a plan of this case can fly: ``open_loop`` alone without gains
        K (cases 0, 1: feedback (8) needs K, the predicted update (13) K S); all three
        with them (cases 2, 3)."""
        return ("open_loop", "feedback", "predicted") if self.has_gains else ("open_loop",)


def case_of(case) -> Case:
    """``case`` (a :class:`Case` or 0-3) as a Case; ConfigError naming ``case`` and the
    allowed values otherwise."""
    try:
        if isinstance(case, bool) or int(case) != case:
            raise ValueError
        return Case(int(case))
    except (TypeError, ValueError):
        raise ConfigError(f"case: {case!r} is not one of 0, 1, 2, 3 (the cases of the "
                          "method: nominal, open-loop, closed-loop, predicted)") from None
