"""The params files ``config/params/<node>.yaml``, generated from the nodes' parameter tables.

Each file holds every parameter a node declares, with its default for the shipped problem
(``config/uav_climb.yaml``) and a comment (description, type, range or choices), under the
key ``/**/<node>`` (any namespace). The parameters whose default comes from the problem
file (N, the gain bounds, p0, the initial state, ...) are commented out, so that a node
given the file with another ``config_file`` takes that problem's defaults. The launch
files pass them with ``parameters=[file]``; by hand: ``<node>_node --ros-args
--params-file config/params/<node>.yaml``.

Regenerate after changing a table: ``python -m robust_traj_ros.nodes.params_files`` (writes
``config/params``; ``--check`` only compares, status 1 if a file differs).
``tests/test_params.py`` fails when a file and its table differ.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Optional

from robust_traj_ros.ros.params import params_file_text

#: node name -> module of the node (each has ``parameters(problem)``)
NODES = {
    "planner": "robust_traj_ros.nodes.planner",
    "drag_estimator": "robust_traj_ros.nodes.drag_estimator",
    "controller": "robust_traj_ros.nodes.controller",
    "sim_uav": "robust_traj_ros.nodes.sim_uav",
    "mavlink_bridge": "robust_traj_ros.nodes.mavlink_bridge",
}
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "config" / "params"


def render(node: str, problem=None) -> str:
    """The params file text of ``node`` (defaults of ``problem``, the shipped one if None)."""
    from robust_traj_ros.core.problem import load_problem  # noqa: PLC0415 (only when rendering)

    pb = problem if problem is not None else load_problem()
    table = importlib.import_module(NODES[node]).parameters(pb)
    header = (f"Parameters of the {node} node and their defaults for the shipped problem\n"
              "(config/uav_climb.yaml), one comment each: description (type; range or "
              "choices).\nThose whose default comes from the problem file are commented "
              "out (the node takes\nthe default of its config_file); uncomment one to fix "
              "it.\nGenerated from the node's parameter table by\n"
              "`python -m robust_traj_ros.nodes.params_files`; do not edit by hand (a test "
              "compares).\nUse: <node>_node --ros-args --params-file <this file>, or "
              "parameters=[<this file>]\nin a launch file. The key /**/<node> matches any "
              "namespace.")
    return params_file_text(node, table, header)


def main(argv: Optional[list] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robust_traj_ros.nodes.params_files",
                                 description="write (or --check) config/params/<node>.yaml")
    ap.add_argument("--dir", type=Path, default=DEFAULT_DIR)
    ap.add_argument("--check", action="store_true", help="compare only; status 1 if stale")
    args = ap.parse_args(argv)
    stale = []
    if not args.check:
        args.dir.mkdir(parents=True, exist_ok=True)
    for node in NODES:
        path = args.dir / f"{node}.yaml"
        text = render(node)
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
        else:
            path.write_text(text)
            print(f"wrote {path}")
    for p in stale:
        print(f"stale: {p}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
