"""How closely ``paper_tables.py --reprofile`` reproduces the profiles of a full run.

    python benchmarks/reprofile_check.py --case aortic_stenosis --dataset D3 --method adam-lbfgs --seeds 10

``paper_tables.py --reprofile`` brings stored fits under a new profile rule by running only their
profile stage again at the stored estimate (``paper_tables.reprofile_cell``). Here it runs under
the stored fits' own rule (``cvfit.profile.PROFILE_INWARD`` set to 0, the rule before the
changelog's seventeenth round) on the stored current-rule fits of one cell whose profiles found
no lower minimum, and compares each profiled unknown's interval with the stored one (that the fit's
own run computed): the relative difference of each end (the rebuilt estimate starts from the
stored parameters, so the fits agree to their tolerances, not to the last digit), the profiled
unknowns and the seconds. Prints and writes ``benchmarks/results/reprofile_check_<case>_<dataset>_<method>.md``.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paper_tables as PT  # noqa: E402

STORE = ROOT / "benchmarks" / "results" / "paper_tables.cells.jsonl"


def main() -> None:
    from cvfit import profile as P

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="aortic_stenosis")
    ap.add_argument("--dataset", default="D3")
    ap.add_argument("--method", default="adam-lbfgs")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    a = ap.parse_args()
    rules = PT.parser().parse_args([])
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    stored = [r for r in map(json.loads, STORE.read_text().splitlines())
              if (r["case"], r["dataset"], r["method"], r["subset"]) == (a.case, a.dataset, a.method, "paper")
              and r["seed"] is not None and r["seed"] < a.seeds and PT.profile_rule(r) == "wide" and PT.reprofilable(r)
              and PT.covered(dict(r, profile_inward=P.PROFILE_INWARD, profile_gate=PT.PROFILE_GATE), rules)]  # but for the profile rule
    P.PROFILE_INWARD = 0.0  # the stored fits' rule
    L = [f"# `--reprofile` against the full run's profiles: {a.case} {a.dataset} {a.method}", "",
         f"Command: `python benchmarks/reprofile_check.py --case {a.case} --dataset {a.dataset} --method {a.method} "
         f"--seeds {a.seeds}` · commit {commit} · {platform.machine()} {os.cpu_count()} cores. Method: the script's "
         "docstring.", "",
         "| seed | profiled (stored) | profiled (again) | largest relative difference of an end | unknown | "
         "stored interval | again | profile s stored | again |", "|---|---|---|---|---|---|---|---|---|"]
    worst = 0.0
    t0 = time.perf_counter()
    for r in sorted(stored, key=lambda r: r["seed"]):
        task = dict(r, profile="wide", profile_inward=0.0, commit=commit, command="reprofile_check", workers=1,
                    stored=r)  # a full task too: a profile that found a lower minimum reruns the fit
        n = PT.reprofile_cell(task)
        prof = [p for p in r["ci95"] if r["interval"][p] == "profile"]
        again = [p for p in n["ci95"] if n["interval"][p] == "profile"]
        diffs = {p: max(abs(n["ci95"][p][j] - r["ci95"][p][j]) / abs(r["ci95"][p][j]) for j in (0, 1))
                 for p in set(prof) & set(again)}
        p = max(diffs, key=diffs.get) if diffs else None
        worst = max([worst, *diffs.values()])
        line = (f"| {r['seed']} | {', '.join(prof) or '-'} | {', '.join(again) or '-'} | "
                + (f"{diffs[p]:.1e} | {p} | ({r['ci95'][p][0]:.5g}, {r['ci95'][p][1]:.5g}) | "
                   f"({n['ci95'][p][0]:.5g}, {n['ci95'][p][1]:.5g})" if p else "- | - | - | -")
                + f" | {(r.get('profile_summary') or {}).get('seconds', 0):.1f} | "
                f"{(n.get('profile_summary') or {}).get('seconds', 0):.1f} |")
        print(line, flush=True)
        L.append(line)
    L += ["", f"{len(stored)} fits; the largest relative difference of a profile interval's end: {worst:.1e}; "
          f"wall time {time.perf_counter() - t0:.0f} s."]
    out = ROOT / "benchmarks" / "results" / f"reprofile_check_{a.case}_{a.dataset}_{a.method}.md"
    out.write_text("\n".join(L) + "\n")
    print(L[-1], f"\nwrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
