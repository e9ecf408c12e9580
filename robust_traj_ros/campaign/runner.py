"""Run a campaign on Dask: plan solves and batches as tasks, results written as they finish.

:func:`run_campaign` validates the spec, opens the output directory (fresh, or resumed:
finished batches are skipped), connects to a cluster (a :class:`~distributed.LocalCluster`
on 127.0.0.1 by default, or ``scheduler=ADDRESS``), submits

* one plan task per distinct OCP (each sweep point's case-0 plan, shared as the warm
  start of its robust cases, and one per sweep point and robust case), and
* one batch task per ``batch_size`` draws of a sweep point and case, depending on its
  plan's future (the plan reaches the workers through the future, once per worker),

and writes every finished batch as a Parquet part file at once. Failures: each task has
``retries`` (default 1) re-executions for exceptions; a worker that dies mid-task has the
task rescheduled by the scheduler (a LocalCluster allows one such death per task:
``distributed.scheduler.allowed-failures = 1``). A batch still failing after that is
recorded as failed, with its error, in the manifest and the summary; the campaign goes on
and ``--resume`` retries it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from robust_traj_ros.campaign.report import figures, summarize
from robust_traj_ros.campaign.spec import (
    ROBUST_OCP_FIELDS,
    CampaignSpec,
    _canonical,
    load_spec,
    problem_json,
)
from robust_traj_ros.campaign.store import Store, json_safe, sweep_column, sweep_value
from robust_traj_ros.campaign.worker import (
    BatchJob,
    PlanJob,
    RunContext,
    identity,
    problem_of,
    run_batch,
    solve_plan,
)
from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import ConfigError, check_int, check_number
from robust_traj_ros.core.ocp.options import is_start_key, per_case, start_options
from robust_traj_ros.version import __version__

#: test hook (like fault_injection): raise KeyboardInterrupt after this many batches
ABORT_ENV = "ROBUST_TRAJ_CAMPAIGN_ABORT_AFTER"


class CampaignInterrupted(KeyboardInterrupt):
    """The campaign was stopped (Ctrl-C or the abort hook); finished batches are kept."""


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def default_out_dir(spec: CampaignSpec) -> Path:
    return Path("out") / "campaign" / spec.name


# ------------------------------------------------------------------ jobs
def _case0_key(raw: dict) -> str:
    """What a case-0 solve depends on: the problem file without the robust-only settings
    (weights, gain bounds, update options, the flight section, validation, the solver
    options of cases 1-3 and of the robust cases' start)."""
    r = {k: v for k, v in raw.items() if k not in ("flight", "validation")}
    r["ocp"] = {k: v for k, v in (raw.get("ocp") or {}).items() if k not in ROBUST_OCP_FIELDS}
    r["solver"] = {k: v for k, v in (raw.get("solver") or {}).items()
                   if not is_start_key(k) and (per_case(k) or (0,))[0] == 0}
    return _canonical(r)


def _has_start(raw: dict) -> bool:
    """The problem's solver section has ``start.`` options: the robust cases start from
    a case-0 solve of their own (core.ocp.robust_ocp.start_plan)."""
    return any(is_start_key(k) for k in (raw.get("solver") or {}))


def plan_jobs(spec: CampaignSpec) -> tuple[dict, dict]:
    """(jobs by id, job id of each (point, case)). Case-0 solves are shared by the sweep
    points whose case-0 problem is the same (``g<k>``); robust cases are ``p<point>c<case>``,
    warm-started from that case-0 plan, or, where the problem has ``start.`` solver
    options, from a shared start job (``s<k>``: case 0 solved with them, as compare does)."""
    jobs, of, guesses, starts = {}, {}, {}, {}

    def shared(table, key, prefix, raw_json, start=False):
        if key not in table:
            jid = table[key] = f"{prefix}{len(table)}"
            jobs[jid] = PlanJob(jid, 0, raw_json, spec.plan_options, start=start)
        return table[key]

    robust = [c for c in spec.cases if c != 0]
    for p in spec.points:
        gid = sid = None
        has_start = _has_start(p.raw)
        if 0 in spec.cases or (robust and not has_start):
            gid = shared(guesses, _case0_key(p.raw), "g", p.raw_json)
            if 0 in spec.cases:
                of[(p.index, 0)] = gid
        if robust and has_start:
            first = dict(p.raw, solver=start_options(p.raw.get("solver") or {}))
            sid = shared(starts, _case0_key(first), "s", p.raw_json, start=True)
        for c in robust:
            jid = f"p{p.index}c{c}"
            jobs[jid] = PlanJob(jid, c, p.raw_json, spec.plan_options, guess=sid or gid)
            of[(p.index, c)] = jid
    return jobs, of


def run_context(spec: CampaignSpec) -> RunContext:
    base = problem_of(problem_json(spec.base_raw))
    m = base.model
    return RunContext(campaign=spec.name, spec_hash=spec.hash, draws=spec.draw_plan,
                      loop=spec.loop, truth_constants=tuple(sorted(m.constants.items())),
                      truth_nominal=tuple(zip(m.parameter_names, m.p0.tolist())),
                      truth_names=tuple(spec.truth_names), fault=spec.fault_injection)


def batch_job(spec: CampaignSpec, b) -> BatchJob:
    p = spec.points[b.point]
    cols = tuple((sweep_column(k), sweep_value(spec, k, v)) for k, v in p.values.items())
    return BatchJob(b, p.raw_json, p.label, cols)


# --------------------------------------------------------------- cluster
def local_cluster_options(n_workers: int) -> dict:
    """LocalCluster keywords: ``n_workers`` single-threaded worker processes on 127.0.0.1,
    no dashboard. The scheduler's remaining HTTP endpoint (health, metrics) takes a free
    loopback port instead of 8787, so concurrent campaigns do not collide."""
    return dict(n_workers=n_workers, threads_per_worker=1, processes=True,
                dashboard_address=None, host="127.0.0.1", silence_logs=logging.CRITICAL,
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})


#: seconds to wait for a ``--scheduler`` to answer (``--connect-timeout``), and its range
CONNECT_TIMEOUT_S = 20.0
CONNECT_TIMEOUT_RANGE = (0.1, 3600.0)


@contextlib.contextmanager
def connect(scheduler: Optional[str] = None, workers: Optional[int] = None,
            log: Callable = _stderr, connect_timeout: float = CONNECT_TIMEOUT_S):
    """A Dask client: to ``scheduler`` if given (waiting up to ``connect_timeout`` s for
    it to answer), else to a new LocalCluster on 127.0.0.1 (``workers`` processes,
    default ``os.cpu_count()``, one thread each, no dashboard)."""
    import dask  # noqa: PLC0415
    from distributed import Client, LocalCluster  # noqa: PLC0415

    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{connect_timeout}s")
        except (OSError, TimeoutError) as e:
            raise ConnectionError(f"--scheduler: cannot connect to {scheduler} within "
                                  f"{connect_timeout:g} s (--connect-timeout): {e}") from e
        log(f"connected to {scheduler}: {len(client.nthreads())} worker(s)")
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    with atomic.on_discard(_stop_worker_processes):
        with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
            cluster = LocalCluster(**local_cluster_options(n))
        client = Client(cluster)
        log(f"local cluster: {n} worker process(es) on {cluster.scheduler_address}")
        try:
            yield client
        finally:
            client.close()
            cluster.close()


def _stop_worker_processes(wait_s: float = 0.3) -> None:
    """The process is interrupted (:func:`robust_traj_ros.core.atomic.discard`) and ends
    without closing its LocalCluster: end the worker processes it started (SIGTERM, then
    SIGKILL after ``wait_s``), so none outlives it."""
    procs = multiprocessing.active_children()
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    end = time.monotonic() + wait_s
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(0.0, end - time.monotonic()))
            if p.is_alive():
                p.kill()


# ------------------------------------------------------------------- run
def run_campaign(spec, out_dir=None, *, scheduler: Optional[str] = None,
                 workers: Optional[int] = None, resume: bool = False, progress: bool = True,
                 log: Callable = _stderr, abort_after_batches: Optional[int] = None,
                 connect_timeout: Optional[float] = None) -> dict:
    """Run (or resume) a campaign; return its summary (also written to OUT/summary.json).

    ``spec``: a :class:`CampaignSpec` or a spec file. ``connect_timeout``: seconds to wait
    for ``scheduler`` to answer (default :data:`CONNECT_TIMEOUT_S`, range
    :data:`CONNECT_TIMEOUT_RANGE`; only with ``scheduler``). Raises ``ConfigError`` for an invalid
    spec or output directory, ``ConnectionError`` when the scheduler is unreachable and
    :class:`CampaignInterrupted` on Ctrl-C (finished batches stay on disk for ``resume``).
    """
    spec = spec if isinstance(spec, CampaignSpec) else load_spec(spec)
    if workers is not None:
        check_int("--workers", workers, 1, 4096)
    if scheduler and workers:
        raise ConfigError("--workers: not with --scheduler (the cluster has its workers)")
    if scheduler is not None:
        check_scheduler_address(scheduler)
    if connect_timeout is None:
        connect_timeout = CONNECT_TIMEOUT_S
    else:
        connect_timeout = check_number("--connect-timeout", connect_timeout,
                                       *CONNECT_TIMEOUT_RANGE)
        if not scheduler:
            raise ConfigError("--connect-timeout: only with --scheduler (the wait for the "
                              "scheduler to answer)")
    if abort_after_batches is None and os.environ.get(ABORT_ENV):
        abort_after_batches = check_int(ABORT_ENV, int(os.environ[ABORT_ENV]), 0, 10**9)
    out = Path(out_dir) if out_dir else default_out_dir(spec)
    store = Store(out, spec)
    store.lock()                  # a second campaign on this --out is refused while we run
    try:
        store.check(resume)
        return _run_locked(spec, store, out, scheduler, workers, resume, progress, log,
                           abort_after_batches, connect_timeout)
    finally:
        store.unlock()


def check_scheduler_address(address: str) -> None:
    """``--scheduler``: a Dask address ``[scheme://]host:port`` with a known scheme
    (ConfigError naming the option otherwise; an unreachable one is a ConnectionError)."""
    from distributed.comm.addressing import parse_address, parse_host_port  # noqa: PLC0415
    from distributed.comm.registry import backends  # noqa: PLC0415

    if not isinstance(address, str) or not address.strip():
        raise ConfigError("--scheduler: an empty address")
    try:
        scheme, loc = parse_address(address)
        host, port = parse_host_port(loc)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"--scheduler: {address!r} is not a Dask scheduler address "
                          f"[scheme://]host:port ({e})") from None
    if scheme not in backends:
        raise ConfigError(f"--scheduler: unknown scheme {scheme!r} in {address!r}; known: "
                          f"{sorted(backends)}")
    if not host or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ConfigError(f"--scheduler: {address!r} needs a host and a port in [1, 65535]")


def _run_locked(spec, store: Store, out: Path, scheduler, workers, resume, progress, log,
                abort_after_batches, connect_timeout=CONNECT_TIMEOUT_S) -> dict:
    todo = []
    for b in store.batches:
        why = store.part_problem(b)
        if why is None:
            continue
        todo.append(b)
        if why != "no part file":
            log(f"batch {b.id}: part file {store.part_path(b).name} not trusted ({why}): "
                f"recomputed")
    skipped = len(store.batches) - len(todo)
    log(f"campaign {spec.name!r} ({spec.hash}): {len(spec.points)} sweep point(s) x "
        f"{len(spec.cases)} case(s) x {spec.draws} draw(s) = {spec.total_runs} runs in "
        f"{len(store.batches)} batches" + (f"; {skipped} done already" if skipped else ""))
    stats = {"runs": 0, "batches_done": 0, "batches_failed": 0, "setup_s": 0.0, "wall_s": 0.0,
             "workers": [], "scheduler": scheduler or "local", "n_workers": 0}
    status = "complete"
    inv = {}
    try:
        if todo:
            t0 = time.perf_counter()
            with connect(scheduler, workers, log, connect_timeout) as client:
                stats["setup_s"] = time.perf_counter() - t0
                stats["n_workers"] = len(client.nthreads())
                store.open()
                inv = store.invocation(scheduler=scheduler or "local", workers=workers,
                                       resume=resume, batches=len(todo))
                _execute(spec, store, client, todo, stats, progress, log, abort_after_batches)
        else:
            store.open()
            inv = store.invocation(scheduler=scheduler or "local", workers=workers,
                                   resume=resume, batches=0)
    except KeyboardInterrupt as e:
        if not store.manifest.get("batches"):     # stopped before anything was written
            raise CampaignInterrupted(str(e)) from e
        status = "interrupted"
        inv.update(finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), status=status, **{
            k: v for k, v in stats.items() if k != "workers"})
        store.flush(status=status)
        done = len(store.done_batches())
        log(f"interrupted: {done} of {len(store.batches)} batches are on disk in {out}; "
            f"continue with --resume")
        raise CampaignInterrupted(str(e)) from e
    table = store.combine()           # (a part that changed since it was written: failed)
    if store.failed():
        status = "incomplete"
    figs = []
    if spec.figures and table.num_rows:       # they replace the earlier ones together
        with atomic.FileSet(store.figures_dir) as fig_set:
            figs = [str(p) for p in fig_set.commit(figures(spec, table, fig_set.staging, log,
                                                           shown=store.figures_dir))]
    summary = summarize(spec, store, table, stats, figs)
    summary["status"] = status
    inv.update(finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), status=status,
               **{k: v for k, v in stats.items() if k != "workers"})
    atomic.write_text(out / "summary.json", json.dumps(json_safe(summary), indent=2))
    store.flush(status=status)
    return summary


def _execute(spec, store: Store, client, todo, stats, progress, log, abort_after) -> None:
    from distributed import as_completed  # noqa: PLC0415
    from tqdm import tqdm  # noqa: PLC0415

    jobs, job_of = plan_jobs(spec)
    ctx = run_context(spec)
    plan_futs: dict = {}          # job id -> future
    solving: dict = {}            # future -> job id (solves whose result is saved)

    def plan_future(jid):
        if jid in plan_futs:
            return plan_futs[jid]
        saved = store.load_plan(jid)
        if saved is not None:     # solved by an earlier invocation: re-enter as data
            fut = client.submit(identity, saved, pure=False)
        else:
            job = jobs[jid]
            guess = plan_future(job.guess) if job.guess else None
            fut = client.submit(solve_plan, job, guess, retries=spec.retries, pure=False,
                                priority=10)
            solving[fut] = jid
        plan_futs[jid] = fut
        return fut

    batch_of = {}
    attempts = {}
    foreign = set()
    t_start = time.perf_counter()
    for b in todo:
        attempts[b.id] = store.attempts(b) + 1
        fut = client.submit(run_batch, ctx, batch_job(spec, b),
                            plan_future(job_of[(b.point, b.case)]),
                            retries=spec.retries, pure=False)
        batch_of[fut] = b
    done_runs = sum(b.size for b in store.done_batches())
    bar = tqdm(total=spec.total_runs, initial=done_runs, unit="run", file=sys.stderr,
               disable=not progress, desc=spec.name, dynamic_ncols=True, smoothing=0.1,
               mininterval=0.5 if sys.stderr.isatty() else 5.0)
    workers = set()
    try:
        for fut in as_completed(list(solving) + list(batch_of)):
            if fut in solving:
                jid = solving.pop(fut)
                if fut.status == "finished":
                    res = fut.result()
                    store.save_plan(jid, res)
                    if not res["ok"]:
                        log(f"plan {jid} (case {res['case']}): solve failed: {res['error']}")
                else:
                    log(f"plan {jid}: task failed: {_error_text(fut)}")
                continue
            b = batch_of.pop(fut)
            if fut.status == "finished":
                res = fut.result()
                store.write_part(b, res, attempts[b.id])
                workers.add(res.get("worker"))
                v = res["rows"][0].get("software_version") if res["rows"] else __version__
                if v != __version__ and v not in foreign:
                    foreign.add(v)
                    log(f"warning: worker {res.get('worker')} runs robust_traj_ros {v}, this "
                        f"client {__version__}; install the same version on every worker")
                stats["runs"] += len(res["rows"])
                stats["batches_done"] += 1
                bar.update(len(res["rows"]))
            else:
                err = _error_text(fut)
                jid = job_of[(b.point, b.case)]
                if plan_futs[jid].status == "error":
                    err = f"its plan {jid} failed: {err}"
                store.fail_batch(b, err, attempts[b.id])
                stats["batches_failed"] += 1
                bar.set_postfix(failed=stats["batches_failed"])
                log(f"batch {b.id} (point {b.point}, case {b.case}, draws {b.start}-"
                    f"{b.stop - 1}) failed: {err}")
            fut.release()
            if abort_after is not None and stats["batches_done"] >= abort_after and batch_of:
                raise KeyboardInterrupt(f"abort hook: stopped after {abort_after} batch(es)")
    finally:
        bar.close()
        stats["wall_s"] = time.perf_counter() - t_start
        stats["workers"] = sorted(w for w in workers if w)
        pending = list(batch_of) + list(solving)
        if pending:
            client.cancel(pending)
        store.flush(force=True)


def _error_text(fut) -> str:
    try:
        exc = fut.exception(timeout=5)
    except Exception as e:  # noqa: BLE001 - cancelled, lost: report what we know
        return f"{type(e).__name__}: {e}"
    name = type(exc).__name__
    if name == "KilledWorker":
        return (f"KilledWorker: the worker running it died on every attempt ({exc})")
    return f"{name}: {exc}"
