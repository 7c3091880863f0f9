"""The cost at a synthetic file's truth from four solves (docs/model.md 9a).

    python benchmarks/accurate_cost.py

For healthy D2 seeds 0 and 7 and aortic stenosis D2 seed 7 (noise weights, the paper subset):
the plain solve at the fit's tolerance (rtol = atol = 1e-6), the sensitivity solve a fit's cost
comes from, ``estimate.accurate_cost`` (plain at 1/100 of the tolerance) and plain solves at
1e-10 / 1e-11 (the reference), each as its relative error from the 1e-10 solve, with the steps
and the time of one plain solve. Writes ``benchmarks/results/accurate_cost.md``.
"""

from __future__ import annotations

import dataclasses
import platform
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

from cvfit import estimate as E  # noqa: E402
from cvfit import registry as reg  # noqa: E402
from cvfit import solve  # noqa: E402
from cvfit.schema import load_case  # noqa: E402
from cvfit.synth import synthesize  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FILES = (("healthy", 0), ("healthy", 7), ("aortic_stenosis", 7))


def _ms(f, *a, n=10):
    jax.block_until_ready(f(*a))
    t = time.perf_counter()
    for _ in range(n):
        out = f(*a)
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / n * 1e3


def main() -> None:
    params = list(reg.PAPER_SUBSET)
    plain, sens = jax.jit(E.cost), jax.jit(E.residuals_and_jacobian)
    beat = jax.jit(solve.beat, static_argnums=3)
    rows = []
    for case, seed in FILES:
        pat = synthesize(load_case(case), "D2", seed, noise=True)
        pr, _ = E.build_problem(pat, params, weights="noise")
        zt = jnp.asarray(E.truth_point(pat, pr, params))
        at = lambda tol: dataclasses.replace(pr, opts=solve.SolverOptions(rtol=tol, atol=tol))  # noqa: E731
        ref = float(plain(zt, at(1e-10)))
        r, _ = sens(zt, pr)
        vals = {"plain 1e-6": float(plain(zt, pr)), "sensitivity 1e-6": float(jnp.sum(r * r)),
                "accurate_cost": float(jax.jit(E.accurate_cost)(zt, pr)), "plain 1e-11": float(plain(zt, at(1e-11)))}
        steps = {}
        for tol in (1e-6, 1e-8):
            p, x0 = E.point(zt, at(tol))
            steps[tol] = (int(beat(x0, p, pr.ts, at(tol).opts).steps), _ms(plain, zt, at(tol)))
        rows.append((case, seed, ref, vals, steps))
        print(case, seed, ref, vals, steps, flush=True)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    L = ["# The cost at the truth from four solves (docs/model.md 9a)", "",
         f"Command: `python benchmarks/accurate_cost.py` · commit {commit} · {platform.machine()} · noise weights, "
         "paper subset, D2. Relative error of each cost from a plain solve at rtol = atol = 1e-10; steps and time of "
         "one jitted plain solve at 1e-6 and 1e-8 (`accurate_cost`'s tolerance).", "",
         "| file | cost (1e-10) | plain 1e-6 | sensitivity 1e-6 | accurate_cost | plain 1e-11 | steps / ms at 1e-6 | "
         "steps / ms at 1e-8 |", "|---|---|---|---|---|---|---|---|"]
    for case, seed, ref, v, st in rows:
        L.append(f"| {case} seed {seed} | {ref:.4f} | " + " | ".join(f"{v[k] / ref - 1:+.1e}" for k in v)
                 + f" | {st[1e-6][0]} / {st[1e-6][1]:.1f} | {st[1e-8][0]} / {st[1e-8][1]:.1f} |")
    out = ROOT / "benchmarks" / "results" / "accurate_cost.md"
    out.write_text("\n".join(L) + "\n")
    print(out.read_text())


if __name__ == "__main__":
    main()
