"""The campaign's output directory: part files, manifest, saved plans, the result table.

Layout of ``OUT/``::

    manifest.json            spec hash, every batch (status, part, rows, error), plans, runs
    parts/batch-000012.parquet   one Parquet file per finished batch (written atomically)
    plans/<job>.npz          every solved plan (Plan.save), reused by --resume
    results.parquet          all rows, sorted by (point, case, draw)
    summary.json             the summary (also printed by --json)
    figures/*.png            histograms, dispersion ellipses, Pareto front

A part file is the proof that its batch is done: it is written to a temporary name and
renamed, so it is either complete or absent, and it carries what it contains: its schema
metadata holds the spec hash (a checksum of the spec, the problem file and the software
version), the batch id, the sweep point, the case and the draws [start, stop). A part is
trusted (``--resume``, and again before the results are combined) only if all of these,
the row count and the rows' own batch, point, case and draw columns match its batch: a
part replaced by another batch's or another campaign's is detected and its batch
recomputed.

``OUT/.lock`` is held (``flock``) while a campaign runs in ``OUT``: a second campaign on
the same directory is refused while the first runs (the lock goes with the process, even
when it is killed).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Optional

import pyarrow as pa
import pyarrow.parquet as pq

from robust_traj_ros.campaign.spec import VOLATILE_COLUMNS, Batch, CampaignSpec, _json_default  # noqa: F401
from robust_traj_ros.campaign.worker import problem_of
from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.jsonio import json_safe  # noqa: F401 (campaign.cli and runner use it from here)
from robust_traj_ros.core.ocp.plan import Plan, PlanFileError

MANIFEST_FORMAT = "robust_traj_ros/campaign-manifest/1"
SORT_KEYS = ("point", "case", "draw")
LOCK_NAME = ".lock"
#: the schema metadata of a part file that says which batch it holds
PART_KEYS = ("spec_hash", "batch", "point", "case", "start", "stop")


def sweep_column(path: str) -> str:
    return f"sweep.{path}"


def sweep_value(spec: CampaignSpec, path: str, v):
    """A sweep value as stored: a float when the path's values are all numbers, else JSON."""
    if _numeric_sweep(spec, path):
        return float(v)
    return json.dumps(v, sort_keys=True, default=_json_default)


def _numeric_sweep(spec: CampaignSpec, path: str) -> bool:
    return all(isinstance(p.values[path], (int, float)) and not isinstance(p.values[path], bool)
               for p in spec.points)


def terminal_states(spec: CampaignSpec) -> list[str]:
    """The states with a required final value in at least one sweep point (a sweep may add
    or remove one), in the model's order: the ``terminal_<s>`` columns, null in the rows of
    the points without it."""
    constrained = {n for p in spec.points for n in p.terminal}
    return [n for n in spec.state_names if n in constrained]


def result_schema(spec: CampaignSpec) -> pa.Schema:
    """The columns of the result table (one row per run)."""
    f64, i64, i32, s, b = pa.float64(), pa.int64(), pa.int32(), pa.string(), pa.bool_()
    fields = [("campaign", s), ("spec_hash", s), ("point", i32), ("point_label", s)]
    fields += [(sweep_column(p), f64 if _numeric_sweep(spec, p) else s)
               for p in spec.sweep_paths]
    fields += [("case", i32), ("law", s), ("draw", i64), ("grid_node", i64), ("batch", i32),
               ("noise_seed", i64)]
    fields += [(f"true_{n}", f64) for n in spec.truth_names]
    fields += [("plan_status", s), ("plan_ok", b), ("plan_iterations", i64),
               ("solve_time_s", f64), ("plan_tf", f64), ("plan_cost_total", f64),
               ("plan_cost_sensitivity", f64), ("plan_pred_dev_x_m", f64),
               ("plan_pred_dev_h_m", f64), ("plan_sens_int_x", f64)]
    fields += [("ok", b), ("error", s), ("diverged", b), ("failure", s),
               ("x_dev_max_m", f64), ("x_dev_final_m", f64), ("h_dev_max_m", f64),
               ("x_dev_vs_original_m", f64), ("estimate_error_pct", f64),
               ("control_bound_excess", f64), ("control_rate_excess", f64), ("t_end", f64)]
    model = problem_of(spec.points[0].raw_json).model
    fields += [(f"terminal_{n}", f64) for n in terminal_states(spec)]
    fields += [(f"final_{n}", f64) for n in model.state_names]
    fields += [(f"final_dev_{n}", f64) for n in model.state_names]
    fields += [(f"sat_{c}_s", f64) for c in model.control_names] + [("sat_max_s", f64)]
    fields += [("worker", s), ("hostname", s), ("pid", i64), ("software_version", s),
               ("casadi_version", s), ("sim_time_s", f64), ("sim_cpu_s", f64)]
    meta = {"format": "robust_traj_ros/campaign-results/1", "campaign": spec.name,
            "spec_hash": spec.hash}
    return pa.schema(fields, metadata={k: str(v) for k, v in meta.items()})


def _atomic_write_text(path: Path, text: str) -> None:
    atomic.write_text(path, text)


def _out_error(out: Path, e: OSError) -> ConfigError:
    """An OSError on ``--out`` itself (a name too long, no permission, ...) as the
    configuration error it is."""
    why = e.strerror or type(e).__name__
    return ConfigError(f"--out: {str(out)!r} cannot be used as the output directory: {why}"
                       f"{f' (errno {e.errno})' if e.errno else ''}; choose another --out")


def check_out_dir(out: Path) -> None:
    """``--out`` must be a writable directory, or creatable: ConfigError otherwise."""
    try:
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out: {str(out)!r} is not a directory")
        anc = out
        while not anc.exists() and anc != anc.parent:
            anc = anc.parent
        if not anc.is_dir():
            raise ConfigError(f"--out: {str(out)!r} cannot be created: {str(anc)!r} is not a "
                              f"directory")
    except OSError as e:            # e.g. ENAMETOOLONG from stat()
        raise _out_error(out, e) from e
    why = atomic.cannot_create_in(anc)     # (not os.access: root passes it on /proc)
    if why is not None:
        raise ConfigError(f"--out: {str(anc)!r} is not writable (a file cannot be created "
                          f"there: {why.strerror or why})")
    try:
        name_max = os.pathconf(anc, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    for part in out.relative_to(anc).parts if out != anc else ():
        if len(os.fsencode(part)) > name_max:     # before mkdir creates the parents
            raise ConfigError(f"--out: {str(out)!r} cannot be created: the name {part[:20]!r}"
                              f"... is {len(os.fsencode(part))} bytes, longer than the "
                              f"{name_max} bytes the file system allows; choose another "
                              f"--out")


class Store:
    """Owns ``OUT/``: opens (fresh or resumed), records batches and plans, combines."""

    def __init__(self, out_dir: Path, spec: CampaignSpec):
        self.out = Path(out_dir)
        self.spec = spec
        self.schema = result_schema(spec)
        self.batches = spec.batches()
        self.parts = self.out / "parts"
        self.plans_dir = self.out / "plans"
        self.figures_dir = self.out / "figures"
        self.manifest_path = self.out / "manifest.json"
        self.manifest: dict = {}
        self._last_flush = 0.0
        self._lock_fh = None
        self._created_out = False

    # ------------------------------------------------------------- lock
    def lock(self) -> None:
        """Take ``OUT/.lock`` (creating ``OUT``): ConfigError if another campaign holds it."""
        check_out_dir(self.out)
        try:
            if not self.out.exists():
                self.out.mkdir(parents=True)
                self._created_out = True
            fh = open(self.out / LOCK_NAME, "a+")
        except OSError as e:        # e.g. ENAMETOOLONG, EACCES, EROFS
            if self._created_out:
                with contextlib.suppress(OSError):
                    self.out.rmdir()
            raise _out_error(self.out, e) from e
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise ConfigError(f"--out: {self.out} is in use by another campaign ({holder}); "
                              f"wait for it to end or choose another --out") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()} since "
                 f"{time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n")
        fh.flush()
        self._lock_fh = fh

    def unlock(self) -> None:
        """Release the lock; remove ``OUT`` again if this run created it and wrote nothing."""
        fh, self._lock_fh = self._lock_fh, None
        if fh is None:
            return
        if self._created_out and not self.manifest_path.exists():
            with contextlib.suppress(OSError):
                (self.out / LOCK_NAME).unlink()
                self.out.rmdir()
        fh.close()

    # ------------------------------------------------------------- open
    def check(self, resume: bool) -> None:
        """Read-only: may this directory be used? (A previous run of the same spec, with
        ``resume``, or none.) Raises ConfigError naming the problem."""
        check_out_dir(self.out)
        if self.manifest_path.exists():
            try:
                old = json.loads(self.manifest_path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ConfigError(f"--out: {self.manifest_path} is unreadable ({e}); remove it "
                                  f"or choose another --out") from e
            if not resume:
                raise ConfigError(f"--out: {self.out} already holds a campaign "
                                  f"({old.get('campaign')!r}, {old.get('status')}); pass "
                                  f"--resume to continue it or choose another --out")
            if old.get("spec_hash") != self.spec.hash:
                raise ConfigError(f"--resume: {self.out} holds campaign "
                                  f"{old.get('campaign')!r} with spec hash "
                                  f"{old.get('spec_hash')}, but this spec's hash is "
                                  f"{self.spec.hash} (spec, problem file or software version "
                                  f"changed); choose another --out")
            self.manifest = old
        else:
            self.manifest = {}

    def open(self) -> None:
        """Create the directory and the manifest, taking over what :meth:`check` found."""
        for d in (self.out, self.parts, self.plans_dir):
            d.mkdir(parents=True, exist_ok=True)
        for d in (self.out, self.parts, self.plans_dir):   # leftovers of a crash mid-write
            for tmp in atomic.temp_files_in(d):
                tmp.unlink(missing_ok=True)
        m = self.manifest
        m.setdefault("format", MANIFEST_FORMAT)
        m.update(campaign=self.spec.name, spec_hash=self.spec.hash, spec=self.spec.source,
                 problem_config=self.spec.config_path, total_runs=self.spec.total_runs,
                 batch_size=self.spec.batch_size)
        m.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        m.setdefault("invocations", [])
        m.setdefault("plans", {})
        old_b = m.get("batches", {})
        m["batches"] = {}
        for b in self.batches:
            e = old_b.get(str(b.id), {})
            e.update(point=b.point, case=b.case, start=b.start, stop=b.stop)
            done = self.part_done(b)
            e["status"] = "done" if done else ("failed" if e.get("status") == "failed"
                                               else "pending")
            if done:
                e["part"] = str(self.part_path(b).relative_to(self.out))
                e["rows"] = b.size
            m["batches"][str(b.id)] = e
        self.flush(force=True)

    def part_path(self, b: Batch) -> Path:
        return self.parts / f"batch-{b.id:06d}.parquet"

    def part_metadata(self, b: Batch) -> dict[str, str]:
        """What the part file of batch ``b`` must say it holds (its schema metadata)."""
        return {"spec_hash": self.spec.hash, "batch": str(b.id), "point": str(b.point),
                "case": str(b.case), "start": str(b.start), "stop": str(b.stop)}

    def part_problem(self, b: Batch) -> Optional[str]:
        """Why the batch's part file cannot be trusted (missing, unreadable, of another
        campaign or batch, rows that are not the batch's draws), or None if it is done."""
        p = self.part_path(b)
        if not p.exists():
            return "no part file"
        try:
            md = pq.read_metadata(p)
            meta = {k.decode(): v.decode() for k, v in
                    (md.schema.to_arrow_schema().metadata or {}).items()}
        except Exception as e:  # noqa: BLE001 - a corrupt part is simply redone
            return f"unreadable ({type(e).__name__})"
        want = self.part_metadata(b)
        wrong = [f"{k} {meta.get(k)!r} (expected {v!r})" for k, v in want.items()
                 if meta.get(k) != v]
        if wrong:
            return "it holds " + ", ".join(wrong)
        if md.num_rows != b.size:
            return f"{md.num_rows} rows, expected {b.size}"
        try:
            cols = pq.read_table(p, columns=["batch", "point", "case", "draw"]).to_pydict()
        except Exception as e:  # noqa: BLE001
            return f"unreadable rows ({type(e).__name__})"
        if set(cols["batch"]) != {b.id} or set(cols["point"]) != {b.point} or \
                set(cols["case"]) != {b.case} or \
                sorted(cols["draw"]) != list(range(b.start, b.stop)):
            return "its rows are not this batch's draws"
        return None

    def part_done(self, b: Batch) -> bool:
        """Is the batch's part file there, complete, and the one of this batch and spec?"""
        return self.part_problem(b) is None

    def is_done(self, b: Batch) -> bool:
        return self.manifest["batches"][str(b.id)]["status"] == "done"

    # ---------------------------------------------------------- record
    def write_part(self, b: Batch, result: dict, attempts: int) -> None:
        rows = sorted(result["rows"], key=lambda r: r["draw"])
        schema = self.schema.with_metadata({**(self.schema.metadata or {}),
                                            **{k.encode(): v.encode() for k, v in
                                               self.part_metadata(b).items()}})
        table = pa.Table.from_pylist(rows, schema=schema)
        path = self.part_path(b)
        with atomic.atomic_open(path) as fh:
            pq.write_table(table, fh)
        e = self.manifest["batches"][str(b.id)]
        e.update(status="done", part=str(path.relative_to(self.out)), rows=len(rows),
                 worker=result.get("worker"), hostname=result.get("hostname"),
                 wall_s=result.get("wall_s"), attempts=attempts, error=None,
                 finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        self.flush()

    def fail_batch(self, b: Batch, error: str, attempts: int) -> None:
        e = self.manifest["batches"][str(b.id)]
        e.update(status="failed", error=error, attempts=attempts,
                 finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        self.flush(force=True)

    def attempts(self, b: Batch) -> int:
        return int(self.manifest["batches"][str(b.id)].get("attempts", 0))

    def save_plan(self, job_id: str, result: dict) -> None:
        entry = {k: v for k, v in result.items() if k != "plan"}
        plan = result.get("plan")
        if plan is not None:
            path = self.plans_dir / f"{job_id}.npz"
            plan.save(path)                       # atomic
            entry["file"] = str(path.relative_to(self.out))
        self.manifest["plans"][job_id] = json_safe(entry)
        self.flush()

    def load_plan(self, job_id: str) -> Optional[dict]:
        """A plan result saved by an earlier invocation (a failed solve too), or None."""
        entry = self.manifest.get("plans", {}).get(job_id)
        if entry is None:
            return None
        res = dict(entry)
        if entry.get("ok"):
            try:
                res["plan"] = Plan.load(self.out / entry["file"])
            except (PlanFileError, KeyError):
                return None
        else:
            res["plan"] = None
        return res

    def invocation(self, **info) -> dict:
        inv = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **info}
        self.manifest["invocations"].append(inv)
        self.flush(force=True)
        return inv

    def flush(self, force: bool = False, status: Optional[str] = None) -> None:
        """Write the manifest (atomically; at most every 0.5 s unless forced)."""
        if status is not None:
            self.manifest["status"] = status
            force = True
        now = time.monotonic()
        if not force and now - self._last_flush < 0.5:
            return
        self.manifest.setdefault("status", "running")
        counts = {}
        for e in self.manifest["batches"].values():
            counts[e["status"]] = counts.get(e["status"], 0) + 1
        self.manifest["batch_counts"] = counts
        self.manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        _atomic_write_text(self.manifest_path, json.dumps(json_safe(self.manifest), indent=1,
                                                          default=_json_default))
        self._last_flush = now

    # --------------------------------------------------------- combine
    def done_batches(self) -> list[Batch]:
        return [b for b in self.batches if self.is_done(b)]

    def failed(self) -> list[dict]:
        return [{"batch": int(k), **{kk: v[kk] for kk in ("point", "case", "start", "stop",
                                                           "error", "attempts") if kk in v}}
                for k, v in self.manifest["batches"].items() if v["status"] == "failed"]

    def combine(self) -> pa.Table:
        """All finished rows, sorted by (point, case, draw); written to results.parquet.
        Each part is checked again first: one that changed since it was recorded marks its
        batch failed (``--resume`` recomputes it) instead of entering the table."""
        tables = []
        for b in self.done_batches():
            why = self.part_problem(b)
            if why is not None:
                self.fail_batch(b, f"part file changed during the run: {why}",
                                self.attempts(b))
                continue
            tables.append(pq.read_table(self.part_path(b)).replace_schema_metadata(
                self.schema.metadata))
        table = pa.concat_tables(tables).cast(self.schema) if tables else \
            self.schema.empty_table()
        table = table.sort_by([(k, "ascending") for k in SORT_KEYS])
        path = self.out / "results.parquet"
        with atomic.atomic_open(path) as fh:
            pq.write_table(table, fh)
        return table
