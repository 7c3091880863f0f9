"""Coverage of cvfit's 95 % confidence intervals over synthetic noise seeds.

    python benchmarks/coverage.py [--case healthy] [--dataset D2] [--seeds 50] [--method adam-lbfgs]
                                  [--start mid] [--params paper]

For each seed: ``synthesize`` -> ``run_estimate`` -> is the true value inside the 95 % interval?
Reports the coverage of every estimated unknown (E_lv_s, E_lv_d first) with a binomial 95 %
range, and writes ``benchmarks/results/coverage_<case>_<dataset>_<method>_<start>.md`` / ``.json``
(``..._volumes-measured`` with ``--initial-volumes measured``; every run before that option existed
held the volumes at the data and is named so).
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
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--method", default="adam-lbfgs")
    ap.add_argument("--start", default="mid")
    ap.add_argument("--params", default="paper")
    ap.add_argument("--initial-volumes", default="estimated", help="cvfit estimate --initial-volumes")
    a = ap.parse_args()

    import cvfit
    from cvfit import registry as reg
    from cvfit.estimate import default_parameters, run_estimate
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET) if a.params == "paper" else list(default_parameters())
    case = load_case(a.case)
    runs = []
    t0 = time.perf_counter()
    for seed in range(a.seeds):
        pat = synthesize(case, a.dataset, seed)
        r = run_estimate(pat, params, a.method, start=a.start, volumes=a.initial_volumes)
        runs.append({"seed": seed, "cost": r["cost"], "rows": [
            {k: row[k] for k in ("name", "estimate", "truth", "ci95", "identifiable", "ape_percent")}
            for row in r["parameters"]]})
        inside = {row["name"]: row["ci95"][0] <= row["truth"] <= row["ci95"][1] for row in r["parameters"]}
        print(f"seed {seed}: E_lv_s {'in' if inside['E_lv_s'] else 'OUT'}, E_lv_d {'in' if inside['E_lv_d'] else 'OUT'}, "
              f"cost {r['cost']:.4f}", flush=True)
    wall = time.perf_counter() - t0
    names = [row["name"] for row in runs[0]["rows"]]
    n = len(runs)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    lines = [f"# Coverage of 95 % intervals: {a.case}, {a.dataset}, {a.method} from `{a.start}`, params `{a.params}`, initial volumes `{a.initial_volumes}`", "",
             f"Command: `python benchmarks/coverage.py --case {a.case} --dataset {a.dataset} --seeds {a.seeds} "
             f"--method {a.method} --start {a.start} --params {a.params} --initial-volumes {a.initial_volumes}` · commit {commit} · {platform.machine()} "
             f"{os.cpu_count()} cores · cvfit {cvfit.__version__} · {wall / 60:.1f} min.", "",
             f"A well-calibrated 95 % interval covers the truth in 95 % of seeds; with {n} seeds a coverage "
             f"between {100 * max(0, 0.95 - 1.96 * np.sqrt(0.95 * 0.05 / n)):.0f} % and "
             f"{100 * min(1, 0.95 + 1.96 * np.sqrt(0.95 * 0.05 / n)):.0f} % is consistent with that.", "",
             "| unknown | coverage % | median APE % | median relative half-width % | flagged in % of seeds |",
             "|---|---|---|---|---|"]
    cover = {}
    for i, nme in enumerate(names):
        rows = [r["rows"][i] for r in runs]
        inside = [row["ci95"][0] <= row["truth"] <= row["ci95"][1] for row in rows]
        cover[nme] = float(np.mean(inside))
        hw = [100 * (row["ci95"][1] - row["ci95"][0]) / 2 / abs(row["estimate"]) for row in rows]
        lines.append(f"| {nme} | {100 * cover[nme]:.0f} | {np.median([row['ape_percent'] for row in rows]):.2f} | "
                     f"{np.median(hw):.1f} | {100 * np.mean([not row['identifiable'] for row in rows]):.0f} |")
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    stem = f"coverage_{a.case}_{a.dataset}_{a.method}_{a.start}" + (
        "" if a.initial_volumes == "estimated" else f"_volumes-{a.initial_volumes}")
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (out / f"{stem}.json").write_text(json.dumps({"commit": commit, "args": vars(a), "coverage": cover, "runs": runs}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
