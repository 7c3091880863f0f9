"""The ``cvfit`` command line: plain functions doing the work, typer only at the edge.

Exit codes: 0 success; 2 bad input or usage (one line naming the field or option; no output file
is written); 1 a solver failure, or an output that could not be written (one line); 130 and 143
interrupted by SIGINT (Ctrl-C) or SIGTERM (no partial file is left).
"""

from __future__ import annotations

import json
import re
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import numpy as np
import typer

from . import __version__, _signals
from .provenance import provenance
from .schema import DATASETS, Case, InputError, bundled_cases, json_schema, load_case, printable

if TYPE_CHECKING:
    from .estimator import EstimateConfig

app = typer.Typer(
    name="cvfit",
    help="Estimate left-ventricle elastances from non-invasive measurements of one heartbeat.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


# --------------------------------------------------------------------------------------------
# Plain functions (also used by tests and benchmarks)


def check_outputs(out: str, plot: str | None = None) -> None:
    """Prove the output paths writable before any work, so a bad path costs nothing and leaves
    nothing: a temporary file is made and removed where each will be written."""
    if plot is not None and not plot.lower().endswith(".png"):
        raise InputError(f"--plot: {plot} must end in .png")
    for flag, path in (("--out", out), ("--plot", plot)):
        if path is None or path == "-":
            continue
        p = Path(path)
        if p.is_dir():
            raise InputError(f"{flag}: {path} is a directory")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"{flag}: directory {parent} does not exist")
        check_writable_dir(parent, f"{flag}: {path} cannot be written")


def check_writable_dir(d: Path, what: str) -> None:
    """Raise InputError(``what (reason)``) unless a file can be created in directory ``d``."""
    import os
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".cvfit-probe.", suffix=".tmp")
        with _signals.temporary(tmp):
            os.close(fd)
            os.unlink(tmp)
    except OSError as e:
        raise InputError(f"{what} ({e.strerror or e.__class__.__name__})") from None


def emit(result, out: str, plot: str | None, quiet: bool, plot_fn, print_fn) -> None:
    """Write the plot, then the JSON result (a dict or a pydantic model's dump; the plot is removed
    if it cannot be written), then the table on stderr."""
    text = dumps(result if isinstance(result, dict) else result.model_dump(mode="json"))
    if plot is not None:
        plot_fn(result, plot)
        _signals.register(plot)  # ours now: removed if a signal comes before the result is written
    try:
        write_output(text, out)
    except BaseException:
        if plot is not None:
            Path(plot).unlink(missing_ok=True)
        raise
    finally:
        if plot is not None:
            _signals.unregister(plot)
    if not quiet:
        print_fn(result)


def write_output(text: str, out: str) -> None:
    """Write ``text`` to ``out`` (``-`` = stdout) atomically: a temporary file, then rename."""
    if out == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    check_outputs(out)
    with _signals.atomic(out) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")


_FLAT_LIST = re.compile(r"\[\s+([^\[\]{}]*?)\s+\]")


def dumps(obj) -> str:
    """JSON with indented structure and each list of scalars on one line; NaN/inf refused."""
    text = json.dumps(obj, indent=1, allow_nan=False)
    return _FLAT_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text) + "\n"


def _fail(msg: str, code: int):
    _warn(msg)
    raise typer.Exit(code)


def _run(fn):
    """Turn domain errors into a message and an exit code; anything else is one line too
    (``CVFIT_DEBUG=1`` shows its traceback)."""
    import os

    try:
        return fn()
    except InputError as e:
        _fail(str(e), 2)
    except OSError as e:
        if os.environ.get("CVFIT_DEBUG"):
            raise
        where = f" {e.filename}" if e.filename else ""
        _fail(f"cannot write{where}: {e.strerror or e}", 1)
    except KeyboardInterrupt:  # the command: only inside _signals.graceful(); in-process: any Ctrl-C
        if _signals.installed():
            _signals.stop()
        _fail(f"interrupted ({_signals.got[0]})", _signals.got[1])
    except (typer.Exit, typer.Abort):
        raise
    except Exception as e:
        solve = sys.modules.get("cvfit.solve")  # not imported (no JAX loaded): no SolverError raised
        if solve is not None and isinstance(e, solve.SolverError):
            _fail(f"solver: {e}", 1)
        if os.environ.get("CVFIT_DEBUG"):
            raise
        _fail(f"internal error: {e.__class__.__name__}: {e} (please report it; CVFIT_DEBUG=1 shows where)", 1)


def entry() -> None:
    """The ``cvfit`` console script: :data:`app` with usage errors on one line (exit 2) and
    SIGINT and SIGTERM handled by :mod:`cvfit._signals` (temporary files removed, exit 130 or 143)."""
    import os

    _signals.install()
    try:
        code = app(prog_name="cvfit", standalone_mode=False)
    except (KeyboardInterrupt, typer.Abort):
        _signals.stop()
    except Exception as e:
        if hasattr(e, "format_message"):  # a usage error (typer's click exceptions)
            hint = "; cvfit --help lists the commands" if "command" in e.format_message().lower() else ""
            print(f"error: {' '.join(e.format_message().split())}{hint}", file=sys.stderr)
            code = getattr(e, "exit_code", 2)
        elif os.environ.get("CVFIT_DEBUG"):
            raise
        else:  # outside a command's work (which _run guards)
            print(f"error: internal error: {e.__class__.__name__}: {e} (please report it; CVFIT_DEBUG=1 shows where)",
                  file=sys.stderr)
            code = 1
    import signal

    # the work is done and written; the interpreter's teardown (Dask's threads and atexit hooks
    # take a second) restores a signal's default action, which would kill the process with no
    # line and exit -2: ignored from here, a late signal lets it end as it would
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    sys.exit(code if isinstance(code, int) else 0)


# --------------------------------------------------------------------------------------------
# Commands


def _version(value: bool):
    if value:
        typer.echo(f"cvfit {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        Optional[bool],
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit."),
    ] = None,
):
    """cvfit: lumped-parameter circulation model fits from one heartbeat."""


@app.command()
def synth(
    case: Annotated[str, typer.Argument(help="Bundled case (healthy, aortic_stenosis, mitral_regurgitation) or a case file.")],
    dataset: Annotated[str, typer.Option("--dataset", "-d", help="Channels to write: D1 (pressure + volumes), D2 (pressure + valve flows), D3 (all).")] = "D3",
    seed: Annotated[Optional[int], typer.Option("--seed", "-s", help="Noise seed (>= 0); same seed, same bytes.")] = 0,
    noise_free: Annotated[bool, typer.Option("--noise-free", help="Write the noise-free beat (no seed needed).")] = False,
    out: Annotated[str, typer.Option("--out", "-o", help="Output patient file, or - for stdout; with --beats, a directory.")] = "-",
    beats: Annotated[int, typer.Option("--beats", help="Write multi-beat recordings of this many beats (pressure; the flows a quarter of them; the volumes one gated beat) instead of a patient file.")] = 0,
    fmt: Annotated[str, typer.Option("--format", help="Recordings as csv or wfdb (with --beats).")] = "csv",
    ectopic: Annotated[int, typer.Option("--ectopic", help="Premature beats in the pressure recording (with --beats).")] = 0,
    rate_variation: Annotated[float, typer.Option("--rate-variation", help="SD of the RR intervals as a share of the heart period (with --beats).")] = 0.03,
    amplitude_variation: Annotated[float, typer.Option("--amplitude-variation", help="SD of each beat's pulse scale (with --beats).")] = 0.0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Do not print the physiology summary to stderr.")] = False,
):
    """Generate a synthetic patient file (steady-state beat, 100 Hz, the study's noise), or with
    --beats the recordings a clinic would hold, for cvfit import."""

    def work():
        from .synth import synthesize

        if dataset not in DATASETS:
            raise InputError(f"--dataset: unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
        if seed is not None and seed < 0:
            raise InputError(f"--seed: must be >= 0, got {seed}")
        if beats:
            return write_recordings()
        check_outputs(out)
        c = load_case(case)
        patient = synthesize(c, dataset, None if noise_free else seed, noise=not noise_free)
        text = dumps(patient.model_dump(mode="json", exclude_none=True))
        write_output(text, out)
        if not quiet:
            from .report import print_physiology

            print_physiology(patient)

    def write_recordings():
        from . import recording
        from .synth import recordings

        if not 3 <= beats <= 1000:
            raise InputError(f"--beats: {beats} must be between 3 and 1000")
        if fmt not in ("csv", "wfdb"):
            raise InputError(f"--format: {fmt!r}; choose csv or wfdb")
        if not (0 <= ectopic <= beats // 3):
            raise InputError(f"--ectopic: {ectopic} must be between 0 and --beats / 3")
        for flag, v in (("--rate-variation", rate_variation), ("--amplitude-variation", amplitude_variation)):
            if not 0 <= v <= 0.1:
                raise InputError(f"{flag}: {v:g} must be between 0 and 0.1")
        if out == "-":
            raise InputError("--out: with --beats, give the directory to write the recordings in")
        d = Path(out)
        if d.exists() and not d.is_dir():
            raise InputError(f"--out: {out} is not a directory")
        if not d.parent.is_dir():
            raise InputError(f"--out: directory {d.parent} does not exist")
        d.mkdir(exist_ok=True)
        check_writable_dir(d, f"--out: {out} cannot be written")
        rec, truth, sds = recordings(load_case(case), dataset, None if noise_free else seed, beats, ectopic,
                                     rate_variation, amplitude_variation, noise=not noise_free)
        for mod, (t, cols) in rec.items():
            if fmt == "csv":
                recording.write_csv(d / f"{mod}.csv", t, cols)
            else:
                recording.write_wfdb(d / mod, t, cols)
        write_output(dumps({"truth": truth.model_dump(mode="json"), "noise_sd_per_sample": sds,
                            "provenance": provenance()}), str(d / "truth.json"))
        if not quiet:
            _note(f"wrote {', '.join(rec)} ({fmt}) and truth.json to {out}")

    _run(work)


def _note(msg: str) -> None:
    from rich.console import Console
    from rich.markup import escape

    Console(stderr=True, soft_wrap=True).print(escape(printable(msg, 2000)), highlight=False)


@app.command()
def sensitivity(
    source: Annotated[str, typer.Argument(help="Bundled case, case file, or patient file (- for stdin).")] = "healthy",
    threshold: Annotated[float, typer.Option("--threshold", help="Share of mean LV pressure AND volume variation the subset must explain.")] = 0.99,
    method: Annotated[str, typer.Option("--method", help="ad (forward sensitivities), fd (central differences) or both.")] = "ad",
    mode: Annotated[str, typer.Option("--mode", help="beat: derivatives of one steady-state beat from its initial state held fixed (what a one-beat fit sees); steady: of the periodic steady state at constant blood volume.")] = "beat",
    out: Annotated[str, typer.Option("--out", "-o", help="JSON results file, or - for stdout.")] = "-",
    plot: Annotated[Optional[str], typer.Option("--plot", help="Bar plot (AD vs FD, pressure and volume) as PNG.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Do not print the table to stderr.")] = False,
):
    """Sensitivity indices of mean LV pressure and volume (eq. 24-27) and the parameter subset."""

    def work():
        from .indices import run_sensitivity

        if method not in ("ad", "fd", "both"):
            raise InputError(f"--method: unknown method {method!r}; choose ad, fd or both")
        if mode not in ("steady", "beat"):
            raise InputError(f"--mode: unknown mode {mode!r}; choose steady or beat")
        if not 0.0 < threshold <= 1.0:
            raise InputError(f"--threshold: must be in (0, 1], got {threshold}")
        check_outputs(out, plot)
        result = run_sensitivity(source_model(source), threshold=threshold, method=method, mode=mode)
        result["provenance"] = provenance()
        from .report import plot_sensitivity, print_sensitivity

        emit(result, out, plot, quiet, plot_sensitivity, print_sensitivity)

    _run(work)


_FLAGS = {"activation": "--activation", "initial_flows": "--initial-flows", "initial_volumes": "--initial-volumes", "initial_p_pat": "--initial-p-pat",
          "initial_p_sat": "--initial-p-sat", "valve_check": "--valve-check", "max_iterations": "--max-iterations"}


def estimate_config(**options) -> "EstimateConfig":
    """The CLI's options as an :class:`EstimateConfig`; a bad value is an InputError naming its flag."""
    from pydantic import ValidationError

    from .estimator import EstimateConfig

    for key in ("params", "profile"):
        v = options.get(key)
        if isinstance(v, str) and v not in ("default", "paper", "none", "flagged", "all"):
            options[key] = tuple(n.strip() for n in v.split(",") if n.strip())
    try:
        return EstimateConfig(**options)
    except ValidationError as e:
        raise _option_error(e, _FLAGS) from None


def _option_error(e, flags: dict[str, str]) -> InputError:
    """A config model's first validation error as an InputError naming the CLI flag."""
    err = e.errors()[0]
    field = str(err["loc"][0]) if err["loc"] else ""
    msg = err["msg"].removeprefix("Value error, ")
    if not field:  # a cross-field rule names its field itself ("seed: ...")
        field, _, msg = msg.partition(": ")
    return InputError(f"{flags.get(field, '--' + field.replace('_', '-'))}: {msg}")


def run_batch(sources: list[str], config, out: str, scheduler: str | None = None, workers: int | None = None,
              keep_going: bool = False, quiet: bool = False) -> None:
    """Several patients (files, directories, manifests) through :mod:`cvfit.cohort`: every file
    checked before the first fit (a bad one stops the batch, exit 2, unless ``keep_going``
    records it), those already done with the same input and configuration skipped, the rest one
    Dask task each; then the summary. Raises InputError if nothing could run, and ends with exit 1
    (one line) when a patient failed."""
    import shutil
    import tempfile

    from . import cohort
    from .estimator.pipeline import prepare
    from .schema import load_patient

    files = cohort.patient_files(sources)
    if out != "-" and not Path(out).is_dir():
        raise InputError(f"--out: with several patients, {out} must be an existing directory (or -)")
    if "-" in files:
        raise InputError("PATIENT: - (stdin) can only be given alone")
    target = Path(out) if out != "-" else Path(tempfile.mkdtemp(prefix="cvfit-batch-"))
    if out == "-":
        _signals.register(str(target))
    try:
        check_writable_dir(target, f"--out: {out} cannot be written")
        entries = cohort.entries(files, config)
        rows, todo, bad, skipped = [None] * len(entries), [], [], 0
        for i, e in enumerate(entries):
            rows[i] = cohort.done_row(e, target) if out != "-" else None
            if rows[i] is not None:
                skipped += 1
                continue
            try:
                prepare(load_patient(e.file), config)
            except InputError as err:
                msg = str(err) if str(err).startswith(f"{e.file}:") else f"{e.file}: {err}"
                if not keep_going:
                    raise InputError(msg) from None
                rows[i] = cohort.failed_row(e, "bad input", msg)
                bad.append(i)
                continue
            todo.append(i)
        if len(bad) == len(rows):
            raise InputError(f"PATIENT: none of the {len(rows)} files is a valid patient file ({rows[0]['error']})")
        for i in bad:  # recorded, and the others fitted
            _warn(rows[i]["error"])
            write_output(dumps({**rows[i], "input_sha256": entries[i].input_sha256,
                                "config_sha256": entries[i].config_sha256}), str(target / f"{entries[i].stem}.error.json"))
        if todo:
            with _progress(len(todo), skipped, quiet) as on_event:
                done = cohort.run_cohort([entries[i] for i in todo], config, str(target), scheduler, workers, on_event)
            for i, r in zip(todo, done):
                rows[i] = r
        prov = provenance()
        if out == "-":
            from .estimator import EstimateResult

            results = [EstimateResult.model_validate_json((target / f"{e.stem}.json").read_text()).model_dump(
                mode="json") for e, r in zip(entries, rows) if r["status"] == "done"]
            write_output(dumps({"patients": results, "summary": rows, "provenance": prov}), "-")
        else:
            cohort.write_summary(rows, target, prov)
    finally:
        if out == "-":
            shutil.rmtree(target, ignore_errors=True)
            _signals.unregister(str(target))
    if not quiet:
        from .report import print_summary

        print_summary(rows, skipped)
    failed = [r for r in rows if r["status"] != "done"]
    if failed:
        kinds = sorted({r["status"] for r in failed})
        where = "the summary" if out == "-" else f"{Path(out) / 'summary.csv'}"
        _fail(f"{len(failed)} of {len(rows)} patients failed ({', '.join(kinds)}); see {where}", 1)


def _warn(msg: str) -> None:
    from rich.console import Console
    from rich.markup import escape

    msg = escape(printable(msg, 2000))  # one line whatever a file name or key holds
    Console(stderr=True, soft_wrap=True).print(f"[bold red]error[/]: {msg}", highlight=False)


class _progress:
    """A progress bar on stderr (done / failed / remaining, ETA) fed by :func:`cvfit.cohort.run_cohort`'s events."""

    def __init__(self, n: int, skipped: int, quiet: bool):
        self.n, self.skipped, self.quiet, self.done, self.failed = n, skipped, quiet, 0, 0

    def __enter__(self):
        if self.quiet:
            return lambda kind, row: None
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.console = Console(stderr=True)
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[counts]}"),
                            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=self.console,
                            transient=False)
        self.bar.__enter__()
        self.task = self.bar.add_task("patients", total=self.n, counts=self._counts())
        return self.event

    def _counts(self) -> str:
        skip = f", {self.skipped} already done" if self.skipped else ""
        return f"{self.done} done, {self.failed} failed, {self.n - self.done - self.failed} remaining{skip}"

    def event(self, kind: str, row):
        if kind.startswith("dashboard:"):
            link = kind.removeprefix("dashboard:")
            if link:
                self.console.print(f"Dask dashboard: {link}", highlight=False, markup=False)
            return
        if row["status"] == "done":
            self.done += 1
        else:
            self.failed += 1
        self.bar.update(self.task, advance=1, counts=self._counts())

    def __exit__(self, *exc):
        if not self.quiet:
            self.bar.__exit__(*exc)
        return False


@app.command()
def estimate(
    patients: Annotated[list[str], typer.Argument(help="Patient file(s) (cvfit.patient/1), or - for stdin; with several, --out is a directory.")],
    method: Annotated[str, typer.Option("--method", "-m", help="lm (Levenberg-Marquardt on the sensitivity Jacobian), or the study's adam-lbfgs, adam, fd-adam.")] = "lm",
    params: Annotated[str, typer.Option("--params", help="Parameters to estimate: default (the cvfit sensitivity subset), paper (eq. 28) or a comma-separated list; the initial pressures are always estimated.")] = "default",
    start: Annotated[str, typer.Option("--start", help="Starting point: nominal (registry values), data (nominal with E_lv_s read off the beat), mid (middle of the bounds, the study's) or random (needs --seed).")] = "nominal",
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of --start random and of the extra --starts.")] = None,
    starts: Annotated[int, typer.Option("--starts", help="Number of starts: --start, then a seeded Latin hypercube; the lowest cost is kept.")] = 1,
    activation: Annotated[str, typer.Option("--activation", help="Ventricular activation: cosine (the study's eq. 4 at its nominal timing), flexible (its timing, time warps and double-Hill weight estimated too) or auto (cosine; flexible where the goodness-of-fit test fails and it lowers the BIC): benchmarks/results/misfit.json shows what each buys.")] = "cosine",
    initial_flows: Annotated[str, typer.Option("--initial-flows", help="Arterial flows at t = 0: quasi-steady (at the unknowns) or paper (SV / T).")] = "quasi-steady",
    initial_volumes: Annotated[str, typer.Option("--initial-volumes", help="Chamber volumes at t = 0: estimated (unknowns within 25 % of the measured values) or measured (held, the study's rule).")] = "estimated",
    initial_p_pat: Annotated[str, typer.Option("--initial-p-pat", help="Pulmonary artery pressure at t = 0: tied (= P_PS(0)) or estimated.")] = "tied",
    initial_p_sat: Annotated[str, typer.Option("--initial-p-sat", help="Arterial pressure at t = 0: estimated (within 25 % of its measured value) or measured (held, the study's rule).")] = "estimated",
    weights: Annotated[str, typer.Option("--weights", help="Residual weights: noise (the channels' noise_sd: chi-square), range (the study's eq. 20) or auto (noise when every channel states one).")] = "auto",
    valve_check: Annotated[str, typer.Option("--valve-check", help="Mitral and tricuspid flow at t = 0 against the first Doppler sample: repair (refit where more than 4 noise SDs off, keep the lower cost) or report.")] = "repair",
    profile: Annotated[str, typer.Option("--profile", help="Profile-likelihood intervals: none, flagged (the unknowns the linearised analysis flags), all, or a comma-separated list.")] = "none",
    rtol: Annotated[float, typer.Option("--rtol", help="ODE relative tolerance.")] = 1e-6,
    atol: Annotated[float, typer.Option("--atol", help="ODE absolute tolerance.")] = 1e-6,
    max_iterations: Annotated[int, typer.Option("--max-iterations", help="Iteration limit of each Levenberg-Marquardt run.")] = 200,
    out: Annotated[str, typer.Option("--out", "-o", help="JSON result, or - for stdout; with several patients an existing directory (one <id>.json each + summary.json) or -.")] = "-",
    plot: Annotated[Optional[str], typer.Option("--plot", help="Measured vs fitted channels, inferred LV pressure, PV loop, correlations (PNG; one patient).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table on stderr.")] = False,
    scheduler: Annotated[Optional[str], typer.Option("--scheduler", help="Several patients: run on this Dask scheduler (e.g. tcp://host:8786) instead of a new LocalCluster.")] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", help="Several patients: LocalCluster worker processes (default: one per core).")] = None,
    keep_going: Annotated[bool, typer.Option("--keep-going", "-k", help="Several patients: record a bad file in the summary and fit the others (exit 1), instead of stopping before any fit (exit 2).")] = False,
):
    """Estimate LV elastances (and the other unknowns) from one measured beat per patient.

    Several patients (files, directories of *.json, or manifests listing one file per line) run as a
    resumable cohort on Dask: one result per patient in --out as it finishes, a rerun skips those done."""

    def work():
        from . import cohort
        from .estimator import estimate as fit
        from .schema import load_patient

        several = len(patients) > 1 or any(Path(p).is_dir() or Path(p).suffix in cohort.MANIFEST_SUFFIXES
                                           for p in patients)
        if several:
            if plot is not None:
                raise InputError("--plot: only with one patient file")
            if workers is not None and workers < 1:
                raise InputError(f"--workers: must be >= 1, got {workers}")
        else:
            check_outputs(out, plot)
        cfg = estimate_config(method=method, params=params, start=start, seed=seed, starts=starts,
                              activation=activation, initial_flows=initial_flows, initial_volumes=initial_volumes,
                              initial_p_pat=initial_p_pat, initial_p_sat=initial_p_sat, weights=weights,
                              valve_check=valve_check, profile=profile, rtol=rtol, atol=atol,
                              max_iterations=max_iterations)
        if several:
            return run_batch(list(patients), cfg, out, scheduler, workers, keep_going, quiet)
        _import_ahead(plot is not None)
        result = fit(load_patient(patients[0]), cfg).model_copy(update={"provenance": provenance()})
        from .report import plot_estimate, print_estimate

        emit(result, out, plot, quiet, plot_estimate, print_estimate)

    _run(work)


def _import_ahead(plot: bool) -> None:
    """Import what the end of an estimate needs (SciPy's chi-square, matplotlib for ``--plot``) on
    a second thread while the fit runs on the first: XLA releases the GIL, so the second core does it."""

    def work():
        try:
            import scipy.special  # noqa: F401
            if plot:
                import matplotlib.backends.backend_agg  # noqa: F401
                import matplotlib.figure  # noqa: F401
        except Exception:  # the main thread's own import reports it
            pass

    threading.Thread(target=work, name="cvfit-import-ahead", daemon=True).start()


def _pairs(values: list[str] | None, flag: str) -> dict[str, str]:
    """``NAME=VALUE`` options as a dict; a malformed one is an InputError naming the flag."""
    out = {}
    for v in values or []:
        k, eq, x = v.partition("=")
        if not eq or not k.strip() or not x.strip():
            raise InputError(f"{flag}: {v!r} is not NAME=VALUE")
        out[k.strip()] = x.strip()
    return out


def import_config(id: str | None, rename, units, scalars, noise_sd, cuff: str | None, **options):
    """The import options as an :class:`cvfit.recording.ImportConfig`; a bad value is an
    InputError naming its flag."""
    from pydantic import ValidationError

    from .recording import ImportConfig

    sc = {}
    for k, v in _pairs(scalars, "--scalar").items():
        val, _, sd = v.partition("+-")
        try:
            sc[k] = (float(val), float(sd) if sd else None)
        except ValueError:
            raise InputError(f"--scalar: {k}={v} is not VALUE or VALUE+-SD") from None
        if not all(np.isfinite(x) and x > 0 for x in sc[k] if x is not None):
            raise InputError(f"--scalar: {k}={v}: the value and its SD must be > 0")
    cf = None
    if cuff is not None:
        try:
            cf = tuple(float(x) for x in cuff.split("/"))
        except ValueError:
            cf = ()
        if len(cf) != 2 or not (0 < cf[1] < cf[0] < 400):
            raise InputError(f"--cuff: {cuff!r} is not SYSTOLIC/DIASTOLIC in mmHg (e.g. 120/80)")
    flags = {"rename": "--map", "units": "--unit", "scalars": "--scalar", "noise_sd": "--noise-sd"}
    try:
        return ImportConfig(id=id, rename=_pairs(rename, "--map"), units=_pairs(units, "--unit"), scalars=sc,
                            noise_sd=_pairs(noise_sd, "--noise-sd"), cuff=cf, **options)
    except ValidationError as e:
        raise _option_error(e, flags) from None


@app.command("import")
def import_(
    files: Annotated[list[str], typer.Argument(help="Recordings, one per modality: CSV (t \\[s], NAME \\[unit] columns; - reads one from stdin), WFDB records (.hea), or directories of them.")],
    out: Annotated[str, typer.Option("--out", "-o", help="Output patient file, or - for stdout.")] = "-",
    id: Annotated[Optional[str], typer.Option("--id", help="Patient id (default: the first file's name).")] = None,
    rename: Annotated[Optional[list[str]], typer.Option("--map", help="COLUMN=CHANNEL: a column's cvfit channel (P_SAT, Q_ao, V_lv, ..., ECG); COLUMN=- drops it. Repeatable.")] = None,
    units: Annotated[Optional[list[str]], typer.Option("--unit", help="COLUMN=UNIT where the header gives none (kPa, L/min, m^3/s, ...). Repeatable.")] = None,
    scalars: Annotated[Optional[list[str]], typer.Option("--scalar", help="NAME=VALUE or NAME=VALUE+-SD: EDV_lv, EDV_rv, V_la_ed, V_ra_ed, SV_lv, SV_rv in mL, or ESV_lv (mL) or EF_lv (a fraction) with EDV_lv. Repeatable.")] = None,
    noise_sd: Annotated[Optional[list[str]], typer.Option("--noise-sd", help="PATTERN=SD or PATTERN=N%: the noise SD of channels matching PATTERN (e.g. 'V_*=3%'), where no scatter measures it. Repeatable.")] = None,
    cuff: Annotated[Optional[str], typer.Option("--cuff", help="SYSTOLIC/DIASTOLIC cuff pressure (mmHg): P_SAT rescaled to it.")] = None,
    samples_per_beat: Annotated[int, typer.Option("--samples-per-beat", help="Most samples per channel in the averaged beat.")] = 100,
    max_rate_difference: Annotated[float, typer.Option("--max-rate-difference", help="Largest share by which a file's heart period may differ from the recordings'.")] = 0.15,
    min_beats: Annotated[int, typer.Option("--min-beats", help="Accepted beats each multi-beat file must have.")] = 1,
    ecg_delay: Annotated[float, typer.Option("--ecg-delay", help="Seconds from the R peak to the onset of ventricular systole.")] = 0.0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Do not print the import's table to stderr.")] = False,
):
    """Recordings of many beats (CSV, WFDB) -> one patient file: beats found, ectopic ones
    rejected, aligned at the onset of systole, averaged; noise SDs from their scatter."""

    def work():
        from . import recording

        check_outputs(out)
        cfg = import_config(id, rename, units, scalars, noise_sd, cuff, samples_per_beat=samples_per_beat,
                            max_rate_difference=max_rate_difference, min_beats=min_beats, ecg_delay=ecg_delay)
        if cfg.id is None and Path(files[0]).is_dir():  # a directory of recordings: its name
            cfg = cfg.model_copy(update={"id": Path(files[0]).resolve().name})
        patient = recording.import_recordings(recording.recording_files(files), cfg)
        if not quiet:  # before the JSON: a pipe's next command then prints after it
            from .report import print_import

            print_import(patient)
        write_output(dumps(patient.model_dump(mode="json", exclude_none=True)), out)

    _run(work)


def source_model(source: str):
    """A bundled case name, a case file, or a patient file (``-`` = stdin) as a Case or Patient."""
    from .schema import Patient, parse, read_text

    if source in bundled_cases() or (source != "-" and not Path(source).exists() and "/" not in source
                                     and not source.endswith(".json")):
        return load_case(source)  # a bundled name, or an unknown one: the message lists them
    text, name = read_text(source)
    try:
        fmt = json.loads(text).get("format") if text.strip().startswith("{") else None
    except (ValueError, RecursionError, AttributeError):  # parse() below says what is wrong
        fmt = None
    if fmt == "cvfit.patient/1":
        return parse(Patient, text, name)
    return parse(Case, text, name)


@app.command()
def schema(
    which: Annotated[str, typer.Argument(help="patient, case or result")] = "patient",
):
    """Print the JSON Schema of the patient file, the case file or the estimate's result."""
    _run(lambda: write_output(dumps(json_schema(which)), "-"))


@app.command()
def parameters():
    """Print the parameter registry: name, unit, nominal, bounds, description, source."""
    from .report import print_registry

    print_registry()


if __name__ == "__main__":  # pragma: no cover
    entry()
