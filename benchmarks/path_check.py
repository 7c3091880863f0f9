"""Does the cost along a linearised interval's own path say where that interval is too narrow?

    python benchmarks/path_check.py --dataset D1 --methods adam-lbfgs,lm

For unknown ``i`` the linearised interval (:mod:`cvfit.uncertainty`, noise weights) is the
end of a straight path in the scaled unknowns ``z``: the others moved as the Gauss-Newton
covariance ``C`` (of the data, without the measured inputs' part) says they follow ``z_i``,

    z(s) = z_hat + s * 1.96 * C[:, i] / sqrt(C[i, i]),      s = -1, +1,

along which a linear model's cost rises by exactly 1.96^2 = 3.841 (the profile threshold); an
unknown the path takes out of its bounds is clipped to them (the point keeps ``z_i``). The
profile minimises over the others at each ``z_i``, so it lies at or below this path: where the
cost at the path's end (``rise``, one plain solve, :func:`cvfit.estimate.accurate_cost`) is
below 3.841, the profile has not reached the threshold there and the 95 % profile interval is
wider than the linearised one on that side -- for certain, whatever the model's shape. With the
rise ``q`` and a root-rise that grows linearly (as for a linear model), that side's end would lie
``sqrt(3.841 / q)`` times as far out.

For every stored fit under the current rules (``paper_tables.py``'s defaults, its ``covered``)
of the dataset and methods, every unknown whose reported interval is linearised gets both ends'
rises; the table pools them by whether the linearised interval holds the truth, so it shows
whether a low rise marks the misses (each fit's estimate rebuilt as ``profile_stored.py``
rebuilds it: its file synthesised again, its cost recomputed). Writes
``benchmarks/results/path_check_<dataset>.md`` and the rises to ``path_check_<dataset>.json``
(``--tables-only`` prints the tables again from it).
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
RULES = PT.parser().parse_args([])
#: rises below which a side is counted as "low" in the summary table (the threshold 3.841, and
#: the rise at which a linear root-rise puts the end 1.5 times as far out).
LOW = (3.841, 3.841 / 1.5**2)


def rises(r: dict, pats: dict) -> list[dict]:
    """Per linearised unknown of stored fit ``r``: both ends' rises and whether the interval
    holds the truth."""
    import jax
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import registry as reg
    from cvfit import solve
    from cvfit import uncertainty as U

    pat, params, pr, ic = PT.problem_of(r, pats)
    names = E.unknown_names(params, pr)
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta = np.array([r["estimate"][n] for n in names])
    z = (theta - lo) / (hi - lo)
    c0 = float(E._COST(jnp.asarray(z), pr))
    _, res, J, _, result = jax.jit(E.jacobians_at)(jnp.asarray(z), pr, jnp.zeros((0, len(reg.STATES))))
    solve.check(result, f"sensitivity solve at the stored {r['case']} {r['method']} seed {r['seed']} estimate")
    stated, channel_of = E.residual_channels(pat, pr)
    sigma2, _ = U.noise_variances(np.asarray(res), channel_of, len(names), stated)
    C, unresolved = U.covariance(np.asarray(J), sigma2)
    out = []
    for i, n in enumerate(names):
        if r["interval"].get(n) != "linearised" or unresolved[i] or C[i, i] <= 0:
            continue
        step = U.Z95 * C[:, i] / np.sqrt(C[i, i])
        row = {"case": r["case"], "seed": r["seed"], "method": r["method"], "unknown": n,
               "holds": PT._covers(r, n),  # the paper tables' coverage, the same test
               "side": "low" if r["truth"][n] < r["ci95"][n][0] else "high" if r["truth"][n] > r["ci95"][n][1] else "-"}
        row["clipped"] = False
        for s, key in ((-1, "low"), (1, "high")):
            zs = z + s * step
            if not 0 <= zs[i] <= 1:  # the interval is cut at the unknown's bound there
                row[key] = None
                continue
            # the others clipped to their bounds: a point with the same z_i, so still at or above the profile
            row["clipped"] |= bool(np.any((zs < 0) | (zs > 1)))
            zs = np.clip(zs, 0.0, 1.0)
            row[key] = float(E._COST(jnp.asarray(zs), pr)) - c0
        out.append(row)
    return out


def _lowest(x: dict) -> float:
    return min(v for v in (x["low"], x["high"], np.inf) if v is not None)


def _toward(x: dict) -> float | None:
    """The rise at the end on the truth's side of a missed interval."""
    return x[x["side"]] if x["side"] != "-" else None


def tables(rows: list[dict], methods: list[str]) -> list[str]:
    """The summary per method (and pooled), the misses per unknown, and the list of misses."""
    L = ["| method | intervals | hold the truth | of those, the lower rise < 3.841 / < 1.71 | miss | "
         "of those, the lower rise < 3.841 / < 1.71 | of the misses, the rise on the side of the truth < 3.841 |",
         "|---|---|---|---|---|---|---|"]

    def low(xs, t):
        return sum(1 for x in xs if _lowest(x) < t)

    for m in [*methods, "all"] if len(methods) > 1 else methods:
        mr = [x for x in rows if m == "all" or x["method"] == m]
        held, miss = [x for x in mr if x["holds"]], [x for x in mr if not x["holds"]]
        toward = sum(1 for x in miss if (_toward(x) is not None and _toward(x) < LOW[0]))
        L.append(f"| {m} | {len(mr)} | {len(held)} ({100 * len(held) / max(len(mr), 1):.1f} %) | "
                 f"{low(held, LOW[0])} ({100 * low(held, LOW[0]) / max(len(held), 1):.0f} %) / {low(held, LOW[1])} | "
                 f"{len(miss)} | {low(miss, LOW[0])} / {low(miss, LOW[1])} | {toward} |")
    L += ["", "The misses per unknown (every method):", "",
          "| unknown | misses | rise on the truth's side < 3.841 | that rise: range | (method, case, seed) |",
          "|---|---|---|---|---|"]
    miss = [x for x in rows if not x["holds"]]
    for u in sorted({x["unknown"] for x in miss}, key=lambda u: (-sum(x["unknown"] == u for x in miss), u)):
        mu = [x for x in miss if x["unknown"] == u]
        tw = [_toward(x) for x in mu if _toward(x) is not None]
        L.append(f"| {u} | {len(mu)} | {sum(t < LOW[0] for t in tw)} | "
                 f"{f'{min(tw):.2f}–{max(tw):.2f}' if tw else '-'} | "
                 + ", ".join(f"{x['method']} {x['case']} {x['seed']}" for x in mu) + " |")
    L += ["", "Every miss, and every interval with a rise below 1.71 (rise at the lower / upper end; `-` = the "
          "path takes the unknown itself out of its bounds; `clipped`: it took another out, clipped):", "",
          "| method | case | seed | unknown | holds | truth beyond the | rise, lower end | rise, upper end | clipped |",
          "|---|---|---|---|---|---|---|---|---|"]

    def f(v):
        return "-" if v is None else f"{v:.2f}"

    for x in rows:
        if not x["holds"] or _lowest(x) < LOW[1]:
            L.append(f"| {x['method']} | {x['case']} | {x['seed']} | {x['unknown']} | {'yes' if x['holds'] else 'no'} | "
                     f"{x['side']} | {f(x['low'])} | {f(x['high'])} | {'yes' if x['clipped'] else '-'} |")
    allr = [v for x in rows for v in (x["low"], x["high"]) if v is not None]
    if allr:
        q = np.percentile(allr, [5, 25, 50, 75, 95])
        L += ["", f"All ends' rises: 5/25/50/75/95th percentiles {', '.join(f'{v:.2f}' for v in q)} "
              f"({len(allr)} ends)."]
    return L


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="D1")
    ap.add_argument("--methods", default="adam-lbfgs,lm")
    ap.add_argument("--cases", default="healthy,aortic_stenosis,mitral_regurgitation")
    ap.add_argument("--tables-only", action="store_true",
                    help="no solves: the tables again from the rises stored in path_check_<dataset>.json")
    a = ap.parse_args()
    methods, cases = a.methods.split(","), a.cases.split(",")
    store = ROOT / "benchmarks" / "results" / f"path_check_{a.dataset}.json"
    if a.tables_only:
        saved = json.loads(store.read_text())
        head, rows = saved["head"], saved["rows"]
    else:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip()
        fits = [r for r in map(json.loads, STORE.read_text().splitlines())
                if r["dataset"] == a.dataset and r["method"] in methods and r["case"] in cases
                and r.get("subset") == "paper" and r.get("seed") is not None and PT.covered(r, RULES)]
        fits.sort(key=lambda r: (r["method"], r["case"], r["seed"]))
        t0, rows, pats = time.perf_counter(), [], {}
        for r in fits:
            rows += rises(r, pats)
            print(f"{r['case']} {r['method']} seed {r['seed']}: {len(rows)} intervals so far", flush=True)
        head = (f"Command: `python benchmarks/path_check.py --dataset {a.dataset} --methods {a.methods}"
                f"{'' if a.cases == ap.get_default('cases') else f' --cases {a.cases}'}` · commit {commit} · "
                f"{platform.machine()} {os.cpu_count()} cores · {len(fits)} stored fits under the current rules · "
                f"{time.perf_counter() - t0:.0f} s. Method: the script's docstring. `rise` = the cost at a path's end "
                "above the estimate's (3.841 for a linear model; below it, the profile interval is wider on that side).")
        store.write_text(json.dumps({"head": head, "rows": rows}, indent=0) + "\n")
    L = [f"# The cost along the linearised intervals' paths: {a.dataset}", "", head, "", *tables(rows, methods)]
    out = ROOT / "benchmarks" / "results" / f"path_check_{a.dataset}.md"
    out.write_text("\n".join(L) + "\n")
    print("\n".join(L))
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
