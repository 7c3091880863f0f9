"""The ``cvfit`` command line: plain functions doing the work, typer only at the edge.

Exit codes: 0 success, 2 bad input (one line naming the field; no output file is written),
1 solver failure.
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
    """Validate output paths before any work, so a bad path costs nothing and leaves nothing."""
    for flag, path in (("--out", out), ("--plot", plot)):
        if path is None or path == "-":
            continue
        p = Path(path)
        if p.is_dir():
            raise InputError(f"{flag}: {path} is a directory")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"{flag}: directory {parent} does not exist")
    if plot is not None and not plot.lower().endswith(".png"):
        raise InputError(f"--plot: {plot} must end in .png")


def emit(result: dict, out: str, plot: str | None, quiet: bool, plot_fn, print_fn) -> None:
    """Write the JSON result, then the plot, then the table on stderr."""
    write_output(dumps(result), out)
    if plot is not None:
        plot_fn(result, plot)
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
    """Turn domain errors into a message and an exit code."""
    from .solve import SolverError

    try:
        return fn()
    except InputError as e:
        _fail(str(e), 2)
    except SolverError as e:
        _fail(f"solver: {e}", 1)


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
    from ._jaxconfig import device_error

    err = device_error()  # read at import, before this runs; reported here, before any work
    if err:
        _fail(err, 2)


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
        from .sensitivity import run_sensitivity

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


@app.command()
def estimate(
    patients: Annotated[list[str], typer.Argument(help="Patient file(s) (cvfit.patient/1), or - for stdin. Several files share the compiled programs and are fitted as --batch says (parallel: as many at once as the CPU has cores); --out is then a directory.")],
    method: Annotated[str, typer.Option("--method", "-m", help="adam-lbfgs (50 Adam steps, then L-BFGS), adam (1000 steps), fd-adam (Adam on finite differences, the study's baseline) or lm (Levenberg-Marquardt, then Gauss-Newton where it stalls).")] = "adam-lbfgs",
    params: Annotated[Optional[str], typer.Option("--params", help="Parameters to estimate: 'default' (the cvfit sensitivity subset), 'paper' (eq. 28) or a comma-separated list. The initial pressures P_PVN, P_SVN, P_PS (and P_PAT with --initial-p-pat estimated) are always estimated.")] = "default",
    start: Annotated[str, typer.Option("--start", help="Starting point: mid (middle of every bound), nominal (registry values) or random (needs --seed).")] = "mid",
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed for --start random and for the extra --starts.")] = None,
    starts: Annotated[int, typer.Option("--starts", help="Number of starts: --start, then a seeded Latin hypercube, screened as --keep says and run as --batch says; the best is reported.")] = 1,
    keep: Annotated[Optional[int], typer.Option("--keep", help="With --starts N: every start first takes 12 Levenberg-Marquardt iterations (initial volumes held) and KEEP are then fitted, each from its starting point: the --start point and the KEEP - 1 others with the lowest cost (default 2); KEEP >= N fits every start.")] = None,
    batch: Annotated[str, typer.Option("--batch", help="How --starts run: parallel (as many at once as the CPU has cores), sequential (one after the other) or vmap (one batched run; for accelerators).")] = "parallel",
    initial_flows: Annotated[str, typer.Option("--initial-flows", help="Arterial flows Q_SAT, Q_PAT at t = 0: quasi-steady (pressure drop / series resistance at the current estimate) or paper (stroke volume / T, the study's rule).")] = "quasi-steady",
    initial_volumes: Annotated[str, typer.Option("--initial-volumes", help="Chamber volumes at t = 0: estimated (unknowns started at the measured values and bounded to within 25 % of them, held for a first stage of the fit; a volume known only from a scalar counts as one weighted residual when its SD and every channel's noise_sd are stated, else stays at the scalar) or measured (held at the data's values, the study's rule).")] = "estimated",
    initial_p_pat: Annotated[str, typer.Option("--initial-p-pat", help="Pulmonary artery pressure at t = 0: tied (= the estimated pulmonary sinus pressure P_PS(0): the valve is closed at end-diastole, as the study sets P_AS(0) = P_SAT(0); 15 unknowns with --params paper, table 4's rows) or estimated (a separate unknown, eq. 28 as written: 16).")] = "tied",
    initial_p_sat: Annotated[str, typer.Option("--initial-p-sat", help="Arterial pressure at t = 0 (P_SAT(0) = P_AS(0)): estimated (an unknown started at the first P_SAT sample and bounded to within 25 % of it: that sample's noise moves the aortic valve's opening) or measured (held at the first sample, the study's rule).")] = "estimated",
    weights: Annotated[str, typer.Option("--weights", help="How each channel's residuals are scaled: noise (divided by the channel's noise_sd: the cost is the chi-square and the fit the maximum-likelihood estimate), range (divided by the channel's measured max - min, the study's eq. 20) or auto (noise when every channel states noise_sd, else range).")] = "auto",
    valve_check: Annotated[str, typer.Option("--valve-check", help="The mitral and tricuspid valves at t = 0 (end-diastole, when they close): each fit's model flow there is checked against the flow channel's first sample. repair: where it misses by more than 4 noise SDs, set the atrium's initial volume so the valve law gives the measured flow, refit from there and keep the lower cost; report: check only.")] = "repair",
    scan: Annotated[int, typer.Option("--scan", help="After the fit, each unknown in turn is set to SCAN values spread over its bounds, the others held; where one lowers the cost by more than 0.1 %, the method's last stage refits from there and the lower cost is kept (up to 3 rounds); then each unknown left within 1e-3 (scaled) of a bound is refitted from the middle of its bounds, the lower cost kept. An estimate these moved gets the valve check again (up to 3 cycles). 0: no scan, no release.")] = 16,
    rescue_starts: Annotated[int, typer.Option("--rescue-starts", help="Under noise weights each fit gets the chi-square goodness-of-fit test (p = P(chi2 with n - k degrees of freedom >= cost) >= 1e-3). A fit that fails it with fewer --starts than this is fitted again: this many Latin-hypercube starts are screened as --starts screens them, and the whole estimate runs from the best, then the next, until one passes (at most 4); the lowest cost is reported. 0: no rescue.")] = 16,
    profile: Annotated[str, typer.Option("--profile", help="Profile-likelihood 95 % intervals (noise weights): each picked unknown is held at values stepping out from the estimate while the others are refitted, and its interval is where the cost stays within 3.84 of the minimum. wide: the unknowns whose linearised interval is wider than +-50 % of the estimate or reaches a bound; check: those, and every other unknown whose cost, refitted at its linearised interval's ends, rises there by less than half or more than twice the 3.84 a quadratic cost would (an end whose rise exceeds 16, a jump of the cost, keeps its linearised end, flagged); all; none; or a comma-separated list of unknowns. A profile point below the estimate's cost is a better fit: the estimate refits from there with the method's last stage, and for adam / fd-adam, where that climbs back out, with Levenberg-Marquardt from the point (at most 2 times; a refit that ends higher is not kept, and the other picked unknowns are profiled at the estimate).")] = "wide",
    rtol: Annotated[float, typer.Option("--rtol", help="ODE relative tolerance.")] = 1e-6,
    atol: Annotated[float, typer.Option("--atol", help="ODE absolute tolerance.")] = 1e-6,
    out: Annotated[str, typer.Option("--out", "-o", help="JSON results file, or - for stdout; with several patients an existing directory (one <id>.json each + summary.json) or -.")] = "-",
    plot: Annotated[Optional[str], typer.Option("--plot", help="Measured vs fitted channels, inferred LV pressure, the PV loop and the correlation matrix, as PNG (one patient only).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table and no progress bar on stderr.")] = False,
):
    """Estimate LV elastances (and the other parameters) from one measured beat per patient."""

    def work():
        from .estimate import default_parameters, run_estimates
        from .schema import Patient, load
        from .solve import SolverOptions

        several = len(patients) > 1
        if several:
            if plot is not None:
                raise InputError("--plot: only with one patient file")
            if out != "-" and not Path(out).is_dir():
                raise InputError(f"--out: with several patients, {out} must be an existing directory (or -)")
            if patients.count("-") > 0:
                raise InputError("PATIENT: - (stdin) can only be given alone")
        else:
            check_outputs(out, plot)
        if seed is not None and seed < 0:
            raise InputError(f"--seed: must be >= 0, got {seed}")
        if starts < 1 or starts > 256:
            raise InputError(f"--starts: must be in 1..256, got {starts}")
        from .estimate import (check_flows, check_keep, check_p_pat, check_p_sat, check_rescue, check_scan,
                               check_valve_check, check_volumes, check_weights)

        check_keep(starts, keep)
        check_rescue(rescue_starts)
        check_valve_check(valve_check)
        check_scan(scan)
        check_flows(initial_flows)
        check_volumes(initial_volumes)
        check_p_pat(initial_p_pat)
        check_p_sat(initial_p_sat)
        check_weights(weights)
        from .fit import BATCHES

        if batch not in BATCHES:
            raise InputError(f"--batch: unknown mode {batch!r}; choose {', '.join(BATCHES)}")
        if start == "random" and seed is None:
            raise InputError("--seed: required with --start random")
        for name, v in (("--rtol", rtol), ("--atol", atol)):
            if not 0 < v < 1e-2:
                raise InputError(f"{name}: must be in (0, 0.01), got {v}")
        if params in (None, "default"):
            names = list(default_parameters())
        elif params == "paper":
            from .registry import PAPER_SUBSET

            names = list(PAPER_SUBSET)
        else:
            names = [n.strip() for n in params.split(",") if n.strip()]
            if not names:
                raise InputError("--params: empty parameter list")
        pats = [load(Patient, f) for f in patients]  # every file validated before any fit
        from .report import estimate_progress, plot_estimate, print_estimate, print_summary

        with estimate_progress(enabled=not quiet) as prog:
            results = run_estimates(pats, names, method, batch, prog, start=start, seed=seed,
                                    opts=SolverOptions(rtol=rtol, atol=atol), starts=starts, flows=initial_flows,
                                    volumes=initial_volumes, p_pat=initial_p_pat, keep=keep,
                                    valve_check=valve_check, scan=scan, p_sat=initial_p_sat,
                                    weights=weights, rescue_starts=rescue_starts, profile=profile)
        prov = provenance()
        for r in results:
            r["provenance"] = prov
        if not several:
            emit(results[0], out, plot, quiet, plot_estimate, print_estimate)
            return
        summary = [summary_row(r) for r in results]
        if out == "-":
            write_output(dumps({"patients": results, "summary": summary, "provenance": prov}), "-")
        else:
            stems = [Path(f).stem for f in patients]
            if len(set(stems)) != len(stems):
                stems = [f"{i:03d}_{s}" for i, s in enumerate(stems)]
            for stem, r in zip(stems, results):
                write_output(dumps(r), str(Path(out) / f"{stem}.json"))
            write_output(dumps({"summary": summary, "provenance": prov}), str(Path(out) / "summary.json"))
        if not quiet:
            print_summary(summary)

    _run(work)


def summary_row(r: dict) -> dict:
    """One line of the several-patients summary: the elastances with their intervals."""
    rows = {x["name"]: x for x in r["parameters"]}
    row = {"patient": r["patient"], "cost": r["cost"], "mape_percent": r["mape_percent"],
           "wall_s": r["timing_s"]["total"], "stopped_by": r["stopped_by"],
           "goodness_of_fit_p": None if r.get("goodness_of_fit") is None else r["goodness_of_fit"]["p_value"],
           "rescued": r.get("rescue") is not None and r["rescue"]["adopted"]}
    for n in ("E_lv_s", "E_lv_d"):
        row[n] = r["elastances"][n]
        if n in rows:
            row[f"{n}_ci95"] = rows[n]["ci95"]
            row[f"{n}_ape_percent"] = rows[n].get("ape_percent")
    return row


def source_model(source: str):
    """A bundled case name, a case file, or a patient file (``-`` = stdin) as a Case or Patient."""
    from .schema import Patient, parse, read_text

    if source in bundled_cases():
        return load_case(source)
    text, name = read_text(source)
    try:
        fmt = json.loads(text).get("format") if text.strip().startswith("{") else None
    except json.JSONDecodeError:
        fmt = None
    if fmt == "cvfit.patient/1":
        return parse(Patient, text, name)
    return parse(Case, text, name)


@app.command()
def schema(
    which: Annotated[str, typer.Argument(help="patient or case")] = "patient",
):
    """Print the JSON Schema of the patient file (or the case file)."""
    _run(lambda: write_output(dumps(json_schema(which)), "-"))


@app.command()
def parameters():
    """Print the parameter registry: name, unit, nominal, bounds, description, source."""
    from .report import print_registry

    print_registry()


if __name__ == "__main__":  # pragma: no cover
    app()
