"""Human-readable output (rich), always on stderr so that stdout can carry JSON."""

from __future__ import annotations

import threading

from rich.console import Console
from rich.table import Table

from . import registry as reg


def _console() -> Console:
    return Console(stderr=True)


def print_physiology(patient) -> None:
    """Noise-free physiology of a synthetic patient (its ``truth.physiology``)."""
    if patient.truth is None:
        return
    t = Table(title=f"{patient.id}: steady state after {patient.truth.beats_to_steady_state} beats (noise-free)")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in patient.truth.physiology.items():
        t.add_row(k, f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}")
    _console().print(t)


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
    t = Table(title=f"Sensitivity of mean LV pressure / volume: {res['source']} ({res['mode']}, {res['method']})")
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
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    import os

    os.replace(tmp, path)


class estimate_progress:
    """A rich progress line on stderr while a fit runs (only when stderr is a terminal)."""

    def __init__(self, enabled: bool = True):
        import sys

        self.enabled = enabled and sys.stderr.isatty()
        self._p = None

    def __enter__(self):
        if not self.enabled:
            return None
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self._p = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("it {task.completed:.0f}"),
                           TextColumn("cost {task.fields[cost]:.4g}"), TimeElapsedColumn(),
                           console=Console(stderr=True), transient=True)
        self._p.__enter__()
        self._tasks = {}
        self._lock = threading.Lock()
        return self

    def __call__(self, phase: str, it: int, cost: float):
        with self._lock:  # starts and patients fitted on parallel threads report here too
            if phase not in self._tasks:
                self._tasks[phase] = self._p.add_task(phase, total=None, cost=cost)
            self._p.update(self._tasks[phase], completed=it, cost=cost)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)
        return False


def _fixed_rate_methods() -> tuple[str, ...]:
    """The methods whose last stage is Adam at the study's fixed learning rate, which stops in local
    minima (the shut-tricuspid one on D2/D3) that the methods ending in L-BFGS or Levenberg-Marquardt
    descend from: the report names those methods after these (docs/model.md §32c, §32d). The set is
    :data:`cvfit.estimate.RELEASE_METHODS`, imported here, not at the top, so that the commands that
    print no estimate (``cvfit parameters``) do not load JAX."""
    from .estimate import RELEASE_METHODS

    return RELEASE_METHODS


def lower_minimum_lines(pf: dict, method: str) -> list[str]:
    """The report's lines on the profiles' lower minima (JSON ``profile.rounds[].lower_minimum``):
    each point below the estimate's cost and what the method's refit from it gave. A refit not
    adopted ended at or above the estimate's cost, so above the profile point's own: the
    method's last stage left the lower minimum (Adam at the study's fixed learning rate does:
    ``docs/model.md`` §32d), and the reported estimate is not the lowest cost the run saw: a
    bold line says so, and for adam / fd-adam names the methods that descend there. For adam /
    fd-adam, where the refit climbed out, the Levenberg-Marquardt fit from the profile point
    (``release_cost``, :func:`cvfit.estimate.profiles`) is named, and is what was adopted."""
    out = []
    for rnd in pf.get("rounds", []):
        lm = rnd.get("lower_minimum")
        if lm is None:
            continue
        after = "a failed solve" if lm["refit_cost"] is None else f"{lm['refit_cost']:.5g}"
        if lm.get("release_cost", None) is not None or lm.get("adopted_fit") == "release":
            rel = "a failed solve" if lm["release_cost"] is None else f"{lm['release_cost']:.5g}"
            after += f"; Levenberg-Marquardt from the point: {rel}"
        out.append(f"profile of {lm['unknown']}: at {lm['value']:.4g} the cost is {lm['profile_cost']:.5g}, below the "
                   f"estimate's {rnd['cost']:.5g}; refitted from there: {after}, "
                   f"{'adopted' if lm['adopted'] else 'not adopted (higher cost)'}")
        if not lm["adopted"]:
            hint = ("; a method ending in L-BFGS or Levenberg-Marquardt (--method adam-lbfgs, lm) descends into "
                    "such minima" if method in _fixed_rate_methods() else "")
            out.append(f"[bold]! profile:[/] {method}'s refit did not stay in the lower minimum at "
                       f"{lm['unknown']} = {lm['value']:.4g} (cost {lm['profile_cost']:.5g}): the estimate is not the "
                       f"lowest cost found{hint} (docs/model.md §32d)")
    return out


def goodness_lines(gof: dict | None, method: str) -> list[str]:
    """The report's warning where the fit fails the goodness-of-fit test (JSON
    ``goodness_of_fit``, ``docs/model.md`` §32c): the possible causes, and for adam / fd-adam,
    whose fixed learning rate stops in the shut-tricuspid minimum on D2/D3 files where the
    methods ending in L-BFGS or Levenberg-Marquardt reach the noise floor (``paper_tables.md``,
    "Why a cell misses"), those methods."""
    if gof is None or gof["passed"]:
        return []
    hint = ("; adam and fd-adam, at the study's fixed learning rate, stop in such minima where --method "
            "adam-lbfgs or lm descends further" if method in _fixed_rate_methods() else "")
    return ["[bold]! goodness of fit:[/] the cost is above what the stated noise allows: a local minimum, noise_sd "
            "understated, or a model that does not describe these data; the intervals assume none of these "
            f"(check each channel's noise_sd; a wider search: --rescue-starts 64{hint})"]


def check_lines(pf: dict) -> list[str]:
    """The report's line on the ``check`` rule's tests at the reported estimate (JSON
    ``profile.rounds[-1].checked``): how many linearised intervals were kept, and each unknown
    profiled because its cost's rises at the interval's ends left the band."""
    rounds = pf.get("rounds") or []
    checked = rounds[-1].get("checked") if rounds else None
    if not checked:
        return []
    kept = [n for n, ck in checked.items() if ck["agrees"]]
    band = next(iter(checked.values()))["band"]

    def rises(ck):
        return " / ".join("failed" if d is None else f"{d:.2f}" for _, d in ck["points"])

    failed = [f"{n} ({rises(ck)})" for n, ck in checked.items() if ck.get("profiled", not ck["agrees"])]
    jumps = [f"{n} ({rises(ck)})" for n, ck in checked.items() if any(ck.get("jump") or ())]
    return [f"linearised intervals checked at their ends (the others refitted; a quadratic cost rises "
            f"{next(iter(checked.values()))['expected_rise']:.2f}, kept within {band[0]:.2f}-{band[1]:.2f}): "
            f"{len(kept)} of {len(checked)} kept" + (f"; profiled instead: {', '.join(failed)}" if failed else "")
            + (f"; an end kept linearised across a jump of the cost: {', '.join(jumps)}" if jumps else "")]


def print_estimate(res: dict) -> None:
    c = Console(stderr=True, width=max(110, Console(stderr=True).width))
    has_truth = any("truth" in r for r in res["parameters"])
    t = Table(title=f"{res['patient']}: {res['method']} from {res['start']} start")
    for col in ("parameter", "unit", "estimate", "95 % CI", "lower", "upper", "start"):
        t.add_column(col, justify="left" if col in ("parameter", "unit") else "right")
    if has_truth:
        t.add_column("truth", justify="right")
        t.add_column("APE %", justify="right")
    for r in res["parameters"]:
        ci = r.get("ci95")
        ci_txt = "-" if ci is None else (f"{ci[0]:.3g} – {ci[1]:.3g}" + (" p" if r.get("interval") == "profile" else "")
                                         + (" *" if r.get("bound_active") else ""))
        if r.get("identifiable") is False:
            ci_txt += " !"
        row = [r["name"], r["unit"], f"{r['estimate']:.4g}" + (" (bound)" if r["at_bound"] else ""), ci_txt,
               f"{r['lower']:.3g}", f"{r['upper']:.3g}", f"{r['start']:.3g}"]
        if has_truth:
            row += [f"{r['truth']:.4g}", f"{r['ape_percent']:.2f}" if r.get("ape_percent") is not None else "-"]
        t.add_row(*row)
    c.print(t)
    flagged = [r for r in res["parameters"] if r.get("flags")]
    if flagged:
        c.print(f"[bold]Identifiability[/] (95 % intervals: {res.get('noise_model', '')}; p = profile likelihood; "
                "* = interval reaches a bound; ! = flagged):")
        for r in flagged:
            c.print(f"  ! {r['name']}: " + "; ".join(r["flags"]), highlight=False)
    e = res["elastances"]
    head = f"[bold]E_lv_s = {e['E_lv_s']:.4g} mmHg/mL, E_lv_d = {e['E_lv_d']:.4g} mmHg/mL[/]"
    if has_truth:
        ape = {r["name"]: r["ape_percent"] for r in res["parameters"]}
        head += f"  (APE {ape.get('E_lv_s', float('nan')):.2f} %, {ape.get('E_lv_d', float('nan')):.2f} %; MAPE {res['mape_percent']:.2f} %)"
    c.print(head)
    ms = res.get("multistart")
    if ms and ms["starts"] > 1:
        n_fit = len(ms.get("kept", range(ms["starts"])))
        head = f"{ms['starts']} starts"
        if ms.get("screen_iterations"):
            head += (f" screened ({ms['screen_iterations']} Levenberg-Marquardt iterations each), {n_fit} "
                     f"(#{', #'.join(str(j) for j in ms['kept'])}) fitted to the end")
        c.print(f"{head}: best is #{ms['best']}; {ms['reached_best_minimum']} of {n_fit} reached "
                f"the same minimum ({ms['same_minimum_rule']})", highlight=False)
    vc = res.get("valve_check") or {}
    sc = res.get("scan") or {}

    def repair_line(rep):
        what = "adopted" if rep["adopted"] else "not adopted (higher cost)"
        after = "a failed solve" if rep["cost_after"] is None else f"{rep['cost_after']:.5g}"
        when = " after the coordinate scan" if rep.get("cycle", 0) > 0 else ""
        c.print(f"t = 0 valve repair{when} ({', '.join(rep['valves'])}): refitted with the atrial V(0) from the "
                f"valve law, cost {rep['cost_before']:.5g} -> {after}, {what}", highlight=False)

    def outcome(f):
        after = "a failed solve" if f["cost_after"] is None else f"{f['cost_after']:.5g}"
        return f"{f['cost_before']:.5g} -> {after}, {'adopted' if f['adopted'] else 'not adopted (higher cost)'}"

    # in the order they ran, cycle by cycle: the valve repair, the scan's refits, the releases
    repairs = ([vc["repair"]] if vc.get("repair") else []) + list(vc.get("repairs_after_scan", []))
    for cycle in range(1 + max([x.get("cycle", 0) for x in repairs + sc.get("rounds", []) + sc.get("releases", [])],
                               default=0)):
        for rep in repairs:
            if rep.get("cycle", 0) == cycle:
                repair_line(rep)
        for rnd in sc.get("rounds", []):
            if rnd["refit"] is not None and rnd.get("cycle", 0) == cycle:
                at = "a failed solve" if rnd["cost_at_estimate"] is None else f"{rnd['cost_at_estimate']:.5g}"
                c.print(f"coordinate scan: {rnd['unknown']} {rnd['scaled_from']:.3f} -> {rnd['scaled_to']:.3f} (scaled) "
                        f"lowers the cost {at} -> {rnd['best_cost']:.5g}; refitted from there: {outcome(rnd['refit'])}",
                        highlight=False)
        for rel in sc.get("releases", []):
            if rel["cycle"] == cycle:
                v = rel["scaled_from"]
                c.print(f"release from a bound: {rel['unknown']} left {min(v, 1 - v):.1e} (scaled) from its "
                        f"{'upper' if v > 0.5 else 'lower'} bound, refitted from the middle of its bounds: "
                        f"{outcome(rel)}", highlight=False)
    pf = res.get("profile")
    if pf:
        for line in lower_minimum_lines(pf, res["method"]) + check_lines(pf):
            c.print(line, highlight=False)
        if pf.get("skipped"):
            c.print(f"profiles: none ({pf['skipped']})", highlight=False)
        elif pf.get("profiled"):
            c.print(f"profile-likelihood intervals (cost within {pf['threshold']:.2f} of the minimum, the others refitted): "
                    f"{', '.join(pf['profiled'])}; {pf['fits']} fits, {pf['seconds']:.1f} s", highlight=False)
        if pf.get("note"):
            c.print(f"[bold]! profile:[/] {pf['note']}", highlight=False)
    for ch in vc.get("at_t0", []):
        if ch["misfit_sd"] is not None and abs(ch["misfit_sd"]) > vc["limit_sd"]:
            c.print(f"[bold]! t = 0:[/] model {ch['channel']} {ch['model_flow'] + 0.0:.3g} mL/s against {ch['measured']:.3g} "
                    f"measured ({ch['misfit_sd']:+.1f} noise SDs): the fit may be in a local minimum, its "
                    f"{'right' if ch['valve'] == 'ti' else 'left'}-heart estimates biased (docs/model.md §22d); "
                    "try --starts", highlight=False)
    tm = res["timing_s"]
    at_truth = (f"; at the truth {res['cost_at_truth']:.5g}" if res.get("cost_at_truth") is not None else "")
    unit = {"noise": "chi-square: residuals in noise SDs", "range": "residuals in channel ranges"}.get(res.get("weights"), "")
    c.print(f"cost {res['cost']:.5g} ({unit + '; ' if unit else ''}MSE {res['mse']:.3g}{at_truth}), "
            f"{res['iterations']} iterations, "
            f"{res['function_evaluations']} model solves; stopped: {res['stopped_by']}; "
            f"time {tm['total']:.1f} s (compile {tm['compile']:.1f} s, run {tm['run']:.1f} s)", highlight=False)
    gof = res.get("goodness_of_fit")
    if gof is not None:
        verdict = "passed" if gof["passed"] else "[bold]failed[/]"
        c.print(f"goodness of fit: chi-square {gof['chi_square']:.5g} on {gof['dof']} degrees of freedom, "
                f"p = {gof['p_value']:.2g} ({verdict}: limit {gof['p_limit']:g})", highlight=False)
    rs = res.get("rescue")
    if rs is not None:
        tried = "; ".join(f"#{a['start']} (screen {'failed' if a['screen_cost'] is None else format(a['screen_cost'], '.3g')}) "
                          f"-> {a['cost']:.5g}, p = {a['p_value']:.2g}" for a in rs["attempts"])
        c.print(f"rescue: the --start fit (cost {rs['trigger']['cost']:.5g}, p = {rs['trigger']['p_value']:.2g}) failed the "
                f"test; {rs['starts_screened']} Latin-hypercube starts screened, fitted from {tried}; reported: "
                f"{rs['reported']}", highlight=False)
    for line in goodness_lines(gof, res["method"]):
        c.print(line, highlight=False)
    if tm.get("by_stage"):
        c.print("time by stage (compile + run): " + ", ".join(f"{k} {v:.1f} s" for k, v in tm["by_stage"].items() if v > 0),
                highlight=False)


def plot_estimate(res: dict, path: str) -> None:
    """Measured vs fitted channels, the inferred LV pressure, the LV pressure-volume loop."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fit = res["fit"]
    t = fit["t"]
    chans = list(fit["channels"])
    corr = res.get("correlation")
    n = len(chans) + 2 + (1 if corr else 0)
    cols = 3
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows))
    axes = axes.ravel()
    for ax, c in zip(axes, chans):
        ax.plot(t, fit["channels"][c]["measured"], ".", ms=3, label="measured")
        ax.plot(t, fit["channels"][c]["fitted"], "-", label="fitted")
        ax.set_title(c)
        ax.set_xlabel("t [s]")
    axes[0].legend(fontsize=7)
    ax = axes[len(chans)]
    ax.plot(t, fit["P_lv"], "-", color="C3")
    ax.set_title("P_lv (inferred, not measured)")
    ax.set_xlabel("t [s]")
    ax = axes[len(chans) + 1]
    ax.plot(fit["V_lv"] + fit["V_lv"][:1], fit["P_lv"] + fit["P_lv"][:1], "-", color="C3")
    ax.set_title("LV pressure-volume loop")
    ax.set_xlabel("V_lv [mL]")
    ax.set_ylabel("P_lv [mmHg]")
    if corr:
        import numpy as np

        ax = axes[len(chans) + 2]
        m = np.array([[np.nan if v is None else v for v in row] for row in corr["matrix"]])
        im = ax.imshow(m, vmin=-1, vmax=1, cmap="RdBu_r")
        ax.set_xticks(range(len(corr["names"])), corr["names"], rotation=90, fontsize=6)
        ax.set_yticks(range(len(corr["names"])), corr["names"], fontsize=6)
        ax.set_title("correlation of the estimates")
        fig.colorbar(im, ax=ax, fraction=0.046)
    for ax in axes[n:]:
        ax.axis("off")
    e = res["elastances"]
    fig.suptitle(f"{res['patient']} ({res['method']}): E_lv_s {e['E_lv_s']:.3g}, E_lv_d {e['E_lv_d']:.3g} mmHg/mL")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def print_summary(rows: list) -> None:
    """Several patients: the LV elastances with their 95 % intervals, one line each."""
    t = Table(title=f"cvfit estimate: {len(rows)} patients")
    for col in ("patient", "E_lv_s", "95 % CI", "E_lv_d", "95 % CI", "cost", "fit p", "MAPE %", "s"):
        t.add_column(col, justify="left" if col == "patient" else "right")

    def ci(row, n):
        c = row.get(f"{n}_ci95")
        return "-" if c is None else f"{c[0]:.3g} – {c[1]:.3g}"

    for row in rows:
        mape = row.get("mape_percent")
        p = row.get("goodness_of_fit_p")
        p_txt = "-" if p is None else f"{p:.2g}" + (" (rescued)" if row.get("rescued") else "")
        t.add_row(row["patient"], f"{row['E_lv_s']:.4g}", ci(row, "E_lv_s"), f"{row['E_lv_d']:.4g}", ci(row, "E_lv_d"),
                  f"{row['cost']:.4g}", p_txt, "-" if mape is None else f"{mape:.2f}", f"{row['wall_s']:.1f}")
    Console(stderr=True, width=max(110, Console(stderr=True).width)).print(t)
