"""Does the identifiability of an unknown left at a bound say whether its release will pay?

    python benchmarks/release_identifiability.py [--rerun aortic_stenosis:D3:7:lm,aortic_stenosis:D2:3:lm,aortic_stenosis:D3:9:lm]

The release (``cvfit estimate``'s ``scan.releases``, docs/model.md 22g) refits an unknown left
within 1e-3 (scaled) of a bound from the middle of its bounds. On healthy D1 it takes about
half of a fit's time and has never lowered the cost by more than 1e-3. A rule that skipped
the unknowns the data do not fix would have to keep the releases that pay. This script
measures, for every release of the stored noise-weighted fits of
``benchmarks/results/paper_tables.cells.jsonl``, the unknown's SD in scaled units (its interval
SD over its bound range, :func:`cvfit.estimate.at_estimate`) at the point it was released from:

- where no release of the fit was adopted, that point is the stored estimate;
- for the fits named by ``--rerun`` (case:dataset:seed:method, from `mid`, the rules of the
  stored fits, no rescue), the fit is run again and the point is taken from the release's
  refit (the estimate with the released unknown at the middle of its bounds, put back);
- the other adopted releases are listed with the SD at the stored (released) estimate, marked.

Writes ``benchmarks/results/release_identifiability.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def problem(case: str, dataset: str, seed: int):
    from cvfit import registry as reg
    from cvfit import estimate as E
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    pat = synthesize(load_case(case), dataset, seed)
    params = list(reg.PAPER_SUBSET)
    pr, ic = E.build_problem(pat, params, volumes="estimated", p_pat="tied", p_sat="estimated", weights="noise")
    return pat, params, pr, ic, E.unknown_names(params, pr)


def sd_z(pat, pr, ic, names, z) -> np.ndarray:
    """Each unknown's interval SD over its bound range at scaled point ``z``."""
    from cvfit import estimate as E

    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    z = np.clip(np.asarray(z, float), E.Z_EPS, 1 - E.Z_EPS)
    _, unc = E.at_estimate(pat, pr, names, lo + z * (hi - lo), z, ic)
    return np.asarray(unc.sd) / (hi - lo)


def rerun(case: str, dataset: str, seed: int, method: str) -> list[dict]:
    """The fit again, each release's starting point caught from its refit."""
    from cvfit import estimate as E

    pat, params, pr, ic, names = problem(case, dataset, seed)
    starts, orig = [], E.refit_last_stage

    def spy(pr_, z0, method_, progress=None, batch="parallel"):
        starts.append(np.array(z0, float))
        return orig(pr_, z0, method_, progress, batch)

    E.refit_last_stage = spy
    try:
        r = E.run_estimate(pat, params, method, start="mid", seed=0, rescue_starts=0)
    finally:
        E.refit_last_stage = orig
    out = []
    for x in r["scan"]["releases"]:
        i = names.index(x["unknown"])
        z = next(z for z in starts if z[i] == E.RELEASE_TO)  # the release's refit starts there
        z = z.copy()
        z[i] = x["scaled_from"]
        out.append({**x, "sd_z": float(sd_z(pat, pr, ic, names, z)[i]), "at": "the release's starting point (rerun)"})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rerun", default="aortic_stenosis:D3:7:lm,aortic_stenosis:D2:3:lm,aortic_stenosis:D3:9:lm")
    a = ap.parse_args()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    reruns = {tuple(s.split(":")[:3]) + (s.split(":")[3],) for s in a.rerun.split(",") if s}
    rows = []
    for line in (RESULTS / "paper_tables.cells.jsonl").read_text().splitlines():
        r = json.loads(line)
        rel = (r.get("scan_summary") or {}).get("releases") or []
        if r.get("weights") != "noise" or r["seed"] is None or r["subset"] != "paper" or not rel:
            continue
        tag = (r["case"], r["dataset"], str(r["seed"]), r["method"])
        if tag in reruns:
            got = rerun(r["case"], r["dataset"], r["seed"], r["method"])
        else:
            pat, params, pr, ic, names = problem(r["case"], r["dataset"], r["seed"])
            lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
            z = [(r["estimate"][n] - lo[i]) / (hi[i] - lo[i]) for i, n in enumerate(names)]
            s = sd_z(pat, pr, ic, names, z)
            adopted = any(x["adopted"] for x in rel)
            at = "the stored estimate (after an adopted release: not the release's starting point)" if adopted \
                else "the stored estimate = the release's starting point (no release adopted)"
            got = [{**x, "sd_z": float(s[names.index(x["unknown"])]), "at": at} for x in rel]
        for x in got:
            gain = (x["cost_before"] - (np.inf if x["cost_after"] is None else x["cost_after"])) / x["cost_before"]
            rows.append({"case": r["case"], "dataset": r["dataset"], "method": r["method"], "seed": r["seed"],
                         "unknown": x["unknown"], "cost_before": x["cost_before"], "cost_after": x["cost_after"],
                         "adopted": x["adopted"], "gain": float(gain), "sd_z": x["sd_z"], "at": x["at"]})
            print(json.dumps(rows[-1]), flush=True)
    L = ["# Releases from a bound against the released unknown's identifiability", "",
         f"Command: `python benchmarks/release_identifiability.py --rerun {a.rerun}` · commit {commit} · stored fits "
         "from `benchmarks/results/paper_tables.cells.jsonl` (noise weights), the named ones run again.", "",
         "`gain` = (cost before − cost after) / cost before (negative: the refit ended higher); `sd_z` = the "
         "unknown's interval SD over its bound range at the point `at` says.", "",
         "| fit | unknown | cost before → after | adopted | gain | sd_z | at |", "|---|---|---|---|---|---|---|"]
    for x in sorted(rows, key=lambda x: -x["gain"]):
        after = "failed" if x["cost_after"] is None else f"{x['cost_after']:.5g}"
        L.append(f"| {x['case']} {x['dataset']} {x['method']} seed {x['seed']} | {x['unknown']} | "
                 f"{x['cost_before']:.5g} → {after} | {'yes' if x['adopted'] else 'no'} | {x['gain']:.2g} | "
                 f"{x['sd_z']:.3g} | {x['at']} |")
    pay = [x for x in rows if x["gain"] > 1e-3]
    rest = [x for x in rows if x["gain"] <= 1e-3]
    L += ["", f"Releases that lowered the cost by more than 1e-3: {len(pay)}, sd_z "
          f"{min(x['sd_z'] for x in pay):.3g}–{max(x['sd_z'] for x in pay):.3g}; the other {len(rest)}: sd_z "
          f"{min(x['sd_z'] for x in rest):.3g}–{max(x['sd_z'] for x in rest):.3g}." if pay and rest else ""]
    (RESULTS / "release_identifiability.md").write_text("\n".join(L) + "\n")
    (RESULTS / "release_identifiability.json").write_text(json.dumps({"commit": commit, "rows": rows}, indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
