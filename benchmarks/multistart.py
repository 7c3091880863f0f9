"""Wall time of N starts against one fit (sequential vs one vmapped batch), and of N patients.

    python benchmarks/multistart.py [--method lm] [--ns 1,4,16] [--vmap-ns 1,4] [--patients 1,4,16]

Healthy D2 (seed 0), the study's parameters, start `mid` plus a Latin hypercube. Compiles are
excluded from the ratio (each configuration is run once to compile, then timed). Patients:
healthy D2 seeds 0..N-1 fitted one after the other with the same compiled programs, as
``cvfit estimate a.json b.json ...`` does (compiled on a separate patient first). Writes
``benchmarks/results/multistart.md`` / ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="lm")
    ap.add_argument("--ns", default="1,4,16")
    ap.add_argument("--vmap-ns", default="1,4")
    ap.add_argument("--patients", default="1,4,16")
    a = ap.parse_args()
    import cvfit
    from cvfit import registry as reg
    from cvfit.estimate import run_estimate
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    pat = synthesize(load_case("healthy"), "D2", 0)
    params = list(reg.PAPER_SUBSET)
    rows = []
    for batch, ns in (("sequential", a.ns), ("vmap", a.vmap_ns)):
        for n in [int(x) for x in ns.split(",") if x]:
            run_estimate(pat, params, a.method, start="mid", seed=0, starts=n, batch=batch)  # compile
            t = time.perf_counter()
            r = run_estimate(pat, params, a.method, start="mid", seed=0, starts=n, batch=batch)
            wall = time.perf_counter() - t
            rows.append({"batch": batch, "starts": n, "wall_s": wall, "best_cost": r["cost"],
                         "reached_best": r["multistart"]["reached_best_minimum"],
                         "E_lv_s_ape": next(x["ape_percent"] for x in r["parameters"] if x["name"] == "E_lv_s"),
                         "E_lv_d_ape": next(x["ape_percent"] for x in r["parameters"] if x["name"] == "E_lv_d")})
            print(rows[-1], flush=True)
    prow = []
    if a.patients:
        pats = {s: synthesize(load_case("healthy"), "D2", s) for s in range(max(int(x) for x in a.patients.split(",")))}
        run_estimate(synthesize(load_case("healthy"), "D2", 999), params, a.method, start="mid")  # compile
        for n in [int(x) for x in a.patients.split(",")]:
            t = time.perf_counter()
            rs = [run_estimate(pats[s], params, a.method, start="mid") for s in range(n)]
            prow.append({"patients": n, "wall_s": time.perf_counter() - t,
                         "E_lv_s_ape_median": float(sorted(next(x["ape_percent"] for x in r["parameters"] if x["name"] == "E_lv_s") for r in rs)[n // 2]),
                         "E_lv_d_ape_median": float(sorted(next(x["ape_percent"] for x in r["parameters"] if x["name"] == "E_lv_d") for r in rs)[n // 2])})
            print(prow[-1], flush=True)
    one = next(r["wall_s"] for r in rows if r["batch"] == "sequential" and r["starts"] == 1)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    lines = [f"# Multiple starts ({a.method}, healthy D2 seed 0, params paper, start mid + Latin hypercube)", "",
             f"Command: `python benchmarks/multistart.py --method {a.method} --ns {a.ns} --vmap-ns {a.vmap_ns} "
             f"--patients {a.patients}` · "
             f"commit {commit} · {platform.machine()} {os.cpu_count()} cores · cvfit {cvfit.__version__}. "
             "Compiled before timing.", "",
             "| batch | starts | wall s | ratio to one fit | best cost | starts at the best minimum | E_lv_s APE % | E_lv_d APE % |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['batch']} | {r['starts']} | {r['wall_s']:.1f} | {r['wall_s'] / one:.1f} | {r['best_cost']:.4f} | "
                     f"{r['reached_best']} | {r['E_lv_s_ape']:.2f} | {r['E_lv_d_ape']:.2f} |")
    if prow:
        lines += ["", "Patients (healthy D2 seeds 0..N-1, one start each, one after the other, compiled programs shared):", "",
                  "| patients | wall s | ratio to one patient | median E_lv_s APE % | median E_lv_d APE % |", "|---|---|---|---|---|"]
        for r in prow:
            lines.append(f"| {r['patients']} | {r['wall_s']:.1f} | {r['wall_s'] / prow[0]['wall_s']:.1f} | "
                         f"{r['E_lv_s_ape_median']:.2f} | {r['E_lv_d_ape_median']:.2f} |")
    out = ROOT / "benchmarks" / "results"
    (out / "multistart.md").write_text("\n".join(lines) + "\n")
    (out / "multistart.json").write_text(json.dumps({"commit": commit, "rows": rows, "patients": prow}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
