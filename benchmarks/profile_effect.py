"""What the profiles changed, seed for seed: two stored coverage runs of one file (without and
with ``--profile``) compared, no fit run.

    python benchmarks/profile_effect.py BEFORE.json AFTER.json [--unknown C_AS]

For each run: the seeds whose cost differs (the fits a profile moved) and by how much; how many
fits have the unknown within 50 % of the truth; the mean over seeds of the MAPE over table 4's
15 rows (the parameters and initial pressures: the unknowns not anchored to a measurement); and,
among the fits with the unknown within 50 %, the largest |error| in units of the stated SD
(interval half-width / 1.96), and the errors of the others. Appends a section to ``benchmarks/results/profile_effect.md``
(rewritten when the same pair is compared again).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
Z95 = 1.959963984540054
ANCHORED = ("P_SAT", "V_la", "V_lv", "V_ra", "V_rv")


def summary(runs, unknown):
    within, mape, z, far = 0, [], [], []
    for r in runs:
        rows = {x["name"]: x for x in r["rows"]}
        u = rows[unknown]
        err = u["estimate"] / u["truth"] - 1
        if abs(err) > 0.5:
            far.append(100 * err)
        else:
            within += 1
            sd = (u["ci95"][1] - u["ci95"][0]) / 2 / Z95
            z.append(abs(u["estimate"] - u["truth"]) / sd)
        mape.append(np.mean([x["ape_percent"] for x in r["rows"] if x["name"] not in ANCHORED]))
    return within, float(np.mean(mape)), max(z) if z else float("nan"), far


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--unknown", default="C_AS")
    a = ap.parse_args()
    b, f = (json.loads(Path(p).read_text()) for p in (a.before, a.after))
    moved = [(x["seed"], x["cost"], y["cost"]) for x, y in zip(b["runs"], f["runs"])
             if abs(x["cost"] - y["cost"]) > 1e-9 * abs(x["cost"])]
    n = len(b["runs"])
    wb, mb, zb, fb = summary(b["runs"], a.unknown)
    wf, mf, zf, ff = summary(f["runs"], a.unknown)
    rng = lambda e: f" (errors {min(e):+.1f} to {max(e):+.1f} %)" if e else ""  # noqa: E731
    title = f"## {Path(a.before).name} -> {Path(a.after).name}"
    L = [title, "",
         f"Command: `python benchmarks/profile_effect.py {a.before} {a.after} --unknown {a.unknown}` (stored runs at "
         f"{b['commit']} and {f['commit']}).", "",
         f"- Fits whose cost changed: {len(moved)} of {n} ("
         + "; ".join(f"seed {s} {c0:.2f} -> {c1:.2f}, {c0 - c1:.2f} lower" for s, c0, c1 in moved)
         + f"); the other {n - len(moved)} identical.",
         f"- {a.unknown} within 50 % of the truth: {wb} -> {wf} of {n}; the others{rng(fb)} ->{rng(ff) or ' none'}.",
         f"- MAPE over table 4's 15 rows, mean over seeds: {mb:.2f} -> {mf:.2f} %.",
         f"- Largest |error| / stated SD of {a.unknown} among the fits within 50 %: {zb:.2f} -> {zf:.2f}.", ""]
    out = ROOT / "benchmarks" / "results" / "profile_effect.md"
    old = out.read_text() if out.exists() else "# What the profiles changed (`benchmarks/profile_effect.py`)\n\n"
    parts = [p for p in old.split("\n## ") if p and not p.startswith(title[3:])]
    head, rest = parts[0], parts[1:]
    text = head.rstrip("\n") + "\n\n" + "".join("## " + p.rstrip("\n") + "\n\n" for p in rest) + "\n".join(L) + "\n"
    out.write_text(text)
    print("\n".join(L))


if __name__ == "__main__":
    main()
