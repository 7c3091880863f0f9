"""What `--profile check` adds to `--profile wide` at stored fits: its checks, the profiles they call for, coverage.

    python benchmarks/profile_check.py --cases healthy,aortic_stenosis,mitral_regurgitation --dataset D1 --method lm

For each seed, the fit stored in ``benchmarks/results/paper_tables.cells.jsonl`` under the current
rules (``paper_tables.py``'s defaults: noise weights, `--profile wide`; its ``covered``) is rebuilt
from its estimate and its linearised intervals computed again (:func:`cvfit.estimate.at_estimate`).
Every unknown the stored fit did not profile is checked as ``cvfit estimate --profile check``
checks it (:func:`cvfit.profile.check_unknown`, from the stored cost, at 1.96 x the SD due to the
data alone), and profiled (:func:`cvfit.profile.profile_unknown`, the interval widened by the
measured inputs as the report widens it) where an end's rise leaves the band without a jump (a
rise above ``PROFILE_STOP``: such an end stays the linearised one). That is what `check` gives at
that estimate where no check point lies below the estimate's cost (the `wide` profiles come
first and are the stored ones; a point below would move the estimate: listed, not followed).
Prints and writes ``benchmarks/results/profile_check_<dataset>_<method>.md`` (+ ``.json``): each
failed check (rises at the two ends, the linearised and the profile interval, whether each holds
the truth), how often each unknown's reported interval holds the truth under `wide` (stored) and
under `check`, and the time the checks and their profiles take a fit.

The point fits get ``cvfit estimate``'s valve repair (:func:`cvfit.estimate.valve_repair_point`,
since the thirty-eighth round; results ``..._point-repair.md``); ``--point-repair off`` fits them
as before it (``profile_check_<dataset>_<method>.md``). ``--wide-again`` also runs the stored
fit's `wide` profiles again under the current code, their intervals beside the stored ones
(``--wide-only``: those alone, no checks): whether the stored tables are what the code gives now.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paper_tables as PT  # noqa: E402

STORE = ROOT / "benchmarks" / "results" / "paper_tables.cells.jsonl"
RULES = PT.parser().parse_args([])


def holds(ci, truth) -> bool:
    return bool(ci[0] <= truth <= ci[1])


def check_fit(r: dict, point_repair: bool = True, wide_again: bool = False, wide_only: bool = False) -> dict:
    """The `check` rule's additions at stored fit ``r`` (the module docstring). ``point_repair``:
    each check and profile point fitted again from a valve repair where its end has an
    atrioventricular valve wrong at t = 0 (:func:`cvfit.estimate.valve_repair_point`, what
    ``cvfit estimate`` does under its default ``--valve-check repair``); ``wide_again``: the stored
    fit's `wide` profiles run again too, their reported intervals beside the stored ones;
    ``wide_only``: those alone, no checks."""
    from cvfit import estimate as E
    from cvfit import profile as P
    from cvfit import uncertainty as U

    pat, params, pr, ic, names, theta, z = PT.at_stored(r)
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    repair = functools.partial(E.valve_repair_point, pat) if point_repair else None
    t0 = time.perf_counter()
    _, unc = E.at_estimate(pat, pr, names, theta, z, ic)
    rows, wide = [], []
    t_checks = t_prof = t_wide = 0.0
    for i, n in enumerate(names):
        def profiled(ci95):
            """Unknown i profiled as cvfit estimate profiles it, and its output row from ``ci95``."""
            pf = P.profile_unknown(pr, z, r["cost"], i, (unc.ci_low[i], unc.ci_high[i]), n, repair=repair)
            out = {"estimate": float(theta[i]), "ci95": list(ci95), "flags": []}
            E._profiled_row(out, pf, float(lo[i]), float(hi[i]), float(unc.sd_inputs[i]))
            return pf, out

        if r["interval"][n] == "profile" and wide_again:
            pf, out = profiled([float(unc.ci_low[i]), float(unc.ci_high[i])])
            t_wide += pf.seconds
            wide.append({"unknown": n, "stored": list(r["ci95"][n]), "again": out["ci95"],
                         "repair_fits": pf.lower.repair_fits + pf.upper.repair_fits,
                         "fits": pf.lower.fits + pf.upper.fits, "seconds": pf.seconds,
                         "better": None if pf.better is None else [pf.better[0], pf.better[1]]})
        if r["interval"][n] == "profile" or not np.isfinite(unc.sd[i]) or wide_only:
            continue
        sd_data = float(np.sqrt(max(unc.sd[i] ** 2 - unc.sd_inputs[i] ** 2, 0.0)))
        ck = P.check_unknown(pr, z, r["cost"], i, U.Z95 * sd_data, n, repair=repair)
        t_checks += ck.seconds
        row = {"unknown": n, "rises": list(ck.rises), "agrees": ck.agrees, "jump": list(ck.jumps),
               "repair_fits": ck.repair_fits, "linearised": r["ci95"][n],
               "truth": r["truth"][n], "better": None if ck.better is None else [ck.better[0], ck.better[1]]}
        if ck.profile and ck.better is None:
            pf, out = profiled(r["ci95"][n])
            t_prof += pf.seconds
            profile_only = list(out["ci95"])
            E._checked_row(out, ck)  # an end where the cost jumped stays linearised
            row.update(profile=profile_only, reported=out["ci95"], profile_fits=pf.lower.fits + pf.upper.fits,
                       profile_repair_fits=pf.lower.repair_fits + pf.upper.repair_fits,
                       better_in_profile=None if pf.better is None else [pf.better[0], pf.better[1]])
        rows.append(row)
    return {"case": r["case"], "dataset": r["dataset"], "method": r["method"], "seed": r["seed"], "cost": r["cost"],
            "checks": rows, "ci95_wide": {n: list(r["ci95"][n]) for n in names},
            "truth": {n: r["truth"][n] for n in names}, "checks_s": t_checks, "profiles_s": t_prof,
            "point_repair": point_repair, "wide_again": wide if wide_again else None, "wide_again_s": t_wide,
            "wall_s": time.perf_counter() - t0}


def check_ci(res: dict) -> dict:
    """The intervals `check` reports at fit ``res``: the stored ones, and where a check called for
    a profile, the profile's ends (the linearised end where the cost jumped)."""
    ci = dict(res["ci95_wide"])
    for x in res.get("wide_again") or []:  # the `wide` profiles run again: their intervals
        ci[x["unknown"]] = x["again"]
    for x in res["checks"]:
        if x.get("reported"):
            ci[x["unknown"]] = x["reported"]
    return ci


def report(results: list, a) -> str:
    """The markdown report of the fits checked so far (each fit carries the commit that checked it)."""
    names = list(results[0]["truth"])
    commits = {}
    for res in results:
        commits[res["commit"]] = commits.get(res["commit"], 0) + 1
    by_commit = ", ".join(f"{c} ({k} fits)" for c, k in commits.items())
    flags = (("" if a.point_repair == "on" else " --point-repair off") + (" --wide-again" if a.wide_again else "")
             + (" --wide-only" if a.wide_only else "") + (" --skip-missing" if a.skip_missing else ""))
    L = [f"# `--profile check` at the stored `wide` fits: {a.dataset} {a.method}", "",
         f"Command: `python benchmarks/profile_check.py --cases {a.cases} --dataset {a.dataset} --method {a.method} "
         f"--seeds {a.seeds}{flags}` (`--resume` keeps the fits already in the .json and runs the rest) · "
         f"{len(results)} fits done · commit {by_commit} · {platform.machine()} {os.cpu_count()} cores. Method: the "
         "script's docstring (each stored estimate rebuilt; the unknowns `wide` left linearised checked at the "
         "ends of their data-only linearised interval and profiled where the cost's rise there is outside "
         "0.5-2 x 3.84). "
         + ("Each check and profile point whose fit ends with an atrioventricular valve more than 4 noise SDs off "
            "its first Doppler sample at t = 0 is fitted again from a valve repair, the lower cost kept "
            "(`cvfit.estimate.valve_repair_point`, as `cvfit estimate` does)." if a.point_repair == "on" else
            "Point fits without the valve repair (`--point-repair off`: cvfit before the thirty-eighth round).")
         + (" The stored fit's `wide` profiles are run again too (`--wide-again`; the `check` column then uses "
            "their intervals)." if a.wide_again and not a.wide_only else
            " Only the stored fit's `wide` profiles are run again (`--wide-only`: no checks, so the `check` column "
            "is `wide` under the current code)." if a.wide_only else ""), "",
         "## Checks that failed", "",
         "| case | seed | unknown | rises at the ends | truth | linearised 95 % | holds | profile 95 % | holds | reported 95 % | holds |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    n_checks = n_failed = 0
    betters = []
    for res in results:
        for x in res["checks"]:
            n_checks += 1
            if x["better"] or x.get("better_in_profile"):
                betters.append((res["case"], res["seed"], x["unknown"], x["better"] or x["better_in_profile"]))
            if x["agrees"]:
                continue
            n_failed += 1
            rs = " / ".join("failed" if not np.isfinite(d) else f"{d:.2f}" for d in x["rises"])
            lin, pro = x["linearised"], x.get("profile")
            L.append(f"| {res['case']} | {res['seed']} | {x['unknown']} | {rs} | {x['truth']:.4g} | "
                     f"({lin[0]:.4g}, {lin[1]:.4g}) | {'yes' if holds(lin, x['truth']) else 'no'} | "
                     + ("- | - |" if pro is None else f"({pro[0]:.4g}, {pro[1]:.4g}) | {'yes' if holds(pro, x['truth']) else 'no'} |")
                     + (" linearised | - |" if not x.get("reported") else
                        f" ({x['reported'][0]:.4g}, {x['reported'][1]:.4g}) | {'yes' if holds(x['reported'], x['truth']) else 'no'} |"))
    L += ["", f"{n_failed} of {n_checks} checks failed over {len(results)} fits."]
    if betters:
        L += ["", "Points below the estimate's cost (would move the estimate; not followed here): "
              + "; ".join(f"{c} seed {s} {u} at {b[0]:.4g}, cost {b[1]:.5g}" for c, s, u, b in betters)]
    rf = [x.get("repair_fits", 0) for res in results for x in res["checks"]]
    if a.point_repair == "on":
        L += ["", f"Valve-repair refits of check points: {sum(rf)} (at {sum(1 for n in rf if n)} of {len(rf)} checks)."]
    again = [(res, x) for res in results for x in res.get("wide_again") or []]
    if again:
        L += ["", "## The `wide` profiles run again", "",
              "| case | seed | unknown | truth | stored 95 % | again 95 % | repair refits | fits |", "|---|---|---|---|---|---|---|---|"]
        for res, x in again:
            L.append(f"| {res['case']} | {res['seed']} | {x['unknown']} | {res['truth'][x['unknown']]:.4g} | "
                     f"({x['stored'][0]:.5g}, {x['stored'][1]:.5g}) | ({x['again'][0]:.5g}, {x['again'][1]:.5g}) | "
                     f"{x['repair_fits']} | {x['fits']} |")
        rel = [max(abs(u - w) / max(abs(w), 1e-300) for u, w in zip(x["again"], x["stored"])) for _, x in again]
        wid = [max(abs(u - w) for u, w in zip(x["again"], x["stored"])) / (x["stored"][1] - x["stored"][0])
               for _, x in again]
        same = sum(d <= 1e-3 for d in rel)
        L += ["", f"{same} of {len(again)} intervals within 1e-3 (relative, each end) of the stored ones (largest "
              f"difference {max(rel):.2g}; of the stored interval's width, {100 * max(wid):.2f} %); repair refits in "
              f"{sum(1 for _, x in again if x['repair_fits'])} of {len(again)} profiles; "
              f"{np.mean([res['wide_again_s'] for res in results]):.1f} s a fit."]
    L += ["", "## How often the reported 95 % interval holds the truth", "",
          "| unknown | `wide` (stored) | `check` |", "|---|---|---|"]
    for n in names:
        w = sum(holds(res["ci95_wide"][n], res["truth"][n]) for res in results)
        k = sum(holds(check_ci(res)[n], res["truth"][n]) for res in results)
        L.append(f"| {n} | {w}/{len(results)} | {k}/{len(results)} |")
    cs = [res["checks_s"] for res in results]
    ps = [res["profiles_s"] for res in results]
    L += ["", f"Checks {np.mean(cs):.1f} s a fit ({min(cs):.1f}-{max(cs):.1f}), the profiles they called for "
          f"{np.mean(ps):.1f} s a fit ({min(ps):.1f}-{max(ps):.1f}); {sum(res['wall_s'] for res in results):.0f} s "
          "in all (each fit's rebuild, checks and profiles)."]
    return "\n".join(L) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="healthy,aortic_stenosis,mitral_regurgitation")
    ap.add_argument("--dataset", default="D1")
    ap.add_argument("--method", default="lm")
    ap.add_argument("--seeds", default="0,1,2,3,4,5,6,7,8,9", help="comma-separated")
    ap.add_argument("--report-only", action="store_true", help="rewrite the .md from the stored .json, run nothing")
    ap.add_argument("--resume", action="store_true",
                    help="keep the fits already in the .json (each with the commit that checked it), run the rest")
    ap.add_argument("--point-repair", choices=("on", "off"), default="on",
                    help="on (cvfit's default): a check or profile point whose fit ends with a valve wrong at t = 0 "
                         "is fitted again from a valve repair; off: cvfit before the thirty-eighth round (its "
                         "results: profile_check_<dataset>_<method>.md, without the _point-repair suffix)")
    ap.add_argument("--wide-again", action="store_true",
                    help="run the stored fit's `wide` profiles again too (their intervals beside the stored ones)")
    ap.add_argument("--skip-missing", action="store_true",
                    help="leave out the (case, seed)s with no stored fit under the current rules instead of stopping")
    ap.add_argument("--wide-only", action="store_true",
                    help="run only the `wide` profiles again (implies --wide-again), no checks")
    a = ap.parse_args()
    stem = ROOT / "benchmarks" / "results" / (f"profile_check_{a.dataset}_{a.method.replace('/', '-')}"
                                              + ("_point-repair" if a.point_repair == "on" else "")
                                              + ("_wide-only" if a.wide_only else "_wide-again" if a.wide_again else ""))
    if a.report_only:
        d = json.loads(stem.with_suffix(".json").read_text())
        stem.with_suffix(".md").write_text(report(_fits(d), a))
        print(stem.with_suffix(".md").read_text())
        return
    cases, seeds = a.cases.split(","), [int(s) for s in a.seeds.split(",")]
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    stored = {}
    for line in STORE.read_text().splitlines():
        r = json.loads(line)
        if (r["case"] in cases and (r["dataset"], r["method"], r.get("subset")) == (a.dataset, a.method, "paper")
                and r.get("seed") in seeds and PT.covered(r, RULES)):
            stored[(r["case"], r["seed"])] = r
    missing = [(c, s) for c in cases for s in seeds if (c, s) not in stored]
    if missing and a.skip_missing:
        print(f"no stored fit under the current rules for {missing}: left out", flush=True)
    elif missing:
        raise SystemExit(f"no stored fit under the current rules for {missing} ({a.dataset} {a.method})")
    done = {}
    if a.resume and stem.with_suffix(".json").exists():
        done = {(f["case"], f["seed"]): f for f in _fits(json.loads(stem.with_suffix(".json").read_text()))}
    results = []
    for c in cases:
        for s in seeds:
            if (c, s) not in stored:
                continue
            if (c, s) in done:
                results.append(done[(c, s)])
                continue
            res = check_fit(stored[(c, s)], a.point_repair == "on", a.wide_again or a.wide_only, a.wide_only)
            res["commit"] = commit
            results.append(res)
            failed = [x["unknown"] for x in res["checks"] if not x["agrees"]]
            print(f"{c} seed {s}: {len(res['checks'])} checked, failed {failed or '-'}, {res['wall_s']:.0f} s",
                  flush=True)
            # written after every fit (with the kept ones), so that a run cut short leaves what it finished
            stem.with_suffix(".json").write_text(json.dumps({"fits": results}, indent=1) + "\n")
            stem.with_suffix(".md").write_text(report(results, a))
    print(report(results, a))
    print(f"wrote {stem.with_suffix('.md').relative_to(ROOT)}")


def _fits(d: dict) -> list:
    """The fits of a stored .json, each with its commit (a file of one commit names it once, at the top)."""
    return [{"commit": d.get("commit"), **f} if "commit" not in f else f for f in d["fits"]]


if __name__ == "__main__":
    main()
