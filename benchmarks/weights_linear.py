"""What the residual weights should buy: the linear-theory error of each unknown at the truth,
range-weighted (the study's eq. 20) against noise-weighted (maximum likelihood).

    python benchmarks/weights_linear.py [--seeds 10] [--cases ...] [--datasets D1,D2,D3]

For each case, dataset and noise seed this builds the synthetic file's problem under the default
rules of ``cvfit estimate`` (table 4's unknowns, ``--params paper``) twice, ``--weights range`` and
``--weights noise``, and at the truth takes one sensitivity solve (:func:`cvfit.estimate.jacobians_at`)
each: the covariance ``cvfit estimate`` would report there (:func:`cvfit.uncertainty.covariance`,
channel noise and the measured initial-state inputs). ``predicted MAPE`` = 0.674 x the mean over
table 4's rows of the SD relative to the true value: the MAPE (mean over rows of the median APE) an
unbiased estimator with that covariance would have. No fit is run. Writes
``benchmarks/results/weights_linear.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HALF = 0.674  # median of |N(0, 1)|


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--cases", default="healthy,aortic_stenosis,mitral_regurgitation")
    ap.add_argument("--datasets", default="D1,D2,D3")
    a = ap.parse_args()

    import jax
    from linear_error import at_truth  # this folder's script (python benchmarks/weights_linear.py)

    from cvfit import estimate as E
    from cvfit import registry as reg
    from cvfit import uncertainty as U
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    t0 = time.perf_counter()
    jac = jax.jit(E.jacobians_at)
    params = list(reg.PAPER_SUBSET)
    out = []
    for case in a.cases.split(","):
        for ds in a.datasets.split(","):
            for seed in range(a.seeds):
                pat = synthesize(load_case(case), ds, seed)
                rec = {"case": case, "dataset": ds, "seed": seed,
                       "noise_over_range": {n: c.noise_sd / (max(c.values) - min(c.values))
                                            for n, c in pat.channels.items()}}
                for w in ("range", "noise"):
                    t = at_truth(pat, params, {"weights": w}, jac)
                    cov, _ = U.covariance(t.J, t.stated[t.channel_of] ** 2, t.J_ic, t.sd_ic)
                    rel = 100 * np.sqrt(np.diag(cov)) * (t.hi - t.lo) / np.abs(t.lo + t.zt * (t.hi - t.lo))
                    rec[w] = {"names": list(t.names), "sd_rel_percent": rel.tolist(),
                              "predicted_mape": float(HALF * np.mean(rel[:len(params)]))}
                out.append(rec)
                print(f"{case} {ds} seed {seed}: predicted MAPE range {rec['range']['predicted_mape']:.2f}, "
                      f"noise {rec['noise']['predicted_mape']:.2f}", flush=True)
    wall = time.perf_counter() - t0
    L = ["# Residual weights in the linear theory: range (the study's eq. 20) against noise (maximum likelihood)", "",
         f"Command: `python benchmarks/weights_linear.py --seeds {a.seeds} --cases {a.cases} --datasets {a.datasets}` · "
         f"commit {commit} · {platform.machine()} {os.cpu_count()} cores · {wall / 60:.1f} min. Method: the script's "
         "docstring (the covariance `cvfit estimate` reports, at the truth; no fit).", "",
         "## Predicted MAPE (%), median over seeds", "",
         "| case | dataset | range | noise | noise / range |", "|---|---|---|---|---|"]
    cells = {}
    for r in out:
        cells.setdefault((r["case"], r["dataset"]), []).append(r)
    for (c, d), rs in cells.items():
        pr_, pn = (np.median([r[w]["predicted_mape"] for r in rs]) for w in ("range", "noise"))
        L.append(f"| {c} | {d} | {pr_:.2f} | {pn:.2f} | {pn / pr_:.2f} |")
    L += ["", "## Each channel's noise SD over its range (what the range weights leave unequal), median over seeds", "",
          "| case | dataset | channels |", "|---|---|---|"]
    for (c, d), rs in cells.items():
        L.append(f"| {c} | {d} | " + ", ".join(f"{n} {np.median([r['noise_over_range'][n] for r in rs]):.4f}"
                                             for n in rs[0]["noise_over_range"]) + " |")
    L += ["", "## SD relative to the true value (%), median over seeds: range → noise", ""]
    names = out[0]["noise"]["names"]
    L += ["| case | dataset | " + " | ".join(names) + " |", "|---" * (len(names) + 2) + "|"]
    for (c, d), rs in cells.items():
        nm = rs[0]["noise"]["names"]
        L.append(f"| {c} | {d} | " + " | ".join(
            f"{np.median([r['range']['sd_rel_percent'][nm.index(n)] for r in rs]):.3g} → "
            f"{np.median([r['noise']['sd_rel_percent'][nm.index(n)] for r in rs]):.3g}" if n in nm else "-"
            for n in names) + " |")
    res_dir = ROOT / "benchmarks" / "results"
    (res_dir / "weights_linear.md").write_text("\n".join(L) + "\n")
    (res_dir / "weights_linear.json").write_text(json.dumps({"commit": commit, "args": vars(a), "wall_s": wall,
                                                             "runs": out}, indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
