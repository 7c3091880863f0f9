"""One profile traced point by point at a stored paper-table fit, with the gradient gate's view.

    python benchmarks/profile_trace.py --case healthy --dataset D1 --method adam-lbfgs --seed 8 --unknown V_lv0

The fit stored in ``benchmarks/results/paper_tables.cells.jsonl`` under the current rules
(``paper_tables.py``'s defaults; its ``covered``) is rebuilt from its estimate and the unknown
profiled as ``cvfit estimate --profile NAME`` profiles it (:func:`cvfit.profile.profile_unknown`,
cvfit's rule: the inward start gated by the cost gradient), with recording wrappers passed as
its ``fit_point`` and ``gradient``: what the table shows is what the profile's own calls did. For
each point the script records the value, the rise of the cost above the estimate's after the
first fit, the unknowns within :data:`cvfit.profile.PROFILE_INWARD` (scaled) of a bound at that
fit's start and at its end, their scaled values and cost gradients there where the gate took
one (``d cost / d z``; > 0 at a lower bound points into it), the gate's verdict and the second
fit's rise where there was one, the first fit's seconds and model solves and the gradient's
seconds; and -- for comparison, after the profile and not part of it -- the rise of a fit from
the point's start with the unknowns near a bound moved inward (:func:`cvfit.profile.inward_start`:
the ungated rule of the changelog's seventeenth round). Writes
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
    pat, params, pr, ic, names, theta, z = PT.at_stored(r)
    _, unc = E.at_estimate(pat, pr, names, theta, z, ic)
    i = names.index(a.unknown)
    cost = r["cost"]
    lock = threading.Lock()
    pts = {}  # value -> what the profile's own calls did at that point

    def near(zz):
        return list(np.flatnonzero(P.near_bound(np.asarray(zz, dtype=float), i)))

    def fit_point(ph, z0):
        """The profile's fit, timed and recorded: the point's first fit, or its second."""
        t0 = time.perf_counter()
        zf, c, n = F.profile_point_fit(ph, z0)
        t_fit = time.perf_counter() - t0
        with lock:
            p = pts.setdefault(float(ph.lower[i]), {})
            if "first" in p:
                p["second"] = c
            else:
                p["first"] = (np.asarray(z0, dtype=float), np.asarray(zf, dtype=float), c, t_fit, n)
                p["seq"] = len(pts)
        return zf, c, n

    def gradient(ph, zf):
        """The profile's gate, timed and recorded."""
        t0 = time.perf_counter()
        g, m = F.profile_point_gradient(ph, zf)
        t_grad = time.perf_counter() - t0
        with lock:
            pts[float(ph.lower[i])]["gradient"] = (np.asarray(g, dtype=float), t_grad)
        return g, m

    t = time.perf_counter()
    pf = P.profile_unknown(pr, z, cost, i, (unc.ci_low[i], unc.ci_high[i]), a.unknown, fit_point=fit_point,
                           gradient=gradient)
    dt = time.perf_counter() - t
    rows = []
    for v, p in sorted(pts.items()):
        z0, zf, c, t_fit, n = p["first"]
        g, t_grad = p.get("gradient", (None, None))
        gate = ("second fit" if g is not None else "second fit (the first failed)") if "second" in p else (
            "held by the bound" if g is not None else "-")
        second = p["second"] - cost if "second" in p else None
        # for comparison only, after the profile: the ungated rule's second fit, from the start
        zi = P.inward_start(z0, i)
        alt = None if zi is None else F.profile_point_fit(P.held(pr, i, v), zi)[1] - cost
        end = "-" if g is None else ", ".join(f"{names[j]} z {zf[j]:.4f}, g {g[j]:+.3g}" for j in near(zf))
        rows.append((v, c - cost, ", ".join(names[j] for j in near(z0)) or "-", end or "-", gate, second, alt,
                     t_fit, n, t_grad))
    # medians over the points after the first two (the programs compile at the first of each side)
    order = sorted(pts, key=lambda v: pts[v]["seq"])[2:]
    grad_s = [pts[v]["gradient"][1] for v in order if "gradient" in pts[v]]
    rise = lambda x: "-" if x is None else f"{x:+.3f}"  # noqa: E731
    solve_s = [pts[v]["first"][3] / pts[v]["first"][4] for v in order]
    L = [f"# Profile of {a.unknown}, point by point: {a.case} {a.dataset} {a.method} seed {a.seed}", "",
         f"Command: `python benchmarks/profile_trace.py --case {a.case} --dataset {a.dataset} --method {a.method} "
         f"--seed {a.seed} --unknown {a.unknown}` · commit {commit} · {platform.machine()} {os.cpu_count()} cores. "
         "Method: the script's docstring.", "",
         f"Estimate {theta[i]:.4g} (truth {r['truth'][a.unknown]:.4g}), cost {cost:.4f}; profile interval "
         f"({pf.interval[0]:.4g}, {pf.interval[1]:.4g}), lower side {'crossed' if pf.lower.crossed else 'to the bound'}, "
         f"upper {'crossed' if pf.upper.crossed else 'to the bound'}; {pf.lower.fits + pf.upper.fits} points, "
         f"{pf.lower.gates + pf.upper.gates} gates, {pf.lower.inward_fits + pf.upper.inward_fits} second fits, "
         f"{dt:.0f} s (the recording included, the comparison fits after it not). The first fit's seconds and model solves and the gate's gradient's "
         "seconds (one sensitivity solve, compiled at the first point) are wall times with the two sides "
         f"traced at once on {os.cpu_count()} cores: over the points after each side's first, the gradient took "
         f"{np.median(grad_s) if grad_s else float('nan'):.2f} s (median) against "
         f"{np.median(solve_s) if solve_s else float('nan'):.2f} s a model "
         "solve in the fits.", "",
         "| value | rise (first fit) | near a bound at the start | near a bound at the end: z, d cost / d z | gate | "
         "rise (second fit) | rise from the inward start (ungated rule) | first fit s (solves) | gradient s |",
         "|---|---|---|---|---|---|---|---|---|"]
    for v, d, s0, end, gate, second, alt, t_fit, n, t_grad in rows:
        L.append(f"| {v:.4g} | {d:+.3f} | {s0} | {end} | {gate} | {rise(second)} | {rise(alt)} | "
                 f"{t_fit:.1f} ({n}) | {'-' if t_grad is None else f'{t_grad:.2f}'} |")
    out = ROOT / "benchmarks" / "results" / f"profile_trace_{a.case}_{a.dataset}_{a.method}_seed{a.seed}_{a.unknown}.md"
    out.write_text("\n".join(L) + "\n")
    print("\n".join(L))
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
