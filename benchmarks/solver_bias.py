"""Is an interval that misses the truth a solver-tolerance bias? Refit at a tighter tolerance.

    python benchmarks/solver_bias.py [--coverage coverage_healthy_D2_lm_mid_p-pat-estimated] [--seeds 4,8] [--rtol 1e-9]

For each listed seed of a coverage run (``benchmarks/coverage.py``): the patient is synthesised
again, the stored estimate is taken as the start, and the same problem is fitted again with the
ODE tolerance ``--rtol`` (= atol) by ``lm``. If the precise unknowns (E_rv_s, V_rv, ...) move
toward the truth by about their miss, the default tolerance (1e-6) biases them; if they stay, it
does not. The cost at the truth (same tolerance) says whether the fit's minimum is one the data
prefer to the truth. Writes ``benchmarks/results/solver_bias.md``.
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--coverage", default="coverage_healthy_D2_lm_mid_p-pat-estimated")
    ap.add_argument("--seeds", default="4,8")
    ap.add_argument("--rtol", type=float, default=1e-9)
    ap.add_argument("--names", default="E_lv_s,E_lv_d,E_rv_s,E_rv_d,V_rv,V_ra")
    a = ap.parse_args()

    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import registry as reg
    from cvfit import solve
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    cov = json.loads((ROOT / "benchmarks" / "results" / f"{a.coverage}.json").read_text())
    args = cov["args"]
    params = list(reg.PAPER_SUBSET) if args["params"] == "paper" else list(E.default_parameters())
    runs = {r["seed"]: r for r in cov["runs"]}
    show = a.names.split(",")
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    L = [f"# Solver tolerance and the estimate: `{a.coverage}` refitted at rtol = atol = {a.rtol:g}", "",
         f"Command: `python benchmarks/solver_bias.py --coverage {a.coverage} --seeds {a.seeds} --rtol {a.rtol:g}` · "
         f"commit {commit} (coverage run at {cov['commit']}) · {platform.machine()} {os.cpu_count()} cores.", "",
         "Per seed and unknown: APE % of the stored estimate (default rtol 1e-6) -> APE % after refitting "
         f"from it at {a.rtol:g}; `in`/`out`: whether the stored 95 % interval holds the truth; the costs "
         "are each evaluated at the tight tolerance.", "",
         "| seed | " + " | ".join(show) + " | cost (stored -> refit) | cost at the truth | s |", "|---" * (len(show) + 4) + "|"]
    for seed in [int(s) for s in a.seeds.split(",")]:
        run = runs[seed]
        pat = synthesize(load_case(args["case"]), args["dataset"], seed)
        tight = solve.SolverOptions(rtol=a.rtol, atol=a.rtol)
        pr, _ = E.build_problem(pat, params, tight, volumes=args.get("initial_volumes", "measured"),
                                p_pat=args.get("initial_p_pat", "estimated"), p_sat=args.get("initial_p_sat", "measured"),
                                weights=args.get("weights", "range"))
        names = E.unknown_names(params, pr)
        rows = {r["name"]: r for r in run["rows"]}
        theta0 = np.array([rows[n]["estimate"] for n in names])
        lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
        z0 = np.clip((theta0 - lo) / (hi - lo), E.Z_EPS, 1 - E.Z_EPS)
        t = time.perf_counter()
        res = F.fit_starts(pr, z0[None], "lm")  # every unknown free, from the stored estimate
        wall = time.perf_counter() - t
        theta = lo + res.z[0] * (hi - lo)
        c0 = float(E.cost(jnp.asarray(z0), pr))
        cells = []
        for n in show:
            i = names.index(n)
            tv = rows[n]["truth"]
            inside = rows[n]["ci95"][0] <= tv <= rows[n]["ci95"][1]
            cells.append(f"{100 * abs(theta0[i] / tv - 1):.2f} ({'in' if inside else 'out'}) -> {100 * abs(theta[i] / tv - 1):.2f}")
        ct = E.truth_cost(pat, pr, params)
        L.append(f"| {seed} | " + " | ".join(cells) + f" | {c0:.5f} -> {res.history[-1, 0]:.5f} | {ct:.5f} | {wall:.0f} |")
        print(L[-1], flush=True)
    out = ROOT / "benchmarks" / "results" / "solver_bias.md"
    out.write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
