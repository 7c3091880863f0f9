"""Human-readable output (rich), always on stderr so that stdout can carry JSON."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from . import _signals
from . import registry as reg


def _console() -> Console:
    return Console(stderr=True)


def print_physiology(patient) -> None:
    """Noise-free physiology of a synthetic patient (its ``truth.physiology``)."""
    if patient.truth is None:
        return
    from rich.markup import escape

    t = Table(title=escape(f"{patient.id}: steady state after {patient.truth.beats_to_steady_state} beats (noise-free)"))
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in patient.truth.physiology.items():
        t.add_row(k, f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}")
    _console().print(t)


def print_import(patient) -> None:
    """What ``cvfit import`` made of each recording, and each channel's noise SD."""
    from rich.markup import escape

    rec = patient.recording
    c = _console()
    c.print(escape(f"{patient.id}: one beat of {patient.heart_period:.3f} s ({60 / patient.heart_period:.0f} bpm) "
                   f"from {len(rec.files)} recordings"), highlight=False)
    for f in rec.files:
        c.print(escape(f"  {f.file}: {', '.join(f.channels)} at {f.rate_hz:.4g} Hz; {f.beats_used} of "
                       f"{f.beats_found} beats ({f.rejected_rr} ectopic, {f.rejected_shape} outliers), RR "
                       f"{f.heart_period_s:.3f} s; t = 0 from {f.alignment} (SD {1e3 * f.timing_sd_s:.2g} ms)"),
                highlight=False)
    for name, how in rec.noise_sd.items():
        sd = patient.channels[name].noise_sd
        c.print(f"  {name}: noise SD {'-' if sd is None else f'{sd:.3g}'} {patient.channels[name].unit}, {escape(how)}",
                highlight=False)
    if any(ch.noise_sd is None for ch in patient.channels.values()):
        c.print("[bold]![/] a channel without a noise SD: cvfit estimate weighs the channels by their range "
                "(no goodness-of-fit test); give --noise-sd to state it", highlight=False)


def print_registry() -> None:
    t = Table(title="cvfit parameter registry")
    for col in ("name", "unit", "nominal", "lower", "upper", "source", "description"):
        t.add_column(col, justify="right" if col in ("nominal", "lower", "upper") else "left")
    for p in reg.PARAMETERS:
        t.add_row(p.name, p.unit, f"{p.nominal:g}", f"{p.lower:g}", f"{p.upper:g}", p.source, p.description)
    Console().print(t)


def print_sensitivity(res: dict) -> None:
    has_fd = res["method"] in ("fd", "both")
    has_ad = res["method"] in ("ad", "both")
    from rich.markup import escape

    t = Table(title=escape(f"Sensitivity of mean LV pressure / volume: {res['source']} ({res['mode']}, {res['method']})"))
    t.add_column("parameter")
    t.add_column("unit")
    cols = []
    if has_ad:
        cols += [("SP_P_ad", "P % (AD)"), ("SP_V_ad", "V % (AD)")]
    if has_fd:
        cols += [("SP_P_fd", "P % (FD)"), ("SP_V_fd", "V % (FD)")]
    for _, h in cols:
        t.add_column(h, justify="right")
    t.add_column("subset", justify="center")
    for row in res["parameters"]:
        t.add_row(row["name"], row["unit"], *[f"{row[k]:.2f}" for k, _ in cols], "*" if row["in_subset"] else "")
    c = Console(stderr=True, width=max(100, Console(stderr=True).width))
    c.print(t)
    c.print(f"subset ({len(res['subset'])}): {', '.join(res['subset'])}  "
            f"[explains {res['subset_share_P_percent']:.2f} % of pressure, {res['subset_share_V_percent']:.2f} % of volume "
            f"variation; threshold {100 * res['threshold']:.0f} %]", highlight=False)
    for g in res["aliases"]:
        c.print(f"aliased (only their combination is identifiable): {', '.join(g)}", highlight=False)


def plot_sensitivity(res: dict, path: str) -> None:
    """Bar plot of SP_P and SP_V per parameter, AD beside FD where both were computed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = res["parameters"]
    names = [r["name"] for r in rows]
    x = np.arange(len(names))
    tags = [t for t in ("ad", "fd") if f"SP_P_{t}" in rows[0]]
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 0.35 * len(names)), 7), sharex=True)
    w = 0.8 / len(tags)
    for ax, q, label in ((axes[0], "P", "mean LV pressure"), (axes[1], "V", "mean LV volume")):
        for k, tag in enumerate(tags):
            ax.bar(x + (k - (len(tags) - 1) / 2) * w, [r[f"SP_{q}_{tag}"] for r in rows], w, label=tag.upper())
        ax.set_ylabel(f"SP_{q} [%]")
        ax.set_title(f"{label}: share of sensitivity ({res['source']}, {res['mode']})")
        ax.legend()
    axes[1].set_xticks(x, names, rotation=70, fontsize=8)
    fig.tight_layout()
    with _signals.atomic(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def print_estimate(res) -> None:
    """The estimate (an :class:`cvfit.estimator.EstimateResult`) as a table and a few lines, on stderr."""
    from rich.markup import escape

    c = Console(stderr=True, width=max(110, Console(stderr=True).width))
    has_truth = any(r.truth is not None for r in res.parameters)
    cfg = res.config
    t = Table(title=escape(f"{res.patient}: {cfg.method} from the {cfg.start} start"))
    for col in ("unknown", "unit", "estimate", "95 % CI", "lower", "upper", "start") + (("truth", "APE %") if has_truth else ()):
        t.add_column(col, justify="left" if col in ("unknown", "unit") else "right")
    for r in res.parameters:
        ci = f"{r.ci95[0]:.3g} – {r.ci95[1]:.3g}" + (" p" if r.interval == "profile" else "")
        ci += "" if r.identifiable else " !"
        row = [r.name, r.unit, f"{r.estimate:.4g}" + (" (bound)" if r.at_bound else ""), ci, f"{r.lower:.3g}",
               f"{r.upper:.3g}", f"{r.start:.3g}"]
        if has_truth:
            row += [f"{r.truth:.4g}", _pct(r.ape_percent)]
        t.add_row(*row)
    c.print(t)
    for name, why in res.held_parameters.items():
        c.print(f"{name}: {escape(why)}", highlight=False)
    flagged = [r for r in res.parameters if r.flags]
    if flagged:
        c.print(f"Identifiability (95 % intervals: {escape(res.noise_model)}; p = profile likelihood; ! = flagged):",
                highlight=False)
        for r in flagged:
            c.print(f"  ! {r.name}: " + escape("; ".join(r.flags)), highlight=False)
    e = res.elastances
    head = f"[bold]E_lv_s = {e['E_lv_s']:.4g} mmHg/mL, E_lv_d = {e['E_lv_d']:.4g} mmHg/mL[/]"
    es, ed = res.row("E_lv_s"), res.row("E_lv_d")
    if has_truth and es is not None and ed is not None:
        head += f"  (APE {_pct(es.ape_percent)} %, {_pct(ed.ape_percent)} %; MAPE {_pct(res.mape_percent)} %)"
    c.print(head)
    for s in res.stages:
        if s.name.startswith("fit") or s.name == "linearised intervals":
            continue
        after = "a failed solve" if s.cost_after is None else f"{s.cost_after:.6g}"
        c.print(f"{s.name}: {escape(s.detail)}; cost {s.cost_before:.6g} -> {after}, "
                f"{'adopted' if s.adopted else 'not adopted'}", highlight=False)
    for v in res.valve_check:
        if v.misfit_sd is not None and abs(v.misfit_sd) > 4:
            c.print(f"[bold]! t = 0:[/] model {v.channel} {v.model_flow:.3g} mL/s against {v.measured:.3g} measured "
                    f"({v.misfit_sd:+.1f} noise SDs)", highlight=False)
    at_truth = "" if res.cost_at_truth is None else f"; at the truth {res.cost_at_truth:.6g}"
    c.print(f"cost {res.cost:.6g} ({'chi-square' if res.weights == 'noise' else 'range-weighted'}{at_truth}); "
            f"{res.iterations} iterations, {res.model_solves} model solves; {escape(res.stopped_by)}", highlight=False)
    mis = res.misfit
    c.print(("" if mis.described else "[bold]! misfit:[/] ") + escape(mis.summary), highlight=False)
    c.print(f"activation: {escape(res.activation)}", highlight=False)
    tm = res.timing
    c.print(f"time {tm.total_s:.1f} s (compile {tm.compile_s:.1f} s): "
            + ", ".join(f"{k} {v:.1f} s" for k, v in tm.by_stage.items() if v >= 0.05), highlight=False)


def plot_estimate(res, path: str) -> None:
    """Measured vs fitted channels, the inferred LV pressure, the PV loop, the correlations (PNG)."""
    import numpy as np
    from matplotlib.figure import Figure  # no pyplot: no backend, no global figure to close

    fit = res.fit
    chans = list(fit.channels)
    n = len(chans) + 3
    cols = 3
    rows = -(-n // cols)
    fig = Figure(figsize=(4.2 * cols, 3.0 * rows))
    axes = fig.subplots(rows, cols).ravel()
    for ax, ch in zip(axes, chans):
        ax.plot(fit.channels[ch].t, fit.channels[ch].measured, ".", ms=3, label="measured")
        ax.plot(fit.channels[ch].t, fit.channels[ch].fitted, "-", label="fitted")
        ax.set_title(ch)
        ax.set_xlabel("t [s]")
    axes[0].legend(fontsize=7)
    ax = axes[len(chans)]
    ax.plot(fit.t, fit.P_lv, "-", color="C3")
    ax.set_title("P_lv (inferred, not measured)")
    ax.set_xlabel("t [s]")
    ax = axes[len(chans) + 1]
    ax.plot(fit.V_lv + fit.V_lv[:1], fit.P_lv + fit.P_lv[:1], "-", color="C3")
    ax.set_title("LV pressure-volume loop")
    ax.set_xlabel("V_lv [mL]")
    ax.set_ylabel("P_lv [mmHg]")
    ax = axes[len(chans) + 2]
    m = np.array([[np.nan if v is None else v for v in row] for row in res.correlation.matrix])
    im = ax.imshow(m, vmin=-1, vmax=1, cmap="RdBu_r")
    names = res.correlation.names
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=6)
    ax.set_yticks(range(len(names)), names, fontsize=6)
    ax.set_title("correlation of the estimates")
    fig.colorbar(im, ax=ax, fraction=0.046)
    for ax in axes[n:]:
        ax.axis("off")
    e = res.elastances
    fig.suptitle(f"{res.patient} ({res.config.method}): E_lv_s {e['E_lv_s']:.3g}, E_lv_d {e['E_lv_d']:.3g} mmHg/mL")
    # margins in inches, not tight_layout: its extra draw was 0.6 s of the README's first command
    h = fig.get_figheight()
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.5 / h, top=1 - 0.65 / h, wspace=0.3, hspace=0.5)
    with _signals.atomic(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")


def print_summary(rows: list, skipped: int = 0) -> None:
    """Several patients (:data:`cvfit.cohort.COLUMNS` rows): the LV elastances with their 95 %
    intervals, or the status and error, one line each."""
    from rich.markup import escape

    done = sum(r["status"] == "done" for r in rows)
    extra = f", {skipped} of them from an earlier run" if skipped else ""
    t = Table(title=f"cvfit estimate: {len(rows)} patients, {done} done{extra}")
    for col in ("patient", "E_lv_s", "95 % CI", "E_lv_d", "95 % CI", "cost", "fit p", "s", "status"):
        t.add_column(col, justify="left" if col in ("patient", "status") else "right")
    for r in rows:
        if r["status"] != "done":
            t.add_row(escape(r["patient"]), "-", "-", "-", "-", "-", "-", f"{r['seconds'] or 0:.1f}",
                      escape(r["status"]))
            continue
        p = r["goodness_of_fit_p"]
        t.add_row(escape(r["patient"]), f"{r['E_lv_s']:.4g}", _ci(r, "E_lv_s"), f"{r['E_lv_d']:.4g}", _ci(r, "E_lv_d"),
                  f"{r['cost']:.4g}", "-" if p is None else f"{p:.2g}", f"{r['seconds']:.1f}", "done")
    Console(stderr=True, width=max(110, Console(stderr=True).width)).print(t)


def _pct(x) -> str:
    """A percentage, or "-" where it is undefined (a truth of zero)."""
    return "-" if x is None else f"{x:.2f}"


def _ci(r: dict, n: str) -> str:
    lo, hi = r[f"{n}_ci_low"], r[f"{n}_ci_high"]
    return "-" if lo is None else f"{lo:.3g} – {hi:.3g}"
