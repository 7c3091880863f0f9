"""cvfit's sensitivity analysis beside the study's (sec. 3.1) for the three bundled cases.

    python benchmarks/sensitivity_table.py

Runs ``cvfit.sensitivity`` (AD) for healthy / aortic stenosis / mitral
regurgitation, on the periodic steady state and on a single beat, and writes
``benchmarks/results/sensitivity.md`` and ``.json``. The study's numbers are the only typed ones.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Sec. 3.1 of the study (healthy case): percentages quoted in the text, and eq. 28's subset.
PAPER = {"E_lv_d": (37.8, 71.2), "C_AS": (18.5, 5.0), "E_lv_s": (12.7, 8.0)}
PAPER_SUBSET = ["E_lv_s", "E_lv_d", "E_rv_s", "E_rv_d", "E_la_max", "E_la_min", "V_lv0", "C_AS", "R_AS",
                "C_SAT", "R_SAT", "R_PAT"]


def main() -> None:
    import cvfit
    from cvfit import load_case
    from cvfit import sensitivity as run_sensitivity

    results = {}
    for case in ("healthy", "aortic_stenosis", "mitral_regurgitation"):
        for mode in ("steady", "beat"):
            t = time.perf_counter()
            res = run_sensitivity(load_case(case), method="ad", mode=mode)
            res["wall_s"] = time.perf_counter() - t
            results[f"{case}/{mode}"] = res
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    lines = [
        "# Sensitivity analysis: cvfit beside the study (sec. 3.1, eq. 28)",
        "",
        f"Command: `python benchmarks/sensitivity_table.py` · commit {commit} · "
        f"{platform.machine()} {os.cpu_count()} cores · cvfit {cvfit.__version__}. AD (forward sensitivities), "
        "threshold 99 %, 32 parameters of tables 1–2, bounds as printed.",
        "",
        "## Healthy case: the study's three quoted parameters",
        "",
        "| parameter | study P % | study V % | steady P % | steady V % | one beat P % | one beat V % |",
        "|---|---|---|---|---|---|---|",
    ]
    rows = {m: {r["name"]: r for r in results[f"healthy/{m}"]["parameters"]} for m in ("steady", "beat")}
    for n, (pp, pv) in PAPER.items():
        s, b = rows["steady"][n], rows["beat"][n]
        lines.append(f"| {n} | {pp} | {pv} | {s['SP_P_ad']:.1f} | {s['SP_V_ad']:.1f} | {b['SP_P_ad']:.1f} | {b['SP_V_ad']:.1f} |")
    lines += ["", "## Subsets", "",
              "| case | mode | size | subset (most influential first) | shares P / V % | in study's 12 | study's 12 missing |",
              "|---|---|---|---|---|---|---|"]
    for key, res in results.items():
        sub = res["subset"]
        merged = {g[0]: g for g in res["subset_merged"]}
        covered = set(sub) | {n for g in res["subset_merged"] for n in g}
        lines.append(
            f"| {key.split('/')[0]} | {key.split('/')[1]} | {len(sub)} | "
            + ", ".join(n + (f" (= {'+'.join(merged[n])})" if n in merged else "") for n in sub)
            + f" | {res['subset_share_P_percent']:.2f} / {res['subset_share_V_percent']:.2f} | "
            f"{sum(n in covered for n in PAPER_SUBSET)} | {', '.join(n for n in PAPER_SUBSET if n not in covered) or '-'} |")
    lines += ["", "## Top ten by P % + V % (AD)", ""]
    for key, res in results.items():
        top = res["parameters"][:10]
        lines.append(f"- **{key}** ({res['wall_s']:.1f} s): " + ", ".join(
            f"{r['name']} {r['SP_P_ad']:.1f}/{r['SP_V_ad']:.1f}" for r in top))
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "sensitivity.md").write_text("\n".join(lines) + "\n")
    (out / "sensitivity.json").write_text(json.dumps({"commit": commit, "results": results}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
