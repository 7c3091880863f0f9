"""The goodness-of-fit rescue on the fits that fail the test: how many screened starts it needs.

    python benchmarks/rescue.py [--case mitral_regurgitation] [--dataset D2] [--method lm]
                                [--seeds 22,26,30,36,38,47] [--rescue-starts 8,16]

For each seed: ``synthesize`` -> ``run_estimate`` from `mid` under noise weights once per
``--rescue-starts`` value (``cvfit estimate --rescue-starts N``). Every run fits the `--start`
point first, the same fit each time; the rescue then screens N Latin-hypercube starts and fits
them in the screen's order until one passes the chi-square test (at most
:data:`cvfit.estimate.RESCUE_FITS`). Reports, per seed and N: the `--start` fit's cost and
p-value, each rescue fit (start, screen cost, cost, passed), the reported cost against the
truth's, E_lv_s / E_lv_d / C_AS APE and the wall time. The default seeds are the mitral
regurgitation D2 files whose lm fit failed the test in
``benchmarks/results/coverage_mitral_regurgitation_D2_lm_mid_p-sat-estimated_weights-noise_rescue-0.md``.
Writes ``benchmarks/results/rescue_<case>_<dataset>_<method>.md`` and ``.json``.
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
    ap.add_argument("--case", default="mitral_regurgitation")
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--method", default="lm")
    ap.add_argument("--seeds", default="22,26,30,36,38,47")
    ap.add_argument("--rescue-starts", default="8,16")
    a = ap.parse_args()

    import cvfit
    from cvfit import registry as reg
    from cvfit.estimate import RESCUE_FITS, run_estimate
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()  # the code that runs, read before the run
    seeds = [int(s) for s in a.seeds.split(",")]
    ns = [int(n) for n in a.rescue_starts.split(",")]
    runs = []
    t0 = time.perf_counter()
    for seed in seeds:
        pat = synthesize(load_case(a.case), a.dataset, seed)
        for n in ns:
            r = run_estimate(pat, list(reg.PAPER_SUBSET), a.method, start="mid", weights="noise", rescue_starts=n)
            rows = {x["name"]: x for x in r["parameters"]}
            rs = r["rescue"]
            runs.append({"seed": seed, "rescue_starts": n, "cost": r["cost"], "cost_truth": r["cost_at_truth"],
                         "p_value": r["goodness_of_fit"]["p_value"], "wall_s": r["timing_s"]["total"],
                         "screen_wall_s": None if rs is None else rs["screen_wall_s"],
                         "ape": {k: rows[k]["ape_percent"] for k in ("E_lv_s", "E_lv_d", "C_AS", "R_SAT")},
                         "rescue": None if rs is None else {k: rs[k] for k in ("trigger", "attempts", "adopted")}})
            print(json.dumps(runs[-1]), flush=True)
    wall = time.perf_counter() - t0

    stem = f"rescue_{a.case}_{a.dataset}_{a.method}"
    L = [f"# The goodness-of-fit rescue: {a.case} {a.dataset}, {a.method} from `mid`, noise weights", "",
         f"Command: `python benchmarks/rescue.py --case {a.case} --dataset {a.dataset} --method {a.method} "
         f"--seeds {a.seeds} --rescue-starts {a.rescue_starts}` · commit {commit} · {platform.machine()} "
         f"{os.cpu_count()} cores · cvfit {cvfit.__version__} · {wall / 60:.1f} min.", "",
         f"Each run: the `--start` fit, then (it failed the chi-square test, p < 1e-3) the screen of N "
         f"Latin-hypercube starts and up to {RESCUE_FITS} fits from them in the screen's order, stopping at the "
         "first that passes. `fits` = start (screen cost) → cost, ✓ passed / ✗ failed.", "",
         "| seed | N | `--start` fit cost (p) | fits | reported cost | truth's cost | ≤ truth | E_lv_s / E_lv_d / C_AS APE % | screen s | wall s |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        rs = r["rescue"]
        first = (f"{r['cost']:.1f} ({r['p_value']:.2g})" if rs is None
                 else f"{rs['trigger']['cost']:.1f} ({rs['trigger']['p_value']:.2g})")
        fits = "–" if rs is None else "; ".join(
            f"#{x['start']} ({x['screen_cost']:.4f}) → {x['cost']:.1f} {'✓' if x['passed'] else '✗'}" for x in rs["attempts"])
        ape = r["ape"]
        scr = "–" if r["screen_wall_s"] is None else f"{r['screen_wall_s']:.1f}"
        L.append(f"| {r['seed']} | {r['rescue_starts']} | {first} | {fits} | {r['cost']:.1f} | {r['cost_truth']:.1f} | "
                 f"{'yes' if r['cost'] <= r['cost_truth'] else 'no'} | {ape['E_lv_s']:.2f} / {ape['E_lv_d']:.2f} / "
                 f"{ape['C_AS']:.1f} | {scr} | "
                 f"{r['wall_s']:.1f} |")
    L.append("")
    for n in ns:
        sel = [r for r in runs if r["rescue_starts"] == n]
        ok = [r for r in sel if r["cost"] <= r["cost_truth"]]
        L.append(f"N = {n}: {len(ok)} of {len(sel)} reported fits at or below the truth's cost; fits per rescue "
                 f"{np.mean([len(r['rescue']['attempts']) for r in sel if r['rescue']]):.2f} (mean); wall "
                 f"{np.mean([r['wall_s'] for r in sel]):.1f} s a file (mean).")
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text("\n".join(L) + "\n")
    (out / f"{stem}.json").write_text(json.dumps({"commit": commit, "args": vars(a), "wall_s": wall, "runs": runs},
                                                 indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
