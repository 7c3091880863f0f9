"""One profile traced point by point at a stored paper-table fit, with the gradient gate's view.

    python benchmarks/profile_trace.py --case healthy --dataset D1 --method adam-lbfgs --seed 8 --unknown V_lv0

The fit stored in ``benchmarks/results/paper_tables.cells.jsonl`` under the current rules
(``paper_tables.py``'s defaults; its ``covered``) is rebuilt from its estimate and the unknown
profiled as ``cvfit estimate --profile NAME`` profiles it (:func:`cvfit.profile.profile_unknown`,
cvfit's rule: the inward start gated by the cost gradient). For each point's first fit the
script records the value, the rise of the cost above the estimate's, the unknowns within
:data:`cvfit.profile.PROFILE_INWARD` (scaled) of a bound at the fit's start and at its end,
their scaled values and cost gradients there (``d cost / d z``; > 0 at a lower bound points
into it), and -- for comparison, not part of the profile -- the rise of a fit from the start
with the unknowns near a bound moved inward (:func:`cvfit.profile.inward_start`: the ungated
rule of the changelog's seventeenth round). Writes
``benchmarks/results/profile_trace_<case>_<dataset>_<method>_seed<k>_<unknown>.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paper_tables as PT  # noqa: E402

STORE = ROOT / "benchmarks" / "results" / "paper_tables.cells.jsonl"
RULES = PT.parser().parse_args([])


def main() -> None:
    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import profile as P

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--dataset", default="D1")
    ap.add_argument("--method", default="adam-lbfgs")
    ap.add_argument("--seed", type=int, default=8)
    ap.add_argument("--unknown", default="V_lv0")
    a = ap.parse_args()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    recs = [r for r in map(json.loads, STORE.read_text().splitlines())
            if (r["case"], r["dataset"], r["method"], r.get("subset"), r.get("seed")) ==
            (a.case, a.dataset, a.method, "paper", a.seed) and PT.covered(r, RULES)]
    if not recs:
        raise SystemExit(f"no stored fit under the current rules for {a.case} {a.dataset} {a.method} seed {a.seed}")
    r = recs[-1]
    pat, params, pr, ic = PT.problem_of(r)
    names = list(E.unknown_names(params, pr))
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta = np.array([r["estimate"][n] for n in names])
    z = (theta - lo) / (hi - lo)
    _, unc = E.at_estimate(pat, pr, names, theta, z, ic)
    i = names.index(a.unknown)
    cost = r["cost"]
    rows, lock = [], threading.Lock()
    firsts = set()  # (thread, value): a point's first fit; the gate's second fit is not traced

    def near(zz):
        return list(np.flatnonzero(P.near_bound(np.asarray(zz, dtype=float), i)))

    def fit_point(ph, z0):
        t0 = time.perf_counter()
        zf, c, n = F.profile_point_fit(ph, z0)
        t_fit = time.perf_counter() - t0
        v = float(ph.lower[i])
        key = (threading.get_ident(), v)
        with lock:
            first = key not in firsts
            firsts.add(key)
        if not first:
            return zf, c, n
        zf = np.asarray(zf, dtype=float)
        t0 = time.perf_counter()
        g, _ = F.profile_point_gradient(ph, zf)
        t_grad = time.perf_counter() - t0
        zi = P.inward_start(np.asarray(z0, dtype=float), i)
        alt = None if zi is None else F.profile_point_fit(ph, zi)[1] - cost
        end = ", ".join(f"{names[j]} z {zf[j]:.4f}, g {g[j]:+.3g}" for j in near(zf)) or "-"
        gate = "second fit" if P.off_bound(zf, g, i).any() else ("held by the bound" if near(zf) else "-")
        with lock:
            rows.append((v, c - cost, ", ".join(names[j] for j in near(np.asarray(z0))) or "-", end, gate, alt,
                         t_fit, n, t_grad))
        return zf, c, n

    t = time.perf_counter()
    pf = P.profile_unknown(pr, z, cost, i, (unc.ci_low[i], unc.ci_high[i]), a.unknown, fit_point=fit_point)
    dt = time.perf_counter() - t
    L = [f"# Profile of {a.unknown}, point by point: {a.case} {a.dataset} {a.method} seed {a.seed}", "",
         f"Command: `python benchmarks/profile_trace.py --case {a.case} --dataset {a.dataset} --method {a.method} "
         f"--seed {a.seed} --unknown {a.unknown}` · commit {commit} · {platform.machine()} {os.cpu_count()} cores. "
         "Method: the script's docstring.", "",
         f"Estimate {theta[i]:.4g} (truth {r['truth'][a.unknown]:.4g}), cost {cost:.4f}; profile interval "
         f"({pf.interval[0]:.4g}, {pf.interval[1]:.4g}), lower side {'crossed' if pf.lower.crossed else 'to the bound'}, "
         f"upper {'crossed' if pf.upper.crossed else 'to the bound'}; {pf.lower.fits + pf.upper.fits} points, "
         f"{pf.lower.gates + pf.upper.gates} gates, {pf.lower.inward_fits + pf.upper.inward_fits} second fits, "
         f"{dt:.0f} s (tracing included). The first fit's seconds and model solves and the gate's gradient's "
         "seconds (one sensitivity solve, compiled at the first point) are wall times with the two sides "
         f"traced at once on {os.cpu_count()} cores: over the points after the first, the gradient took "
         f"{np.median([x[8] for x in rows[2:]]) if len(rows) > 2 else float('nan'):.2f} s (median) against "
         f"{np.median([x[6] / x[7] for x in rows[2:]]) if len(rows) > 2 else float('nan'):.2f} s a model "
         "solve in the fits.", "",
         "| value | rise (first fit) | near a bound at the start | near a bound at the end: z, d cost / d z | gate | "
         "rise from the inward start (ungated rule) | first fit s (solves) | gradient s |",
         "|---|---|---|---|---|---|---|---|"]
    for v, d, s0, end, gate, alt, t_fit, n, t_grad in sorted(rows):
        L.append(f"| {v:.4g} | {d:+.3f} | {s0} | {end} | {gate} | {'-' if alt is None else f'{alt:+.3f}'} | "
                 f"{t_fit:.1f} ({n}) | {t_grad:.2f} |")
    out = ROOT / "benchmarks" / "results" / f"profile_trace_{a.case}_{a.dataset}_{a.method}_seed{a.seed}_{a.unknown}.md"
    out.write_text("\n".join(L) + "\n")
    print("\n".join(L))
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
