"""The study's protocol end to end: tables 4 and 5, elastance errors, run times, MSE histories.

    python benchmarks/paper_tables.py --quick          # seed 0, 12 fits: ~12 min on 2 cores
    python benchmarks/paper_tables.py                  # the full protocol (hours on 2 cores)
    python benchmarks/paper_tables.py --seeds 3 --methods adam-lbfgs,lm --workers 2
    python benchmarks/paper_tables.py --seed-list 2,5,9 --methods adam-lbfgs/16k2 --datasets D1

Protocol (paper sec. 2.5 and 3.2): cases healthy / aortic_stenosis / mitral_regurgitation ×
datasets D1, D2, D3 × methods, over noise seeds 0..N-1 (``--seeds N``; ``--seed-list`` names them
instead; the study used one draw), every fit from
the same initial vector (``--start``, default ``mid``: eq. 29 cannot be mapped onto eq. 28, see
docs/model.md choice 19), estimating eq. 28's 16 unknowns (``paper``); ``--subsets paper,default``
adds cvfit's own sensitivity subset beside it. A method written ``lm/4`` runs 4 starts (``--start``
then a Latin hypercube seeded 0, the same for every cell) and keeps the best.

Every fit goes through :func:`cvfit.estimate.run_estimate`, the code ``cvfit estimate`` runs.
Besides the APEs, each fit records the evidence needed to say *why* a cell misses the study:
- ``cost_truth``: the cost at the true parameters and initial pressures (the rest of the initial
  state from the data, as in the fit; with `--initial-volumes estimated` the true initial volumes
  too). A fit whose cost is at or below it found a point the data
  prefer to the truth: its error is the data's (noise, identifiability), not the optimiser's;
  a cost above it is a local minimum or an unfinished fit.
- ``sd_rel``: the fit's own standard error of each unknown (cvfit's intervals / 1.96) relative to
  the truth; 0.674 x that is the median APE an unbiased estimator would have with these data.
- ``--noise-free`` adds one fit per (case, dataset, method) on noise-free data: with no noise the
  truth is the global minimum (cost 0), so a large APE there is a local minimum or a flat valley.
  The file states the noisy files' noise SDs (:func:`stated_noise`), so the fit runs their rules.

Results per fit are appended to ``benchmarks/results/paper_tables.cells.jsonl`` (so an interrupted
or extended run resumes; ``--fresh`` starts over); the tables go to ``paper_tables.md`` and
``paper_tables.json``, the MSE histories (seed 0) to ``paper_tables_history_<case>.png``; fits with
``--initial-volumes measured`` (the study's fixed initial volumes; fits stored before that option
existed count as such) to ``paper_tables_volumes-measured*``, and fits with ``--initial-p-pat
estimated`` (eq. 28's 16 unknowns, P_PAT(0) free; fits stored before that option existed count as
such) to ``paper_tables*_p-pat-estimated.*``. adam-lbfgs fits are also keyed by the L-BFGS step
limit they ran under (``cvfit.fit.LBFGS_MAX``; fits stored without it ran under 500): the tables
cover the current limit's, and a section compares them seed for seed with the older limit's,
which stay in the store. Every fit is keyed by its P_SAT(0) rule too (``--initial-p-sat``; fits
stored before it held P_SAT(0), ``measured``), and a section compares the two seed for seed; and by
its residual weights (``--weights``: ``noise``, the default, or ``range``, the study's eq. 20; fits
stored before the option existed count as ``range``), with a seed-for-seed section too; ``--weights
range`` writes ``paper_tables_weights-range.*``. Under noise weights fits are keyed by their profile
rule too (``--profile``: ``wide``, the default, as ``cvfit estimate``'s; fits stored before the option
existed count as ``none``, which ``--profile none`` tabulates in ``paper_tables_profile-none.*``),
with a seed-for-seed section; the coverage counts use a row's profile interval where it has one.
The only typed numbers are the study's.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results"

CASES = ("healthy", "aortic_stenosis", "mitral_regurgitation")
DATASETS = ("D1", "D2", "D3")
METHODS = ("adam", "adam-lbfgs", "fd-adam", "lm")
#: The study's table-4 rows: eq. 28 without P_PAT (docs/model.md choice 19).
TABLE4_ROWS = ("E_lv_s", "E_lv_d", "E_rv_s", "E_rv_d", "E_la_max", "E_la_min", "V_lv0", "C_AS", "R_AS",
               "C_SAT", "R_SAT", "R_PAT", "P_PVN", "P_SVN", "P_PS")
STUDY_METHOD = {"adam": "ADAM", "adam-lbfgs": "LBFGS", "fd-adam": "FDM"}

# ---- the study's numbers (paper tables 4 and 5, sec. 3.2): the only typed numbers here ----------
_T4_COLS = [(d, m) for d in DATASETS for m in ("ADAM", "LBFGS", "FDM")]
_T4 = {
    "E_lv_s": [3.01, 0.83, 2.84, 9.79, 0.06, 7.46, 6.37, 0.23, 2.34],
    "E_lv_d": [7.11, 4.67, 12.60, 8.25, 3.05, 1.37, 4.22, 5.17, 4.26],
    "E_rv_s": [6.68, 5.71, 15.24, 1.06, 1.79, 3.42, 0.89, 2.54, 31.66],
    "E_rv_d": [0.48, 0.52, 0.39, 0.32, 8.37, 12.04, 0.29, 0.77, 2.02],
    "E_la_max": [8.01, 5.10, 9.39, 8.58, 5.05, 19.29, 5.86, 6.03, 5.51],
    "E_la_min": [6.65, 7.29, 8.13, 6.30, 3.41, 15.11, 4.70, 7.56, 7.68],
    "V_lv0": [18.78, 33.74, 61.13, 5.89, 39.26, 23.83, 35.22, 38.41, 63.23],
    "C_AS": [54.17, 27.45, 81.37, 178.93, 2.90, 71.83, 1.66, 4.55, 87.34],
    "R_AS": [77.08, 42.60, 188.27, 113.63, 3.89, 57.03, 96.30, 6.73, 44.96],
    "C_SAT": [8.59, 7.91, 15.60, 21.02, 7.16, 16.69, 8.93, 7.54, 7.95],
    "R_SAT": [7.74, 8.49, 13.17, 15.03, 10.95, 15.43, 8.34, 9.51, 3.90],
    "R_PAT": [24.09, 1.70, 29.46, 6.79, 4.17, 14.28, 12.53, 3.32, 33.36],
    "P_PVN": [2.81, 2.78, 2.99, 2.41, 5.80, 5.80, 2.95, 2.86, 5.73],
    "P_SVN": [3.62, 9.28, 5.50, 4.50, 2.86, 0.64, 2.03, 2.81, 5.84],
    "P_PS": [9.12, 7.83, 21.93, 0.50, 4.97, 7.10, 1.69, 2.03, 30.84],
    "MAPE": [15.86, 11.06, 31.20, 25.53, 6.91, 18.09, 12.80, 6.67, 22.44],
}
#: STUDY_T4[param][(dataset, study method)] = APE %
STUDY_T4 = {p: dict(zip(_T4_COLS, v)) for p, v in _T4.items()}
#: Table 5 (cases 2 and 3, D2 and D3) plus table 4's MAPE row for case 1: STUDY_MAPE[(case, ds, method)].
STUDY_MAPE = {("healthy", d, m): STUDY_T4["MAPE"][(d, m)] for d, m in _T4_COLS}
for _case, _vals in (("aortic_stenosis", {"D2": (17.50, 7.68, 17.09), "D3": (18.95, 14.14, 21.03)}),
                     ("mitral_regurgitation", {"D2": (8.01, 6.79, 88.14), "D3": (7.05, 6.16, 76.17)})):
    for _d, (_a, _l, _f) in _vals.items():
        STUDY_MAPE.update({(_case, _d, "ADAM"): _a, (_case, _d, "LBFGS"): _l, (_case, _d, "FDM"): _f})
#: Sec. 3.2, 2020 MacBook Pro M1: (iterations, wall s).
STUDY_TIME = {"FDM": (1000, 230.0), "ADAM": (1000, 71.0), "LBFGS": (200, 40.0)}
#: The issue's bar for the LV elastances: median APE (%) per dataset.
ELASTANCE_BAR = {"D2": 2.0, "D3": 5.0}


# ---- one fit (runs in a worker process) ----------------------------------------------------------

def _worker_init(workers: int) -> None:
    # the workers share the cores instead of fighting over them: no Eigen thread pool, and each
    # worker's share of the cores as its host devices (cvfit._jaxconfig; fd-adam's differences
    # run on all of them). Until the thirty-third round the flags also held a token that is not
    # an XLA flag ("intra_op_parallelism_threads=1", last, so it changed nothing; XLA stops
    # reading XLA_FLAGS there)
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
    os.environ.setdefault("CVFIT_CPU_DEVICES", str(max(1, (os.cpu_count() or 1) // workers)))


def parse_method(spec: str) -> tuple[str, int, int]:
    """``m`` (one start), ``m/N`` (N starts, every one fitted to the end) or ``m/NkK`` (N starts
    screened, the K best fitted to the end: ``cvfit estimate --starts N --keep K``) ->
    (method, starts, kept)."""
    m, _, n = spec.partition("/")
    n, _, k = n.partition("k")
    starts = int(n) if n else 1
    return m, starts, int(k) if k else starts


def _lowest_other(r: dict, rs) -> float | None:
    """The lowest cost of the adam-lbfgs / lm fits among ``rs`` of stored fit ``r``'s file (case,
    dataset, seed) under the same weights; None if there is none."""
    cs = [y["cost"] for y in rs if y["method"].split("/")[0] in ("adam-lbfgs", "lm")
          and (y["case"], y["dataset"], y["seed"]) == (r["case"], r["dataset"], r["seed"])
          and weights_rule(y) == weights_rule(r)]
    return min(cs) if cs else None


def profile_summary(pf: dict | None) -> dict | None:
    """What a stored fit keeps of ``cvfit estimate``'s JSON ``profile`` record (None: nothing profiled)."""
    return None if not pf or not pf.get("rounds") else {
        "profiled": pf["profiled"], "fits": pf["fits"], "seconds": pf["seconds"], "final": pf["final"],
        **{k: pf[k] for k in ("gates", "inward_fits", "repair_fits") if k in pf},
        "lower_minima": [x["lower_minimum"] for x in pf["rounds"] if x["lower_minimum"]],
        "cost_before": pf["rounds"][0]["cost"],
        # the `check` rule's tests at the reported estimate: name -> rises at the two ends, kept
        **({"checked": {n: {"rises": [d for _, d in ck["points"]], "agrees": ck["agrees"], "jump": ck["jump"],
                            "profiled": ck["profiled"]}
                        for n, ck in pf["rounds"][-1]["checked"].items()}} if "checked" in pf["rounds"][-1] else {})}


def problem_of(r: dict, pats: dict | None = None):
    """(patient, unknowns' parameters, Problem, InitialState) of stored fit ``r``: its file
    synthesised again and its problem built under its rules; ``pats`` caches the files."""
    from cvfit import estimate as E
    from cvfit import registry as reg
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET) if r["subset"] == "paper" else list(E.default_parameters())
    seed = r["seed"]
    f = (r["case"], r["dataset"], seed)
    pats = {} if pats is None else pats
    if f not in pats:
        pats[f] = synthesize(load_case(r["case"]), r["dataset"], seed, noise=seed is not None)
    pr, ic = E.build_problem(pats[f], params, flows=r["flows"], volumes=r.get("volumes", "measured"),
                             p_pat=r.get("p_pat", "estimated"), p_sat=psat_rule(r), weights=weights_rule(r))
    return pats[f], params, pr, ic


def at_stored(r: dict, pats: dict | None = None):
    """Stored fit ``r`` rebuilt at its estimate: :func:`problem_of`'s (patient, parameters,
    Problem, InitialState), then the unknowns' names, the estimate ``theta`` and its scaled point
    ``z = (theta - lower) / (upper - lower)``."""
    from cvfit import estimate as E

    pat, params, pr, ic = problem_of(r, pats)
    names = list(E.unknown_names(params, pr))
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta = np.array([r["estimate"][n] for n in names])
    return pat, params, pr, ic, names, theta, (theta - lo) / (hi - lo)


def stated_noise(clean, noisy):
    """Noise-free patient ``clean`` stating the noise SDs of ``noisy`` (the same case and dataset).

    The SDs depend on the noise-free beat only (3 % / 1 % of each channel's mean, 3 % of each
    scalar), so any seed's file has them. With them the noise-free fit runs the estimator of the
    noisy files -- noise weights, the chi-square test, the profiles -- and its cost at the truth
    is near 0 (the solver's and the initial-state rules' error; measured 8e-5 on D1, 0.01-0.06 on
    D2/D3, where the noisy files' costs at the truth are 417-938): a large APE there is the optimiser's (a
    local minimum or a flat valley it stopped in), not the data's."""
    channels = {n: ch.model_copy(update={"noise_sd": noisy.channels[n].noise_sd}) for n, ch in clean.channels.items()}
    return clean.model_copy(update={"channels": channels, "scalar_noise_sd": dict(noisy.scalar_noise_sd)})


def run_cell(task: dict) -> dict:
    from cvfit import estimate as E
    from cvfit import registry as reg
    from cvfit.provenance import provenance
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    prov = provenance()
    method, starts, keep = parse_method(task["method"])
    params = list(reg.PAPER_SUBSET) if task["subset"] == "paper" else list(E.default_parameters())
    seed = task["seed"]
    pat = synthesize(load_case(task["case"]), task["dataset"], None if seed is None else seed, noise=seed is not None)
    if seed is None:
        pat = stated_noise(pat, synthesize(load_case(task["case"]), task["dataset"], 0))
    t = time.perf_counter()
    vol = task.get("volumes", "measured")
    pp = task.get("p_pat", "estimated")
    r = E.run_estimate(pat, params, method, start=task["start"], seed=0, starts=starts, flows=task["flows"],
                       volumes=vol, p_pat=pp, keep=keep, valve_check=task.get("valve_check", "report"),
                       scan=task.get("scan", 0), p_sat=psat_rule(task), weights=weights_rule(task),
                       profile="none" if profile_rule(task) == "none" else task["profile"])
    wall = time.perf_counter() - t
    names = r["estimated"]
    n_res = r["n_residuals"]
    cost_truth = r["cost_at_truth"]
    rows = {row["name"]: row for row in r["parameters"]}
    ape = {n: rows[n]["ape_percent"] for n in names}
    sd_rel = {n: (None if rows[n]["sd"] is None else 100.0 * rows[n]["sd"] / abs(rows[n]["truth"])) for n in names}
    t4 = [ape[n] for n in TABLE4_ROWS if n in ape]
    vc = r["valve_check"]
    sc = r["scan"]
    refits = [] if sc is None else [x["refit"] for x in sc["rounds"] if x["refit"] is not None]
    adopted = [f for f in refits if f["adopted"]]
    # the first refit the scan phase ran: the cost before it (rounds before releases in a cycle, each
    # list in the order it ran; until the twenty-seventh round the cost broke ties, which picked a
    # later refit's: `cost_before_of` marks the summaries stored since, `_scan_cost_before`)
    first = [] if sc is None else sorted(
        [(x.get("cycle", 0), 0, j, x["refit"]["cost_before"]) for j, x in enumerate(sc["rounds"])
         if x["refit"] is not None]
        + [(x["cycle"], 1, j, x["cost_before"]) for j, x in enumerate(sc.get("releases", []))])
    scan_sum = None if sc is None else {
        "refits": len(refits), "adopted": len(adopted),
        "releases": [{k: x[k] for k in ("unknown", "scaled_from", "cost_before", "cost_after", "adopted")}
                     for x in sc.get("releases", [])], "cost_before": first[0][3] if first else r["cost"],
        "cost_before_of": "first refit",
        "ape_before": None if not (adopted or any(x["adopted"] for x in sc.get("releases", []))) else {n: 100 * abs(rows[n]["lower"] + z * (rows[n]["upper"] - rows[n]["lower"])
                                                             - rows[n]["truth"]) / abs(rows[n]["truth"])
                                               for n, z in zip(names, sc["scaled_before"])}}
    rep_ = vc["repair"]
    prof_sum = profile_summary(r["profile"])
    return {**task, "estimate": {n: rows[n]["estimate"] for n in names},
            "valve_t0": {"misfit_sd": {c["valve"]: c["misfit_sd"] for c in vc["at_t0"]},
                         "misfit_sd_before_repair": None if rep_ is None else {c["valve"]: c["misfit_sd"] for c in rep_["checks_before"]},
                         "repaired": None if rep_ is None else rep_["valves"],
                         "repair_adopted": None if rep_ is None else rep_["adopted"],
                         "cost_before_repair": None if rep_ is None else rep_["cost_before"],
                         "repairs_after_scan": [{"valves": x["valves"], "adopted": x["adopted"]}
                                                for x in vc.get("repairs_after_scan", [])]}, "wall_s": wall, "iterations": r["iterations"], "evaluations": r["function_evaluations"],
            "compile_s": r["timing_s"]["compile"], "run_s": r["timing_s"]["run"],
            "time_by_stage_s": r["timing_s"]["by_stage"], "cost": r["cost"],
            "mse": r["mse"], "cost_truth": cost_truth, "n_residuals": n_res,
            "ape": ape, "sd_rel": sd_rel, "mape_table4": float(np.mean(t4)), "mape_all": r["mape_percent"],
            "reached_best": r["multistart"]["reached_best_minimum"],
            "stopped_by": [ph["stopped_by"] for ph in r["phases"]],
            "history_mse": [c / n_res for c in r["cost_history"]] if seed in (0, None) else None,
            "scan_summary": scan_sum,
            "profile_summary": prof_sum,
            "truth": {n: rows[n]["truth"] for n in names},
            "ci95": {n: rows[n]["ci95"] for n in names},
            "interval": {n: rows[n]["interval"] for n in names},
            "goodness_of_fit": r["goodness_of_fit"],
            "rescue": None if r["rescue"] is None else {k: r["rescue"][k] for k in ("trigger", "attempts", "adopted")},
            "commit": task["commit"],
            # what the last bits depend on (docs/model.md 9b: the CPU, and on an AVX-512 one the
            # device count, CVFIT_CPU_DEVICES in `environment`); fits stored before the forty-fifth round lack it
            "machine": {k: prov[k] for k in ("cpu", "cpu_flags", "cpu_count", "python", "packages", "environment")}}


def machines_line(recs: list[dict]) -> str:
    """Which CPUs the stored fits say they ran on (docs/model.md 9b: the last bits depend on it)."""
    seen = Counter((m["cpu"], m["cpu_count"], ",".join(m["cpu_flags"] or []),
                    " ".join(f"{k}={v}" for k, v in sorted((m.get("environment") or {}).items()) if k != "CVFIT_CPU_DEVICES"))
                   for r in recs if (m := r.get("machine")))
    parts = [f"{cpu} ({n} cores; {flags or 'no flags read'}{'; ' + env if env else ''}): {k} fit{'s' if k > 1 else ''}"
             for (cpu, n, flags, env), k in seen.most_common()]
    bare = sum(1 for r in recs if not r.get("machine"))
    if bare:
        parts.append(f"{bare} fit{'s' if bare > 1 else ''} stored before the forty-fifth round record{'' if bare > 1 else 's'} no machine")
    return "machines the fits recorded: " + "; ".join(parts)


def reprofile_cell(task: dict) -> dict:
    """``task`` (the current rules) from its stored fit ``task["stored"]``, the same but for an
    older profile rule (``--reprofile``): the stored estimate rebuilt (its scaled point from the
    stored parameters), its linearised intervals computed again (:func:`cvfit.estimate.at_estimate`)
    and its profile stage run again under ``task``'s rule (:func:`cvfit.estimate.profiles`, as
    ``cvfit estimate`` runs it after the fit). That is what :func:`run_cell` gives where the fit
    before the profiles reproduces the stored one (the stages before the profiles are
    deterministic: ``--quick --fresh`` from a clean clone reproduced all 12 stored costs to the
    last digit, CHANGELOG sixteenth round), so the stored fit must have had no profile lower
    minimum and no rescue; where the new profiles find a lower minimum the whole fit is rerun
    (:func:`run_cell`). ``wall_s`` becomes the stored one less its profiles' seconds plus the new
    ones'; ``reprofile`` says when, how and at what cost."""
    import jax.numpy as jnp

    from cvfit import estimate as E

    r = task["stored"]
    task = {k: v for k, v in task.items() if k != "stored"}
    t_all = time.perf_counter()
    method = parse_method(r["method"])[0]
    pat, params, pr, ic, names, theta, z = at_stored(r)
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    # a plain solve at the fit's tolerance: it differs from the stored (sensitivity-solve) cost
    # by up to ~1e-2 relative (cvfit.estimate.PLAIN_TOL_FACTOR); a check of the rebuilt point only
    rebuilt = float(E.cost(jnp.asarray(z), pr))
    ys, unc = E.at_estimate(pat, pr, names, theta, z, ic)
    rule = E.check_profile_rule(task["profile"], names, pr.weights)
    prof = E.profiles(pat, pr, names, z, r["cost"], ys, unc, ic, rule, method)
    if prof["moved"]:
        out = run_cell(task)
        out["reprofile"] = {"full_rerun": "the new profiles found a lower minimum", "commit": task["commit"]}
        return out
    ci95, interval = {}, {}
    for i, n in enumerate(names):
        row = {"estimate": float(theta[i]), "ci95": [float(unc.ci_low[i]), float(unc.ci_high[i])], "flags": []}
        if n in prof["final"]:
            E._profiled_row(row, prof["final"][n], lo[i], hi[i], unc.sd_inputs[i])
        if n in prof["checks"]:
            E._checked_row(row, prof["checks"][n])
        ci95[n], interval[n] = row["ci95"], row.get("interval", "linearised")
    pf = prof["record"]
    old_s = (r.get("profile_summary") or {}).get("seconds", 0.0)
    new_s = pf["seconds"] if pf else 0.0
    prof_sum = profile_summary(pf)
    stages = dict(r.get("time_by_stage_s") or {}, profiles=new_s)
    return {**r, **{k: task.get(k) for k in ("profile", "profile_inward", "profile_gate", "profile_release")},
            "ci95": ci95, "interval": interval,
            "profile_summary": prof_sum, "wall_s": r["wall_s"] - old_s + new_s, "time_by_stage_s": stages,
            "reprofile": {"commit": task["commit"], "command": task["command"], "workers": task["workers"],
                          "fit_commit": r["commit"], "rule_before": profile_rule(r),
                          "profile_s_before": old_s, "profile_s": new_s, "wall_s": time.perf_counter() - t_all,
                          "cost_rebuilt": rebuilt}}


def reprofilable(r: dict) -> bool:
    """Whether stored fit ``r`` can be brought under a new profile rule by :func:`reprofile_cell`:
    profiled under an older rule (not ``none``), no lower minimum adopted from its profiles, no
    rescue attempt."""
    ps = r.get("profile_summary") or {}
    return (profile_rule(r) != "none" and not any(x["adopted"] for x in ps.get("lower_minima", []))
            and not (r.get("rescue") or {}).get("attempts"))


def refresh_truth_costs(done: dict, commit: str) -> None:
    """Recompute ``cost_truth`` of every stored fit in place (``cost_truth_commit`` says when):
    the same file, unknowns and rules as the fit, no fit."""
    from cvfit import estimate as E

    pats = {}
    for i, r in enumerate(done.values()):
        pat, params, pr, _ = problem_of(r, pats)
        old, r["cost_truth"], r["cost_truth_commit"] = r["cost_truth"], E.truth_cost(pat, pr, params), commit
        print(f"[{i + 1}/{len(done)}] {key(r)}: cost at truth {old:.6g} -> {r['cost_truth']:.6g}", flush=True)


def covered(r: dict, a) -> bool:
    """Whether stored fit ``r`` was run under the rules the tables of this invocation cover."""
    return (same_rules(r, a) and lbfgs_rule(r) == current_lbfgs_rule(r["method"])
            and fd_rule(r) == current_fd_rule(r["method"])
            and valve_rule(r) in (None, a.valve_check) and scan_rule(r) == a.scan and psat_rule(r) == a.initial_p_sat
            and weights_rule(r) == a.weights and rescue_unchanged(r) and profile_rule(r) == current_profile_rule(a))


def rescue_unchanged(r: dict) -> bool:
    """Whether ``cvfit estimate``'s goodness-of-fit rescue (``--rescue-starts``, on by default)
    leaves stored fit ``r`` as it is: it ran with the rescue, or the rescue would not have run --
    no test without noise weights, and none for a fit that passes it."""
    from cvfit.uncertainty import goodness_of_fit

    if "rescue" in r or weights_rule(r) != "noise":
        return True
    return goodness_of_fit(r["cost"], r["n_residuals"], len(r["ape"]))["passed"]


#: Marks a cell whose fits were all stored under an older rule -- before ``--valve-check``
#: existed (no repair; D2/D3), before the coordinate scan, before adam-lbfgs's
#: Levenberg-Marquardt polish or before ``--initial-p-sat`` -- shown in the tables while the cell
#: has none under the current rules.
NO_REPAIR = "†"


def cell(r: dict) -> tuple:
    """The table cell of fit ``r``: (case, dataset, method, subset, noisy or not)."""
    return r["case"], r["dataset"], r["method"], r["subset"], r["seed"] is None


def mark(rs) -> str:
    """:data:`NO_REPAIR` if any of fits ``rs`` ran under an older rule than the current ones."""
    return NO_REPAIR if any(r.get("no_repair") for r in rs) else ""


def named_seeds(rs) -> str:
    """`` [seeds 2, 5, 9]`` when fits ``rs`` are not noise seeds 0..n-1 (``--seed-list`` ran chosen
    files: their mean is not comparable with a 0..n-1 cell's, only seed for seed); else ``""``."""
    seeds = sorted(r["seed"] for r in rs if r["seed"] is not None)
    return "" if seeds == list(range(len(seeds))) else f" [seeds {', '.join(map(str, seeds))}]"


def valve_rule(t: dict) -> str | None:
    """The t = 0 valve rule fit ``t`` ran under (``cvfit estimate --valve-check``; fits stored
    before it existed had none, which is ``report``'s outcome); None on D1, which has no flow
    channel to check (both rules give the same fit)."""
    return None if t["dataset"] == "D1" else t.get("valve_check", "report")


def psat_rule(t: dict) -> str:
    """The P_SAT(0) rule fit ``t`` ran under (``cvfit estimate --initial-p-sat``); fits stored
    before it existed held it at the first sample (``measured``)."""
    return t.get("p_sat", "measured")


def weights_rule(t: dict) -> str:
    """The residual weights fit ``t`` ran under (``cvfit estimate --weights``, resolved); fits
    stored before the option existed divided each channel by its range (``range``); ``noise, one
    pass`` = fits of 4047247, noise-weighted from the start (before the range-weighted first pass
    of :func:`cvfit.estimate.fit_problem`)."""
    return t.get("weights", "range")


def scan_rule(t: dict) -> int:
    """Points per unknown of the coordinate scan fit ``t`` ran with (``cvfit estimate --scan``);
    fits stored before it existed had none (0)."""
    return t.get("scan", 0)


#: How cvfit.profile gates a profile point's inward start (stored as ``profile_gate``): since the
#: changelog's eighteenth round, only where the point's fit ends with an unknown near a bound
#: whose cost gradient points off it (``cvfit.profile.off_bound``).
PROFILE_GATE = "gradient"


#: What follows the method's refit from a profile's lower minimum where it climbed out (stored as
#: ``profile_release``): since the changelog's forty-first round, for adam and fd-adam
#: (:data:`cvfit.estimate.RELEASE_METHODS`), Levenberg-Marquardt from the profile point where the
#: refit ends above the point's cost, the lower of the two kept. ``lm`` (0b4d812, stored by its
#: reruns): only where the refit ended at or above the estimate's cost.
PROFILE_RELEASE = "lm, refit above the point"


def release_unseen(t: dict) -> bool:
    """Whether stored fit ``t`` may differ under :data:`PROFILE_RELEASE`: an adam or fd-adam fit
    stored under an older release rule (none: ``profile_release`` absent; or ``lm``) with a
    goodness-of-fit rescue (the fits the rescue compared, the first from ``--start`` among them,
    are not stored: any of them may have had a lower minimum, and the rescue may then not have
    run), or with a lower minimum the older rule treated otherwise: none, one its refit did not
    keep; ``lm``, one its refit kept though it ended above the profile point's cost."""
    from cvfit.estimate import RELEASE_METHODS

    rel = t.get("profile_release")
    if rel == PROFILE_RELEASE or parse_method(t["method"])[0] not in RELEASE_METHODS:
        return False
    lows = (t.get("profile_summary") or {}).get("lower_minima", [])
    if (t.get("rescue") or {}).get("attempts"):
        return True
    if rel is None:
        return any(not x["adopted"] for x in lows)
    return any(x.get("adopted_fit") == "refit" and not (x["refit_cost"] or np.inf) <= x["profile_cost"] for x in lows)


def profile_rule(t: dict) -> str:
    """The profile rule fit ``t`` ran (or runs) under (``cvfit estimate --profile``); fits stored
    before it existed had none; under range weights every rule profiles nothing (``none``). Since
    the changelog's seventeenth round a profile point whose start has an unknown near a bound is
    also fitted from a start with it moved inward (``cvfit.profile.PROFILE_INWARD``, stored as
    ``profile_inward``): ``wide, inward 0.02``; fits stored before it have the plain rule. Since
    the eighteenth, that second fit is gated (:data:`PROFILE_GATE`): ``wide, inward 0.02 gradient``.
    Since the forty-first, adam / fd-adam fits are released from a lower minimum their refit
    climbed out of (:data:`PROFILE_RELEASE`); a stored fit it may change (:func:`release_unseen`)
    has ``..., release none`` (or ``..., release lm``, the rule of 0b4d812)."""
    if weights_rule(t) != "noise" or t.get("profile", "none") == "none":
        return "none"
    z, g = t.get("profile_inward"), t.get("profile_gate")
    rule = t["profile"] if z is None else f"{t['profile']}, inward {z:g}" + ("" if g is None else f" {g}")
    return rule + (f", release {t.get('profile_release') or 'none'}" if release_unseen(t) else "")


def current_profile_rule(a) -> str:
    """The profile rule of this invocation's fits (:func:`profile_rule`)."""
    from cvfit.profile import PROFILE_INWARD

    return profile_rule({"weights": a.weights, "profile": a.profile, "profile_inward": PROFILE_INWARD,
                         "profile_gate": PROFILE_GATE, "profile_release": PROFILE_RELEASE})


def same_rules(r: dict, a) -> bool:
    """Whether ``r`` ran from this invocation's start and initial-state rules (any L-BFGS limit)."""
    return (r["start"] == a.start and r["flows"] == a.initial_flows and r.get("volumes", "measured") == a.initial_volumes
            and r.get("p_pat", "estimated") == a.initial_p_pat)


#: L-BFGS's step limit before cvfit.fit.LBFGS_MAX existed (cvfit.fit.QN_MAX): fits stored without
#: ``lbfgs_max`` ran under it.
OLD_LBFGS_MAX = 500
#: adam-lbfgs's rules in the order they were introduced: the old step limit, the current one
#: (cvfit.fit.LBFGS_MAX), and the Levenberg-Marquardt polish after L-BFGS (docs/model.md 26c;
#: fits stored before it have no ``lbfgs_polish``).
LBFGS_RULES = ("limit 500", "limit 2000", "limit 2000, LM polish")


def lbfgs_rule(t: dict) -> str | None:
    """The L-BFGS rule fit ``t`` ran (or runs) under (:data:`LBFGS_RULES`); None for a method
    without L-BFGS."""
    if parse_method(t["method"])[0] != "adam-lbfgs":
        return None
    rule = f"limit {t.get('lbfgs_max', OLD_LBFGS_MAX)}"
    return rule + (", LM polish" if t.get("lbfgs_polish") == "lm" else "")


def current_lbfgs_rule(method: str) -> str | None:
    from cvfit import fit as F

    return f"limit {F.LBFGS_MAX}, LM polish" if parse_method(method)[0] == "adam-lbfgs" else None


#: fd-adam's differences before the twenty-fourth round (step 1e-2 of solves at the fit's
#: tolerance): fits stored without ``fd_step`` ran under it.
OLD_FD_RULE = {"fd_step": 1e-2, "fd_cost": "cost"}


def fd_rule(t: dict) -> str | None:
    """fd-adam's central differences fit ``t`` ran (or runs) under: step and differenced cost
    (:data:`cvfit.fit.FD_STEP`, :data:`cvfit.fit.FD_COST`); None for the other methods."""
    if parse_method(t["method"])[0] != "fd-adam":
        return None
    return f"step {t.get('fd_step', OLD_FD_RULE['fd_step']):g} of {t.get('fd_cost', OLD_FD_RULE['fd_cost'])}"


def current_fd_rule(method: str) -> str | None:
    from cvfit import fit as F

    return fd_rule({"method": method, "fd_step": F.FD_STEP, "fd_cost": F.FD_COST.__name__})


def next_lbfgs_rule(rule: str | None) -> str | None:
    """The rule that followed ``rule`` (:data:`LBFGS_RULES`), None for the last or none."""
    if rule is None or rule not in LBFGS_RULES[:-1]:
        return None
    return LBFGS_RULES[LBFGS_RULES.index(rule) + 1]


def fallback(recs: list, superseded: list, a) -> list:
    """Fits shown, marked :data:`NO_REPAIR`, for the cells that have none under the current rules:
    of each such cell's stored fits (same start and initial-state rules, not the old L-BFGS
    limit), those of the rules closest to the current ones (the L-BFGS rule and the valve rule
    each current or not), the largest such group where several are equally close."""
    have = {cell(r) for r in recs}
    cands: dict = {}
    for r in superseded:
        if cell(r) in have or lbfgs_rule(r) == LBFGS_RULES[0] or (a.valve_check != "repair" and valve_rule(r) == "repair"):
            continue
        rules = (lbfgs_rule(r), valve_rule(r), scan_rule(r), psat_rule(r), weights_rule(r), profile_rule(r))
        cands.setdefault(cell(r), {}).setdefault(rules, []).append(r)
    out = []
    for c, groups in cands.items():
        def close(rules):
            return ((rules[0] == current_lbfgs_rule(c[2])) + (rules[1] in (None, a.valve_check)) + (rules[2] == a.scan)
                    + (rules[3] == a.initial_p_sat) + (rules[4] == a.weights) + (rules[5] == current_profile_rule(a)),
                    len(groups[rules]))
        out += [dict(r, no_repair=True) for r in groups[max(groups, key=close)]]
    return out


def workers(r: dict) -> int:
    """How many fits ran at once when ``r`` was run (from its command where not stored)."""
    if "workers" in r:
        return r["workers"]
    m = re.search(r"--workers (\d+)", r["command"])
    return int(m.group(1)) if m else 2  # the option's default


def _covers(r: dict, p: str) -> bool:
    """Whether fit ``r``'s 95 % interval of ``p`` holds the truth: its profile interval where it has
    one (``cvfit estimate --profile``), else the linearised one (estimate ± 1.96 SD); no interval
    (an unidentifiable direction) counts as not holding it."""
    if r.get("interval", {}).get(p) == "profile":
        lo, hi = r["ci95"][p]
        return lo <= r["truth"][p] <= hi
    sd = r["sd_rel"][p]
    return sd is not None and r["ape"][p] <= 1.96 * sd


def _lbfgs_stop(r: dict) -> str:
    """Why adam-lbfgs fit ``r``'s L-BFGS phase stopped (the second, after Adam's; its best
    start's, for several starts)."""
    s = r["stopped_by"][1]
    return s if isinstance(s, str) else s[0]


def key(t: dict) -> tuple:
    return (t["case"], t["dataset"], t["method"], t["subset"], t["start"], t["flows"], t.get("volumes", "measured"),
            t.get("p_pat", "estimated"), t["seed"], lbfgs_rule(t), valve_rule(t), scan_rule(t), psat_rule(t),
            weights_rule(t), profile_rule(t))


# ---- tables ---------------------------------------------------------------------------------------

def _fmt(v, nd=2):
    return "-" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


def _ms(vals):
    v = [x for x in vals if x is not None]
    if not v:
        return "-"
    return f"{np.mean(v):.2f}" if len(v) == 1 else f"{np.mean(v):.2f} ± {np.std(v):.2f}"


def _median_sd(rs, p):
    """The median over fits ``rs`` of unknown ``p``'s relative SD (%; fits without one left out)."""
    sds = [r["sd_rel"][p] for r in rs if r["sd_rel"][p] is not None]
    return float(np.median(sds)) if sds else None


def _below_truth(r: dict, cost: float | None = None) -> bool:
    """Whether fit ``r``'s cost (or ``cost``, one it had before a later stage) is at or below the
    cost at the truth (to 1e-6 relative): the optimiser found a point the data prefer."""
    return (r["cost"] if cost is None else cost) <= r["cost_truth"] * (1 + 1e-6)


def _scan_cost_before(x: dict) -> float | None:
    """The cost before the coordinate scan's first refit or release, from scan summary ``x``.

    Until the twenty-seventh round the summary's ``cost_before`` was the lowest starting cost of the
    refits (or, with none in its cycle, the releases) of the first cycle, a later one's where there
    were two. The cost never rises during the scan phase, so the first one's is the highest: the
    releases store theirs, and with at most one refit the answer is the highest of those and
    ``cost_before``; with two or more refits theirs are not stored: None."""
    if "cost_before_of" in x:
        return x["cost_before"]
    if x["refits"] >= 2:
        return None
    return max([x["cost_before"]] + [v["cost_before"] for v in x.get("releases", [])])


def _elv_medians(rs) -> str:
    """``E_lv_s / E_lv_d`` median APE over fits ``rs`` (``-`` for none)."""
    return " / ".join(f"{np.median([r['ape'][p] for r in rs]):.2f}" for p in ("E_lv_s", "E_lv_d")) if rs else "-"


def _calibrated(n: int) -> tuple[float, float]:
    """The range (fractions) a calibrated 95 % interval's coverage reads over ``n`` independent fits."""
    half = 1.96 * np.sqrt(0.95 * 0.05 / n)
    return max(0.0, 0.95 - half), min(1.0, 0.95 + half)


def tables(recs: list[dict], a, commits: list[str], wall_total: float, superseded: list[dict] = ()) -> tuple[str, dict]:
    noisy = [r for r in recs if r["seed"] is not None]
    clean = [r for r in recs if r["seed"] is None]
    cases = [c for c in CASES if any(r["case"] == c for r in recs)]
    dsets = [d for d in DATASETS if any(r["dataset"] == d for r in recs)]
    order = {m: i for i, m in enumerate(METHODS)}
    methods = sorted(dict.fromkeys(r["method"] for r in recs), key=lambda m: (order.get(parse_method(m)[0], 9), m))
    subsets = list(dict.fromkeys(r["subset"] for r in recs))
    seeds = sorted({r["seed"] for r in noisy})

    def sel(rs=noisy, **kw):
        return [r for r in rs if all(r[k] == v for k, v in kw.items())]

    def paper_cells():
        """(case, dataset, method, fits) of every cell with eq.-28 fits, in table order."""
        for c in cases:
            for d in dsets:
                for m in methods:
                    rs = sel(case=c, dataset=d, method=m, subset="paper")
                    if rs:
                        yield c, d, m, rs

    def study(case, ds, m, what="MAPE"):
        sm = STUDY_METHOD.get(m)
        if sm is None:
            return None
        if what == "MAPE":
            return STUDY_MAPE.get((case, ds, sm))
        return STUDY_T4.get(what, {}).get((ds, sm)) if case == "healthy" else None

    cmds = list(dict.fromkeys([r["command"] for r in recs]
                              + [r["reprofile"]["command"] for r in recs if r.get("reprofile", {}).get("command")]))
    L = ["# The study's tables 4 and 5, reproduced", "",
         "Commands (each stored fit names the one that ran it; the tables cover all of them): "
         + "; ".join(f"`{c}`" for c in cmds) + f" · commit{'s' if len(commits) > 1 else ''} {', '.join(commits)} · "
         f"tables rendered on {platform.machine()} {os.cpu_count()} cores; {machines_line(recs)}; fits run "
         f"{'/'.join(map(str, sorted({workers(r) for r in recs})))} at once (`--workers`) · "
         f"{datetime.date.today().isoformat()} · this run's wall time {wall_total / 60:.1f} min "
         f"(fits reused from earlier runs of the same cells are not timed again).", "",
         f"Cells: mean ± SD over the noise seeds stored for the cell (seeds {seeds[0]}..{seeds[-1]}; how many "
         "each cell has is the denominator of `cost ≤ truth` below) of the absolute "
         f"percentage error (eq. 30), every fit from start `{a.start}`, arterial flows at t = 0 "
         f"`{a.initial_flows}`, chamber volumes at t = 0 `{a.initial_volumes}`, P_PAT(0) `{a.initial_p_pat}`, "
         f"P_SAT(0) = P_AS(0) `{a.initial_p_sat}`, residual weights `{a.weights}` (docs/model.md 23a), "
         f"t = 0 valve check `{a.valve_check}`, coordinate scan `{a.scan or 'none'}`, profile intervals "
         f"`{current_profile_rule(a)}` (docs/model.md 32d; fits stored before `--profile` count as `none`), adam-lbfgs with its "
         f"Levenberg–Marquardt polish, fd-adam with its differences of `{current_fd_rule('fd-adam')}` (docs/model.md 22d, 22e, 22f, 26b, 26c; `{NO_REPAIR}` = a cell not yet rerun under "
         "these rules: its fits were stored before the check, the scan, the polish, the P_SAT(0) rule, the profiles or fd-adam's "
         f"current differences (until the twenty-fourth round `{fd_rule(dict(method='fd-adam'))}`) existed and "
         "ran without them; fits stored before `--weights` count as `range`; with the scan, since 27880e4, an "
         "unknown left at a bound is released (docs/model.md 22g) and the check, scan and release run up to three "
         "times (22d); since 1e73632 the truth's and the scan's costs are plain solves at 1/100 of the fit's "
         "tolerance (9a): the fits of older commits ran without these and are not marked; section \"The coordinate "
         "scan\" counts the releases), "
         + ("unknowns: table 4's 15 rows (`paper`: eq. 28 with P_PAT(0) = P_PS(0)). "
            if a.initial_p_pat == "tied" else
            "unknowns: eq. 28 (`paper`, 16; MAPE over table 4's 15 rows, P_PAT left out as the study did). ")
         + "`(x)` = the study's number (one draw); `[seeds …]` = a cell of chosen seeds only (`--seed-list`), "
         "not 0..n-1: its mean is not comparable with the other cells', only seed for seed (section \"Several "
         "starts against one\"). Method `m/N` = N starts, each fitted to the end, the best kept; `m/NkK` = N starts "
         "screened (cvfit estimate --starts N --keep K), the K best fitted to the end.", ""]
    res = {"commits": commits, "commands": cmds, "seeds": seeds, "start": a.start, "initial_flows": a.initial_flows,
           "initial_volumes": a.initial_volumes, "initial_p_pat": a.initial_p_pat, "initial_p_sat": a.initial_p_sat,
           "weights": a.weights, "valve_check": a.valve_check,
           "cells": []}

    # table 4 layout
    if "healthy" in cases:
        cols = [(d, m) for d in dsets for m in methods if sel(case="healthy", dataset=d, method=m, subset="paper")]
        L += ["## Table 4 layout: case 1 (healthy), APE % per parameter", "",
              "| parameter | " + " | ".join(f"{d} {m}" for d, m in cols) + " |", "|---" * (len(cols) + 1) + "|"]
        # P_PAT(0) is an unknown only with --initial-p-pat estimated
        for p in TABLE4_ROWS + (("P_PAT",) if any("P_PAT" in r["ape"] for r in recs) else ()) + ("MAPE",):
            cells = []
            for d, m in cols:
                rs = sel(case="healthy", dataset=d, method=m, subset="paper")
                v = _ms([r["mape_table4"] if p == "MAPE" else r["ape"].get(p) for r in rs])
                s = study("healthy", d, m, p)
                cells.append(v + mark(rs) + named_seeds(rs) + (f" ({s:g})" if s is not None else ""))
            L.append(f"| {'**MAPE**' if p == 'MAPE' else p} | " + " | ".join(cells) + " |")
        L.append("")

    # table 5 layout
    L += ["## Table 5 layout: MAPE % per (case, dataset, method)", "",
          "| case | dataset | " + " | ".join(methods) + " |", "|---|---" + "|---" * len(methods) + "|"]
    for c in cases:
        for d in dsets:
            cells = []
            for m in methods:
                rs = sel(case=c, dataset=d, method=m, subset="paper")
                s = study(c, d, m)
                cells.append(_ms([r["mape_table4"] for r in rs]) + mark(rs) + named_seeds(rs)
                             + (f" ({s:g})" if s is not None else ""))
            L.append(f"| {c} | {d} | " + " | ".join(cells) + " |")
    L.append("")

    # elastances
    L += ["## LV elastances: APE % (median; mean ± SD) and the bar (median ≤ 2 % on D2, ≤ 5 % on D3)", "",
          "| case | dataset | method | E_lv_s median | E_lv_s mean ± SD | E_lv_d median | E_lv_d mean ± SD | bar |",
          "|---|---|---|---|---|---|---|---|"]
    for c, d, m, rs in paper_cells():
        med = [float(np.median([r["ape"][p] for r in rs])) for p in ("E_lv_s", "E_lv_d")]
        bar = ELASTANCE_BAR.get(d)
        ok = "-" if bar is None else ("met" if max(med) <= bar else "missed")
        L.append(f"| {c} | {d} | {m}{mark(rs)}{named_seeds(rs)} | {med[0]:.2f} | {_ms([r['ape']['E_lv_s'] for r in rs])} | {med[1]:.2f} | "
                 f"{_ms([r['ape']['E_lv_d'] for r in rs])} | {ok} |")
    L.append("")

    # run time
    L += ["## Run time per fit (mean over all cells of the method)", "",
          "| method | fits | fits at once | wall s | compile s | iterations | model solves | study: iterations, wall s (M1) |",
          "|---|---|---|---|---|---|---|---|"]
    for m in methods:
        rs = sel(method=m, subset="paper")
        if not rs:
            continue
        sm = STUDY_TIME.get(STUDY_METHOD.get(m, ""))
        L.append(f"| {m}{' (with ' + NO_REPAIR + ' cells)' if mark(rs) else ''} | {len(rs)} | {'/'.join(map(str, sorted({workers(r) for r in rs})))} | {np.mean([r['wall_s'] for r in rs]):.1f} | {np.mean([r['compile_s'] for r in rs]):.1f} | "
                 f"{np.mean([r['iterations'] for r in rs]):.0f} | {np.mean([r['evaluations'] for r in rs]):.0f} | "
                 f"{'-' if sm is None else f'{sm[0]}, {sm[1]:g}'} |")
    L += ["", f"Timings are per fit with `fits at once` fits running at once on the {os.cpu_count()} cores; "
          "`model solves` counts one sensitivity solve (or, for fd-adam, one batch of 2k + 1 plain solves) per "
          "evaluation.", ""]
    staged = [r for r in recs if r.get("time_by_stage_s") and r["subset"] == "paper" and r["seed"] is not None]
    if staged:
        stages = list(dict.fromkeys(k for r in staged for k in r["time_by_stage_s"]))
        L += ["### Where a fit's time goes (mean s a fit; the fits that store it)", "",
              "| method | dataset | fits | wall | " + " | ".join(stages) + " | other |",
              "|---|---|---|---|" + "---|" * (len(stages) + 1)]
        for m in methods:
            for d in DATASETS:
                rs = [r for r in staged if r["method"] == m and r["dataset"] == d]
                if not rs:
                    continue
                by = {k: np.mean([r["time_by_stage_s"].get(k, 0.0) for r in rs]) for k in stages}
                other = np.mean([r["wall_s"] - sum(r["time_by_stage_s"].values()) for r in rs])
                L.append(f"| {m} | {d} | {len(rs)} | {np.mean([r['wall_s'] for r in rs]):.1f} | "
                         + " | ".join(f"{by[k]:.1f}" for k in stages) + f" | {other:.1f} |")
        L += ["", "Each stage's compile and run time (`cvfit estimate`'s `timing_s.by_stage`): `fit` is the method's "
              "own phases, the refit stages are those of the valve check (22d), the coordinate scan (22e) and the "
              "release from a bound (22g), `scan solves` the scan's plain solves, `at the estimate` the sensitivity "
              "solve of the intervals, `profiles` the profile-likelihood intervals' fits and `profile refit` the refits "
              "from a lower minimum they found (32d); `other` is the rest of the wall time (the problem's set-up, the valve checks); with several starts (`m/N`, `m/NkK`) the screen and the fit count each start's seconds, the starts running at once in threads (`cvfit.estimate.stage_times`), so there `other` is negative.",
              ""]

    # evidence
    L += ["## Why a cell misses: optimiser or data?", "",
          "Per (case, dataset, method): in how many seeds the fit's cost is at or below the cost at the truth "
          "(`≤ truth`: the optimiser found a point the data prefer to the truth, so the remaining error is "
          "the data's); the median MSE and the truth's; the MAPE an unbiased estimator would have with "
          "these data (median over seeds of the mean over table-4 rows of 0.674 × the fit's own standard "
          "error, `predicted`); and the MAPE of the noise-free fit (the truth is then the global minimum, "
          "cost 0); `seeds ≤ study`: in how many seeds this fit's own MAPE is at or below the study's one-draw "
          "number.", "",
          "| case | dataset | method | cost ≤ truth | MSE fit | MSE truth | MAPE | seeds ≤ study | predicted MAPE | noise-free MAPE | noise-free MSE | verdict |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c, d, m, rs in paper_cells():
        below = sum(map(_below_truth, rs))
        mape = float(np.mean([r["mape_table4"] for r in rs]))
        pred = float(np.median([np.mean([0.674 * (r["sd_rel"][p] if r["sd_rel"][p] is not None else np.inf)
                                         for p in TABLE4_ROWS]) for r in rs]))
        nf = sel(clean, case=c, dataset=d, method=m, subset="paper")
        nf_mape = nf[0]["mape_table4"] if nf else None
        nf_mse = nf[0]["mse"] if nf else None
        s = study(c, d, m)
        le_study = "-" if s is None else f"{sum(r['mape_table4'] <= s for r in rs)}/{len(rs)}"
        if below == len(rs):
            verdict = "data: every fit is at least as good as the truth"
        else:
            verdict = f"optimiser: {len(rs) - below} of {len(rs)} fits above the truth's cost (local minimum or unfinished)"
        if below == len(rs) and mape > 1.5 * pred:
            verdict += (f", but its MAPE is {mape / pred:.1f}x what the data allow: a poorer minimum of "
                        "similar cost (compare the other methods' MSE)")
        if s is not None and pred > s:
            verdict += f"; the study's {s:g} is below what these data allow an unbiased estimator ({pred:.1f})"
        old_fd = sorted({fd_rule(r) for r in rs} - {current_fd_rule(m)} - {None})
        if old_fd:
            verdict += (f"; fd-adam's old differences ({', '.join(old_fd)}), which near the minimum are off by several "
                        "times the largest gradient component (`fd_adam_stop.md`, docs/model.md 26b)")
        L.append(f"| {c} | {d} | {m}{mark(rs)} | {below}/{len(rs)} | {np.median([r['mse'] for r in rs]):.2e} | "
                 f"{np.median([r['cost_truth'] / r['n_residuals'] for r in rs]):.2e} | {mape:.2f} | "
                 f"{le_study} | {pred:.1f} | "
                 f"{_fmt(nf_mape)} | {'-' if nf_mse is None else f'{nf_mse:.1e}'} | {verdict} |")
        res["cells"].append({"case": c, "dataset": d, "method": m, "subset": "paper", "fits": len(rs),
                             "valve_repair": not mark(rs),
                             "mape_mean": mape, "mape_sd": float(np.std([r["mape_table4"] for r in rs])),
                             "study_mape": s, "cost_at_or_below_truth": below, "predicted_mape": pred,
                             "noise_free_mape": nf_mape,
                             "E_lv_s_median": float(np.median([r["ape"]["E_lv_s"] for r in rs])),
                             "E_lv_d_median": float(np.median([r["ape"]["E_lv_d"] for r in rs])),
                             "ape_mean": {p: float(np.mean([r["ape"][p] for r in rs])) for p in rs[0]["ape"]}})
    L.append("")

    # per-parameter predicted vs actual, healthy D2 adam-lbfgs (where the study's gap is largest)
    for c, d in (("healthy", "D2"), ("healthy", "D3")):
        rs = sel(case=c, dataset=d, method="adam-lbfgs", subset="paper")
        if not rs:
            continue
        L += [f"### {c} {d} adam-lbfgs: each parameter's APE against what the data allow", "",
              "| parameter | median APE | median predicted APE (0.674 × SD) | median relative SD | study APE |",
              "|---|---|---|---|---|"]
        for p in TABLE4_ROWS:
            sd = _median_sd(rs, p)
            s = study(c, d, "adam-lbfgs", p)
            L.append(f"| {p} | {np.median([r['ape'][p] for r in rs]):.2f} | "
                     f"{_fmt(None if sd is None else 0.674 * sd)} | {_fmt(sd)} | "
                     f"{'-' if s is None else f'{s:g}'} |")
        L.append("")

    # D1 (pressures only): which unknowns carry each case's MAPE
    d1 = [(c, sel(case=c, dataset="D1", method="adam-lbfgs", subset="paper")) for c in cases]
    d1 = [(c, rs) for c, rs in d1 if rs]
    if d1:
        L += ["### D1 adam-lbfgs: each parameter's APE and its share of the MAPE", "",
              "Mean APE over the seeds; share = that mean over the sum of the table-4 rows' means (the MAPE "
              "times 15); predicted = the median over the seeds of 0.674 × the fit's own relative SD.", "",
              "| parameter | " + " | ".join(f"{c} mean APE | share % | predicted APE" for c, _ in d1) + " |",
              "|---|" + "---|---|---|" * len(d1)]
        means = {c: {p: float(np.mean([r["ape"][p] for r in rs])) for p in TABLE4_ROWS} for c, rs in d1}
        total = {c: sum(m.values()) for c, m in means.items()}
        for p in TABLE4_ROWS:
            cols = []
            for c, rs in d1:
                sd = _median_sd(rs, p)
                cols.append(f"{means[c][p]:.2f} | {100 * means[c][p] / total[c]:.1f} | "
                            f"{_fmt(None if sd is None else 0.674 * sd)}")
            L.append(f"| {p} | " + " | ".join(cols) + " |")
        top = []
        for c, rs in d1:
            big = sorted(TABLE4_ROWS, key=lambda p: -means[c][p])[:3]
            top.append(f"{c} ({len(rs)} seeds): {', '.join(big)} carry "
                       f"{100 * sum(means[c][p] for p in big) / total[c]:.1f} %")
        L += ["", "The three largest shares: " + "; ".join(top) + ".", ""]

    # cvfit's own subset beside the study's
    if "default" in subsets:
        L += ["## cvfit's own subset (`default`, 21 unknowns) beside eq. 28 (`paper`, 16)", "",
              "MAPE here is over every estimated unknown of the subset (the two subsets share 15 of them), "
              "both sides over the seeds the `default` fits have.", "",
              "| case | dataset | method | paper MAPE (16) | default MAPE (21) | paper E_lv_s / E_lv_d median | default E_lv_s / E_lv_d median |",
              "|---|---|---|---|---|---|---|"]
        for c in cases:
            for d in dsets:
                for m in methods:
                    rp, rd = sel(case=c, dataset=d, method=m, subset="paper"), sel(case=c, dataset=d, method=m, subset="default")
                    if not rd:
                        continue
                    rp = [r for r in rp if r["seed"] in {x["seed"] for x in rd}]  # the same seeds on both sides

                    def el(rs):
                        return _elv_medians(rs)
                    L.append(f"| {c} | {d} | {m} | {_ms([r['mape_all'] for r in rp])} | {_ms([r['mape_all'] for r in rd])} | "
                             f"{el(rp)} | {el(rd)} |")
        L.append("")

    # L-BFGS to its own test against the fits stored under the older step limit, seed for seed
    # (under the same t = 0 valve rule on both sides)
    def partner(r, pool, **want):
        return next((x for x in pool if x["method"] == r["method"] and x["subset"] == r["subset"]
                     and (x["case"], x["dataset"], x["seed"]) == (r["case"], r["dataset"], r["seed"])
                     and all(f(x) == v for f, v in want.values())), None)

    def pair_up(pool, skip, want, rule):
        """{(case, dataset, method, rule of the older fit, rule of its partner): [(older, partner)]}
        over the noisy superseded fits not skipped, each with its partner in ``pool`` (``want(r)``:
        what the partner must have, as :func:`partner`'s keywords)."""
        out = {}
        for r in superseded:
            if r["seed"] is None or skip(r):
                continue
            new_r = partner(r, pool, **want(r))
            if new_r is not None:
                out.setdefault((r["case"], r["dataset"], r["method"], rule(r), rule(new_r)), []).append((r, new_r))
        return out

    current = [x for x in recs if not x.get("no_repair")]
    pool = current + list(superseded)
    pairs = pair_up(pool, lambda r: next_lbfgs_rule(lbfgs_rule(r)) is None,
                    lambda r: {"lim": (lbfgs_rule, next_lbfgs_rule(lbfgs_rule(r))), "valve": (valve_rule, valve_rule(r)),
                               "psat": (psat_rule, psat_rule(r)), "w": (weights_rule, weights_rule(r))}, lbfgs_rule)
    if pairs:
        L += ["## adam-lbfgs's L-BFGS rules, one against the next", "",
              "The same files, start and valve rule, seed for seed: adam-lbfgs under one L-BFGS rule and the next — "
              "the old step limit against the current one (`cvfit.fit.LBFGS_MAX`), then that against the "
              "Levenberg–Marquardt polish after L-BFGS (docs/model.md 26c). `by its test` = fits whose L-BFGS "
              "stopped by its convergence test, not by the limit; `iterations` include the polish's; costs are relative "
              "to the cost at the truth.", "",
              "| case | dataset | method | L-BFGS rule | seeds | iterations (mean; max) | by its test | cost / truth's (median) | fits at or below the truth's cost | MAPE | E_lv_s / E_lv_d median APE | 95 % intervals holding the truth (table-4 rows pooled; lowest row) | wall s (fits at once) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for (c, d, m, lo, hi), ps in pairs.items():
            for lim, rs in ((lo, [p[0] for p in ps]), (hi, [p[1] for p in ps])):
                its = [r["iterations"] for r in rs]
                test = sum(_lbfgs_stop(r).startswith(("converged", "stalled")) for r in rs)
                ratio = np.median([r["cost"] / r["cost_truth"] for r in rs])
                below = sum(map(_below_truth, rs))
                el = _elv_medians(rs)
                cov = {p: np.mean([_covers(r, p) for r in rs]) for p in TABLE4_ROWS}
                low = min(cov, key=cov.get)
                L.append(f"| {c} | {d} | {m} | {lim} | {len(rs)} | {np.mean(its):.0f}; {max(its)} | {test}/{len(rs)} | "
                         f"{ratio:.4f} | {below}/{len(rs)} | {_ms([r['mape_table4'] for r in rs])} | {el} | "
                         f"{100 * np.mean(list(cov.values())):.0f} %; {low} {100 * cov[low]:.0f} % | "
                         f"{np.mean([r['wall_s'] for r in rs]):.1f} ({'/'.join(map(str, sorted({workers(r) for r in rs})))}) |")
        L.append("")

    # the t = 0 valve check: the fits stored without repair against this run's rule, seed for seed
    vpairs = pair_up(pool, lambda r: valve_rule(r) in (None, a.valve_check),
                     lambda r: {"lim": (lbfgs_rule, lbfgs_rule(r)), "valve": (valve_rule, a.valve_check),
                                "scan": (scan_rule, scan_rule(r)), "psat": (psat_rule, psat_rule(r)),
                                "w": (weights_rule, weights_rule(r))}, valve_rule)
    if vpairs:
        rh = ("P_SVN", "E_rv_d", "P_PS", "R_PAT")
        L += ["## The t = 0 valve check (`cvfit estimate --valve-check`), seed for seed", "",
              "The same files, start, rules and L-BFGS limit: fits without the repair (`report`; stored before the option "
              "existed) and with it (`repair`: where the model's mitral or tricuspid flow at t = 0 misses the flow "
              "channel's first sample by more than `cvfit.estimate.VALVE_T0_LIMIT` noise SDs, the atrium's V(0) is set "
              "from the valve law and the method's last stage refits; the lower cost is kept; docs/model.md 22d). "
              "`repaired` = fits where it refitted (adopted: the refit's cost was lower).", "",
              "| case | dataset | method | rule | seeds | repaired (adopted) | cost / truth's (median) | fits at or below the truth's cost | MAPE | E_lv_s / E_lv_d median APE | "
              + " / ".join(rh) + " intervals holding the truth | iterations (mean) | wall s (fits at once) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for (c, d, m, r_old, r_new), ps in vpairs.items():
            for rule, rs in ((r_old, [p[0] for p in ps]), (r_new, [p[1] for p in ps])):
                vt = [r.get("valve_t0") for r in rs]
                fixed = "-" if any(v is None for v in vt) else (
                    f"{sum(v['repaired'] is not None for v in vt)} ({sum(bool(v['repair_adopted']) for v in vt)})")
                below = sum(map(_below_truth, rs))
                el = _elv_medians(rs)
                L.append(f"| {c} | {d} | {m} | {rule} | {len(rs)} | {fixed} | {np.median([r['cost'] / r['cost_truth'] for r in rs]):.4f} | "
                         f"{below}/{len(rs)} | {_ms([r['mape_table4'] for r in rs])} | {el} | "
                         + " / ".join(f"{100 * np.mean([_covers(r, p) for r in rs]):.0f}" for p in rh) + " | "
                         f"{np.mean([r['iterations'] for r in rs]):.0f} | "
                         f"{np.mean([r['wall_s'] for r in rs]):.1f} ({'/'.join(map(str, sorted({workers(r) for r in rs})))}) |")
        L.append("")

    # P_SAT(0) held at the first sample (fits stored before --initial-p-sat) against this run's
    # rule, seed for seed, every other rule current on both sides
    spairs = pair_up(current, lambda r: (psat_rule(r) == a.initial_p_sat or lbfgs_rule(r) != current_lbfgs_rule(r["method"])
                                          or valve_rule(r) not in (None, a.valve_check) or scan_rule(r) != a.scan),
                     lambda r: {"lim": (lbfgs_rule, lbfgs_rule(r)), "valve": (valve_rule, valve_rule(r)),
                                "scan": (scan_rule, a.scan), "psat": (psat_rule, a.initial_p_sat),
                                "w": (weights_rule, weights_rule(r))}, psat_rule)
    if spairs:
        L += ["## P_SAT(0) = P_AS(0): held at the first sample or estimated (`cvfit estimate --initial-p-sat`), seed for seed", "",
              "The same files and every other rule: fits with P_SAT(0) = P_AS(0) held at the first P_SAT sample (`measured`, "
              "the study's rule; stored before the option existed) and with it an unknown (`estimated`, docs/model.md 22f). "
              "The cost at the truth is each rule's own (held: the truth's parameters with the measured P_SAT(0)); "
              "`worst truth` = the largest of them.", "",
              "| case | dataset | method | P_SAT(0) | seeds | cost at the truth (median; worst) | cost / truth's (median) | "
              "fits at or below the truth's cost | MAPE | E_lv_s / E_lv_d median APE | seeds with lower MAPE | wall s (fits at once) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for (c, d, m, r_old, r_new), ps in spairs.items():
            for side, (rule, rs) in enumerate(((r_old, [p[0] for p in ps]), (r_new, [p[1] for p in ps]))):
                ct = [r["cost_truth"] for r in rs]
                below = sum(map(_below_truth, rs))
                el = _elv_medians(rs)
                lower = sum((p[side]["mape_table4"] < p[1 - side]["mape_table4"]) for p in ps)
                L.append(f"| {c} | {d} | {m} | {rule} | {len(rs)} | {np.median(ct):.4g}; {max(ct):.4g} | "
                         f"{np.median([r['cost'] / r['cost_truth'] for r in rs]):.4f} | {below}/{len(rs)} | "
                         f"{_ms([r['mape_table4'] for r in rs])} | {el} | {lower}/{len(rs)} | "
                         f"{np.mean([r['wall_s'] for r in rs]):.1f} ({'/'.join(map(str, sorted({workers(r) for r in rs})))}) |")
        L.append("")

    # residuals divided by the channel's range (fits stored before --weights) against this run's
    # weights, seed for seed, every other rule current on both sides
    wpairs = pair_up(current, lambda r: (weights_rule(r) == a.weights or lbfgs_rule(r) != current_lbfgs_rule(r["method"])
                                          or valve_rule(r) not in (None, a.valve_check) or scan_rule(r) != a.scan
                                          or psat_rule(r) != a.initial_p_sat),
                     lambda r: {"lim": (lbfgs_rule, lbfgs_rule(r)), "valve": (valve_rule, valve_rule(r)),
                                "scan": (scan_rule, a.scan), "psat": (psat_rule, a.initial_p_sat),
                                "w": (weights_rule, a.weights)}, weights_rule)
    if wpairs:
        L += ["## Residual weights: each channel's range or its noise SD (`cvfit estimate --weights`), seed for seed", "",
              "The same files and every other rule: fits whose residuals are divided by each channel's measured range "
              "(`range`, the study's eq. 20; stored before the option existed) and by its stated noise SD (`noise`: the "
              "cost is the chi-square, its minimum the maximum-likelihood estimate; docs/model.md 23a). Costs are not "
              "comparable across the two; each is relative to the cost at the truth under its own weights.", "",
              "| case | dataset | method | weights | seeds | cost / truth's (median) | fits at or below the truth's cost | "
              "MAPE | E_lv_s / E_lv_d median APE | seeds with lower MAPE | 95 % intervals holding the truth (table-4 rows "
              "pooled; lowest row) | iterations (mean) | wall s (fits at once) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for (c, d, m, r_old, r_new), ps in wpairs.items():
            for side, (rule, rs) in enumerate(((r_old, [p[0] for p in ps]), (r_new, [p[1] for p in ps]))):
                below = sum(map(_below_truth, rs))
                el = _elv_medians(rs)
                lower = sum((p[side]["mape_table4"] < p[1 - side]["mape_table4"]) for p in ps)
                cov = {p: np.mean([_covers(r, p) for r in rs]) for p in TABLE4_ROWS}
                low = min(cov, key=cov.get)
                L.append(f"| {c} | {d} | {m} | {rule} | {len(rs)} | "
                         f"{np.median([r['cost'] / r['cost_truth'] for r in rs]):.4f} | {below}/{len(rs)} | "
                         f"{_ms([r['mape_table4'] for r in rs])} | {el} | {lower}/{len(rs)} | "
                         f"{100 * np.mean(list(cov.values())):.0f} %; {low} {100 * cov[low]:.0f} % | "
                         f"{np.mean([r['iterations'] for r in rs]):.0f} | "
                         f"{np.mean([r['wall_s'] for r in rs]):.1f} ({'/'.join(map(str, sorted({workers(r) for r in rs})))}) |")
        L.append("")

    # the coordinate scan: each fit before and after it (the fit stores both)
    scanned = [(c, d, m, rs) for c, d, m, rs0 in paper_cells()
               if (rs := [r for r in rs0 if r.get("scan_summary") and not r.get("no_repair")])]
    if scanned:
        L += ["## The coordinate scan (`cvfit estimate --scan`), before and after", "",
              "Each fit of the current rules, before its coordinate scan and after it (docs/model.md 22e): each unknown "
              f"in turn at {a.scan} values over its bounds, the others held; where one lowers the cost by more than "
              "`cvfit.estimate.SCAN_GAIN`, the method's last stage refits from there and the lower cost is kept. "
              "`refitted (adopted)` = fits where it refitted (and the refit's cost was lower); `released (adopted)` = "
              "fits where an unknown ended within `cvfit.estimate.RELEASE_Z` (scaled) of a bound and the last stage "
              "refitted from the middle of its bounds (stored before that rule existed: none); costs relative to the "
              "truth's; `adopted fits` = fits a scan refit or a release moved.", "",
              "| case | dataset | method | fits | refitted (adopted) | released (adopted) | cost / truth's, adopted fits (median): "
              "before → after | fits at or below the truth's cost: before → after | MAPE: before → after |",
              "|---|---|---|---|---|---|---|---|---|"]
        unknown = []
        for c, d, m, rs in scanned:
            ss = [r["scan_summary"] for r in rs]
            rel = [x.get("releases", []) for x in ss]
            ad = [(r, x) for r, x, y in zip(rs, ss, rel) if x["adopted"] or any(v["adopted"] for v in y)]
            # a fit whose cost before the scan is not stored: the costs only fall, so one that ends above
            # the truth's cost was above it before (else: not known); the ratio's median leaves it out
            # (listed below the table)
            before = [b if (b := _scan_cost_before(x)) is not None else (None if _below_truth(r) else r["cost"])
                      for r, x in zip(rs, ss)]
            unknown += [(c, d, m, r) for r, x in zip(rs, ss) if _scan_cost_before(x) is None]
            n_unk = sum(b is None for b in before)
            mb = [np.mean([x["ape_before"][p] for p in TABLE4_ROWS if p in x["ape_before"]]) if x["ape_before"]
                  else r["mape_table4"] for r, x in zip(rs, ss)]
            known = [(r, x) for r, x in ad if _scan_cost_before(x) is not None]
            ratio = ("-" if not known else f"{np.median([x['cost_before'] / r['cost_truth'] for r, x in known]):.3f} → "
                     f"{np.median([r['cost'] / r['cost_truth'] for r, _ in known]):.3f}"
                     + ("" if len(known) == len(ad) else f" ({len(known)} of {len(ad)})"))
            L.append(f"| {c} | {d} | {m} | {len(rs)} | {sum(x['refits'] > 0 for x in ss)} "
                     f"({sum(x['adopted'] > 0 for x in ss)}) | {sum(bool(y) for y in rel)} "
                     f"({sum(any(v['adopted'] for v in y) for y in rel)}) | {ratio} | "
                     f"{sum(_below_truth(r, b) for b, r in zip(before, rs) if b is not None)}"
                     f"{f' (+{n_unk} not known)' if n_unk else ''} → "
                     f"{sum(map(_below_truth, rs))} | {_ms(mb)} → "
                     f"{_ms([r['mape_table4'] for r in rs])} |")
        L.append("")
        if unknown:
            L += ["Fits whose cost before the scan is not stored (two or more refits, summarised by this "
                  "script before the twenty-seventh round's fix, which kept a later refit's starting cost; left "
                  "out of the ratio's median): " + "; ".join(f"{c} {d} {m} seed {r['seed']} ({r['commit']})"
                                                   for c, d, m, r in unknown) + ".", ""]

    # the goodness-of-fit rescue (cvfit estimate --rescue-starts): which fits failed the test, and
    # what the rescue's fits gave them
    rescued = [(c, d, m, rs) for c, d, m, rs0 in paper_cells()
               if (rs := [r for r in rs0 if "rescue" in r and not r.get("no_repair")])]
    if rescued:
        L += ["## The goodness-of-fit rescue (`cvfit estimate --rescue-starts`)", "",
              "Each fit of the current rules that stores its rescue record (docs/model.md 32c): `failed` = fits whose "
              "chi-square test failed (p < `cvfit.uncertainty.GOF_P_LIMIT`), so the rescue fitted again from screened "
              "starts; `rescue fits: passed / above the truth's cost / all`; `adopted` = fits where a rescue fit's "
              "cost was lower and was kept, `> 0.1 %` = of them, those lowered by more than 0.1 %; `cost / truth's` "
              "(median over the failed fits) before the rescue → after; `passed after` = fits whose reported estimate passes the test; `share of wall` = the rescue fits' seconds "
              "over the fit's wall time (median).", "",
              "| case | dataset | method | fits | failed | rescue fits: passed / above truth / all | adopted (> 0.1 %) | "
              "cost / truth's: before → after | passed after | share of wall |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        lowered = []
        for c, d, m, rs in rescued:
            fl = [r for r in rs if r["rescue"] and r["rescue"]["attempts"]]
            att = [(x, r) for r in fl for x in r["rescue"]["attempts"]]
            passed = sum(bool((r.get("goodness_of_fit") or {}).get("passed")) for r in rs)
            if not fl:
                L.append(f"| {c} | {d} | {m} | {len(rs)} | 0 | - | - | - | {passed} | - |")
                continue
            low = [r for r in fl if r["cost"] < r["rescue"]["trigger"]["cost"] * (1 - 1e-3)]
            lowered += [f"{c} {d} {m} seed {r['seed']} {r['rescue']['trigger']['cost'] / r['cost_truth']:.3f} → "
                        f"{r['cost'] / r['cost_truth']:.3f}" for r in low]
            L.append(f"| {c} | {d} | {m} | {len(rs)} | {len(fl)} | {sum(x['passed'] for x, _ in att)} / "
                     f"{sum(x['cost'] > r['cost_truth'] for x, r in att)} / {len(att)} | "
                     f"{sum(bool(r['rescue']['adopted']) for r in fl)} ({len(low)}) | "
                     f"{np.median([r['rescue']['trigger']['cost'] / r['cost_truth'] for r in fl]):.3f} → "
                     f"{np.median([r['cost'] / r['cost_truth'] for r in fl]):.3f} | {passed} | "
                     f"{np.median([sum(x['seconds'] for x in r['rescue']['attempts']) / r['wall_s'] for r in fl]):.2f} |")
        L.append("")
        if lowered:
            L += ["The fits whose rescue lowered the cost by more than 0.1 % (cost / truth's, before → after): "
                  + "; ".join(lowered) + ".", ""]

    # several starts (m/N, m/NkK) against the single start of the same method, seed for seed, both
    # under the current rules
    multi = []
    for c, d, m, rs in paper_cells():
        base, starts, kept = parse_method(m)
        if starts == 1 or any(r.get("no_repair") for r in rs):
            continue
        one = {r["seed"]: r for r in sel(case=c, dataset=d, method=base, subset="paper") if not r.get("no_repair")}
        ps = [(one[r["seed"]], r) for r in rs if r["seed"] in one]
        if ps:
            multi.append((c, d, m, base, kept, ps))
    if multi:
        L += ["## Several starts against one, seed for seed", "",
              "Each current-rules fit with several starts (`m/N`, `m/NkK`: `cvfit estimate --starts N --keep K`) beside "
              "the single-start fit of the same method on the same file, every other rule the same (the valve check, "
              "the scan, the release, the rescue and the profiles run after the best kept start's fit either way). "
              "`lower / same / higher` = the several starts' cost below the single start's by more than 0.01 %, within "
              "0.01 %, above it by more; costs relative to the truth's; `at the best` = the kept starts that reached the "
              "best one's minimum (`multistart.reached_best_minimum`, mean over seeds).", "",
              "| case | dataset | method | against | seeds | cost lower / same / higher | cost / truth's (median): one → "
              "several | fits at or below the truth's cost: one → several | MAPE: one → several | E_lv_s / E_lv_d "
              "median APE: one → several | kept starts at the best (of K) | wall s: one → several (fits at once) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        moved = []
        for c, d, m, base, kept, ps in multi:
            rel = [s["cost"] / o["cost"] - 1 for o, s in ps]
            moved += [f"{c} {d} {m} seed {s['seed']}: cost {100 * x:+.2f} % ({o['cost'] / o['cost_truth']:.4f} → "
                      f"{s['cost'] / s['cost_truth']:.4f} the truth's), MAPE {o['mape_table4']:.2f} → {s['mape_table4']:.2f}"
                      for (o, s), x in zip(ps, rel) if abs(x) > 1e-4]
            sides = [[p[0] for p in ps], [p[1] for p in ps]]
            el = [_elv_medians(rs) for rs in sides]
            L.append(f"| {c} | {d} | {m} | {base} | {len(ps)} | {sum(x < -1e-4 for x in rel)} / "
                     f"{sum(abs(x) <= 1e-4 for x in rel)} / {sum(x > 1e-4 for x in rel)} | "
                     + " → ".join(f"{np.median([r['cost'] / r['cost_truth'] for r in rs]):.4f}" for rs in sides) + " | "
                     + " → ".join(f"{sum(map(_below_truth, rs))}/{len(rs)}" for rs in sides)
                     + f" | {_ms([r['mape_table4'] for r in sides[0]])} → {_ms([r['mape_table4'] for r in sides[1]])} | "
                     f"{el[0]} → {el[1]} | {np.mean([r['reached_best'] for r in sides[1]]):.1f} "
                     f"(of {kept}) | "
                     + " → ".join(f"{np.mean([r['wall_s'] for r in rs]):.1f}" for rs in sides)
                     + f" ({'/'.join(map(str, sorted({workers(r) for r in sides[0] + sides[1]})))}) |")
        L.append("")
        if moved:
            L += ["The fits whose several starts moved the cost by more than 0.01 %: " + "; ".join(moved) + ".", ""]

    # the lowest minimum any method found on each file, against adam-lbfgs's fit there: if taking it
    # does not lower the error, the cell's error is the data's, not a local minimum's
    files = {}  # (case, dataset) -> seed -> the file's fits
    for r in current:
        if r["seed"] is not None and r["subset"] == "paper" and weights_rule(r) == a.weights:
            files.setdefault((r["case"], r["dataset"]), {}).setdefault(r["seed"], []).append(r)
    low_rows = []
    for (c, d), by_seed in sorted(files.items(), key=lambda x: (cases.index(x[0][0]), dsets.index(x[0][1]))):
        fs = []
        for _, rs in sorted(by_seed.items()):
            ours = next((r for r in rs if r["method"] == "adam-lbfgs"), None)
            # costs compare only where the fits share the cost at the truth (the same residuals and rules)
            rs = [] if ours is None else [r for r in rs if abs(r["cost_truth"] / ours["cost_truth"] - 1) < 1e-9]
            if len(rs) > 1:
                fs.append((ours, rs))
        if not fs:
            continue
        ours = [o for o, _ in fs]
        best = [min(rs, key=lambda r: r["cost"]) for _, rs in fs]
        rel = [b["cost"] / o["cost"] for b, o in zip(best, ours)]
        low_rows.append(
            f"| {c} | {d} | {len(fs)} | {np.mean([len(rs) for _, rs in fs]):.1f} | "
            + ", ".join(f"{m} {n}" for m, n in Counter(b["method"] for b in best).most_common()) + " | "
            f"{np.median(rel):.5f}; {min(rel):.5f}–{max(rel):.5f} | {_ms([r['mape_table4'] for r in ours])} → "
            f"{_ms([r['mape_table4'] for r in best])} | {_elv_medians(ours)} → {_elv_medians(best)} | "
            f"{_ms([min(r['mape_table4'] for r in rs) for _, rs in fs])} |")
    if low_rows:
        L += ["## The lowest minimum found on each file, against adam-lbfgs's", "",
              "Every file (case, dataset, seed) with an adam-lbfgs fit and at least one other current-rules fit "
              f"(any method, one start or several; residual weights `{a.weights}` and the same cost at the truth, so "
              "the costs compare): `lowest` = "
              "the fit of lowest cost there, whichever method found it. If the lowest minimum known has no lower "
              "error than adam-lbfgs's, a cell's miss is not a local minimum the optimiser could leave: the data "
              "do not single out the truth's basin. `best MAPE of the file's fits` = the lowest MAPE among the fits "
              "on the file (which needs the truth to pick: no cost can).", "",
              "| case | dataset | files | fits a file (mean) | lowest found by (files) | lowest cost / adam-lbfgs's "
              "(median; range) | MAPE: adam-lbfgs → lowest | E_lv_s / E_lv_d median APE: adam-lbfgs → lowest | "
              "best MAPE of the file's fits |",
              "|---|---|---|---|---|---|---|---|---|"] + low_rows + [""]

    # the profile intervals (cvfit estimate --profile) against the fits stored before them, seed for
    # seed, every other rule current on both sides
    ppairs = pair_up(current, lambda r: (profile_rule(r) == current_profile_rule(a) or current_profile_rule(a) == "none"
                                          or lbfgs_rule(r) != current_lbfgs_rule(r["method"])
                                          or valve_rule(r) not in (None, a.valve_check) or scan_rule(r) != a.scan
                                          or psat_rule(r) != a.initial_p_sat or weights_rule(r) != a.weights),
                     lambda r: {"lim": (lbfgs_rule, lbfgs_rule(r)), "valve": (valve_rule, valve_rule(r)),
                                "scan": (scan_rule, a.scan), "psat": (psat_rule, a.initial_p_sat),
                                "w": (weights_rule, a.weights), "prof": (profile_rule, current_profile_rule(a))},
                     profile_rule)
    if ppairs:
        L += ["## Profile-likelihood intervals (`cvfit estimate --profile`), seed for seed", "",
              "The same files and every other rule: fits stored under an older profile rule -- `none`, before the "
              "profiles existed; `wide`, before a profile point near a bound was also fitted from an inward start "
              "(the changelog's seventeenth round); `wide, inward 0.02`, before that second fit was made only where the "
              "cost's gradient at the first fit's end points off the bound (`gradient`, the eighteenth) -- and the same fits under the current one (docs/model.md 32d: each "
              "unknown whose linearised 95 % interval is wider than ±50 % of its estimate or reaches a bound gets a "
              "profile-likelihood interval; a profile point below the estimate's cost moves the estimate there). Fits "
              "brought from an older profile rule by `--reprofile` had only their profiles run again, at the stored estimate. `moved` = fits whose estimate a profile moved (a lower minimum), with the "
              "cost relative to the truth's before → after; intervals: the share of the table-4 rows' 95 % intervals "
              "that hold the truth (pooled; the lowest row), profile intervals where a row has one; `C_AS` its APE "
              "(median; worst) and coverage, the unknown whose minima the profiles found below the truth's cost "
              "(`benchmarks/results/profile_effect.md`).", "",
              "`same before` = fits whose cost before the profiles is the stored fit's to the last digit (a reprofiled "
              "fit's is, by construction). `ends moved` = 95 % interval ends (every unknown's) of the fits no profile "
              "moved that differ from the older rule's fit's by more than 1 % (relative), and the largest difference.", "",
              "| case | dataset | method | profile | seeds | same before | moved | cost / truth's of the moved (median) | MAPE | "
              "C_AS APE median; worst | intervals holding the truth: pooled; lowest row | C_AS | ends moved > 1 %; largest | "
              "profiled (fits with any; the most often) | profile fits (refitted from the inward start; gradient gates), "
              "s a fit (mean) | wall s (fits at once) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for (c, d, m, r_old, r_new), ps in ppairs.items():
            same_before = sum(bool(y.get("profile_summary")) and y["profile_summary"]["cost_before"] == x["cost"]
                              for x, y in ps)
            moved = [(x, y) for x, y in ps
                     if any(m_["adopted"] for m_ in (y.get("profile_summary") or {}).get("lower_minima", []))]
            rel = [abs(y["ci95"][n][j] - x["ci95"][n][j]) / max(abs(x["ci95"][n][j]), 1e-300)
                   for x, y in ps if not any(x is p[0] for p in moved) for n in x.get("ci95", {}) if n in y.get("ci95", {})
                   for j in (0, 1)]
            ends = f"{sum(e > 0.01 for e in rel)}; {max(rel):.1e}" if rel else "-"
            for side, (rule, rs) in enumerate(((r_old, [p[0] for p in ps]), (r_new, [p[1] for p in ps]))):
                cov = {p: np.mean([_covers(r, p) for r in rs]) for p in TABLE4_ROWS}
                low = min(cov, key=cov.get)
                ca = [r["ape"]["C_AS"] for r in rs]
                ratio = "-" if not moved else f"{np.median([p[side]['cost'] / p[side]['cost_truth'] for p in moved]):.4f}"
                summ = [r.get("profile_summary") for r in rs]
                names = [n for x in summ if x for n in x["profiled"]]
                shown = rule != "none" and any(summ)  # an older profiled rule's profiles too
                prof = ("-" if not shown else
                        f"{sum(bool(x and x['profiled']) for x in summ)}/{len(rs)}; "
                        + (max(dict.fromkeys(names), key=names.count) if names else "-"))  # ties: the first seen
                counted = shown and all("inward_fits" in x for x in summ if x)  # since the eighteenth round
                cost_s = ("-" if not shown else
                          f"{np.mean([x['fits'] if x else 0 for x in summ]):.0f}"
                          + (f" ({np.mean([x['inward_fits'] if x else 0 for x in summ]):.1f}; "
                             f"{np.mean([x['gates'] if x else 0 for x in summ]):.1f})" if counted else "")
                          + f", {np.mean([x['seconds'] if x else 0.0 for x in summ]):.1f}")
                L.append(f"| {c} | {d} | {m} | {rule} | {len(rs)} | {same_before if side else '-'} | "
                         f"{len(moved) if side else '-'} | {ratio} | "
                         f"{_ms([r['mape_table4'] for r in rs])} | {np.median(ca):.2f}; {max(ca):.2f} | "
                         f"{100 * np.mean(list(cov.values())):.0f} %; {low} {100 * cov[low]:.0f} % | "
                         f"{100 * cov['C_AS']:.0f} % | {ends if side else '-'} | {prof} | {cost_s} | "
                         f"{np.mean([r['wall_s'] for r in rs]):.1f} ({'/'.join(map(str, sorted({workers(r) for r in rs})))}) |")
        L.append("")

    # how often each unknown's interval holds the truth, per dataset, pooled over the cases
    old = [r for r in superseded if r["seed"] is not None and r["subset"] == "paper"]

    def label(r):
        parts = ([f"L-BFGS {lbfgs_rule(r)}"] if lbfgs_rule(r) != current_lbfgs_rule(r["method"]) else []) + (
            [f"valve check {valve_rule(r)}"] if valve_rule(r) not in (None, a.valve_check) else []) + (
            [f"scan {scan_rule(r) or 'none'}"] if scan_rule(r) != a.scan else []) + (
            [f"P_SAT(0) {psat_rule(r)}"] if psat_rule(r) != a.initial_p_sat else []) + (
            [f"weights {weights_rule(r)}"] if weights_rule(r) != a.weights else []) + (
            [f"profile {profile_rule(r)}"] if weights_rule(r) == "noise" and profile_rule(r) != current_profile_rule(a) else [])
        return f"{r['method']} ({', '.join(parts)})"

    L += ["## How often the 95 % intervals hold the truth", ""]
    for d in dsets:
        groups = [(m, rs) for m in methods
                  if (rs := [r for r in sel(dataset=d, method=m, subset="paper") if not r.get("no_repair")])]
        groups += [(g, rs) for g in sorted({label(r) for r in old})
                   if (rs := [r for r in old if r["dataset"] == d and label(r) == g])]
        groups = [(g, rs) for g, rs in groups if len(rs) >= 10]
        if not groups:
            continue
        names = [n for n in groups[0][1][0]["sd_rel"] if all(n in r["sd_rel"] for _, rs in groups for r in rs)]
        L += [f"### {d}, every case (%)", "",
              "Methods with 10 or more fits. `calibrated` = the range a calibrated 95 % interval reads over that many "
              "independent fits. The cases are not independent: `cvfit synth` draws a seed's noise from "
              "`default_rng(seed)` whatever the case, so the three cases' files of one seed share their standardised "
              "noise, and a seed that misses in one case tends to miss in the others (the lists below the tables: a "
              "current-rules row below the range, its misses), so a row's spread is nearer the range over as many "
              "fits as it has seeds (`over its seeds`).", "",
              "| method | fits | calibrated | seeds | over its seeds | " + " | ".join(names) + " |",
              "|---" * (len(names) + 5) + "|"]

        def calibrated(n_fits):
            lo, hi = _calibrated(n_fits)
            return f"{100 * lo:.0f}–{100 * hi:.0f}"

        def half(r, n):  # in % of the truth: what _covers compares the APE with
            if r.get("interval", {}).get(n) == "profile":
                lo, hi = r["ci95"][n]
                return f"profile, {100 * (hi - lo) / 2 / abs(r['truth'][n]):.1f}"
            sd = r["sd_rel"][n]
            return "linearised, " + ("none" if sd is None else f"{1.96 * sd:.1f}")
        for g, rs in groups:
            n_seeds = len({r["seed"] for r in rs})
            L.append(f"| {g} | {len(rs)} | {calibrated(len(rs))} | {n_seeds} | {calibrated(n_seeds)} | "
                     + " | ".join(f"{100 * np.mean([_covers(r, n) for r in rs]):.0f}" for n in names) + " |")
        L.append("")
        # the current rules' rows below the calibrated range: which fits miss, and with what interval
        for g, rs in groups:
            if g not in methods:
                continue
            low = _calibrated(len(rs))[0]
            for n in names:
                miss = [r for r in rs if not _covers(r, n)]
                if 1 - len(miss) / len(rs) >= low - 1e-9:
                    continue
                L.append(f"- {g} {n}, {len(rs) - len(miss)} of {len(rs)} (below the calibrated range): the misses "
                         "(case seed: interval, its half-width (1.96 SD where linearised) and the APE, in % of the "
                         "truth): " + "; ".join(f"{r['case']} {r['seed']}: {half(r, n)}, {r['ape'][n]:.1f}"
                                                for r in miss) + ".")
                L.append("")

    # two methods on the same files: one minimum or two (adam-lbfgs against lm; fd-adam and adam against adam-lbfgs)
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    truth = {}  # (case, dataset) -> true parameters and initial state (noise-free file), shared by the pairs
    for ma, mb in (("adam-lbfgs", "lm"), ("fd-adam", "adam-lbfgs"), ("adam", "adam-lbfgs")):
        both = [(x, y) for x in sel(method=ma, subset="paper") if "estimate" in x
                for y in sel(method=mb, subset="paper") if "estimate" in y
                and (y["case"], y["dataset"], y["seed"]) == (x["case"], x["dataset"], x["seed"])
                and weights_rule(y) == weights_rule(x)]  # costs under other weights are in other units
        if not both:
            continue
        for x, _ in both:
            if (x["case"], x["dataset"]) not in truth:
                t = synthesize(load_case(x["case"]), x["dataset"], None, noise=False).truth
                truth[x["case"], x["dataset"]] = {**t.parameters, **t.initial_state}
        L += [f"## {ma} against {mb}, file for file", "",
              "The same files (fits that store their estimates). `same basin` = every table-4 unknown within one "
              "standard error of the other fit's (the larger of the two fits' SDs): the same minimum as far as the data "
              "can tell; "
              "`two minima below the truth` = not the same basin, both at or below the cost at the truth: the data do not "
              "single out one point, and an interval drawn round either cannot describe that; `elsewhere` = the other "
              "files (one fit above the truth's cost), by which method's cost is lower.", "",
              f"| case | dataset | files | same basin | {ma} cost / {mb}'s there (median; range) | two minima below the truth | of them: seeds | {ma} lower elsewhere | {mb} lower elsewhere |",
              "|---|---|---|---|---|---|---|---|---|"]
        for c in cases:
            for d in dsets:
                ps = [(x, y) for x, y in both if x["case"] == c and x["dataset"] == d]
                if not ps:
                    continue

                def same(x, y):
                    tv = truth[x["case"], x["dataset"]]

                    def sd(r, n):
                        return np.inf if r["sd_rel"][n] is None else r["sd_rel"][n] / 100 * abs(tv[n])
                    return all(abs(x["estimate"][n] - y["estimate"][n]) <= max(sd(x, n), sd(y, n)) for n in TABLE4_ROWS)

                sm = [(x, y) for x, y in ps if same(x, y)]
                ratios = [x["cost"] / y["cost"] for x, y in sm]
                two = [(x, y) for x, y in ps if not same(x, y) and _below_truth(x)
                       and _below_truth(y)]
                rest = [(x, y) for x, y in ps if not same(x, y) and (x, y) not in two]
                L.append(f"| {c} | {d} | {len(ps)} | {len(sm)} | "
                         + (f"{np.median(ratios):.5f}; {min(ratios):.5f}–{max(ratios):.5f}" if ratios else "-") + " | "
                         f"{len(two)} | {', '.join(str(sd) for sd in sorted(x['seed'] for x, _ in two)) or '-'} | "
                         f"{sum(x['cost'] < y['cost'] for x, y in rest)} | {sum(x['cost'] > y['cost'] for x, y in rest)} |")
        L.append("")

    # profile points below an estimate that the method's refit did not keep (Adam's refits climb back out)
    left = [(r, m) for r in sel(subset="paper") for m in (r.get("profile_summary") or {}).get("lower_minima") or []
            if not m["adopted"]]
    if left:
        def lowest(r):
            return _lowest_other(r, sel(subset="paper"))
        L += ["## Profile lower minima the refit did not keep", "",
              "Fits whose profiles found a point below the estimate's cost from which the method's last stage, "
              "refitting every unknown, ended at or above the estimate's cost (not adopted: the estimate stays the "
              "method's; `cvfit estimate` reports it in bold). `lowest adam-lbfgs / lm` = the lowest cost of those "
              "methods' fits of the same file under the same weights.", "",
              "| case | dataset | method | seed | unknown | at | profile point's cost | estimate's cost | refit's cost "
              "| lowest adam-lbfgs / lm | profile point / it − 1 |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r, m in sorted(left, key=lambda x: (x[0]["method"], x[0]["case"], x[0]["dataset"], x[0]["seed"])):
            b = lowest(r)
            rc = "failed" if m["refit_cost"] is None else f"{m['refit_cost']:.2f}"
            L.append(f"| {r['case']} | {r['dataset']} | {r['method']} | {r['seed']} | {m['unknown']} | {m['value']:.4g} | "
                     f"{m['profile_cost']:.2f} | {r['cost']:.2f} | {rc} | " + ("-" if b is None else f"{b:.2f}") + " | "
                     + ("-" if b is None else f"{100 * (m['profile_cost'] / b - 1):+.3f} %") + " |")
        L.append("")

    # lower minima adam / fd-adam's refit climbed out of, kept by Levenberg-Marquardt from the point
    kept = [(r, j, m) for r in sel(subset="paper")
            for j, m in enumerate((r.get("profile_summary") or {}).get("lower_minima") or [])
            if m.get("adopted_fit") == "release"]
    if kept:
        L += ["## Profile lower minima kept by Levenberg–Marquardt from the point", "",
              "adam / fd-adam fits (since the forty-first round, `cvfit.estimate.RELEASE_METHODS`) whose profiles found "
              "a point below the estimate's cost, from which the method's last stage climbed back out (`refit's cost`), "
              "and Levenberg–Marquardt of every unknown from the point ended lower (`LM's cost`): the estimate moved "
              "there. `estimate's cost` = before the move (the first lower minimum of the fit; `-` for a later one); "
              "`final` = the fit's reported cost; `lowest adam-lbfgs / lm` as in the section above.", "",
              "| case | dataset | method | seed | unknown | at | profile point's cost | estimate's cost | refit's cost "
              "| LM's cost | final | lowest adam-lbfgs / lm | final / it − 1 | MAPE |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r, j, m in sorted(kept, key=lambda x: (x[0]["method"], x[0]["case"], x[0]["dataset"], x[0]["seed"], x[1])):
            b = _lowest_other(r, sel(subset="paper"))
            rc = "failed" if m["refit_cost"] is None else f"{m['refit_cost']:.2f}"
            before = f"{r['profile_summary']['cost_before']:.2f}" if j == 0 else "-"
            L.append(f"| {r['case']} | {r['dataset']} | {r['method']} | {r['seed']} | {m['unknown']} | {m['value']:.4g} | "
                     f"{m['profile_cost']:.2f} | {before} | {rc} | {m['release_cost']:.2f} | {r['cost']:.2f} | "
                     + ("-" if b is None else f"{b:.2f}") + " | "
                     + ("-" if b is None else f"{100 * (r['cost'] / b - 1):+.3f} %") + f" | {r['mape_table4']:.2f} |")
        L.append("")

    # bar summary
    lb = [x for x in res["cells"] if x["method"] == "adam-lbfgs" and x["study_mape"] is not None]
    if lb:
        met = [x for x in lb if x["mape_mean"] <= x["study_mape"]]
        L += ["## The bar", "",
              f"- adam-lbfgs MAPE at or below the study's: {len(met)} of {len(lb)} cells with a study number"
              + (f" ({', '.join(x['case'] + ' ' + x['dataset'] for x in met)})." if met else "."),
              ]
        for x in lb:  # each miss with the evidence of section "Why a cell misses"
            if x["mape_mean"] > x["study_mape"]:
                nf = x["noise_free_mape"]
                L.append(f"- missed: {x['case']} {x['dataset']}, {x['mape_mean']:.2f} against {x['study_mape']:g}: "
                         f"{x['cost_at_or_below_truth']} of {x['fits']} fits at or below the truth's cost; an unbiased "
                         f"estimator's MAPE with these data {x['predicted_mape']:.1f}; "
                         + ("no noise-free fit" if nf is None else f"the noise-free fit's {nf:.2f}") + ".")
        el = [x for x in res["cells"] if x["method"] == "adam-lbfgs" and x["dataset"] in ELASTANCE_BAR]
        ok = [x for x in el if max(x["E_lv_s_median"], x["E_lv_d_median"]) <= ELASTANCE_BAR[x["dataset"]]]
        L.append(f"- adam-lbfgs LV elastance median APE within the bar (≤ 2 % D2, ≤ 5 % D3): {len(ok)} of {len(el)} cells.")
        L.append("")
    res["fits"] = [{k: v for k, v in r.items() if k != "history_mse"} for r in recs]
    return "\n".join(L) + "\n", res


def history_plots(recs: list[dict], stem: str, weights: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    for c in CASES:
        # only fits under this run's weights: an MSE under other weights is in other units
        rs = [r for r in recs if r["case"] == c and r["seed"] == 0 and r["subset"] == "paper" and r["history_mse"]
              and weights_rule(r) == weights]
        if not rs:
            continue
        dsets = [d for d in DATASETS if any(r["dataset"] == d for r in rs)]
        fig, axes = plt.subplots(1, len(dsets), figsize=(4.2 * len(dsets), 3.4), squeeze=False, sharey=True)
        for ax, d in zip(axes[0], dsets):
            for r in rs:
                if r["dataset"] == d:
                    ax.semilogy(np.arange(1, len(r["history_mse"]) + 1), r["history_mse"], label=r["method"])
            ax.set_title(f"{c} {d} (seed 0)")
            ax.set_xlabel("iteration")
            ax.grid(True, which="both", alpha=0.3)
        axes[0][0].set_ylabel("MSE (residuals in noise SDs)" if weights == "noise" else "MSE (min-max scaled)")
        axes[0][-1].legend(fontsize=8)
        fig.tight_layout()
        f = OUT / f"{stem}_history_{c}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        made.append(f.name)
    return made


def _seed_list(v: str) -> list[int]:
    """``--seed-list``'s value: comma-separated non-negative integers, each once."""
    try:
        seeds = [int(x) for x in v.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r} is not a comma-separated list of integers") from None
    if any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{v!r}: seeds must be non-negative and each given once")
    return seeds


def parser() -> argparse.ArgumentParser:
    """The command line; ``parser().parse_args([])`` is the current rules, the ones the tables
    cover by default (other benchmarks select stored fits with it and :func:`covered`)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="seed 0; adam-lbfgs and lm on D2 and D3 of every case (12 fits)")
    ap.add_argument("--seeds", type=int, default=10, help="noise seeds 0..N-1")
    ap.add_argument("--seed-list", type=_seed_list, default=None,
                    help="comma-separated noise seeds to run instead of 0..N-1 (e.g. 2,5,9: the files one rule "
                         "singles out); the tables still cover every stored seed")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--datasets", default=",".join(DATASETS))
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated; m/N = N starts fitted to the end, m/NkK = N screened, K fitted")
    ap.add_argument("--subsets", default="paper", help="paper and/or default (cvfit's sensitivity subset)")
    ap.add_argument("--start", default="mid")
    ap.add_argument("--initial-flows", default="quasi-steady", help="Q_SAT(0), Q_PAT(0) rule (cvfit estimate --initial-flows)")
    ap.add_argument("--initial-volumes", default="estimated",
                    help="chamber volumes at t = 0 (cvfit estimate --initial-volumes); `measured` writes "
                         "paper_tables_volumes-measured.md and its own history PNGs")
    ap.add_argument("--initial-p-pat", default="tied",
                    help="P_PAT(0) rule (cvfit estimate --initial-p-pat); `estimated` (eq. 28's 16 unknowns; fits "
                         "stored before that option existed count as such) writes ..._p-pat-estimated.md")
    ap.add_argument("--initial-p-sat", default="estimated",
                    help="P_SAT(0) = P_AS(0) rule (cvfit estimate --initial-p-sat; fits stored before the option "
                         "existed count as `measured`); `measured` writes ..._p-sat-measured.md")
    ap.add_argument("--weights", default="noise", choices=("noise", "range"),
                    help="residual weights (cvfit estimate --weights; fits stored before the option existed count as "
                         "`range`); `range` writes ..._weights-range.md")
    ap.add_argument("--scan", type=int, default=16, help="cvfit estimate --scan (points per unknown; 0: none; "
                    "fits stored before the option existed count as 0)")
    ap.add_argument("--valve-check", default="repair", help="cvfit estimate --valve-check (repair or report; fits "
                    "stored before the option existed count as report)")
    ap.add_argument("--profile", default="wide", help="cvfit estimate --profile (wide, all, none or names; fits "
                    "stored before the option existed count as `none`; range weights profile nothing); under noise "
                    "weights any rule but wide writes ..._profile-<rule>.md")
    ap.add_argument("--noise-free", action="store_true", help="also one noise-free fit per cell")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fresh", action="store_true", help="ignore fits stored by earlier runs")
    ap.add_argument("--tables-only", action="store_true", help="write the tables from the stored fits, run nothing")
    ap.add_argument("--reprofile", action="store_true",
                    help="a fit to run that is stored under an older profile rule, every other rule current, and "
                         "whose profiles found no lower minimum, gets only its profile stage run again at its stored "
                         "estimate (reprofile_cell); the others run in full")
    ap.add_argument("--refresh-truth-costs", action="store_true",
                    help="recompute the cost at the truth of the stored fits these tables cover with "
                         "cvfit.estimate.truth_cost (jitted, as the fits' costs are; fits stored before it have an "
                         "un-jitted one), then go on")
    return ap


def main() -> None:
    from cvfit import fit as F
    from cvfit import profile as P

    a = parser().parse_args()

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", "HEAD", "--", "cvfit"]).returncode:
        commit += "+dirty"
    cmd = " ".join(["python", "benchmarks/paper_tables.py"] + sys.argv[1:])
    tasks = []

    def add(case, ds, m, subset, seed):
        tasks.append({"case": case, "dataset": ds, "method": m, "subset": subset, "start": a.start, "seed": seed,
                      "flows": a.initial_flows, "volumes": a.initial_volumes, "p_pat": a.initial_p_pat,
                      "p_sat": a.initial_p_sat, "weights": a.weights, "commit": commit, "command": cmd, "workers": a.workers, "valve_check": a.valve_check,
                      "scan": a.scan, "profile": a.profile, "profile_inward": P.PROFILE_INWARD,
                      "profile_gate": PROFILE_GATE, "profile_release": PROFILE_RELEASE,
                      **({} if current_lbfgs_rule(m) is None else {"lbfgs_max": F.LBFGS_MAX, "lbfgs_polish": "lm"}),
                      **({} if current_fd_rule(m) is None else {"fd_step": F.FD_STEP, "fd_cost": F.FD_COST.__name__})})

    if a.quick:
        for c in CASES:
            for d in ("D2", "D3"):
                for m in ("adam-lbfgs", "lm"):
                    add(c, d, m, "paper", 0)
    else:
        for c in a.cases.split(","):
            for d in a.datasets.split(","):
                for m in a.methods.split(","):
                    for s in a.subsets.split(","):
                        seeds = (list(range(a.seeds)) if a.seed_list is None else a.seed_list) \
                            + ([None] if a.noise_free else [])
                        for seed in seeds:
                            add(c, d, m, s, seed)
    OUT.mkdir(parents=True, exist_ok=True)
    store = OUT / "paper_tables.cells.jsonl"
    done = {}
    if store.exists() and not a.fresh:
        for line in store.read_text().splitlines():
            r = json.loads(line)
            done[key(r)] = r
    elif a.fresh and store.exists():
        store.unlink()
    if a.refresh_truth_costs:  # the fits these tables cover; older rules' fits keep their values
        refresh_truth_costs({k: r for k, r in done.items() if covered(r, a)}, commit)
        store.write_text("".join(json.dumps(r) + "\n" for r in done.values()))
    todo = [] if a.tables_only else [t for t in tasks if key(t) not in done]
    cost = {"fd-adam": 6, "adam": 2}
    todo.sort(key=lambda t: -cost.get(parse_method(t["method"])[0], 1) * parse_method(t["method"])[2])
    if a.reprofile:  # the stored fit of the same key but the profile rule
        older = {key(r)[:-1]: r for r in done.values() if reprofilable(r)}
        todo = [dict(t, stored=older[key(t)[:-1]]) if key(t)[:-1] in older else t for t in todo]
        print(f"{sum('stored' in t for t in todo)} of them from a stored fit, their profiles only", flush=True)
    print(f"{len(tasks)} fits, {len(tasks) - len(todo)} stored, {len(todo)} to run on {a.workers} worker(s)", flush=True)
    t0 = time.perf_counter()
    if todo:
        with ProcessPoolExecutor(a.workers, mp_context=get_context("spawn"), initializer=_worker_init,
                                 initargs=(a.workers,)) as ex:
            futs = {ex.submit(reprofile_cell if "stored" in t else run_cell, t): t for t in todo}
            for i, f in enumerate(as_completed(futs), 1):
                t = futs[f]
                try:
                    r = f.result()
                except Exception as e:  # a failed fit is reported, not hidden
                    print(f"[{i}/{len(todo)}] {key(t)} FAILED: {e!r}", flush=True)
                    continue
                done[key(r)] = r
                with store.open("a") as fh:
                    fh.write(json.dumps(r) + "\n")
                print(f"[{i}/{len(todo)}] {r['case']} {r['dataset']} {r['method']} {r['subset']} seed {r['seed']}: "
                      f"MAPE {r['mape_table4']:.2f} E_lv_s {r['ape']['E_lv_s']:.2f} E_lv_d {r['ape']['E_lv_d']:.2f} "
                      f"cost {r['cost']:.4g} (truth {r['cost_truth']:.4g}) {r['wall_s']:.0f} s", flush=True)
    wall = time.perf_counter() - t0
    # the tables cover every stored fit of this start and flow rule (this run's and earlier runs')
    recs = [r for r in done.values() if covered(r, a)]
    superseded = [r for r in done.values() if same_rules(r, a) and not covered(r, a)]
    recs += fallback(recs, superseded, a)
    commits = sorted({r["commit"] for r in recs} | {r["reprofile"]["commit"] for r in recs if r.get("reprofile")})
    md, res = tables(recs, a, commits, wall, superseded)
    stem = ("paper_tables" + ("" if a.initial_volumes == "estimated" else f"_volumes-{a.initial_volumes}")
            + ("" if a.initial_p_pat == "tied" else f"_p-pat-{a.initial_p_pat}")
            + ("" if a.valve_check == "repair" else f"_valve-{a.valve_check}")
            + ("" if a.scan == 16 else f"_scan-{a.scan}")
            + ("" if a.initial_p_sat == "estimated" else f"_p-sat-{a.initial_p_sat}")
            + ("" if a.weights == "noise" else f"_weights-{a.weights}")
            + ("" if a.weights == "range" or a.profile == "wide" else f"_profile-{a.profile}"))
    pngs = history_plots(recs, stem, a.weights)
    md += "\nMSE histories (seed 0): " + ", ".join(f"`{p}`" for p in pngs) + "\n" if pngs else ""
    (OUT / f"{stem}.md").write_text(md)
    (OUT / f"{stem}.json").write_text(json.dumps(res, indent=1) + "\n")
    print(md)


if __name__ == "__main__":
    main()
