"""How much of the cost at the truth is the noise of the measured initial state?

    python benchmarks/initial_state_noise.py [--seeds 0,1,2]

For synthetic patients (healthy, D1/D2/D3): the cost at the true parameters and initial
pressures with the initial state taken from the data as ``cvfit estimate`` does (first samples,
scalars), then with one group of data-derived states replaced by its true value, then all.
A fit cannot undo a wrong fixed initial state except by moving parameters, so a large drop
here is parameter error no optimiser can remove. Writes
``benchmarks/results/initial_state_noise.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {"P_SAT, P_AS": ["P_SAT", "P_AS"], "V_lv": ["V_lv"], "V_la": ["V_la"], "V_rv": ["V_rv"],
          "V_ra": ["V_ra"], "Q_AS": ["Q_AS"], "Q_PS": ["Q_PS"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2")
    a = ap.parse_args()
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import cvfit
    from cvfit import estimate as E
    from cvfit import registry as reg
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET)
    groups = {"(none: data as measured)": [], **GROUPS, "all of them": sum(GROUPS.values(), [])}
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False).stdout.strip()
    seeds = [int(s) for s in a.seeds.split(",")]
    L = ["# Cost at the truth: the share of the measured initial state's noise", "",
         f"Command: `python benchmarks/initial_state_noise.py --seeds {a.seeds}` · commit {commit} · "
         f"{platform.machine()} {os.cpu_count()} cores · cvfit {cvfit.__version__}. Healthy case, the study's 16 "
         "unknowns at their true values, arterial flows quasi-steady. Cells: cost (sum of squared min-max "
         "scaled residuals) with the named states set to their true values, mean over seeds "
         f"{a.seeds}.", "",
         "| true states | D1 | D2 | D3 |", "|---|---|---|---|"]
    cells = {}
    for ds in ("D1", "D2", "D3"):
        for seed in seeds:
            pat = synthesize(load_case("healthy"), ds, seed)
            pr, _ = E.build_problem(pat, params, volumes="measured")  # the data-derived volumes are the subject
            truth = np.array([pat.truth.parameters[n] for n in params]
                             + [pat.truth.initial_state[n] for n in reg.PAPER_INITIAL_PRESSURES])
            zt = jnp.asarray((truth - np.asarray(pr.lower)) / np.asarray(pr.upper - pr.lower))
            for g, states in groups.items():
                xb = np.asarray(pr.x_base).copy()
                for st in states:
                    xb[reg.STATE_INDEX[st]] = pat.truth.initial_state[st]
                c = float(E.cost(zt, eqx.tree_at(lambda q: q.x_base, pr, jnp.asarray(xb))))
                cells.setdefault((g, ds), []).append(c)
    for g in groups:
        L.append(f"| {g} | " + " | ".join(f"{np.mean(cells[(g, ds)]):.4f}" for ds in ("D1", "D2", "D3")) + " |")
    (ROOT / "benchmarks" / "results" / "initial_state_noise.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
