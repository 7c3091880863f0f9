"""Is a stored adam fit's difference from its rerun the code or the machine?

    python benchmarks/machine_bits.py --case healthy --dataset D2 --seed 1 --commits 0e04098,HEAD --stores-at baa6368

For each commit (a temporary ``git worktree``; its own ``cvfit`` on ``PYTHONPATH``), in a fresh
process with the paper-tables workers' XLA flags: the first Adam run of an ``adam`` fit from
``mid`` (:func:`cvfit.fit._adam`, the study's 1000 iterations with the early stop) and the
goodness-of-fit rescue's screen (:func:`cvfit.estimate.screen_starts` over
:func:`cvfit.estimate.starting_points`' ``RESCUE_STARTS + 1`` starts) of the fit's patient file,
printed to the last digit beside the stored records' screen costs (``rescue.attempts``, every
stored record of that file, method ``adam``, current rules). Where every commit gives the same
digits and they differ from a stored record's, the stored fit came from another machine's last
bits, not from the code. Writes ``benchmarks/results/machine_bits_<case>_<dataset>_seed<seed>.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STORE = ROOT / "benchmarks" / "results" / "paper_tables.cells.jsonl"

PROBE = r"""
import json, os, sys
os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false"
import jax
import numpy as np
from cvfit import estimate as E, fit as F, registry as reg
from cvfit.schema import load_case
from cvfit.synth import synthesize
case, ds, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
pat = synthesize(load_case(case), ds, seed, noise=True)
params = list(reg.PAPER_SUBSET)
pr, _ = E.build_problem(pat, params, flows="quasi-steady", volumes="estimated", p_pat="tied",
                        p_sat="estimated", weights="noise")
Z0 = E.starting_points(pr, params, "mid", 0, E.RESCUE_STARTS + 1)
_, scr = E.screen_starts(pr, Z0, 2, None, "parallel")
z = E.start_point(pr, params, "mid", 0)
_, hist, ph = F._adam(pr, np.atleast_2d(z), F.ADAM_ITERS, jax.value_and_grad(E.cost), "Adam", None, early_stop=True)
print(json.dumps({"screen": [float(c) for c in scr.history[-1]], "adam_iterations": len(hist),
                  "adam_last": float(hist[-1][0]), "adam_stopped": ph.stopped_by[0]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--commits", default="HEAD", help="comma-separated commits to run the probe at")
    ap.add_argument("--stores-at", default="", help="comma-separated commits whose stored records (the store "
                    "file as committed there) are listed too, beside the working store's")
    a = ap.parse_args()
    texts = [STORE.read_text()] + [subprocess.run(["git", "-C", str(ROOT), "show", f"{c}:{STORE.relative_to(ROOT)}"],
                                                  capture_output=True, text=True, check=True).stdout
                                   for c in a.stores_at.split(",") if c]
    stored = {}
    for text in texts:
        for r in map(json.loads, text.splitlines()):
            if (r["case"], r["dataset"], r["method"], r.get("seed"), r.get("subset"), r.get("weights"),
                    r.get("profile")) == (a.case, a.dataset, "adam", a.seed, "paper", "noise", "wide"):
                stored.setdefault((r["commit"], r["cost"]), r)
    stored = list(stored.values())
    runs = {}
    for c in a.commits.split(","):
        sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", c], capture_output=True, text=True,
                             check=True).stdout.strip()
        with tempfile.TemporaryDirectory() as tmp:
            wt = Path(tmp) / "wt"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(wt), sha], check=True)
            try:
                out = subprocess.run([sys.executable, "-c", PROBE, a.case, a.dataset, str(a.seed)], capture_output=True,
                                     text=True, env=dict(os.environ, PYTHONPATH=str(wt)), cwd=tmp)
            finally:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], check=True)
        if out.returncode:
            sys.exit(f"probe at {sha} failed:\n{out.stderr[-2000:]}")
        runs[sha] = json.loads(out.stdout.strip().splitlines()[-1])
        print(sha, runs[sha], flush=True)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    starts = sorted({x["start"] for r in stored for x in (r.get("rescue") or {}).get("attempts", [])})
    L = [f"# Code or machine? {a.case} {a.dataset} seed {a.seed}, adam", "",
         f"Command: `python benchmarks/machine_bits.py --case {a.case} --dataset {a.dataset} --seed {a.seed} "
         f"--commits {a.commits}" + (f" --stores-at {a.stores_at}" if a.stores_at else "") + f"` · run from {head} · {platform.machine()} {os.cpu_count()} cores "
         f"({platform.processor() or 'cpu'}). Method: the script's docstring.", "",
         "| | " + " | ".join(["first Adam run: iterations, last cost"] + [f"screen, start {j}" for j in starts]) + " |",
         "|---|" + "---|" * (1 + len(starts))]
    for sha, x in runs.items():
        L.append(f"| probe at {sha} | {x['adam_iterations']}, {x['adam_last']!r} | "
                 + " | ".join(repr(x["screen"][j]) for j in starts) + " |")
    for r in stored:
        sc = {x["start"]: x["screen_cost"] for x in (r.get("rescue") or {}).get("attempts", [])}
        L.append(f"| stored fit at {r['commit']} | - | " + " | ".join(repr(sc[j]) if j in sc else "-" for j in starts) + " |")
    out = ROOT / "benchmarks" / "results" / f"machine_bits_{a.case}_{a.dataset}_seed{a.seed}.md"
    out.write_text("\n".join(L) + "\n")
    print("\n".join(L))
    print("wrote", out.relative_to(ROOT))


if __name__ == "__main__":
    main()
