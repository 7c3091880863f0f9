"""Profile-likelihood intervals of unknowns the `--profile wide` rule left linearised, at stored fits.

    python benchmarks/profile_stored.py --case healthy --dataset D1 --method adam-lbfgs --seeds 5,6,9 --unknowns C_SAT

For each seed, the fit stored in ``benchmarks/results/paper_tables.cells.jsonl`` under the current
rules (``paper_tables.py``'s defaults: noise weights, `--profile wide`, …; its ``covered``) is
rebuilt from its estimate (its cost recomputed by a plain solve at 1/100 of the fit's tolerance,
:func:`cvfit.estimate.accurate_cost`, and printed beside the stored one), its linearised
intervals are computed again (:func:`cvfit.estimate.at_estimate`), and each named unknown is
profiled as ``cvfit estimate --profile NAME`` would profile it, its rises measured from the
stored fit's own cost as ``cvfit estimate``'s are from the fit's
(:func:`cvfit.profile.profile_unknown`, the interval widened by the measured inputs held in the
fit as the report widens it; no refit). Prints and writes
``benchmarks/results/profile_stored_<case>_<dataset>_<method>.md``: the linearised and the
profile interval, whether each holds the truth, the profile's points (value, rise of the cost
above the estimate's) and the unknown's larger correlations. Use it to ask whether an unknown
whose linearised interval is narrow (so `wide` does not profile it) is as well determined as
that interval says.
"""

from __future__ import annotations

import argparse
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
#: The current rules (paper_tables.py's defaults): the stored fits this script profiles.
RULES = PT.parser().parse_args([])


def near_bounds(zlim: float) -> None:
    """Print, per (case, dataset, method), how many stored noise-weighted `--profile wide` fits
    have one of eq. 28's twelve parameters within ``zlim`` (scaled) of a bound at the estimate
    (the initial pressures and volumes are not counted), and which parameters."""
    from collections import Counter

    from cvfit import registry as reg

    bounds = {p.name: (p.lower, p.upper) for p in reg.PARAMETERS}
    near, total, names = Counter(), Counter(), Counter()
    for line in STORE.read_text().splitlines():
        r = json.loads(line)
        if r.get("subset") != "paper" or r.get("seed") is None or not PT.covered(r, RULES):
            continue
        k = (r["case"], r["dataset"], r["method"])
        total[k] += 1
        at = [n for n, v in r["estimate"].items() if n in bounds
              and min(v - bounds[n][0], bounds[n][1] - v) < zlim * (bounds[n][1] - bounds[n][0])]
        near[k] += bool(at)
        names.update(at)
    print(f"| case | dataset | method | fits with a parameter within {zlim:g} of a bound |\n|---|---|---|---|")
    for k in sorted(total):
        print(f"| {k[0]} | {k[1]} | {k[2]} | {near[k]}/{total[k]} |")
    print("parameters:", ", ".join(f"{n} {c}" for n, c in names.most_common()))


def stored_under(r: dict, release: str | None) -> bool:
    """Whether stored fit ``r`` is one this script profiles: under the current rules
    (``paper_tables.covered``), or, with ``release`` (``none`` / ``lm``), an adam / fd-adam fit
    stored under that older release rule and otherwise the current ones."""
    if release is None:
        return PT.covered(r, RULES)
    rel = {"none": None, "lm": "lm"}[release]
    return (r.get("profile_release") == rel and PT.release_unseen(r)
            and PT.covered({**r, "profile_release": PT.PROFILE_RELEASE}, RULES))


def main() -> None:
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import profile as P

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--dataset", default="D1")
    ap.add_argument("--method", default="adam-lbfgs")
    ap.add_argument("--seeds", default="5,6,9", help="comma-separated")
    ap.add_argument("--unknowns", default="C_SAT", help="comma-separated names")
    ap.add_argument("--inward", type=float, default=None,
                    help="cvfit.profile.PROFILE_INWARD for these profiles (default: cvfit's, 0.02; 0: each profile "
                         "point fitted from its start only, cvfit's profile before the changelog's seventeenth "
                         "round; another value writes ..._inward-<z>.md)")
    ap.add_argument("--near-bounds", type=float, default=None, metavar="Z",
                    help="only count, per (case, dataset, method), the stored noise-weighted `--profile wide` fits "
                         "with one of eq. 28's twelve parameters within Z (scaled) of a bound at the estimate "
                         "(where --inward Z acts first) and print them")
    ap.add_argument("--release", default=None, choices=("none", "lm"),
                    help="profile the adam / fd-adam fits stored under an older release rule "
                         "(paper_tables.release_unseen: none, before the forty-first round; lm, 0b4d812's) "
                         "instead of the current ones; writes ..._release-<rule>.md")
    a = ap.parse_args()
    if a.near_bounds is not None:
        near_bounds(a.near_bounds)
        return
    inward = P.PROFILE_INWARD if a.inward is None else a.inward
    seeds = [int(s) for s in a.seeds.split(",")]
    unknowns = a.unknowns.split(",")
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    stored = {}
    for line in STORE.read_text().splitlines():
        r = json.loads(line)
        if (r["case"], r["dataset"], r["method"], r.get("subset")) == (a.case, a.dataset, a.method, "paper") \
                and r.get("seed") in seeds and stored_under(r, a.release):
            stored[r["seed"]] = r
    missing = [s for s in seeds if s not in stored]
    if missing:
        raise SystemExit(f"no stored fit under {'the current rules' if a.release is None else 'release rule ' + a.release} for seeds {missing} of {a.case} {a.dataset} {a.method}")
    L = [f"# Profiles at stored fits: {a.case} {a.dataset} {a.method}", "",
         f"Command: `python benchmarks/profile_stored.py --case {a.case} --dataset {a.dataset} --method {a.method} "
         f"--seeds {a.seeds} --unknowns {a.unknowns}{'' if a.inward is None else f' --inward {a.inward:g}'}{'' if a.release is None else f' --release {a.release}'}` · commit {commit} · {platform.machine()} {os.cpu_count()} "
         "cores. Method: the script's docstring (each stored estimate rebuilt, the named unknowns profiled as "
         "`cvfit estimate --profile NAME` would, no refit).", "",
         "| seed | unknown | stored cost | rebuilt cost | estimate | truth | linearised 95 % | holds | profile 95 % | "
         "holds | profile fits | s | unknowns within 1e-3 (scaled) of a bound | correlations > 0.5 |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    points = []
    t_all = time.perf_counter()
    for s in seeds:
        r = stored[s]
        pat, params, pr, ic, names, theta, z = PT.at_stored(r)
        lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
        # the rises are measured from the fit's own cost, as cvfit estimate measures them (the
        # profile points' costs come from fits too); a plain solve at the fit's tolerance is off
        # by up to ~1 % at these estimates (cvfit.estimate.PLAIN_TOL_FACTOR), which moved the
        # baseline by up to 8.4 here before this script used the stored cost
        c = float(r["cost"])
        c_rebuilt = float(E.accurate_cost(jnp.asarray(z), pr))
        _, unc = E.at_estimate(pat, pr, names, theta, z, ic)
        at_bound = [n for n, zz in zip(names, z) if min(zz, 1 - zz) < 1e-3]
        for u in unknowns:
            i = names.index(u)
            t = time.perf_counter()
            pf = P.profile_unknown(pr, z, c, i, (unc.ci_low[i], unc.ci_high[i]), u,
                                   inward=inward)
            dt = time.perf_counter() - t
            tv = float(r["truth"][u])
            lin = (float(unc.ci_low[i]), float(unc.ci_high[i]))
            # the interval cvfit estimate reports: the profile's, widened by the measured inputs
            row = {"estimate": float(theta[i]), "ci95": list(lin), "flags": []}
            E._profiled_row(row, pf, float(lo[i]), float(hi[i]), float(unc.sd_inputs[i]))
            prof = tuple(row["ci95"])
            corr = ", ".join(f"{names[j]} {unc.correlation[i, j]:+.2f}" for j in range(len(names))
                             if j != i and np.isfinite(unc.correlation[i, j]) and abs(unc.correlation[i, j]) > 0.5)
            line = (f"| {s} | {u} | {r['cost']:.4f} | {c_rebuilt:.4f} | {theta[i]:.4g} | {tv:.4g} | ({lin[0]:.4g}, {lin[1]:.4g}) | "
                   f"{'yes' if lin[0] <= tv <= lin[1] else 'no'} | ({prof[0]:.4g}, {prof[1]:.4g}) | "
                   f"{'yes' if prof[0] <= tv <= prof[1] else 'no'} | {pf.lower.fits + pf.upper.fits} | {dt:.1f} | "
                   f"{', '.join(at_bound) or '-'} | {corr or '-'} |")
            print(line, flush=True)
            L.append(line)
            pts = [*zip(pf.lower.values[::-1], pf.lower.rises[::-1]), (float(theta[i]), 0.0),
                   *zip(pf.upper.values, pf.upper.rises)]
            better = pf.lower.better or pf.upper.better
            points.append(f"- seed {s}, {u}: " + ", ".join(f"{v:.4g} ({q:+.2f})" for v, q in pts)
                          + ("" if better is None else f"; a point below the estimate's cost at {better[0]:.4g}"))
    L += ["", "Profile points, value (rise of the cost above the estimate's; an interval ends where the rise "
          f"crosses {P.PROFILE_DELTA:.3f}):", "", *points, "", f"Wall time {time.perf_counter() - t_all:.0f} s."]
    tag = ("" if inward == P.PROFILE_INWARD else f"_inward-{inward:g}") + ("" if a.release is None else f"_release-{a.release}")
    out = ROOT / "benchmarks" / "results" / f"profile_stored_{a.case}_{a.dataset}_{a.method}{tag}.md"
    out.write_text("\n".join(L) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
