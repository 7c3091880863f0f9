"""The chi-square goodness-of-fit test on stored noise-weighted fits: does it tell the local minima apart?

    python benchmarks/goodness_of_fit.py

For every stored noise-weighted fit -- the ``benchmarks/coverage.py`` results files
``coverage_*_weights-noise*.json`` and the ``weights: noise`` fits of
``benchmarks/results/paper_tables.cells.jsonl`` -- the p-value of
:func:`cvfit.uncertainty.goodness_of_fit` at its cost (the number of residuals from the problem
``cvfit estimate`` builds for that case and dataset), split by whether the fit ended at or
below the cost at the truth (within 1e-4 relative, as ``coverage.py`` counts) or above it (a
local minimum). Runs nothing but that. Writes ``benchmarks/results/goodness_of_fit.md`` and
``.json``.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def n_residuals(case: str, dataset: str, params: str) -> tuple[int, int]:
    """(residuals, unknowns) of ``cvfit estimate``'s problem for ``case`` / ``dataset`` under
    noise weights with the default initial-state rules."""
    from cvfit import registry as reg
    from cvfit.estimate import build_problem, default_parameters, n_residuals as n_res, unknown_names
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    names = list(reg.PAPER_SUBSET) if params == "paper" else list(default_parameters())
    pr, _ = build_problem(synthesize(load_case(case), dataset, 0), names, weights="noise")
    return n_res(pr), len(unknown_names(names, pr))


def main() -> None:
    from cvfit.uncertainty import GOF_P_LIMIT, goodness_of_fit

    groups = []  # (source, label, [(seed, cost, cost_truth, p)])
    shapes = {}
    for f in sorted(RESULTS.glob("coverage_*_weights-noise*.json")):
        d = json.loads(f.read_text())
        a = d["args"]
        key = (a["case"], a["dataset"], a["params"])
        if a.get("initial_volumes", "estimated") != "estimated" or a.get("initial_p_pat", "tied") != "tied":
            continue  # the residual count below is the default rules'
        shapes.setdefault(key, n_residuals(*key))
        n, k = shapes[key]
        rows = [(r["seed"], r["cost"], r["cost_truth"], goodness_of_fit(r["cost"], n, k)["p_value"]) for r in d["runs"]]
        groups.append((f.name, f"{a['case']} {a['dataset']} {a['method']} (commit {d['commit']})", rows))
    cells = {}
    for line in (RESULTS / "paper_tables.cells.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("weights") != "noise" or r["seed"] is None or r["subset"] != "paper":
            continue
        k = len(r["ape"])
        p = goodness_of_fit(r["cost"], r["n_residuals"], k)["p_value"]
        cells.setdefault((r["case"], r["dataset"], r["method"]), []).append((r["seed"], r["cost"], r["cost_truth"], p))
    for (case, ds, m), rows in sorted(cells.items()):
        groups.append(("paper_tables.cells.jsonl", f"{case} {ds} {m}", rows))

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    L = ["# The chi-square goodness-of-fit test on the stored noise-weighted fits", "",
         f"Command: `python benchmarks/goodness_of_fit.py` · commit {commit} · reads stored fits, runs none.", "",
         f"p = P(χ²_(n−k) ≥ cost) (`cvfit.uncertainty.goodness_of_fit`; n residuals, k unknowns); a fit fails at "
         f"p < {GOF_P_LIMIT:g}. `≤ truth` = the fit ended at or below the cost at the truth (within 1e-4 relative); "
         "`above` = a local minimum. A rule that tells them apart has every `≤ truth` p above the limit and every "
         "`above` p below it.", "",
         "| source | fits | ≤ truth | lowest p of those | above truth | highest p of those | fail the test |",
         "|---|---|---|---|---|---|---|"]
    out = []
    for src, label, rows in groups:
        good = [x for x in rows if x[1] <= x[2] * (1 + 1e-4)]
        bad = [x for x in rows if x[1] > x[2] * (1 + 1e-4)]
        fail = [x for x in rows if not x[3] >= GOF_P_LIMIT]
        L.append(f"| `{src}`: {label} | {len(rows)} | {len(good)} | {min(x[3] for x in good):.2g} | {len(bad)} | "
                 + (f"{max(x[3] for x in bad):.2g}" if bad else "–") + f" | {len(fail)}"
                 + (f" (seeds {', '.join(str(x[0]) for x in fail)})" if fail else "") + " |")
        out.append({"source": src, "label": label,
                    "fits": [{"seed": s, "cost": c, "cost_truth": t, "p_value": p} for s, c, t, p in rows]})
    allgood = [x for _, _, rows in groups for x in rows if x[1] <= x[2] * (1 + 1e-4)]
    allbad = [x for _, _, rows in groups for x in rows if x[1] > x[2] * (1 + 1e-4)]
    L += ["", f"In all: {len(allgood)} fits at or below the truth's cost, lowest p {min(x[3] for x in allgood):.2g}; "
          f"{len(allbad)} above it" + (f", highest p {max(x[3] for x in allbad):.2g}." if allbad else ".")]
    (RESULTS / "goodness_of_fit.md").write_text("\n".join(L) + "\n")
    (RESULTS / "goodness_of_fit.json").write_text(json.dumps({"commit": commit, "groups": out}, indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
