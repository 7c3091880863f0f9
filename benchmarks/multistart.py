"""Multiple starts: wall time against one fit, and whether the screen keeps the best basin.

    python benchmarks/multistart.py [--method lm] [--configs 1,4k4,4k2,16k2,16k16]
                                    [--instances healthy:0,aortic_stenosis:7,healthy:6]
                                    [--batch parallel] [--vmap-configs 4k4] [--patients 1,4,16]

Every instance is a D2 file (case:seed), the study's parameters, start `mid` plus a seeded
Latin hypercube (``cvfit estimate --starts N --keep K``; config ``N`` alone or ``NkN`` fits all
N starts to the end, ``NkK`` screens them and fits the K best). The default instances are the
first healthy D2 seed and two seeds whose `mid` fit ends in a local minimum
(benchmarks/results/paper_tables.md). For each instance and config: wall time and its ratio to
the one-start fit of the same instance, model solves over all starts, the best cost against the
cost at the truth, and the elastance APEs and MAPE. Everything is compiled before timing (a
3-start, 2-kept run of a separate seed). Patients: healthy D2 seeds 0..N-1 fitted with the same
compiled programs as ``cvfit estimate a.json b.json ... --batch B`` does. Writes
``benchmarks/results/multistart.md`` / ``.json`` (``multistart_<batch>.*`` for a ``--batch``
other than parallel). Run it on an otherwise idle machine: ``parallel`` uses every core.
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


def parse_config(c: str) -> tuple[int, int]:
    n, _, k = c.partition("k")
    return int(n), int(k) if k else int(n)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="lm")
    ap.add_argument("--configs", default="1,4k4,4k2,16k2,16k16", help="N (every start fitted) or NkK (K kept)")
    ap.add_argument("--instances", default="healthy:0,aortic_stenosis:7,healthy:6", help="D2 case:seed,...")
    ap.add_argument("--batch", default="parallel", help="cvfit estimate --batch for the configs")
    ap.add_argument("--vmap-configs", default="", help="configs also run with --batch vmap (first instance only)")
    ap.add_argument("--patients", default="1,4,16")
    a = ap.parse_args()
    import cvfit
    from cvfit import registry as reg
    from cvfit.estimate import run_estimate, run_estimates
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    params = list(reg.PAPER_SUBSET)
    configs = [c for c in a.configs.split(",") if c]
    if "1" not in configs:
        configs.insert(0, "1")  # the denominator of every ratio
    run_estimate(synthesize(load_case("healthy"), "D2", 999), params, a.method, start="mid", seed=0, starts=3, keep=2)

    def one(pat, cfg, batch):
        n, k = parse_config(cfg)
        t = time.perf_counter()
        r = run_estimate(pat, params, a.method, start="mid", seed=0, starts=n, keep=k, batch=batch)
        ape = {x["name"]: x["ape_percent"] for x in r["parameters"]}
        ms = r["multistart"]
        return {"starts": n, "kept": len(ms["kept"]), "batch": batch, "wall_s": time.perf_counter() - t,
                "model_solves": ms["model_solves_all_starts"], "best": ms["best"], "cost": r["cost"],
                "cost_truth": r["cost_at_truth"], "reached_best": ms["reached_best_minimum"],
                "E_lv_s_ape": ape["E_lv_s"], "E_lv_d_ape": ape["E_lv_d"], "mape": r["mape_percent"]}

    rows = []
    insts = [(c, int(s)) for c, s in (x.split(":") for x in a.instances.split(",") if x)]
    for i, (case, seed) in enumerate(insts):
        pat = synthesize(load_case(case), "D2", seed)
        runs = [(cfg, a.batch) for cfg in configs] + ([(cfg, "vmap") for cfg in a.vmap_configs.split(",") if cfg]
                                                            if i == 0 else [])
        for cfg, batch in runs:
            rows.append({"case": case, "seed": seed, **one(pat, cfg, batch)})
            print(rows[-1], flush=True)
    prow = []
    if a.patients:
        ns = [int(x) for x in a.patients.split(",")]
        pats = {s: synthesize(load_case("healthy"), "D2", s) for s in range(max(ns))}
        for n in ns:
            t = time.perf_counter()
            rs = run_estimates([pats[s] for s in range(n)], params, a.method, a.batch, start="mid")
            apes = {p: [next(x["ape_percent"] for x in r["parameters"] if x["name"] == p) for r in rs]
                    for p in ("E_lv_s", "E_lv_d")}
            prow.append({"patients": n, "wall_s": time.perf_counter() - t,
                         **{f"{p}_ape_median": float(np.median(v)) for p, v in apes.items()}})
            print(prow[-1], flush=True)

    cmd = " ".join(["python", "benchmarks/multistart.py"] + sys.argv[1:])
    L = [f"# Multiple starts ({a.method}, D2, params paper, start `mid` + Latin hypercube)", "",
         f"Command: `{cmd}` · commit {commit} · {platform.machine()} {os.cpu_count()} cores · cvfit {cvfit.__version__}. "
         "Compiled before timing.", "",
         "`kept` = starts fitted to the end after the screen (every start first takes "
         "the screen's Levenberg-Marquardt iterations when kept < starts; `cvfit estimate --starts N --keep K`). "
         "`ratio` = wall time over the same instance's one-start fit. `cost ≤ truth`: the best fit is at least "
         "as good as the truth (not a local minimum).", "",
         "| instance | starts | kept | batch | wall s | ratio | model solves | best cost | cost at truth | cost ≤ truth "
         "| starts at the best minimum | E_lv_s APE % | E_lv_d APE % | MAPE % |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        base = next(x["wall_s"] for x in rows if (x["case"], x["seed"], x["starts"]) == (r["case"], r["seed"], 1))
        L.append(f"| {r['case']} {r['seed']} | {r['starts']} | {r['kept']} | {r['batch']} | {r['wall_s']:.1f} | "
                 f"{r['wall_s'] / base:.2f} | {r['model_solves']} | {r['cost']:.4f} | {r['cost_truth']:.4f} | "
                 f"{'yes' if r['cost'] <= r['cost_truth'] * (1 + 1e-6) else 'no'} | {r['reached_best']} of {r['kept']} | "
                 f"{r['E_lv_s_ape']:.2f} | {r['E_lv_d_ape']:.2f} | {r['mape']:.2f} |")
    if prow:
        L += ["", f"Patients (healthy D2 seeds 0..N-1, one start each, compiled programs shared, `--batch {a.batch}`):", "",
              "| patients | wall s | ratio to one patient | median E_lv_s APE % | median E_lv_d APE % |", "|---|---|---|---|---|"]
        for r in prow:
            L.append(f"| {r['patients']} | {r['wall_s']:.1f} | {r['wall_s'] / prow[0]['wall_s']:.1f} | "
                     f"{r['E_lv_s_ape_median']:.2f} | {r['E_lv_d_ape_median']:.2f} |")
    out = ROOT / "benchmarks" / "results"
    stem = "multistart" + ("" if a.batch == "parallel" else f"_{a.batch}")
    (out / f"{stem}.md").write_text("\n".join(L) + "\n")
    (out / f"{stem}.json").write_text(json.dumps({"command": cmd, "commit": commit, "rows": rows, "patients": prow},
                                                    indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
