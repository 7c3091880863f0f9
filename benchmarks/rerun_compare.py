"""Stored paper-table fits against the same files' fits in an earlier revision of the store.

    python benchmarks/rerun_compare.py [--base 56a39ef] [--method adam-lbfgs] [--datasets D2,D3]

For the fits of the twelfth round's rules (noise weights, start `mid`, the paper subset, noise
seeds; no profile intervals, which came later, b78ee70: so its figures stay reproducible)
in ``benchmarks/results/paper_tables.cells.jsonl`` and in that file at git revision ``--base``:
the largest relative change of the cost, how many changed by more than 1e-6 and 1e-4, the
releases, scan refits and repairs after the scan the current fits made, the mean MAPE per cell
before and after. Prints only (the figures of CHANGELOG's twelfth round and docs/model.md 22g).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paper_tables as P  # noqa: E402

STORE = "benchmarks/results/paper_tables.cells.jsonl"
RULES = argparse.Namespace(start="mid", initial_flows="quasi-steady", initial_volumes="estimated",
                           initial_p_pat="tied", initial_p_sat="estimated", weights="noise", scan=16,
                           valve_check="repair", profile="none")


def fits(text: str, method: str, datasets: list[str]) -> dict:
    out = {}
    for line in text.splitlines():
        r = json.loads(line)
        if (r["method"] == method and r["dataset"] in datasets and r["subset"] == "paper"
                and r["seed"] is not None and P.covered(r, RULES)):
            out[(r["case"], r["dataset"], r["seed"])] = r
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default="56a39ef")
    ap.add_argument("--method", default="adam-lbfgs")
    ap.add_argument("--datasets", default="D2,D3")
    a = ap.parse_args()
    ds = a.datasets.split(",")
    old = fits(subprocess.run(["git", "-C", str(ROOT), "show", f"{a.base}:{STORE}"], capture_output=True, text=True,
                              check=True).stdout, a.method, ds)
    new = fits((ROOT / STORE).read_text(), a.method, ds)
    both = sorted(k for k in new if k in old and new[k]["commit"] != old[k]["commit"])
    rel = np.array([abs(new[k]["cost"] / old[k]["cost"] - 1) for k in both])
    print(f"{len(both)} fits rerun ({', '.join(sorted({new[k]['commit'] for k in both}))} against "
          f"{', '.join(sorted({old[k]['commit'] for k in both}))})")
    if not both:
        return
    print(f"cost change: max {rel.max():.3g} relative; {int(np.sum(rel > 1e-6))} by > 1e-6, {int(np.sum(rel > 1e-4))} by > 1e-4")
    sc = [new[k]["scan_summary"] or {} for k in both]
    print(f"releases {sum(len(s.get('releases', [])) for s in sc)}, scan refits {sum(s.get('refits', 0) for s in sc)}, "
          f"repairs after the scan {sum(len(new[k]['valve_t0'].get('repairs_after_scan', [])) for k in both)}; "
          f"at or below the truth's cost {sum(new[k]['cost'] <= new[k]['cost_truth'] for k in both)} of {len(both)}")
    for cell in sorted({k[:2] for k in both}):
        ks = [k for k in both if k[:2] == cell]
        mo, mn = ([d[k]["mape_table4"] for k in ks] for d in (old, new))
        print(f"{cell[0]} {cell[1]}: {len(ks)} fits, MAPE {np.mean(mo):.2f} ± {np.std(mo):.2f} -> "
              f"{np.mean(mn):.2f} ± {np.std(mn):.2f}")


if __name__ == "__main__":
    main()
