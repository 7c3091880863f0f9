"""One jumped check end taken apart: is it the refit or the cost?

    python benchmarks/jump_anatomy.py --case healthy --seed 0 --dataset D2 --unknown V_lv --end lower

The stored lm fit (``paper_tables.cells.jsonl``, the current rules; :func:`paper_tables.at_stored`)
is rebuilt, the unknown held at its data-only linearised end (as ``--profile check`` holds it) and
the others refitted as the check does (:func:`cvfit.profile.point_rise`, with the valve repair). At
that point: each channel's chi-square against the estimate's and the samples that moved most, the
valves at t = 0, each unknown's relative move; then the same point fitted from a start moved along
the linearised covariance (the others at their conditional optimum given the held value) instead
of from the estimate; then the unknown's profile (:func:`cvfit.profile.profile_unknown`). A jump
that both starts reach and that the profile climbs through smoothly is a cliff of the cost, not a
failed refit. Writes ``benchmarks/results/jump_anatomy_<case>_<dataset>_seed<seed>_<unknown>_<end>.md``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paper_tables as PT  # noqa: E402

STORE = ROOT / "benchmarks" / "results" / "paper_tables.cells.jsonl"


def main() -> None:
    import jax
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import profile as P
    from cvfit import uncertainty as U

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--method", default="lm")
    ap.add_argument("--unknown", default="V_lv")
    ap.add_argument("--end", choices=("lower", "upper"), default="lower")
    a = ap.parse_args()
    rules = PT.parser().parse_args([])
    r = next(r for r in map(json.loads, STORE.read_text().splitlines())
             if (r["case"], r["dataset"], r["method"], r.get("seed"), r.get("subset")) ==
             (a.case, a.dataset, a.method, a.seed, "paper") and PT.covered(r, rules))
    pat, params, pr, ic, names, theta, z = PT.at_stored(r)
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    _, unc = E.at_estimate(pat, pr, names, theta, z, ic)
    i = names.index(a.unknown)
    sd_data = float(np.sqrt(max(unc.sd[i] ** 2 - unc.sd_inputs[i] ** 2, 0.0)))
    v = float(np.clip(theta[i] + (-1 if a.end == "lower" else 1) * U.Z95 * sd_data, lo[i], hi[i]))
    repair = functools.partial(E.valve_repair_point, pat)
    rise, zv, *_ = P.point_rise(pr, i, v, z, r["cost"], F.profile_point_fit, F.profile_point_gradient,
                                P.PROFILE_INWARD, repair)
    ph = P.held(pr, i, v)
    res = jax.jit(E.residuals)
    r0, r1 = np.asarray(res(jnp.asarray(z), pr)), np.asarray(res(jnp.asarray(zv), ph))
    n_t = pr.data.shape[1]
    L = [f"# A jumped check end: {a.case} {a.dataset} seed {a.seed} {a.method}, {a.unknown} {a.end}", "",
         f"Command: `python benchmarks/jump_anatomy.py --case {a.case} --seed {a.seed} --dataset {a.dataset} "
         f"--method {a.method} --unknown {a.unknown} --end {a.end}` · commit "
         + subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
         + f" · {platform.machine()} {os.cpu_count()} cores.", "",
         f"Estimate {a.unknown} = {theta[i]:.5g} (cost {r['cost']:.2f}); held at {v:.5g} (the data-only "
         f"linearised end): the refit from the estimate rises {rise:.2f}.", "",
         "| channel | chi-square at the estimate | at the point | samples moved most (index: change) |", "|---|---|---|---|"]
    for k, ch in enumerate(pat.channels):
        a0, a1 = r0[k * n_t:(k + 1) * n_t] ** 2, r1[k * n_t:(k + 1) * n_t] ** 2
        top = np.argsort(-np.abs(a1 - a0))[:4]
        L.append(f"| {ch} | {a0.sum():.1f} | {a1.sum():.1f} | " + ", ".join(f"{j}: {a1[j] - a0[j]:+.1f}" for j in top) + " |")
    vc = E.valve_checks(pat, ph, zv)
    L += ["", "Valves at t = 0 at the point: " + ", ".join(f"{c['valve']} {c['misfit_sd']:+.1f} SD" for c in vc), "",
          "Each unknown's move from the estimate (% of its estimate): "
          + ", ".join(f"{n} {100 * (lo[j] + zv[j] * (hi[j] - lo[j]) - theta[j]) / abs(theta[j]):+.2f}"
                      for j, n in enumerate(names))]
    # the same point from the linearised covariance's conditional optimum
    sd = np.where(np.isfinite(unc.sd), unc.sd, 0.0)
    C = np.nan_to_num(unc.correlation) * np.outer(sd, sd)
    zc = np.clip((theta + C[:, i] / C[i, i] * (v - theta[i]) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    zc[i] = z[i]
    rise_c, *_ = P.point_rise(pr, i, v, zc, r["cost"], F.profile_point_fit, F.profile_point_gradient,
                              P.PROFILE_INWARD, repair)
    L += ["", f"From a start along the linearised covariance instead: rise {rise_c:.2f}."]
    pf = P.profile_unknown(pr, z, r["cost"], i, (unc.ci_low[i], unc.ci_high[i]), a.unknown, repair=repair)
    L += ["", f"{a.unknown}'s profile: 95 % interval ({pf.interval[0]:.5g}, {pf.interval[1]:.5g}) against the "
          f"linearised ({unc.ci_low[i]:.5g}, {unc.ci_high[i]:.5g}); truth {r['truth'][a.unknown]:.5g}.", "",
          "| side | value | rise |", "|---|---|---|"]
    for name, s in (("lower", pf.lower), ("upper", pf.upper)):
        L += [f"| {name} | {val:.6g} | {d:.2f} |" for val, d in zip(s.values, s.rises)]
    out = ROOT / "benchmarks" / "results" / f"jump_anatomy_{a.case}_{a.dataset}_seed{a.seed}_{a.unknown}_{a.end}.md"
    out.write_text("\n".join(L) + "\n")
    print("\n".join(L))
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
