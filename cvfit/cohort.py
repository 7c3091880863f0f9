"""Cohorts: one :func:`cvfit.estimate` task per patient on Dask distributed, resumable and
fault-tolerant, ending in one summary table.

- **Engine**: a ``LocalCluster`` of worker processes (one fit each at a time) sized to the machine,
  or an existing cluster (``scheduler``). A worker compiles its programs once and reuses them for
  every patient of the same shapes; the persistent compilation cache (``CVFIT_CACHE_DIR``) is
  shared only between machines of the same CPU type.
- **Resumable**: each patient's result is written atomically to ``OUT/<stem>.json`` as it
  finishes, its ``provenance`` holding the SHA-256 of the input file and of the configuration; a
  rerun skips every patient whose result carries the same two hashes.
- **Faults**: a patient that fails (a bad file, a solver failure) is recorded with its error in
  ``OUT/<stem>.error.json`` and the summary, and does not stop the others (a rerun tries it
  again); a task whose worker dies is retried by the scheduler on another.
- **Summary**: ``summary.parquet``, ``summary.csv`` (pyarrow) and ``summary.json``, one row per
  patient in input order (:data:`COLUMNS`).
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path
from typing import Callable, NamedTuple

from . import _signals
from .schema import InputError

#: The summary's columns, in order.
COLUMNS = ("patient", "file", "status", "error", "E_lv_s", "E_lv_s_ci_low", "E_lv_s_ci_high", "E_lv_d",
           "E_lv_d_ci_low", "E_lv_d_ci_high", "goodness_of_fit_p", "model_describes_data", "flagged", "cost",
           "mape_percent", "E_lv_s_ape_percent", "E_lv_d_ape_percent", "seconds", "stopped_by", "activation")
#: Manifest files list one patient file per line (relative to the manifest; ``#`` comments).
MANIFEST_SUFFIXES = (".txt", ".lst", ".manifest")


class Entry(NamedTuple):
    """One patient of a cohort: its file, the stem its outputs are named by, and the hashes."""

    file: str
    stem: str
    input_sha256: str
    config_sha256: str


def patient_files(sources: list[str]) -> list[str]:
    """Patient files from ``sources``: files, directories (their ``*.json``, sorted) and manifests."""
    files = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            found = sorted(str(f) for f in p.glob("*.json") if not f.name.startswith(".") and f.name != "summary.json")
            if not found:
                raise InputError(f"{s}: a directory without patient files (*.json)")
            files += found
        elif p.suffix in MANIFEST_SUFFIXES:
            try:
                lines = p.read_text().splitlines()
            except OSError as e:
                raise InputError(f"{s}: cannot read the manifest ({e.strerror})") from None
            listed = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
            files += [str(p.parent / f) if not Path(f).is_absolute() else f for f in listed]
        else:
            files.append(s)
    if not files:
        raise InputError("PATIENT: no patient files given")
    return files


def config_hash(config) -> str:
    return hashlib.sha256(config.model_dump_json().encode()).hexdigest()


def entries(files: list[str], config) -> list[Entry]:
    """The cohort's entries; stems unique (``NNN_stem`` where two files share one)."""
    stems = [Path(f).stem for f in files]
    if len(set(stems)) != len(stems):
        stems = [f"{i:03d}_{s}" for i, s in enumerate(stems)]
    ch = config_hash(config)
    out = []
    for f, s in zip(files, stems):
        try:
            digest = hashlib.sha256(Path(f).read_bytes()).hexdigest()
        except OSError:
            digest = ""  # the task records why it cannot be read
        out.append(Entry(f, s, digest, ch))
    return out


def done_row(entry: Entry, out_dir: Path) -> dict | None:
    """The summary row of a result already in ``out_dir`` for this input and configuration."""
    path = out_dir / f"{entry.stem}.json"
    if not path.is_file() or not entry.input_sha256:
        return None
    try:
        from .estimator import EstimateResult

        res = EstimateResult.model_validate_json(path.read_text())
    except Exception:  # noqa: BLE001  (a file from elsewhere: fitted again)
        return None
    prov = res.provenance or {}
    if prov.get("input_sha256") != entry.input_sha256 or prov.get("config_sha256") != entry.config_sha256:
        return None
    return summary_row(res, entry, "done")


def summary_row(res, entry: Entry, status: str) -> dict:
    row = dict.fromkeys(COLUMNS)
    row.update(patient=res.patient, file=entry.file, status=status, goodness_of_fit_p=None if res.goodness_of_fit is None
               else res.goodness_of_fit.p_value, model_describes_data=res.misfit.described, cost=res.cost,
               mape_percent=res.mape_percent, seconds=res.timing.total_s, stopped_by=res.stopped_by,
               activation=res.activation.split(":")[0],
               flagged=";".join(r.name for r in res.parameters if r.flags))
    for n in ("E_lv_s", "E_lv_d"):
        row[n] = res.elastances[n]
        x = res.row(n)
        if x is not None:
            row[f"{n}_ci_low"], row[f"{n}_ci_high"] = x.ci95
            row[f"{n}_ape_percent"] = x.ape_percent
    return row


def failed_row(entry: Entry, status: str, error: str, seconds: float = 0.0) -> dict:
    row = dict.fromkeys(COLUMNS)
    row.update(patient=entry.stem, file=entry.file, status=status, error=error, seconds=seconds)
    return row


def fit_one(entry: Entry, config, out_dir: str, check_only: bool = False) -> dict:
    """The task of one patient (runs on a worker): load, estimate, write ``<stem>.json``
    atomically; a failure is written to ``<stem>.error.json`` and returned as its row."""
    from .cli import dumps, write_output
    from .estimator import estimate
    from .estimator.pipeline import prepare
    from .provenance import provenance
    from .schema import load_patient
    from .solve import SolverError

    out = Path(out_dir)
    t = time.perf_counter()
    hashes = {"input_sha256": entry.input_sha256, "config_sha256": entry.config_sha256}
    try:
        patient = load_patient(entry.file)
        if check_only:
            prepare(patient, config)
            return failed_row(entry, "valid", "")
        res = estimate(patient, config)
    except (InputError, SolverError, Exception) as e:  # noqa: BLE001  (a fault stays with its patient)
        status = ("bad input" if isinstance(e, InputError) else "solver failure" if isinstance(e, SolverError)
                  else "internal error")
        msg = str(e) if isinstance(e, (InputError, SolverError)) else f"{e.__class__.__name__}: {e}"
        row = failed_row(entry, status, msg, time.perf_counter() - t)
        if not check_only:
            write_output(dumps({**row, **hashes}), str(out / f"{entry.stem}.error.json"))
        return row
    res = res.model_copy(update={"provenance": {**provenance(), **hashes}})
    write_output(dumps(res.model_dump(mode="json")), str(out / f"{entry.stem}.json"))
    (out / f"{entry.stem}.error.json").unlink(missing_ok=True)
    return summary_row(res, entry, "done")


class Cohort(NamedTuple):
    rows: list[dict]
    skipped: int  # already done with the same hashes
    seconds: float
    dashboard: str | None

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] != "done"]


def start_client(scheduler: str | None, workers: int | None):
    """A Dask client: on ``scheduler``, or on a new LocalCluster of ``workers`` processes (default:
    one per core), one thread each (a fit uses its process's cores through XLA)."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="30s"), None
        except (OSError, TimeoutError) as e:
            raise InputError(f"--scheduler: cannot reach {scheduler} ({e})") from None
    n = workers or os.cpu_count() or 1
    quiet_resource_tracker()
    # quiet workers (the summary records every fault) that leave Ctrl-C, which reaches the whole
    # process group, to this process: it stops them
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.CRITICAL)
    client = Client(cluster)
    client.register_plugin(_ignore_sigint())
    return client, cluster


def quiet_resource_tracker() -> None:
    """Keep multiprocessing's resource tracker, which this process's first worker starts, from
    warning of leaked semaphores: workers stopped by an interrupt leave it theirs, which it unlinks,
    and the warning would be a second line on stderr after "interrupted" (one run in three killed
    while fitting). Through the environment it inherits: starting the tracker here instead let a
    SIGINT kill the process outright (exit -2, no line) in 3 of 8 runs."""
    rule = "ignore:resource_tracker:UserWarning"
    old = os.environ.get("PYTHONWARNINGS", "")
    if rule not in old.split(","):
        os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [old, rule]))


def _ignore_sigint():
    """A Dask worker plugin: the worker process ignores SIGINT (also when restarted)."""
    from distributed import WorkerPlugin

    class IgnoreSigint(WorkerPlugin):
        name = "cvfit-ignore-sigint"

        def setup(self, worker):
            import signal
            import threading

            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreSigint()


def run_cohort(todo: list[Entry], config, out_dir: str, scheduler: str | None = None, workers: int | None = None,
               on_event: Callable[[str, dict | None], None] | None = None) -> list[dict]:
    """Fit ``todo`` on Dask, one task per patient; ``on_event(kind, row)`` sees ``"dashboard"``
    (row None; the link in ``kind`` after a colon) and each finished row. Rows come back in the
    order of ``todo``."""
    from distributed import as_completed

    with _signals.deferred() as pending:  # a cluster half started cannot be closed cleanly
        client, cluster = start_client(scheduler, workers)
    try:
        with _signals.graceful():  # a signal raises here, so that the workers are closed first
            pending.deliver()
            if on_event is not None:
                on_event(f"dashboard:{client.dashboard_link}", None)
            futures = {client.submit(fit_one, e, config, out_dir, key=f"cvfit-{e.stem}-{e.input_sha256[:12]}",
                                     pure=False, retries=2): i for i, e in enumerate(todo)}
            rows = [None] * len(todo)
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    rows[i] = fut.result()
                except Exception as e:  # noqa: BLE001  (the task's worker died more often than the scheduler retries)
                    rows[i] = failed_row(todo[i], "worker lost", f"{e.__class__.__name__}: {e}")
                if on_event is not None:
                    on_event("row", rows[i])
            return rows
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def write_summary(rows: list[dict], out_dir: Path, prov: dict) -> None:
    """``summary.parquet``, ``summary.csv`` and ``summary.json`` in ``out_dir``, each atomically."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    from .cli import dumps, write_output

    table = pa.Table.from_pylist([{c: r.get(c) for c in COLUMNS} for r in rows], schema=_schema())
    for name, write in (("summary.parquet", pq.write_table), ("summary.csv", pacsv.write_csv)):
        with _signals.atomic(out_dir / name) as tmp:
            write(table, tmp)
    write_output(dumps({"summary": rows, "provenance": prov}), str(out_dir / "summary.json"))


def _schema():
    import pyarrow as pa

    text = {"patient", "file", "status", "error", "flagged", "stopped_by", "activation"}
    return pa.schema([(c, pa.string() if c in text else pa.bool_() if c == "model_describes_data" else pa.float64())
                      for c in COLUMNS])
