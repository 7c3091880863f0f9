"""The step of ``fd-adam``'s central differences: error of the FD gradient of the cost against
the sensitivity (AD) gradient, at the default tolerance, for several steps.

    python benchmarks/fd_step.py

Bundled healthy D2 patient, the study's 16 unknowns, start ``mid``. Finite differences of an
adaptive solve see its step-choice noise (about 1e-5 relative in the cost) divided by the step;
truncation error grows with the step squared. Writes ``benchmarks/results/fd_step.md``.

It differences plain solves at the fit's tolerance, at the start only: what chose fd-adam's step
until the twenty-fourth round (1e-2). fd-adam now differences solves at a tighter tolerance with
step 1e-4 (``cvfit.fit.FD_STEP``, ``FD_COST``), chosen at the start and near the minimum, where
1e-2 is off by several times the largest component: ``benchmarks/fd_adam_stop.py``.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import cvfit
    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import registry as reg
    from cvfit.schema import Patient, load

    pat = load(Patient, str(ROOT / "cases" / "patients" / "healthy_D2_seed0.json"))
    params = list(reg.PAPER_SUBSET)
    pr, _ = E.build_problem(pat, params)
    z = jnp.asarray(E.start_point(pr, params, "mid", None))
    g = np.asarray(jax.jit(jax.grad(E.cost))(z, pr))
    k = z.shape[0]
    c = jax.jit(jax.vmap(E.cost, in_axes=(0, None)))
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False).stdout.strip()
    lines = ["# fd-adam: central-difference step against the sensitivity gradient", "",
             f"Command: `python benchmarks/fd_step.py` · commit {commit} · {platform.machine()} {os.cpu_count()} cores · "
             f"cvfit {cvfit.__version__}. Healthy D2 seed 0, 16 unknowns, at `mid`, rtol = atol = 1e-6. "
             f"cvfit's fd-adam: step {F.FD_STEP:g} of `{F.FD_COST.__name__}` (fd_adam_stop.md).", "",
             "| step (scaled units) | max error / max abs gradient | median relative error |", "|---|---|---|"]
    for h in (1e-5, 1e-4, 1e-3, 1e-2, 3e-2):
        pts = jnp.concatenate([z + h * jnp.eye(k), z - h * jnp.eye(k)])
        v = np.asarray(c(pts, pr))
        gf = (v[:k] - v[k:]) / (2 * h)
        lines.append(f"| {h:g} | {np.max(np.abs(gf - g)) / np.max(np.abs(g)):.3g} | {np.median(np.abs(gf - g) / np.abs(g)):.3g} |")
    (ROOT / "benchmarks" / "results" / "fd_step.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
