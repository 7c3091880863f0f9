"""The ``cvfit`` command line: plain functions doing the work, typer only at the edge.

Exit codes: 0 success; 2 bad input or usage (one line naming the field or option; no output file
is written); 1 a solver failure, or an output that could not be written (one line); 130 and 143
interrupted by SIGINT (Ctrl-C) or SIGTERM (no partial file is left).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import __version__
from .provenance import provenance
from .schema import DATASETS, Case, InputError, bundled_cases, json_schema, load_case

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
    try:
        write_output(text, out)
    except BaseException:
        if plot is not None:
            Path(plot).unlink(missing_ok=True)
        raise
    if not quiet:
        print_fn(result)


def write_output(text: str, out: str) -> None:
    """Write ``text`` to ``out`` (``-`` = stdout) atomically: a temporary file, then rename."""
    if out == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    import os
    import tempfile

    check_outputs(out)
    path = Path(out)
    parent = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_FLAT_LIST = re.compile(r"\[\s+([^\[\]{}]*?)\s+\]")


def dumps(obj) -> str:
    """JSON with indented structure and each list of scalars on one line; NaN/inf refused."""
    text = json.dumps(obj, indent=1, allow_nan=False)
    return _FLAT_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text) + "\n"


def _fail(msg: str, code: int):
    from rich.console import Console
    from rich.markup import escape

    Console(stderr=True, soft_wrap=True).print(f"[bold red]error[/]: {escape(msg)}", highlight=False, markup=True)
    raise typer.Exit(code)


def _run(fn):
    """Turn domain errors into a message and an exit code; anything else is one line too
    (``CVFIT_DEBUG=1`` shows its traceback)."""
    import os

    from .solve import SolverError

    try:
        return fn()
    except InputError as e:
        _fail(str(e), 2)
    except SolverError as e:
        _fail(f"solver: {e}", 1)
    except OSError as e:
        if os.environ.get("CVFIT_DEBUG"):
            raise
        where = f" {e.filename}" if e.filename else ""
        _fail(f"cannot write{where}: {e.strerror or e}", 1)
    except KeyboardInterrupt:
        from .estimator.methods import cancel

        cancel.set()
        _fail(f"interrupted ({_SIGNAL_NAME[0]})", _SIGNAL_CODE[0])
    except (typer.Exit, typer.Abort):
        raise
    except Exception as e:
        if os.environ.get("CVFIT_DEBUG"):
            raise
        _fail(f"internal error: {e.__class__.__name__}: {e} (please report it; CVFIT_DEBUG=1 shows where)", 1)


_SIGNAL_NAME, _SIGNAL_CODE = ["SIGINT"], [130]


def entry() -> None:
    """The ``cvfit`` console script: :data:`app` with usage errors on one line (exit 2) and
    SIGTERM handled as Ctrl-C is (temporary files removed, exit 143)."""
    import signal

    def terminate(signum, frame):
        _SIGNAL_NAME[0], _SIGNAL_CODE[0] = "SIGTERM", 143
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminate)
    try:
        code = app(prog_name="cvfit", standalone_mode=False)
    except KeyboardInterrupt:
        code = _SIGNAL_CODE[0]
        print(f"error: interrupted ({_SIGNAL_NAME[0]})", file=sys.stderr)
    except typer.Abort:
        code = _SIGNAL_CODE[0]
        print(f"error: interrupted ({_SIGNAL_NAME[0]})", file=sys.stderr)
    except Exception as e:
        if not hasattr(e, "format_message"):  # not a usage error: _run has handled the rest
            raise
        hint = "; cvfit --help lists the commands" if "command" in e.format_message().lower() else ""
        print(f"error: {' '.join(e.format_message().split())}{hint}", file=sys.stderr)
        code = getattr(e, "exit_code", 2)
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
    out: Annotated[str, typer.Option("--out", "-o", help="Output patient file, or - for stdout.")] = "-",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Do not print the physiology summary to stderr.")] = False,
):
    """Generate a synthetic patient file: steady-state beat, 100 Hz, the study's noise."""

    def work():
        from .synth import synthesize

        if dataset not in DATASETS:
            raise InputError(f"--dataset: unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
        if seed is not None and seed < 0:
            raise InputError(f"--seed: must be >= 0, got {seed}")
        check_outputs(out)
        c = load_case(case)
        patient = synthesize(c, dataset, None if noise_free else seed, noise=not noise_free)
        text = dumps(patient.model_dump(mode="json", exclude_none=True))
        write_output(text, out)
        if not quiet:
            from .report import print_physiology

            print_physiology(patient)

    _run(work)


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


_FLAGS = {"initial_flows": "--initial-flows", "initial_volumes": "--initial-volumes", "initial_p_pat": "--initial-p-pat",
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
        err = e.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else ""
        msg = err["msg"].removeprefix("Value error, ")
        if not field:  # a cross-field rule names its field itself ("seed: ...")
            field, _, msg = msg.partition(": ")
        flag = _FLAGS.get(field, "--" + field.replace("_", "-"))
        raise InputError(f"{flag}: {msg}") from None


def summary_row(r) -> dict:
    """One line of the several-patients summary."""
    row = {"patient": r.patient, "cost": r.cost, "seconds": r.timing.total_s, "stopped_by": r.stopped_by,
           "goodness_of_fit_p": None if r.goodness_of_fit is None else r.goodness_of_fit.p_value,
           "model_describes_data": r.misfit.described, "mape_percent": r.mape_percent}
    for n in ("E_lv_s", "E_lv_d"):
        row[n] = r.elastances[n]
        x = r.row(n)
        row[f"{n}_ci95"] = None if x is None else list(x.ci95)
        row[f"{n}_ape_percent"] = None if x is None else x.ape_percent
    return row


def run_estimates(patients: list, config, names: list | None = None) -> list:
    """:func:`cvfit.estimate` for each patient, as many at once as the CPU has cores (threads; the
    compiled programs are shared). Every problem is built -- every file checked -- before the first
    fit; with several, an error names the file (``names``)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    from .estimator import estimate
    from .estimator.methods import cancel
    from .estimator.pipeline import prepare

    for i, p in enumerate(patients):
        try:
            prepare(p, config)
        except InputError as e:
            raise InputError(f"{names[i]}: {e}" if names and len(patients) > 1 else str(e)) from None
    if len(patients) == 1:
        return [estimate(patients[0], config)]
    cancel.clear()
    ex = ThreadPoolExecutor(min(os.cpu_count() or 1, len(patients)))
    try:
        return list(ex.map(lambda p: estimate(p, config), patients))
    except BaseException:
        cancel.set()  # the running fits stop at their next solve, the queued ones never start
        raise
    finally:
        ex.shutdown(wait=not cancel.is_set(), cancel_futures=True)


@app.command()
def estimate(
    patients: Annotated[list[str], typer.Argument(help="Patient file(s) (cvfit.patient/1), or - for stdin; with several, --out is a directory.")],
    method: Annotated[str, typer.Option("--method", "-m", help="lm (Levenberg-Marquardt on the sensitivity Jacobian), or the study's adam-lbfgs, adam, fd-adam.")] = "lm",
    params: Annotated[str, typer.Option("--params", help="Parameters to estimate: default (the cvfit sensitivity subset), paper (eq. 28) or a comma-separated list; the initial pressures are always estimated.")] = "default",
    start: Annotated[str, typer.Option("--start", help="Starting point: nominal (registry values), data (nominal with E_lv_s read off the beat), mid (middle of the bounds, the study's) or random (needs --seed).")] = "nominal",
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of --start random and of the extra --starts.")] = None,
    starts: Annotated[int, typer.Option("--starts", help="Number of starts: --start, then a seeded Latin hypercube; the lowest cost is kept.")] = 1,
    initial_flows: Annotated[str, typer.Option("--initial-flows", help="Arterial flows at t = 0: quasi-steady (at the unknowns) or paper (SV / T).")] = "quasi-steady",
    initial_volumes: Annotated[str, typer.Option("--initial-volumes", help="Chamber volumes at t = 0: estimated (unknowns within 25 % of the measured values) or measured (held, the study's rule).")] = "estimated",
    initial_p_pat: Annotated[str, typer.Option("--initial-p-pat", help="Pulmonary artery pressure at t = 0: tied (= P_PS(0)) or estimated.")] = "tied",
    initial_p_sat: Annotated[str, typer.Option("--initial-p-sat", help="Arterial pressure at t = 0: estimated (within 25 % of the first sample) or measured (held, the study's rule).")] = "estimated",
    weights: Annotated[str, typer.Option("--weights", help="Residual weights: noise (the channels' noise_sd: chi-square), range (the study's eq. 20) or auto (noise when every channel states one).")] = "auto",
    valve_check: Annotated[str, typer.Option("--valve-check", help="Mitral and tricuspid flow at t = 0 against the first Doppler sample: repair (refit where more than 4 noise SDs off, keep the lower cost) or report.")] = "repair",
    profile: Annotated[str, typer.Option("--profile", help="Profile-likelihood intervals: none, flagged (the unknowns the linearised analysis flags), all, or a comma-separated list.")] = "none",
    rtol: Annotated[float, typer.Option("--rtol", help="ODE relative tolerance.")] = 1e-6,
    atol: Annotated[float, typer.Option("--atol", help="ODE absolute tolerance.")] = 1e-6,
    max_iterations: Annotated[int, typer.Option("--max-iterations", help="Iteration limit of each Levenberg-Marquardt run.")] = 200,
    out: Annotated[str, typer.Option("--out", "-o", help="JSON result, or - for stdout; with several patients an existing directory (one <id>.json each + summary.json) or -.")] = "-",
    plot: Annotated[Optional[str], typer.Option("--plot", help="Measured vs fitted channels, inferred LV pressure, PV loop, correlations (PNG; one patient).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table on stderr.")] = False,
):
    """Estimate LV elastances (and the other unknowns) from one measured beat per patient."""

    def work():
        from .schema import load_patient

        several = len(patients) > 1
        if several:
            if plot is not None:
                raise InputError("--plot: only with one patient file")
            if out != "-" and not Path(out).is_dir():
                raise InputError(f"--out: with several patients, {out} must be an existing directory (or -)")
            if "-" in patients:
                raise InputError("PATIENT: - (stdin) can only be given alone")
        else:
            check_outputs(out, plot)
        cfg = estimate_config(method=method, params=params, start=start, seed=seed, starts=starts,
                              initial_flows=initial_flows, initial_volumes=initial_volumes,
                              initial_p_pat=initial_p_pat, initial_p_sat=initial_p_sat, weights=weights,
                              valve_check=valve_check, profile=profile, rtol=rtol, atol=atol,
                              max_iterations=max_iterations)
        pats = [load_patient(f) for f in patients]
        results = run_estimates(pats, cfg, list(patients))
        prov = provenance()
        results = [r.model_copy(update={"provenance": prov}) for r in results]
        from .report import plot_estimate, print_estimate, print_summary

        if not several:
            emit(results[0], out, plot, quiet, plot_estimate, print_estimate)
            return
        summary = [summary_row(r) for r in results]
        if out == "-":
            write_output(dumps({"patients": [r.model_dump(mode="json") for r in results], "summary": summary,
                                "provenance": prov}), "-")
        else:
            stems = [Path(f).stem for f in patients]
            if len(set(stems)) != len(stems):
                stems = [f"{i:03d}_{s}" for i, s in enumerate(stems)]
            for stem, r in zip(stems, results):
                write_output(dumps(r.model_dump(mode="json")), str(Path(out) / f"{stem}.json"))
            write_output(dumps({"summary": summary, "provenance": prov}), str(Path(out) / "summary.json"))
        if not quiet:
            print_summary(summary)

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
