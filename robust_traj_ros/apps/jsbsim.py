"""``robust-traj jsbsim ...``: the JSBSim aircraft tools (see docs/jsbsim.md).

``jsbsim fit --aircraft NAME [--out FILE]`` trims the aircraft over a grid of speeds and
flight-path angles, fits the point mass (CD0, k, Tmax, C_L range) and writes a problem
file (:mod:`robust_traj_ros.jsbsim.fit`), atomically (complete or absent). ``--aircraft``,
``--speeds`` (not below the aircraft's stall speed:
:func:`~robust_traj_ros.jsbsim.fit.lowest_speed`) and ``--out`` are checked before the fit;
``--out``: a file name in an existing, writable directory (a directory, or a missing parent
directory, is a configuration error); only the default ``out/jsbsim/<aircraft>.yaml`` has
its directory created; ``--template`` is loaded before the fit too. :func:`register` adds
the subcommand to the command line's subparsers; :func:`run` runs the chosen tool. Exit
codes: 0 success, 2 invalid arguments, found before the fit (an unknown aircraft or one
without an engine, speeds below its stall, ``--out``, ``--template``), 3 the fit failed
after its trims (fewer than 3 trims succeeded, or the fitted constants do not make a valid
problem: nothing written), 6 the file could not be written.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from robust_traj_ros.apps.common import (
    EXIT_SOLVE,
    check_output_dir,
    check_output_file,
    exit_codes,
    print_json,
    standalone,
)
from robust_traj_ros.core.checks import ConfigError, check_number
from robust_traj_ros.jsbsim.fdm import GAMMA_RANGE, V_RANGE

#: the largest |--gammas| [deg]: the trim's range
GAMMA_MAX_DEG = round(math.degrees(GAMMA_RANGE[1]), 2)
#: --speeds' default [m/s]: the package's UAV's (the fit of docs/jsbsim.md)
DEFAULT_SPEEDS = [14.0, 15.5, 17.0, 18.5, 20.0]
#: the exit code of a fit that failed after its trims, in the --help epilogue
FIT_FAILED = (f"{EXIT_SOLVE} the fit failed (fewer than 3 trims succeeded, or the fitted "
              "constants do not make a valid problem), ")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``jsbsim`` (with its tool ``fit``) to the ``robust-traj`` subcommands."""
    p = subparsers.add_parser("jsbsim",
                              description="Tools for the JSBSim aircraft (docs/jsbsim.md).",
                              epilog=exit_codes(own=FIT_FAILED))
    p.set_defaults(func=run, exit_now=True)   # no teardown: see common.exit_now
    sub = p.add_subparsers(dest="jsbsim_command", required=True, metavar="TOOL",
                           help="fit: the point mass fitted to an aircraft")
    f = sub.add_parser("fit", help="fit the point-mass model to an aircraft and write a "
                       "problem file", description=(
                           "Trim the aircraft over a grid of airspeeds and flight-path "
                           "angles, fit CD0 + k C_L^2, Tmax and the C_L range, and write a "
                           "problem file (the template's states, controls and settings)."),
                       epilog="example: robust-traj jsbsim fit --aircraft c172p --speeds "
                              "45 50 55 --gammas 0 2 4 --standard-atmosphere --out c172p.yaml "
                              "(the default speeds are the UAV's, below a C172's stall); "
                              + exit_codes(own=FIT_FAILED) + " (an unknown aircraft or "
                              "speeds below its stall are configuration errors, found before "
                              "the fit)")
    f.add_argument("--aircraft", default="rtr_uav",
                   help="aircraft name: the package's own (rtr_uav) or one of the jsbsim "
                        "wheel's (c172p, ...)")
    f.add_argument("--out", default=None, metavar="FILE",
                   help="problem file to write, in an existing directory (default: "
                        "out/jsbsim/<aircraft>.yaml, its directory created if missing)")
    f.add_argument("--template", default="uav_climb.yaml",
                   help="problem file whose states, controls and settings are kept")
    f.add_argument("--speeds", type=float, nargs="+", default=DEFAULT_SPEEDS,
                   metavar="V", help=f"trim airspeeds [m/s], each in [{V_RANGE[0]:g}, "
                                     f"{V_RANGE[1]:g}] and not far below the aircraft's "
                                     "stall speed (checked before the fit)")
    f.add_argument("--gammas", type=float, nargs="+", default=[0.0, 5.0, 10.0, 15.0, 20.0,
                                                                25.0],
                   metavar="DEG", help=f"trim flight-path angles [deg], each in "
                                       f"[{-GAMMA_MAX_DEG:g}, {GAMMA_MAX_DEG:g}]; at least "
                                       "3 distinct points in all (speeds x angles)")
    f.add_argument("--standard-atmosphere", action="store_true",
                   help="JSBSim's standard atmosphere instead of the template's rho")
    f.add_argument("--json", action="store_true", help="print the fit as JSON on stdout")
    f.set_defaults(tool=cmd_fit)
    return p


def run(args) -> int:
    """``robust-traj jsbsim TOOL``: the tool's exit code."""
    return args.tool(args)


def output_path(args) -> Path:
    """The problem file ``fit`` writes, checked: ``--out`` must name a file (not a
    directory) in an existing, writable directory; the default
    ``out/jsbsim/<aircraft>.yaml`` is in a directory created if missing. ConfigError
    (exit 2) otherwise."""
    if args.out is not None:
        return check_output_file("--out", args.out)
    out = Path("out") / "jsbsim" / f"{args.aircraft}.yaml"
    check_output_dir("--out", out.parent)
    if out.parent.exists():
        check_output_file("--out", out)
    return out


def check_grid(args) -> None:
    """--speeds and --gammas within the trim's ranges, with 3 distinct points at least
    (ConfigError naming the option: exit 2, before any trim)."""
    for v in args.speeds:
        check_number("--speeds", v, *V_RANGE)
    for g in args.gammas:
        check_number("--gammas", g, -GAMMA_MAX_DEG, GAMMA_MAX_DEG)
    n = len(set(args.speeds)) * len(set(args.gammas))
    if n < 3:
        raise ConfigError(f"--speeds, --gammas: {n} distinct trim point(s); the fit needs 3 "
                          "at least (distinct speeds x distinct angles)")


def _option_error(e: Exception) -> ConfigError:
    """A JSBSim error about the aircraft (``aircraft: ...``) as one about ``--aircraft``;
    any other (the jsbsim package missing, ...) as it is."""
    msg = str(e)
    return ConfigError(f"--{msg}" if msg.startswith("aircraft:") else msg)


def cmd_fit(args) -> int:
    from robust_traj_ros.core.problem import find_config, load_problem  # noqa: PLC0415
    from robust_traj_ros.jsbsim.fdm import JSBSimError, aircraft_dir  # noqa: PLC0415
    from robust_traj_ros.jsbsim.fit import (  # noqa: PLC0415
        fit_aircraft,
        lowest_speed,
        write_problem,
    )

    check_grid(args)
    try:
        aircraft_dir(args.aircraft)             # (its name is in the default --out)
    except JSBSimError as e:                    # "aircraft: ..." -> "--aircraft: ..."
        raise _option_error(e) from e
    out = output_path(args)                     # before the fit (seconds), not after it
    try:                                        # (written with the fit: checked before it)
        template = load_problem(find_config(args.template))
    except ConfigError as e:
        raise ConfigError(f"--template: {e}") from e
    rho = None if args.standard_atmosphere else template.model.constants["rho"]
    try:
        v_min, v_stall, clmax = lowest_speed(args.aircraft, args.gammas,
                                             V=min(args.speeds), rho=rho)
    except JSBSimError as e:                    # "aircraft: ..." (no engine, no lift)
        raise _option_error(e) from e
    slow = sorted({v for v in args.speeds if v < v_min})
    if slow:
        raise ConfigError(
            f"--speeds: {', '.join(f'{v:g}' for v in slow)} m/s below what "
            f"{args.aircraft} can trim at: its stall speed is {v_stall:.3g} m/s (C_L max "
            f"{clmax:.3g} of an alpha sweep), the fit needs speeds in [{v_min:.3g}, "
            f"{V_RANGE[1]:g}] m/s" + (" (the default speeds are the package's UAV's)"
                                      if args.speeds == DEFAULT_SPEEDS else ""))
    try:
        fit = fit_aircraft(args.aircraft, speeds=args.speeds, gammas_deg=args.gammas, rho=rho)
        if args.out is None:
            out.parent.mkdir(parents=True, exist_ok=True)     # the default directory only
        out = write_problem(fit, out, template=args.template)
    except (JSBSimError, ConfigError) as e:     # the arguments passed: the fit itself failed
        print(f"robust-traj jsbsim fit: the fit failed: {e}", file=sys.stderr)
        return EXIT_SOLVE
    if args.json:
        print_json({**fit.to_dict(), "out": str(out)})
    else:
        print(f"{fit.aircraft}: CD0 {fit.CD0:.6g}, k {fit.k:.6g}, Tmax {fit.Tmax:.4g} N, "
              f"C_L max {fit.C_L_max:.4g}; C_D residuals rms {fit.rms_residual:.3g}, max "
              f"{fit.max_residual:.3g}; {len(fit.points)} trims in {fit.seconds:.1f} s -> {out}")
    return 0


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.jsbsim fit ...`` (= ``robust-traj jsbsim fit``)."""
    return standalone(register, "jsbsim", argv)


if __name__ == "__main__":
    sys.exit(main())
