"""What the `check` rule's jumps are: the valves at t = 0 at each jumped check point, and the rise after a valve repair.

    python benchmarks/check_jumps.py --dataset D2 --method lm [--fits 9]

For each fit in ``benchmarks/results/profile_check_<dataset>_<method>.json`` (written by
``profile_check.py``) and each end of a check whose rise exceeded ``PROFILE_STOP`` (a *jump*: that
end stays linearised), the stored fit is rebuilt (``paper_tables.problem_of``), the check point
fitted again as the check fitted it before the thirty-eighth round (:func:`cvfit.profile.point_rise`
without its ``repair`` hook, the unknown held at its data-only linearised end), and at that point:

- the atrioventricular valves at t = 0 (:func:`cvfit.estimate.valve_checks`: the model's first
  mitral / tricuspid flow against the first Doppler sample, in noise SDs) -- and at the estimate;
- where one misses by more than ``VALVE_T0_LIMIT`` SDs: the point refitted from a valve repair
  (:func:`cvfit.estimate.valve_repair_point`, what ``--valve-check repair`` does to an estimate, and
  since the thirty-eighth round to each profile and check point) and its rise. The repair goes
  through the atrium's V(0), or, since that round, the ventricle's where the atrium's is the held
  unknown; the committed ``check_jumps_D2_lm`` / ``D3_lm`` results (b5857e3, c6fa404) are from before, the
  atrium only (V_ra's ends there: not repairable).

A jump whose repaired rise is near 3.84 is the refit's failure to reopen a valve, not the cost's
shape: the cost's true profile there is smooth. Writes ``benchmarks/results/check_jumps_<dataset>_<method>.md``.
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
import profile_check as PC  # noqa: E402


def valves(checks) -> str:
    return ", ".join(f"{c['valve']} {c['misfit_sd']:+.1f}" for c in checks if c["misfit_sd"] is not None) or "-"


def jumps_at(r: dict, fit: dict) -> list:
    """The jumped check ends of stored fit ``r`` (``fit``: its profile_check record), measured."""
    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import profile as P
    from cvfit import uncertainty as U

    pat, params, pr, ic, names, theta, z = PT.at_stored(r)
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    _, unc = E.at_estimate(pat, pr, names, theta, z, ic)
    at_est = valves(E.valve_checks(pat, pr, z))
    rows = []
    for x in fit["checks"]:
        if not any(x["jump"]):
            continue
        i = names.index(x["unknown"])
        sd_data = float(np.sqrt(max(unc.sd[i] ** 2 - unc.sd_inputs[i] ** 2, 0.0)))
        for end, sign in ((0, -1), (1, 1)):
            if not x["jump"][end]:
                continue
            v = float(np.clip(theta[i] + sign * U.Z95 * sd_data, lo[i], hi[i]))
            t0 = time.perf_counter()
            rise, zv, *_ = P.point_rise(pr, i, v, z, r["cost"], F.profile_point_fit, F.profile_point_gradient,
                                        P.PROFILE_INWARD)
            ph = P.held(pr, i, v)
            vc = E.valve_checks(pat, ph, zv)
            # the estimate's repair, never through the held unknown (what the point fits now do themselves)
            zr = E.valve_repair_point(pat, ph, zv, i)
            repaired = after = None
            if zr is not None:
                zf, cf, _ = F.profile_point_fit(ph, zr)
                repaired = cf - r["cost"] if np.isfinite(cf) else float("inf")
                after = valves(E.valve_checks(pat, ph, np.asarray(zf)))
            rows.append({"case": r["case"], "seed": r["seed"], "unknown": x["unknown"], "end": "lower" if end == 0 else "upper",
                         "value": v, "stored_rise": x["rises"][end], "rise": rise, "valves_at_estimate": at_est,
                         "valves": valves(vc), "worst_valve_sd": max([abs(c["misfit_sd"]) for c in vc
                                                                      if c["misfit_sd"] is not None], default=None),
                         "repaired_rise": repaired, "valves_after_repair": after,
                         "seconds": time.perf_counter() - t0})
            print(f"{r['case']} seed {r['seed']} {x['unknown']} {rows[-1]['end']}: rise {rise:.2f} (stored "
                  f"{x['rises'][end]:.2f}), valves {rows[-1]['valves']} (estimate {at_est}), repaired "
                  f"{'-' if repaired is None else f'{repaired:.2f}'}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--method", default="lm")
    ap.add_argument("--fits", type=int, default=0, help="only the first N fits of the .json (0: all)")
    a = ap.parse_args()
    stem = ROOT / "benchmarks" / "results" / f"profile_check_{a.dataset}_{a.method}"
    fits = PC._fits(json.loads(stem.with_suffix(".json").read_text()))
    if a.fits:
        fits = fits[:a.fits]
    stored = {}
    for line in PC.STORE.read_text().splitlines():
        r = json.loads(line)
        if ((r["dataset"], r["method"], r.get("subset")) == (a.dataset, a.method, "paper") and PT.covered(r, PC.RULES)):
            stored[(r["case"], r["seed"])] = r
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    t0 = time.perf_counter()
    rows = []
    for f in fits:
        rows += jumps_at(stored[(f["case"], f["seed"])], f)
    L = [f"# The `check` rule's jumps at the stored fits: {a.dataset} {a.method}", "",
         f"Command: `python benchmarks/check_jumps.py --dataset {a.dataset} --method {a.method}"
         + (f" --fits {a.fits}" if a.fits else "") + f"` · {len(fits)} fits of `{stem.name}.json` · commit {commit} · "
         f"{platform.machine()} {os.cpu_count()} cores · {time.perf_counter() - t0:.0f} s. Method: the script's docstring. "
         "Valves: the model's t = 0 flow minus the first Doppler sample, in noise SDs (mi mitral, ti tricuspid).", "",
         "| case | seed | unknown | end | held at | rise (stored) | valves at the point | at the estimate | rise after a valve repair | valves then |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for x in rows:
        rep = "-" if x["repaired_rise"] is None else f"{x['repaired_rise']:.2f}"
        L.append(f"| {x['case']} | {x['seed']} | {x['unknown']} | {x['end']} | {x['value']:.5g} | {x['rise']:.2f} "
                 f"({x['stored_rise']:.2f}) | {x['valves']} | {x['valves_at_estimate']} | {rep} | {x['valves_after_repair'] or '-'} |")
    n_rep = [x for x in rows if x["repaired_rise"] is not None]
    L += ["", f"{len(rows)} jumped ends; a valve off by more than 4 SDs at {sum((x['worst_valve_sd'] or 0) > 4 for x in rows)}; "
          f"repairable (a free V(0) on the valve's side) at {len(n_rep)}, of which the repaired rise is within "
          f"1.92-7.68 at {sum(1.92 <= x['repaired_rise'] <= 7.68 for x in n_rep)} and below 16 at "
          f"{sum(x['repaired_rise'] < 16 for x in n_rep)}."]
    out = ROOT / "benchmarks" / "results" / f"check_jumps_{a.dataset}_{a.method}"
    out.with_suffix(".md").write_text("\n".join(L) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"commit": commit, "rows": rows}, indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
