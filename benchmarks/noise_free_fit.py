"""The fit of ``tests/test_estimate.py::test_noise_free_data_recovers_the_elastances``, timed and
counted: noise-free healthy data, the paper's unknowns, a start 0.05 (scaled) around the truth
(``default_rng(0)``), ``cvfit.fit.fit`` with each method, on D2 and D3.

    python benchmarks/noise_free_fit.py

Why the test fits adam-lbfgs on D2 and lm on D3: on noise-free data L-BFGS's first-order test,
relative to a cost the fit drives towards zero, takes many steps, and on D3 more than on D2.
Writes ``benchmarks/results/noise_free_fit.md``.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CELLS = [("adam-lbfgs", "D2"), ("adam-lbfgs", "D3"), ("lm", "D3")]


def main() -> None:
    import numpy as np

    import cvfit  # noqa: F401  (float64, the compilation cache)
    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import registry as reg
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    lines = ["# The noise-free recovery test's fit", "",
             f"Command: `python benchmarks/noise_free_fit.py` · commit {commit} · {platform.machine()} "
             f"{os.cpu_count()} cores · nothing else is known about the load: wall times are this run's.", "",
             "| method | dataset | wall s (compile included) | iterations by phase | cost start → end | "
             "E_lv_s APE % | E_lv_d APE % |", "|---|---|---|---|---|---|---|"]
    for method, ds in CELLS:
        pat = synthesize(load_case("healthy"), ds, None, noise=False)
        pr, _ = E.build_problem(pat, params)
        zt = E.truth_point(pat, pr, params)
        z0 = np.clip(zt + np.random.default_rng(0).uniform(-0.05, 0.05, zt.size), 0.01, 0.99)
        t = time.perf_counter()
        res = F.fit(pr, z0, method)
        wall = time.perf_counter() - t
        theta = np.asarray(pr.lower) + res.z[0] * np.asarray(pr.upper - pr.lower)
        ape = [100 * abs(theta[i] - pat.truth.parameters[n]) / pat.truth.parameters[n]
               for i, n in enumerate(("E_lv_s", "E_lv_d"))]
        its = ", ".join(f"{ph.name} {ph.iterations[0]}" for ph in res.phases)
        lines.append(f"| {method} | {ds} | {wall:.1f} | {its} | {res.history[0, 0]:.3g} → {res.history[-1, 0]:.2g} | "
                     f"{ape[0]:.2g} | {ape[1]:.2g} |")
        print(lines[-1], flush=True)
    (ROOT / "benchmarks" / "results" / "noise_free_fit.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
