"""How many Levenberg-Marquardt steps a profile point's fit needs (cvfit.fit.PROFILE_STATIONARY_STEPS).

    python benchmarks/profile_point_steps.py

Aortic stenosis D3 seed 34, lm from `mid` (noise weights, ``--scan 0``: the fit ends in the
C_AS local minimum), then four profile points (an unknown held), each fitted twice from the
estimate: LM to its own test (the ``lm`` method's stage) and :func:`cvfit.fit.profile_point_fit`
(stopped once the cost has not fallen by 1e-6 relative in 5 steps). Prints the steps and model
solves, the rise d = cost - cost at the estimate, and when the cost first came within 0.01 of
LM's own end;
writes ``benchmarks/results/profile_point_steps.md``.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from cvfit import fit as F
    from cvfit import registry as reg
    from cvfit.estimate import build_problem, run_estimate
    from cvfit.profile import held
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    params = list(reg.PAPER_SUBSET)
    pat = synthesize(load_case("aortic_stenosis"), "D3", 34)
    r = run_estimate(pat, params, "lm", start="mid", weights="noise", p_sat="estimated", scan=0, profile="none")
    pr, _ = build_problem(pat, params, weights="noise", p_sat="estimated")
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    z = (np.array([row["estimate"] for row in r["parameters"]]) - lo) / (hi - lo)
    c0 = r["cost"]
    L = ["# Steps of a profile point's fit", "",
         f"Command: `python benchmarks/profile_point_steps.py` · commit {commit} · {platform.machine()} "
         f"{os.cpu_count()} cores.", "",
         f"Aortic stenosis D3 seed 34, lm from `mid`, noise weights, `--scan 0`: cost {c0:.2f}. Each point fitted "
         "from the estimate with the unknown held.", "",
         "| held | LM to its own test: steps (model solves) | d | steps until within 0.01 of its end | "
         "profile_point_fit: model solves | d | s |",
         "|---|---|---|---|---|---|---|"]
    for name, v in (("C_AS", 0.02), ("C_AS", 0.0373), ("E_lv_s", 2.4405), ("R_AS", 0.0025)):
        i = r["estimated"].index(name)
        ph = held(pr, i, v)
        rr = F.fit_starts(ph, z[None], "lm", None, "sequential")
        h = rr.history[:, 0]
        within = int(np.argmax(np.abs(h - h[-1]) <= 0.01)) + 1
        n_lm = sum(int(p.evaluations[0]) for p in rr.phases)
        t = time.perf_counter()
        _, c, n = F.profile_point_fit(ph, z)
        s = time.perf_counter() - t
        L.append(f"| {name} = {v:g} | {len(h)} ({n_lm}) | {h[-1] - c0:+.3f} | {within} | {n} | {c - c0:+.3f} | {s:.1f} |")
    out = ROOT / "benchmarks" / "results"
    (out / "profile_point_steps.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
