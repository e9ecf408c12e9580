"""``robust-traj campaign``: Monte Carlo dispersions and Pareto sweeps on Dask, the command
line of :mod:`robust_traj_ros.campaign` (also ``python -m robust_traj_ros.apps.campaign``).

The subcommand registers without the ``campaign`` extra (Dask, pyarrow, tqdm) and names it
when it is missing. Exit codes: 0 complete; 2 invalid spec, arguments or output
directory (the message names the field); 4 finished with failed batches (recorded in
the summary and the manifest; ``--resume`` retries them); 5 the cluster could not be
reached or failed; 6 a file of ``--out`` could not be written (the system's reason and the
file; finished batches are kept, ``--resume`` continues); 130 / 143 interrupted by SIGINT
/ SIGTERM (finished batches are kept, unfinished part files removed, the local worker
processes stopped; ``--resume`` continues). A second campaign on the same ``--out`` is
refused (2) while one runs.
"""

from __future__ import annotations

import argparse
import sys
import traceback

from robust_traj_ros.apps.common import (
    EXIT_OUTPUT,
    exit_codes,
    print_json,
    print_output,
    standalone,
)
from robust_traj_ros.core.checks import ConfigError

EXIT_OK, EXIT_CONFIG, EXIT_FAILED_BATCHES, EXIT_CLUSTER, EXIT_INTERRUPTED = 0, 2, 4, 5, 130


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``campaign`` to the ``robust-traj`` subcommands."""
    p = subparsers.add_parser(
        "campaign",
        epilog=exit_codes("4 finished with failed batches (--resume retries them), 5 the "
                          "cluster could not be reached or failed, "),
        description="Run a robustness campaign: OCP solves and closed-loop runs as Dask "
                    "tasks, one Parquet part per finished batch, resumable. See "
                    "docs/campaign.md for the spec.")
    p.add_argument("spec", help="campaign spec (YAML)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", default=None,
                       help="connect to a running Dask scheduler (e.g. tcp://host:8786) "
                            "instead of starting a local cluster")
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local worker processes (default: os.cpu_count())")
    p.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                   help="with --scheduler: seconds to wait for the scheduler to answer "
                        "(default 20, allowed 0.1 to 3600)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: out/campaign/<spec name>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign in --out: skip finished batches, retry failed")
    p.add_argument("--json", action="store_true",
                   help="print the summary as one JSON object on stdout (progress on stderr)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """``robust-traj campaign``: the exit codes of the module docstring."""
    try:    # the campaign extra: Dask, pyarrow (the store), tqdm (the progress bar)
        import distributed  # noqa: F401, PLC0415 (optional: extra 'campaign')
        import tqdm  # noqa: F401, PLC0415 (optional: extra 'campaign')

        from robust_traj_ros.campaign.report import format_summary  # noqa: PLC0415 (pyarrow: extra 'campaign')
        from robust_traj_ros.campaign.runner import (  # noqa: PLC0415 (pyarrow: extra 'campaign')
            CampaignInterrupted,
            run_campaign,
        )
    except ImportError as e:
        print(f"robust-traj campaign: {e}; install the campaign extra: pip install "
              f"'robust_traj_ros[campaign]' (dask[distributed], pyarrow, tqdm)", file=sys.stderr)
        return EXIT_CONFIG

    import robust_traj_ros.jsbsim  # noqa: F401, PLC0415 (registers loop.vehicle: jsbsim)

    try:
        summary = run_campaign(args.spec, args.out, scheduler=args.scheduler,
                               workers=args.workers, resume=args.resume, progress=True,
                               connect_timeout=args.connect_timeout)
    except ConfigError as e:
        print(f"robust-traj campaign: configuration error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except ConnectionError as e:
        print(f"robust-traj campaign: {e}", file=sys.stderr)
        return EXIT_CLUSTER
    except (CampaignInterrupted, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - e.g. the scheduler went away mid-run
        if isinstance(e, OSError) and getattr(e, "filename", None):
            # a file the store writes (a part, the manifest, a plan; atomic writes name
            # their target): the disk, not the cluster. A socket's error names no file
            print(f"robust-traj campaign: cannot write {e.filename}: {e.strerror or e}; "
                  f"finished batches are kept, continue with --resume", file=sys.stderr)
            return EXIT_OUTPUT
        traceback.print_exc(file=sys.stderr)
        print(f"robust-traj campaign: the campaign stopped: {type(e).__name__}: {e}; finished "
              f"batches are kept, continue with --resume", file=sys.stderr)
        return EXIT_CLUSTER
    if args.json:
        print_json(summary)
    else:
        print_output(format_summary(summary))
    return EXIT_FAILED_BATCHES if summary["failed_batches"] else EXIT_OK


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.campaign SPEC ...`` (= ``robust-traj campaign``)."""
    return standalone(register, "campaign", argv)


if __name__ == "__main__":
    sys.exit(main())
