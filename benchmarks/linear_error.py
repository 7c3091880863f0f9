"""Are the 95 % intervals right where the fit is linear? The Gauss-Newton error from the truth, seed for seed.

    python benchmarks/linear_error.py [--case healthy] [--dataset D2] [--seeds 50] [--initial-p-sat estimated]
        [--fits benchmarks/results/coverage_healthy_D2_lm_mid.json]

For each noise seed this script builds the synthetic file's least-squares problem (table 4's
unknowns, estimated initial volumes, P_PAT(0) tied, P_SAT(0) as ``--initial-p-sat`` says; the rules
of ``cvfit estimate``'s default)
and, at the truth ``z_t``, takes one sensitivity solve: the residuals ``r_t``, the Jacobian ``J``
and the Jacobian ``J_ic`` of the measured initial-state inputs. Its linear prediction of the
estimate is the Gauss-Newton step ``z_lin = z_t - A r_t``, ``A = J^+``: what a fit would return
if the model were linear in the unknowns over the noise's reach. Its error splits exactly into

- ``noise``: ``-A r_noise``, ``r_noise`` = the channel noise itself (noisy minus noise-free file)
  and the scalar residuals;
- ``nuisance``: ``-A (r_t - r_A)``, ``r_A`` = the residuals with the measured initial-state inputs
  (P_SAT(0) = P_AS(0) where held, Q_AS(0), Q_PS(0)) at their true values -- the error of those inputs;
- ``rule``: ``-A (r_A - r_noise)``, the same for every seed (the quasi-steady flows, the tie).

``-A r_noise`` is linear in Gaussian noise of the stated SDs, so its covariance is exactly the
noise part of the sandwich that ``cvfit estimate`` reports (:mod:`cvfit.uncertainty`); the table
says whether the seeds' errors scatter as that covariance says (RMS of error / SD near 1, within
the chi-square band for that many seeds). Then, for stored fits of the same files -- a
``benchmarks/coverage.py`` results file (``--fits``) and the fits of ``paper_tables.cells.jsonl``
under the default rules -- how far each fit is from the truth and from ``z_lin``, in the same SDs
(those at the truth, so that every fit is measured with one yardstick). A fit that matches
``z_lin`` is as calibrated as the linear theory; one far from it is where the nonlinearity or a
local minimum is. Needs SciPy (the ``test`` extra) for the chi-square band. Writes
``benchmarks/results/linear_error_<case>_<dataset>[_p-sat-measured].md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STORE = ROOT / "benchmarks/results/paper_tables.cells.jsonl"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="healthy")
    ap.add_argument("--dataset", default="D2")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--initial-p-sat", default="estimated",
                    help="cvfit estimate --initial-p-sat; `measured` (the rule before it existed) writes ..._p-sat-measured")
    ap.add_argument("--weights", default="range", choices=("range", "noise"),
                    help="cvfit estimate --weights (default range: the rule the stored results ran under, so their "
                         "commands reproduce them; noise writes ..._weights-noise)")
    ap.add_argument("--fits", default=None,
                    help="a benchmarks/coverage.py results file of the same case, dataset and rules ('' for none; "
                         "default: coverage_healthy_D2_lm_mid.json with --initial-p-sat measured, else none)")
    a = ap.parse_args()
    if a.fits is None:
        a.fits = str(ROOT / "benchmarks/results/coverage_healthy_D2_lm_mid.json") if a.initial_p_sat == "measured" else ""

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import registry as reg
    from cvfit import uncertainty as U
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    params = list(reg.PAPER_SUBSET)
    rules = {"volumes": "estimated", "p_pat": "tied", "p_sat": a.initial_p_sat, "weights": a.weights}
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    t_start = time.perf_counter()
    jac = jax.jit(E.jacobians_at)
    resid = jax.jit(E.residuals)
    case = load_case(a.case)
    clean = synthesize(case, a.dataset, None, noise=False)
    x_true = jnp.asarray([clean.truth.initial_state[s] for s in reg.STATES])

    # stored fits of these files: (group, seed) -> estimates
    groups: dict[str, dict[int, dict]] = {}
    if a.fits:
        src = json.loads(Path(a.fits).read_text())
        sa = src["args"]
        assert (sa["case"], sa["dataset"], sa["params"]) == (a.case, a.dataset, "paper"), "--fits: another problem"
        assert (sa.get("initial_volumes"), sa.get("initial_p_pat"), sa.get("initial_p_sat", "measured"),
                sa.get("weights", "range")) == ("estimated", "tied", a.initial_p_sat, a.weights), "--fits: other rules"
        g = f"{sa['method']} from `{sa['start']}`, no valve check ({Path(a.fits).name}, {src['commit']})"
        groups[g] = {run["seed"]: {row["name"]: row["estimate"] for row in run["rows"]} for run in src["runs"]}
    for line in STORE.read_text().splitlines():
        r = json.loads(line)
        if (r["case"], r["dataset"], r["subset"], r["start"], r.get("volumes"), r.get("p_pat"), r.get("valve_check")) \
                == (a.case, a.dataset, "paper", "mid", "estimated", "tied", "repair") and "estimate" in r \
                and r.get("p_sat", "measured") == a.initial_p_sat and r.get("weights", "range") == a.weights \
                and r["method"] in ("adam-lbfgs", "lm"):
            polish = ", L-BFGS + LM polish" if r.get("lbfgs_polish") == "lm" else ""
            scan = f", scan {r['scan']}" if r.get("scan") else ""
            g = f"{r['method']} from `mid`, valve check repair{polish}{scan} (paper_tables, {r['commit']})"
            groups.setdefault(g, {})[r["seed"]] = r["estimate"]

    seeds = []
    for seed in range(a.seeds):
        pat = synthesize(case, a.dataset, seed)
        t = at_truth(pat, params, rules, jac)
        pr, names, lo, hi, zt, sd_ic, stated, channel_of, r, J, J_ic = (
            t.pr, t.names, t.lo, t.hi, t.zt, t.sd_ic, t.stated, t.channel_of, t.r, t.J, t.J_ic)
        d, n_t = pr.data.shape
        A = np.linalg.pinv(J, rcond=U.RCOND)
        sig2 = stated[channel_of] ** 2
        cov_noise, _ = U.covariance(J, sig2)
        cov, _ = U.covariance(J, sig2, J_ic, sd_ic)
        r_A = np.asarray(resid(jnp.asarray(zt), eqx.tree_at(lambda q: q.x_base, pr, x_true)))
        cl = np.array([clean.channels[n].values for n in pat.channels])
        r_noise = np.concatenate([((cl - np.asarray(pr.data)) / np.asarray(pr.scale)[:, None]).ravel(), r[d * n_t:]])
        sd = np.sqrt(np.diag(cov))
        rec = {"seed": seed, "names": list(names), "z_truth": zt.tolist(), "sd": sd.tolist(),
               "sd_noise": np.sqrt(np.diag(cov_noise)).tolist(),
               "truth": (lo + zt * (hi - lo)).tolist(), "width": (hi - lo).tolist(),
               "cost_truth": float(r @ r), "cost_true_inputs": float(r_A @ r_A),
               "e_noise": (-A @ r_noise).tolist(), "e_nuisance": (-A @ (r - r_A)).tolist(),
               "e_rule": (-A @ (r_A - r_noise)).tolist(), "fits": {}}
        z_lin = zt - A @ r
        for g, by_seed in groups.items():
            if seed in by_seed:
                z = (np.array([by_seed[seed][n] for n in names]) - lo) / (hi - lo)
                ti = {c["valve"]: c["dp_mmHg"] for c in E.valve_checks(pat, pr, z)}.get("ti")
                rec["fits"][g] = {"z": z.tolist(), "to_truth": ((z - zt) / sd).tolist(),
                                  "to_linear": ((z - z_lin) / sd).tolist(), "dp_ti": ti}
        seeds.append(rec)
        print(f"seed {seed}: cost at the truth {rec['cost_truth']:.4f} ({rec['cost_true_inputs']:.4f} with the true "
              f"initial-state inputs)", flush=True)
    write(a, seeds, list(groups), commit, time.perf_counter() - t_start)


class AtTruth(NamedTuple):
    """A synthetic file's problem linearised at its truth (one sensitivity solve)."""

    pr: object
    ic: object
    names: tuple
    lo: np.ndarray
    hi: np.ndarray
    zt: np.ndarray  # scaled truth
    sd_ic: np.ndarray  # SDs of the measured initial-state inputs
    stated: np.ndarray  # noise SD of each residual channel, scaled units
    channel_of: np.ndarray  # channel of each residual
    r: np.ndarray  # residuals at the truth
    J: np.ndarray
    J_ic: np.ndarray


def at_truth(pat, params, rules: dict, jac) -> AtTruth:
    """:class:`AtTruth` of file ``pat`` under ``rules`` (:func:`cvfit.estimate.build_problem`'s
    keywords); ``jac`` = ``jax.jit(cvfit.estimate.jacobians_at)``."""
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import registry as reg

    pr, ic = E.build_problem(pat, params, **rules)
    zt = E.truth_point(pat, pr, params)
    dirs = np.array([d for d, _ in ic.errors]).reshape(-1, len(reg.STATES))
    stated, channel_of = E.residual_channels(pat, pr)
    _, r, J, J_ic, result = (np.asarray(v) for v in jac(jnp.asarray(zt), pr, jnp.asarray(dirs)))
    assert result == 0, f"{pat.id}: the solve at the truth failed"
    return AtTruth(pr, ic, E.unknown_names(params, pr), np.asarray(pr.lower), np.asarray(pr.upper), zt,
                   np.array([sd for _, sd in ic.errors]), stated, channel_of, r, J, J_ic)


def band(n: int) -> tuple[float, float]:
    """Central 95 % range of the RMS of n standard normal draws."""
    from scipy.stats import chi2

    return float(np.sqrt(chi2.ppf(0.025, n) / n)), float(np.sqrt(chi2.ppf(0.975, n) / n))


def write(a, seeds, groups, commit, wall) -> None:
    names = seeds[0]["names"]
    n = len(seeds)
    split = min(10, n)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")  # noqa: E731
    col = lambda key, i, sel=slice(None): np.array([s[key][i] for s in seeds[sel]])  # noqa: E731
    fmt = lambda v: "-" if not np.isfinite(v) else f"{v:.2f}"  # noqa: E731
    b_all, b_10, b_rest = band(n), band(split), band(n - split) if n > split else (np.nan, np.nan)
    L = [f"# The linear error from the truth: {a.case}, {a.dataset}", "",
         f"Command: `python benchmarks/linear_error.py --case {a.case} --dataset {a.dataset} --seeds {a.seeds}"
         f" --initial-p-sat {a.initial_p_sat} --weights {a.weights}{' --fits ' + os.path.relpath(a.fits, ROOT) if a.fits else ''}` · commit {commit} · {platform.machine()} "
         f"{os.cpu_count()} cores · {wall / 60:.1f} min. Unknowns: table 4's 15 rows (`--params paper`) and the four "
         f"initial chamber volumes{', P_SAT(0)' if a.initial_p_sat == 'estimated' else ''}; rules: volumes estimated, "
         f"P_PAT(0) tied, P_SAT(0) = P_AS(0) {a.initial_p_sat}, arterial flows quasi-steady. Method: this script's docstring.", "",
         "## Does the linear error scatter as the intervals say?", "",
         "`SD` = the intervals' SD at the truth (the sandwich of `cvfit.uncertainty`, channel noise and measured "
         "initial-state inputs), % of the true value; `noise share` = the channel-noise part of its variance. "
         f"`RMS z` = RMS over seeds of the linear error (`noise` + `nuisance` + `rule`) / SD; a calibrated SD gives "
         f"1, within {b_10[0]:.2f}–{b_10[1]:.2f} over {split} seeds, {b_rest[0]:.2f}–{b_rest[1]:.2f} over "
         f"{n - split}, {b_all[0]:.2f}–{b_all[1]:.2f} over {n} (chi-square, 95 %). `noise only` = the same for "
         "the channel-noise part against its own SD. `rule` = the mean of the seed-independent part / SD (a bias). "
         "`cover` = seeds whose linear prediction lies within 1.96 SD of the truth.", "",
         f"| unknown | SD % | noise share % | RMS z, seeds 0–{split - 1} | RMS z, seeds {split}–{n - 1} | RMS z, all "
         f"| noise only, seeds 0–{split - 1} | noise only, all | rule | cover % |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    res = {"commit": commit, "args": vars(a), "wall_s": wall, "band_95": {"all": b_all, "first": b_10, "rest": b_rest},
           "unknowns": {}, "fits": {}, "seeds": seeds}
    for i, nm in enumerate(names):
        sd, sdn = col("sd", i), col("sd_noise", i)
        rel = 100 * sd * col("width", i) / np.abs(col("truth", i))
        z = (col("e_noise", i) + col("e_nuisance", i) + col("e_rule", i)) / sd
        zn = col("e_noise", i) / sdn
        u = {"sd_rel_percent": float(np.median(rel)), "noise_share": float(np.median(sdn**2 / sd**2)),
             "rms_z_first": rms(z[:split]), "rms_z_rest": rms(z[split:]), "rms_z": rms(z),
             "rms_z_noise_first": rms(zn[:split]), "rms_z_noise": rms(zn), "rule": float(np.mean(col("e_rule", i) / sd)),
             "cover": float(100 * np.mean(np.abs(z) < 1.959963984540054))}
        res["unknowns"][nm] = u
        L.append(f"| {nm} | {u['sd_rel_percent']:.3g} | {100 * u['noise_share']:.0f} | {fmt(u['rms_z_first'])} | "
                 f"{fmt(u['rms_z_rest'])} | {fmt(u['rms_z'])} | {fmt(u['rms_z_noise_first'])} | {fmt(u['rms_z_noise'])} | "
                 f"{u['rule']:+.2f} | {u['cover']:.0f} |")
    L += ["", "The noise of seed s is `numpy.random.default_rng(s)` draws scaled by each channel's SD "
          "(`cvfit.synth`), so the three cases' files of one seed carry the same standardised noise: "
          "pooled over the cases, the paper tables' 30 D2 fits per method are 10 noise draws.", ""]
    if groups:
        L += ["## Stored fits against the linear prediction", "",
              "Per group of fits of these files: `to truth` = RMS over its fits of (estimate − truth) / SD, "
              "`to linear` = RMS of (estimate − linear prediction) / SD, both in the SDs at the truth. "
              "`tricuspid` splits fits by the sign of the tricuspid ΔP at t = 0 in the fitted model "
              "(`cvfit.estimate.valve_checks`).", ""]
        for g in groups:
            for side, keep in (("open", lambda d: d is None or d >= 0), ("shut", lambda d: d is not None and d < 0)):
                fs = [s for s in seeds if g in s["fits"] and keep(s["fits"][g]["dp_ti"])]
                if not fs:
                    continue
                L += [f"### {g}: tricuspid {side} at t = 0, {len(fs)} fits (seeds "
                      f"{', '.join(str(s['seed']) for s in fs) if len(fs) <= 12 else f'{len(fs)} of 0–{n - 1}'})", "",
                      "| unknown | to truth | to linear | linear to truth (the same seeds) |", "|---|---|---|---|"]
                rec = {}
                for i, nm in enumerate(names):
                    tt = rms([s["fits"][g]["to_truth"][i] for s in fs])
                    tl = rms([s["fits"][g]["to_linear"][i] for s in fs])
                    lt = rms([(s["e_noise"][i] + s["e_nuisance"][i] + s["e_rule"][i]) / s["sd"][i] for s in fs])
                    rec[nm] = {"to_truth": tt, "to_linear": tl, "linear_to_truth": lt}
                    L.append(f"| {nm} | {fmt(tt)} | {fmt(tl)} | {fmt(lt)} |")
                res["fits"][f"{g}: tricuspid {side}"] = {"seeds": [s["seed"] for s in fs], "unknowns": rec}
                L.append("")
    out = ROOT / "benchmarks/results"
    stem = (f"linear_error_{a.case}_{a.dataset}" + ("" if a.initial_p_sat == "estimated" else f"_p-sat-{a.initial_p_sat}")
            + ("" if a.weights == "range" else f"_weights-{a.weights}"))
    (out / f"{stem}.md").write_text("\n".join(L) + "\n")
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1))
    print("\n".join(L))


if __name__ == "__main__":
    main()
