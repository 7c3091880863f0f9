"""Case study 1 (healthy) estimates with D2 and D3: APE per parameter, MAPE, wall time.

    python benchmarks/estimate_case1.py [--seeds 3] [--methods adam-lbfgs,lm] [--params paper]

For each noise seed and dataset: ``cvfit synth healthy`` then ``run_estimate`` from the ``mid``
start (the middle of every bound). Also times the whole ``cvfit estimate`` command in fresh
processes with an empty and then a warm compilation cache. Writes
``benchmarks/results/estimate_case1.md`` and ``.json``; the study's table 4 numbers are the only
typed ones.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: Table 4 of the study, Adam + LBFGS columns (D2, D3), in eq. 28 order (15 rows; no P_PAT).
STUDY_LBFGS = {
    "D2": {"E_lv_s": 0.06, "E_lv_d": 3.05, "E_rv_s": 1.79, "E_rv_d": 8.37, "E_la_max": 5.05, "E_la_min": 3.41,
           "V_lv0": 39.26, "C_AS": 2.90, "R_AS": 3.89, "C_SAT": 7.16, "R_SAT": 10.95, "R_PAT": 4.17,
           "P_PVN": 5.80, "P_SVN": 2.86, "P_PS": 4.97, "MAPE": 6.91},
    "D3": {"E_lv_s": 0.23, "E_lv_d": 5.17, "E_rv_s": 2.54, "E_rv_d": 0.77, "E_la_max": 6.03, "E_la_min": 7.56,
           "V_lv0": 38.41, "C_AS": 4.55, "R_AS": 6.73, "C_SAT": 7.54, "R_SAT": 9.51, "R_PAT": 3.32,
           "P_PVN": 2.86, "P_SVN": 2.81, "P_PS": 2.03, "MAPE": 6.67},
}


def cli_timing(patient_file: str, params: str) -> dict:
    """Wall time of the whole default ``cvfit estimate`` in fresh processes: cold, then warm cache."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        for label in ("cold", "warm"):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "cvfit", "estimate", patient_file, "--params", params, "-q",
                            "-o", os.devnull], env={**os.environ, "CVFIT_CACHE_DIR": cache}, check=True)
            out[label] = time.perf_counter() - t
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--methods", default="adam-lbfgs,lm")
    ap.add_argument("--params", default="paper", help="paper (eq. 28) or default (the sensitivity subset)")
    a = ap.parse_args()

    import cvfit
    from cvfit import registry as reg
    from cvfit.estimate import default_parameters, run_estimate
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET) if a.params == "paper" else list(default_parameters())
    case = load_case("healthy")
    runs = []
    for ds in ("D2", "D3"):
        for seed in range(a.seeds):
            pat = synthesize(case, ds, seed)
            for m in a.methods.split(","):
                t = time.perf_counter()
                r = run_estimate(pat, params, m, start="mid")
                wall = time.perf_counter() - t
                runs.append({"dataset": ds, "seed": seed, "method": m, "wall_s": wall,
                             "ape": {row["name"]: row["ape_percent"] for row in r["parameters"]},
                             "mape": r["mape_percent"], "cost": r["cost"], "iterations": r["iterations"],
                             "evaluations": r["function_evaluations"], "stopped_by": r["stopped_by"],
                             "compile_s": r["timing_s"]["compile"], "run_s": r["timing_s"]["run"]})
                print(f"{ds} seed {seed} {m}: MAPE {r['mape_percent']:.2f} E_lv_s {runs[-1]['ape']['E_lv_s']:.2f} "
                      f"E_lv_d {runs[-1]['ape']['E_lv_d']:.2f} cost {r['cost']:.4f} {wall:.1f} s", flush=True)
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "p.json"
        f.write_text(synthesize(case, "D2", 0).model_dump_json(exclude_none=True))
        timing = cli_timing(str(f), a.params)

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    names = [n for n in runs[0]["ape"]]
    methods = a.methods.split(",")
    lines = [f"# Case study 1 (healthy): estimates with D2 and D3, start `mid`, parameters `{a.params}`", "",
             f"Command: `python benchmarks/estimate_case1.py --seeds {a.seeds} --methods {a.methods} --params {a.params}` · "
             f"commit {commit} · {platform.machine()} {os.cpu_count()} cores · cvfit {cvfit.__version__}. "
             f"Cells: mean ± SD of the APE (%) over {a.seeds} noise seeds; `study` = table 4, Adam+LBFGS, one draw.", ""]
    head = "| parameter | " + " | ".join(f"{ds} {m}" for ds in ("D2", "D3") for m in methods) + " | D2 study | D3 study |"
    lines += [head, "|" + "---|" * (3 + 2 * len(methods))]

    def cell(ds, m, key):
        v = [r["ape"][key] if key != "MAPE" else r["mape"] for r in runs if r["dataset"] == ds and r["method"] == m]
        return f"{np.mean(v):.2f} ± {np.std(v):.2f}"

    for n in names + ["MAPE"]:
        lines.append(f"| {n} | " + " | ".join(cell(ds, m, n) for ds in ("D2", "D3") for m in methods)
                     + f" | {STUDY_LBFGS['D2'].get(n, '-')} | {STUDY_LBFGS['D3'].get(n, '-')} |")
    lines += ["", "| dataset | method | wall s (mean) | compile s | run s | iterations | model solves | final cost | stopped by |",
              "|---|---|---|---|---|---|---|---|---|"]
    for ds in ("D2", "D3"):
        for m in methods:
            rs = [r for r in runs if r["dataset"] == ds and r["method"] == m]
            lines.append(f"| {ds} | {m} | {np.mean([r['wall_s'] for r in rs]):.1f} | {np.mean([r['compile_s'] for r in rs]):.1f} | "
                         f"{np.mean([r['run_s'] for r in rs]):.1f} | {np.mean([r['iterations'] for r in rs]):.0f} | "
                         f"{np.mean([r['evaluations'] for r in rs]):.0f} | {np.mean([r['cost'] for r in rs]):.4f} | "
                         f"{'; '.join(sorted({r['stopped_by'][:40] for r in rs}))} |")
    lines += ["", f"Whole `cvfit estimate` command (D2, seed 0, `--params {a.params}`, default adam-lbfgs), fresh process: "
              f"cold cache {timing['cold']:.1f} s, warm cache {timing['warm']:.1f} s. Study: ≈ 40 s on an M1."]
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"estimate_case1_{a.params}.md").write_text("\n".join(lines) + "\n")
    (out / f"estimate_case1_{a.params}.json").write_text(json.dumps({"commit": commit, "runs": runs, "cli_timing_s": timing}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
