"""``robust-traj``: solve, compare and stress the robust plans, fly them through the ROS
nodes, serve the simulated UAV over MAVLink, run campaigns, fit the point mass to a JSBSim
aircraft.

``--json`` prints exactly one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import textwrap
from typing import Iterable, Optional

from robust_traj_ros.version import __version__

DESCRIPTION = ("Solve, compare and stress the robust plans, fly them through the ROS nodes, "
               "serve the simulated UAV over MAVLink, run campaigns.")

#: the subcommands, in the order of ``robust-traj --help``, with the line it shows for each.
#: Command NAME is the module ``robust_traj_ros.apps.NAME``: its ``register(subparsers)``
#: adds the parser (this table gives the summary line) and sets ``func`` to its ``run``.
#: A command line imports only its own command's module (``robust-traj --help`` none).
COMMANDS = {
    "solve": "solve one case and optionally save the plan",
    "compare": "solve and validate cases 0-3, print a table, plot",
    "stress": "fly cases 0-3 through the sampled, saturated, rate-limited loop with the EKF, "
              "at both ends of P and several seeds",
    "campaign": "Monte Carlo dispersions and Pareto sweeps on Dask (local by default)",
    "sitl": "run the simulated UAV as a MAVLink vehicle (PX4-like by default)",
    "fly": "fly a case through the ROS nodes (simulated UAV, lockstep)",
    "jsbsim": "JSBSim 6-DOF aircraft tools: fit the point mass to an aircraft",
}


def command_module(name: str):
    """The module of subcommand ``name`` (imported now)."""
    return importlib.import_module(f"robust_traj_ros.apps.{name}")


class _Summarized:
    """The subparsers action as a command module's ``register`` sees it: every parser it
    adds gets its summary line from :data:`COMMANDS`."""

    def __init__(self, sub):
        self._sub = sub

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        return self._sub.add_parser(name, help=COMMANDS[name], **kwargs)


#: the examples at the end of each subcommand's --help (and of the top-level one)
EXAMPLES = {
    None: ["robust-traj fly --true-cd0 0.0195          # plan, estimate, control, fly",
           "robust-traj compare                        # the four cases, validated",
           "robust-traj <command> --help               # options of one command"],
    "solve": ["robust-traj solve --case 3",
              "robust-traj solve --case 3 --flight --out plan.npz   # the plan fly flies",
              "robust-traj fly --plan plan.npz                      # ... without solving"],
    "compare": ["robust-traj compare --out-dir out/compare",
                "robust-traj compare --nodes 50 --method hermite-simpson --json"],
    "stress": ["robust-traj stress --seeds 0 1 2",
               "robust-traj stress --no-estimator --rate 20",
               "robust-traj stress --replan --json"],
    "campaign": ["robust-traj campaign config/campaigns/<spec>.yaml --workers 2",
                 "robust-traj campaign SPEC.yaml --out out/campaign/run1 --resume"],
    "sitl": ["robust-traj sitl --duration 30",
             "robust-traj sitl --connect udpout:127.0.0.1:14550 --speed 2 --true-cd0 0.0195"],
    "fly": ["robust-traj fly --true-cd0 0.0195",
            "robust-traj fly --case 2 --mode feedback --true-cd0 0.0105 --out-dir out/fly2",
            "robust-traj fly --plan plan.npz --record out/bag --json",
            "robust-traj fly --vehicle jsbsim --true-cd0 0.0195   # on the 6-DOF aircraft"],
    "jsbsim": ["robust-traj jsbsim fit --aircraft rtr_uav --json",
               "robust-traj jsbsim fit --aircraft c172p --out c172p.yaml"],
}


def _epilog(name) -> str:
    return "examples:\n" + "\n".join("  " + line for line in EXAMPLES[name])


def build_parser(commands: Optional[Iterable[str]] = None) -> argparse.ArgumentParser:
    """The ``robust-traj`` parser with the full parsers of ``commands`` (default: all),
    whose modules are imported; the other commands are listed by name and summary only."""
    full = set(COMMANDS if commands is None else commands)
    ap = argparse.ArgumentParser(prog="robust-traj", description=textwrap.fill(DESCRIPTION, 79),
                                 epilog=_epilog(None),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"robust-traj {__version__}",
                    help="print the version and exit")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND",
                            title="commands")
    for name, summary in COMMANDS.items():
        if name not in full:
            sub.add_parser(name, help=summary, add_help=False)
            continue
        p = command_module(name).register(_Summarized(sub))
        if name in EXAMPLES:
            # the examples keep their lines; the description and the command's own
            # epilogue (its exit codes) are wrapped here instead
            own = "\n\n" + textwrap.fill(p.epilog, 79) if p.epilog else ""
            p.epilog = _epilog(name) + own
            p.formatter_class = argparse.RawDescriptionHelpFormatter
            if p.description and "\n" not in p.description:
                p.description = textwrap.fill(p.description, 79)
    return ap


def _command_of(argv: list[str]) -> Optional[str]:
    """The subcommand named on a command line (the first word that is not an option:
    ``robust-traj`` itself has no option taking a value), or None."""
    name = next((a for a in argv if not a.startswith("-")), None)
    return name if name in COMMANDS else None


def main(argv=None) -> int:
    """The ``robust-traj`` console command. Exit codes: 0 success, 2 configuration error,
    3 solver failure, 130 interrupted, and each subcommand's own (its module docstring)."""
    words = sys.argv[1:] if argv is None else list(argv)
    command = _command_of(words)
    args = build_parser([command] if command else []).parse_args(words)
    from robust_traj_ros.apps.common import exit_now, run_command  # noqa: PLC0415 (a command)

    rc = run_command(args)
    if argv is None and getattr(args, "exit_now", False):
        exit_now(rc)        # the process's own command line (robust-traj fly ...) only
    return rc


if __name__ == "__main__":
    sys.exit(main())
