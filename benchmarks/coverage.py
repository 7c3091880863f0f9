"""Coverage of cvfit's 95 % confidence intervals over synthetic noise seeds.

    python benchmarks/coverage.py [--case healthy] [--dataset D2] [--seeds 50] [--method adam-lbfgs]
                                  [--start mid] [--params paper]

For each seed: ``synthesize`` -> ``run_estimate`` -> is the true value inside the 95 % interval?
Reports the coverage of every estimated unknown (E_lv_s, E_lv_d first) with a binomial 95 %
range, and writes ``benchmarks/results/coverage_<case>_<dataset>_<method>_<start>.md`` / ``.json``
(``..._volumes-measured`` with ``--initial-volumes measured``, ``..._p-pat-estimated`` with
``--initial-p-pat estimated``, ``..._p-sat-estimated`` with ``--initial-p-sat estimated`` (the
default; the runs before that option existed held P_SAT(0) and keep their names); every run
before an option existed used the older rule and is named so). Each seed also records the cost
at the truth (:func:`cvfit.estimate.truth_cost`): a
fit that ends above it stopped in a local minimum, and the coverage is reported for the seeds
at or below it too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
Z95 = 1.959963984540054


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--method", default="adam-lbfgs")
    ap.add_argument("--start", default="mid")
    ap.add_argument("--params", default="paper")
    ap.add_argument("--initial-volumes", default="estimated", help="cvfit estimate --initial-volumes")
    ap.add_argument("--initial-p-pat", default="tied", help="cvfit estimate --initial-p-pat")
    ap.add_argument("--initial-p-sat", default="estimated", help="cvfit estimate --initial-p-sat (runs stored "
                    "before the option existed: measured)")
    ap.add_argument("--weights", default="range", choices=("range", "noise"),
                    help="cvfit estimate --weights (default range: the rule every stored result ran under, so their "
                         "commands reproduce them; noise writes ..._weights-noise)")
    ap.add_argument("--rescue-starts", type=int, default=16,
                    help="cvfit estimate --rescue-starts (runs stored before the option existed: 0, written ..._rescue-0)")
    ap.add_argument("--profile", default="wide",
                    help="cvfit estimate --profile (runs stored before the option existed: none; under noise weights "
                         "any other rule writes ..._profile-<rule>)")
    ap.add_argument("--tables-from", default=None,
                    help="a results JSON of this script: rewrite its tables from the stored fits, run nothing")
    a = ap.parse_args()
    if a.tables_from:
        stored = json.loads(Path(a.tables_from).read_text())
        args = argparse.Namespace(**{"initial_volumes": "measured", "initial_p_pat": "estimated",
                                     "initial_p_sat": "measured", "weights": "range", "rescue_starts": 0,
                                     "profile": "none",
                                     **stored["args"],
                                     "tables_from": a.tables_from})
        if any("cost_truth" not in r for r in stored["runs"]):  # runs from before it was recorded
            for r in stored["runs"]:
                r["cost_truth"] = truth_cost(args, r["seed"])
            stored["cost_truth_commit"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                                         capture_output=True, text=True).stdout.strip()
        args.cost_truth_commit = stored.get("cost_truth_commit")
        write(args, stored["runs"], stored.get("wall_s"), stored["commit"])
        return

    from cvfit import registry as reg
    from cvfit.estimate import default_parameters, run_estimate
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET) if a.params == "paper" else list(default_parameters())
    case = load_case(a.case)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()  # the code that runs, read before the run
    runs = []
    t0 = time.perf_counter()
    for seed in range(a.seeds):
        pat = synthesize(case, a.dataset, seed)
        r = run_estimate(pat, params, a.method, start=a.start, volumes=a.initial_volumes, p_pat=a.initial_p_pat,
                         p_sat=a.initial_p_sat, weights=a.weights, rescue_starts=a.rescue_starts, profile=a.profile)
        cost_truth = r["cost_at_truth"]
        rs = r["rescue"]
        runs.append({"seed": seed, "cost": r["cost"], "cost_truth": cost_truth, "wall_s": r["timing_s"]["total"],
                     "goodness_of_fit": r["goodness_of_fit"],
                     "rescue": None if rs is None else {k: rs[k] for k in ("trigger", "attempts", "adopted", "cost_after")},
                     "profile": None if not r.get("profile") else {
                         k: r["profile"].get(k) for k in ("profiled", "rounds", "fits", "seconds", "final")},
                     "rows": [
            {k: row[k] for k in ("name", "estimate", "truth", "ci95", "identifiable", "ape_percent")}
            | {k: row[k] for k in ("interval", "ci95_linearised") if k in row}
            for row in r["parameters"]]})
        inside = {row["name"]: row["ci95"][0] <= row["truth"] <= row["ci95"][1] for row in r["parameters"]}
        print(f"seed {seed}: E_lv_s {'in' if inside['E_lv_s'] else 'OUT'}, E_lv_d {'in' if inside['E_lv_d'] else 'OUT'}, "
              f"cost {r['cost']:.4f} (truth {cost_truth:.4f})", flush=True)
    wall = time.perf_counter() - t0
    write(a, runs, wall, commit)


def truth_cost(a, seed: int) -> float:
    """The cost at the truth of seed ``seed``'s file, synthesised again, under the rules of ``a``
    (no fit: it depends on the data and the problem, not on the fit), for runs stored before
    ``cvfit estimate`` reported it."""
    from cvfit import registry as reg
    from cvfit.estimate import build_problem, default_parameters
    from cvfit.estimate import truth_cost as cost_at_truth
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET) if a.params == "paper" else list(default_parameters())
    pat = synthesize(load_case(a.case), a.dataset, seed)
    pr, _ = build_problem(pat, params, volumes=a.initial_volumes, p_pat=a.initial_p_pat, p_sat=a.initial_p_sat,
                          weights=a.weights)
    return cost_at_truth(pat, pr, params)


def write(a, runs, wall, commit) -> None:
    import cvfit

    names = [row["name"] for row in runs[0]["rows"]]
    n = len(runs)
    out = ROOT / "benchmarks" / "results"
    stem = (f"coverage_{a.case}_{a.dataset}_{a.method}_{a.start}"
            + ("" if a.initial_volumes == "estimated" else f"_volumes-{a.initial_volumes}")
            + ("" if a.initial_p_pat == "tied" else f"_p-pat-{a.initial_p_pat}")
            # the files of the runs before --initial-p-sat existed (measured) keep their names
            + ("" if a.initial_p_sat == "measured" else f"_p-sat-{a.initial_p_sat}")
            + ("" if a.weights == "range" else f"_weights-{a.weights}")
            # a rescue needs a failed goodness-of-fit test, so only under noise weights can it change a fit
            + ("" if a.weights == "range" or a.rescue_starts == 16 else f"_rescue-{a.rescue_starts}")
            # profiles need noise weights; the files of the runs before --profile existed (none) keep their names
            + ("" if a.weights == "range" or a.profile == "none" else f"_profile-{a.profile}"))
    if wall is None and (out / f"{stem}.md").exists():  # a rewrite keeps the run's wall time
        import re

        m = re.search(r"· ([0-9.]+) min\.", (out / f"{stem}.md").read_text())
        wall = None if m is None else 60 * float(m.group(1))
    lines = [f"# Coverage of 95 % intervals: {a.case}, {a.dataset}, {a.method} from `{a.start}`, params `{a.params}`, initial volumes `{a.initial_volumes}`, P_PAT(0) `{a.initial_p_pat}`, P_SAT(0) `{a.initial_p_sat}`, weights `{a.weights}`", "",
             f"Command: `python benchmarks/coverage.py --case {a.case} --dataset {a.dataset} --seeds {a.seeds} "
             f"--method {a.method} --start {a.start} --params {a.params} --initial-volumes {a.initial_volumes} --initial-p-pat {a.initial_p_pat} --initial-p-sat {a.initial_p_sat} --weights {a.weights} --rescue-starts {a.rescue_starts} --profile {a.profile}` · commit {commit} · {platform.machine()} "
             f"{os.cpu_count()} cores · cvfit {cvfit.__version__} · "
             + (f"{wall / 60:.1f} min." if wall is not None else "wall time not stored.")
             + (f" Tables rewritten from `{Path(a.tables_from).name}` by `benchmarks/coverage.py --tables-from`."
                if getattr(a, "tables_from", None) else "")
             + (f" The costs at the truth were added at {a.cost_truth_commit} (the fits predate them)."
                if getattr(a, "cost_truth_commit", None) else ""), "",
             f"A well-calibrated 95 % interval covers the truth in 95 % of seeds; with {n} seeds a coverage "
             f"between {100 * max(0, 0.95 - 1.96 * np.sqrt(0.95 * 0.05 / n)):.0f} % and "
             f"{100 * min(1, 0.95 + 1.96 * np.sqrt(0.95 * 0.05 / n)):.0f} % is consistent with that.", "",
             "Calibration: `bias` = mean signed error (estimate / truth − 1) over the seeds, `error SD` = its "
             "SD, `stated SD` = the mean of the intervals' SDs (half-width / 1.96, relative to the truth); "
             "for calibrated intervals of an unbiased estimate, bias ≈ 0 (± error SD / √seeds) and "
             "error SD ≈ stated SD.", "",
             "| unknown | coverage % | median APE % | median relative half-width % | flagged in % of seeds "
             "| bias % | error SD % | stated SD % |",
             "|---|---|---|---|---|---|---|---|"]
    good = [r for r in runs if "cost_truth" in r and r["cost"] <= r["cost_truth"] * (1 + 1e-4)]
    if all("cost_truth" in r for r in runs):
        lines[-2:-2] = [f"Local minima: {n - len(good)} of {n} fits ended above the cost at the truth. "
                        f"`coverage % (cost ≤ truth)` counts only the other {len(good)}.", ""]
        lines[-2] = lines[-2].replace("| stated SD % |", "| stated SD % | coverage % (cost ≤ truth) |")
        lines[-1] += "---|"
    if any(r.get("goodness_of_fit") for r in runs):
        rescued = [r for r in runs if r.get("rescue")]
        p = [r["goodness_of_fit"]["p_value"] for r in runs]
        lines[-2:-2] = [f"Goodness of fit (chi-square, `cvfit estimate`'s `goodness_of_fit`): p from {min(p):.2g} to "
                        f"{max(p):.2g}; {sum(not r['goodness_of_fit']['passed'] for r in runs)} of {n} reported fits "
                        f"fail it. Rescued (the `--start` fit failed it): {len(rescued)} of {n}"
                        + (": " + "; ".join(
                            f"seed {r['seed']} {r['rescue']['trigger']['cost']:.1f} (p {r['rescue']['trigger']['p_value']:.1g})"
                            f" -> {r['cost']:.1f} after {len(r['rescue']['attempts'])} fit(s), {r['wall_s']:.0f} s"
                            for r in rescued) if rescued else "") + ".", ""]
    profiled = [r for r in runs if r.get("profile") and r["profile"].get("profiled") is not None]
    if profiled:
        moved = [r for r in profiled if any(x.get("lower_minimum") and x["lower_minimum"]["adopted"]
                                            for x in r["profile"].get("rounds") or [])]
        any_profiled = sum(any(x["profiled"] for x in r["profile"].get("rounds") or []) for r in profiled)
        lines[-2:-2] = [f"Profiles (`cvfit estimate --profile {a.profile}`): {any_profiled} "
                        f"of {n} fits profiled at least one unknown, {sum(r['profile'].get('fits') or 0 for r in profiled)} profile fits, "
                        f"{np.mean([r['profile'].get('seconds') or 0.0 for r in profiled]):.1f} s a file on average. A profile found a lower "
                        f"minimum and the estimate moved there in {len(moved)} of {n}"
                        + (": " + "; ".join(f"seed {r['seed']} ("
                                            + ", ".join(f"{x['lower_minimum']['unknown']} {x['cost']:.1f} -> "
                                                        f"{x['lower_minimum']['refit_cost']:.1f}"
                                                        for x in r["profile"].get("rounds") or [] if x.get("lower_minimum"))
                                            + ")" for r in moved) if moved else "")
                        + ". `profiled in % of seeds`: the seeds whose reported interval is the profile's.", ""]
        lines[-2] = lines[-2].replace("| flagged in % of seeds |", "| flagged in % of seeds | profiled in % of seeds |")
        lines[-1] += "---|"
    cover = {}
    for i, nme in enumerate(names):
        rows = [r["rows"][i] for r in runs]
        inside = [row["ci95"][0] <= row["truth"] <= row["ci95"][1] for row in rows]
        cover[nme] = float(np.mean(inside))
        hw = [100 * (row["ci95"][1] - row["ci95"][0]) / 2 / abs(row["estimate"]) for row in rows]
        err = np.array([100 * (row["estimate"] / row["truth"] - 1) for row in rows])
        sd = np.array([100 * (row["ci95"][1] - row["ci95"][0]) / 2 / Z95 / abs(row["truth"]) for row in rows])
        lines.append(f"| {nme} | {100 * cover[nme]:.0f} | {np.median([row['ape_percent'] for row in rows]):.2f} | "
                     f"{np.median(hw):.1f} | {100 * np.mean([not row['identifiable'] for row in rows]):.0f} | "
                     + (f"{100 * np.mean([row.get('interval') == 'profile' for row in rows]):.0f} | " if profiled else "")
                     + f"{err.mean():+.2f} | {err.std(ddof=1):.2f} | {sd.mean():.2f} |"
                     + ((f" {100 * np.mean([r['rows'][i]['ci95'][0] <= r['rows'][i]['truth'] <= r['rows'][i]['ci95'][1] for r in good]):.0f} |"
                         if good else " – |") if all("cost_truth" in r for r in runs) else ""))
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (out / f"{stem}.json").write_text(json.dumps({"commit": commit, "args": {k: v for k, v in vars(a).items() if k not in ("tables_from", "cost_truth_commit")},
                                                 **({"cost_truth_commit": a.cost_truth_commit}
                                                    if getattr(a, "cost_truth_commit", None) else {}),
                                                 "wall_s": wall, "coverage": cover, "runs": runs}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
