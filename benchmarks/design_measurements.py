"""The measurements behind design choices in docs/model.md and cvfit/fit.py.

    python benchmarks/design_measurements.py

1. Valve-root regularisation delta: steps of a healthy beat (rtol 1e-6) and the change of the
   outputs against delta = 1e-4 (rtol 1e-10 solves), for delta in 1e-4 .. 1.
2. XLA kernels: fused kernels in the compiled vector field and in the 16-direction augmented one.
3. Batching: a vmapped 16-direction sensitivity solve of N starts against one solve.
4. L-BFGS memory: iterations and final cost of the healthy D2 fit (start mid, 50 Adam steps
   first) with 10 and with 30 correction pairs.
Writes ``benchmarks/results/design_measurements.md``.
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
    import diffrax
    import jax
    import jax.numpy as jnp

    import cvfit
    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import model, solve
    from cvfit import registry as reg
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    lines = []
    case = load_case("healthy")
    p = jnp.asarray(case.parameter_vector())
    ts = jnp.asarray(solve.sample_times(1.0))
    ss = solve.steady_state(case.state_vector(), np.asarray(p), np.asarray(ts))
    x0 = jnp.asarray(ss.x0)

    # 1. delta sweep (the model's root replaced by the same formula with another delta)
    lines += ["## 1. Valve-root regularisation", "", "| delta mmHg | steps (rtol 1e-6) | max output change vs 1e-4, fraction of range |",
              "|---|---|---|"]
    ref = None
    orig = model.signed_sqrt
    for delta in (1e-4, 1e-3, 1e-2, 1e-1, 1.0):
        model.signed_sqrt = lambda dp, d=delta: dp * (dp * dp + d * d) ** -0.25

        def vf(t, x, p_):
            return model.vector_field(t, x, p_)

        def run(rtol):
            return diffrax.diffeqsolve(
                diffrax.ODETerm(vf), diffrax.Tsit5(), 0.0, 1.0, None, x0, p, saveat=diffrax.SaveAt(ts=ts),
                stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol, pcoeff=0.3, icoeff=0.3),
                max_steps=400_000)

        steps = int(run(1e-6).stats["num_accepted_steps"])
        ys = np.asarray(jax.vmap(lambda t, x: model.outputs(t, x, p))(ts, run(1e-10).ys))
        if ref is None:
            ref = ys
        dev = np.max(np.abs(ys - ref), axis=0) / np.ptp(ref, axis=0)
        lines.append(f"| {delta:g} | {steps} | {dev.max():.1e} ({model.OUTPUTS[int(np.argmax(dev))]}) |")
    model.signed_sqrt = orig

    # 2. kernel counts
    def fusions(f, *args):
        txt = jax.jit(f).lower(*args).compile().as_text()
        return txt[txt.find("ENTRY"):].count(" fusion(")

    dx0, dp = solve.directions(list(reg.PAPER_SUBSET) + list(reg.PAPER_INITIAL_PRESSURES))
    y_aug = jnp.concatenate([x0, jnp.asarray(dx0).T.ravel()])
    lines += ["", "## 2. XLA kernels", "",
              f"- vector field: {fusions(model.vector_field, 0.1, x0, p)} fused kernels",
              f"- augmented field, 16 directions: {fusions(lambda t, y: solve._augmented_field(t, y, (p, jnp.asarray(dp).T)), 0.1, y_aug)} fused kernels"]

    # 3. batching
    pat = synthesize(case, "D2", 0)
    params = list(reg.PAPER_SUBSET)
    pr, _ = E.build_problem(pat, params)
    Z = jnp.asarray(E.starting_points(pr, params, "mid", 1, 16))
    one = jax.jit(E.residuals_and_jacobian)
    many = jax.jit(jax.vmap(E.residuals_and_jacobian, in_axes=(0, None)))
    lines += ["", "## 3. vmapped sensitivity solves", "", "| N | ms | ratio to one solve |", "|---|---|---|"]
    base = None
    for n in (1, 4, 16):
        f, a = (one, Z[0]) if n == 1 else (many, Z[:n])
        jax.block_until_ready(f(a, pr))
        best = min(_timed(lambda: jax.block_until_ready(f(a, pr))) for _ in range(3))
        base = base or best
        lines.append(f"| {n} | {1e3 * best:.0f} | {best / base:.1f} |")

    # 4. L-BFGS memory
    import optimistix as optx

    z0 = E.start_point(pr, params, "mid", None)[None]
    za, _, _ = F._adam(pr, z0, F.ADAM_WARMUP, jax.value_and_grad(E.cost), "Adam", None, False)
    fn = lambda u, pr_: (E.cost(jax.nn.sigmoid(u), pr_), None)  # noqa: E731
    lines += ["", "## 4. L-BFGS memory (healthy D2 seed 0, after 50 Adam steps from mid)", "",
              "| history | iterations | final cost |", "|---|---|---|"]
    for h in (10, 30):
        zz, hist, ph = F._optimistix(pr, za, optx.LBFGS(rtol=F.QN_RTOL, atol=F.QN_ATOL, history_length=h), fn,
                                     jax.ShapeDtypeStruct((), jnp.float64), lambda s: s.f_info.f, f"lbfgs{h}", None)
        lines.append(f"| {h} | {ph.iterations[0]} | {float(hist[-1][0]):.5f} |")

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    head = ["# Measurements behind design choices", "",
            f"Command: `python benchmarks/design_measurements.py` · commit {commit} · {platform.machine()} "
            f"{os.cpu_count()} cores · cvfit {cvfit.__version__}.", ""]
    out = ROOT / "benchmarks" / "results" / "design_measurements.md"
    out.write_text("\n".join(head + lines) + "\n")
    print("\n".join(head + lines))


def _timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
