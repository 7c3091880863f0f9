"""The atrioventricular valves at t = 0: which side of closure stored fits ended on, and what that did.

    python benchmarks/valve_t0.py [--from benchmarks/results/coverage_healthy_D2_lm_mid.json] [--no-refit]

t = 0 is the onset of ventricular activation (end-diastole), when the mitral and tricuspid valves
close. For the fits stored in a ``benchmarks/coverage.py`` results file (their estimates, from the
commit that file names) this script reconstructs each fit's scaled unknowns and reports, per
side of closure of each valve at t = 0 in the fitted model:

- how many fits, and how many ended above the cost at the truth (a local minimum);
- the t = 0 flow misfit against the channel's first sample, in noise SDs
  (:func:`cvfit.estimate.valve_checks`);
- bias, error SD and the intervals' stated SD of the right-heart unknowns, and how often the
  95 % interval holds the truth;
- the condition number of the residual Jacobian at the estimate (one sensitivity solve).

Then (unless ``--no-refit``), for every fit whose t = 0 flow misses by more than
:data:`cvfit.estimate.VALVE_T0_LIMIT` SDs, the repair ``cvfit estimate`` now makes
(:func:`cvfit.estimate.valve_repaired`, then the method's last stage from there, as
``--valve-check repair`` does) with the current code: cost and MAPE before and after.
Writes ``benchmarks/results/valve_t0.md`` and ``.json``.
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
RIGHT = ("P_SVN", "V_ra", "E_rv_d", "P_PS", "R_PAT", "E_rv_s", "V_rv")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--from", dest="src", default=str(ROOT / "benchmarks/results/coverage_healthy_D2_lm_mid.json"))
    ap.add_argument("--no-refit", action="store_true")
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import fit as F
    from cvfit import model
    from cvfit import registry as reg
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    src = json.loads(Path(a.src).read_text())
    args = src["args"]
    assert args["params"] == "paper", "only the paper subset is supported"
    params = list(reg.PAPER_SUBSET)
    case = load_case(args["case"])
    rules = {"volumes": args.get("initial_volumes", "measured"), "p_pat": args.get("initial_p_pat", "estimated"),
             "p_sat": args.get("initial_p_sat", "measured"), "weights": args.get("weights", "range")}
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    t_start = time.perf_counter()
    jac = jax.jit(E.jacobians_at)
    jcost = jax.jit(E.cost)

    # the truth's valves at t = 0 (noise-free steady state)
    clean = synthesize(case, args["dataset"], None, noise=False)
    x_true = np.array([clean.truth.initial_state[s] for s in reg.STATES])
    p_true = case.parameter_vector()
    _, Fl = model.pressures_and_flows(0.0, jnp.asarray(x_true), jnp.asarray(p_true))
    dp_true = E.av_pressure_differences(jnp.asarray(p_true), jnp.asarray(x_true))
    truth_valves = {"mi": (dp_true["mi"], float(Fl[0])), "ti": (dp_true["ti"], float(Fl[2]))}
    # how far P_ra(0) moves for a 3 % change of V_ra(0) (eq. 1: e_ra(0) x dV)
    dP_ra_3pct = float(model.elastances(0.0, jnp.asarray(p_true))[3]) * 0.03 * clean.truth.initial_state["V_ra"]

    fits = []
    for run in src["runs"]:
        seed = run["seed"]
        pat = synthesize(case, args["dataset"], seed)
        pr, ic = E.build_problem(pat, params, **rules)
        names = E.unknown_names(params, pr)
        est = {row["name"]: row for row in run["rows"]}
        lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
        z = (np.array([est[n]["estimate"] for n in names]) - lo) / (hi - lo)
        found = E.valve_checks(pat, pr, z)
        checks = {c["valve"]: c for c in found}
        _, _, J, _, _ = jac(jnp.asarray(z), pr, jnp.zeros((0, len(reg.STATES))))
        sv = np.linalg.svd(np.asarray(J), compute_uv=False)
        rec = {"seed": seed, "cost": run["cost"], "cost_truth": run["cost_truth"],
               "dp_t0": {v: c["dp_mmHg"] for v, c in checks.items()},
               "misfit_sd": {v: c["misfit_sd"] for v, c in checks.items()}, "condition": float(sv[0] / sv[-1]),
               "rows": {n: {k: est[n][k] for k in ("estimate", "truth", "ci95")} for n in names}}
        todo, zr = E.valve_repair_start(pr, z, found)
        if todo and not a.no_refit:
            t = time.perf_counter()
            rr = F.fit_starts(pr, zr[None], F.STAGES[args["method"]][1])
            zf = np.asarray(rr.z[0])
            zt = E.truth_point(pat, pr, params)

            def mape(zz):
                th, tt = lo + zz * (hi - lo), lo + zt * (hi - lo)
                return float(np.mean([100 * abs(th[i] / tt[i] - 1) for i, n in enumerate(names) if n in params]))

            after = E.valve_checks(pat, pr, zf)
            rec["repair"] = {"valves": [c["valve"] for c in todo], "start_cost": float(jcost(jnp.asarray(zr), pr)),
                             "cost": float(rr.history[-1, 0]), "mape_before": mape(z), "mape_after": mape(zf),
                             "dp_t0_after": {c["valve"]: c["dp_mmHg"] for c in after},
                             "misfit_sd_after": {c["valve"]: c["misfit_sd"] for c in after},
                             "iterations": int(sum(ph.iterations[0] for ph in rr.phases)),
                             "wall_s": time.perf_counter() - t}
            print(f"seed {seed}: {rec['cost'] / rec['cost_truth']:.3f} -> {rec['repair']['cost'] / rec['cost_truth']:.3f} "
                  f"x the truth's cost", flush=True)
        fits.append(rec)
    write(a, src, args, fits, truth_valves, dP_ra_3pct, commit, time.perf_counter() - t_start, E.VALVE_T0_LIMIT)


def write(a, src, args, fits, truth_valves, dP_ra_3pct, commit, wall, limit) -> None:
    out = ROOT / "benchmarks" / "results"
    n = len(fits)
    L = [f"# The atrioventricular valves at t = 0: {args['case']} {args['dataset']}, {args['method']} from `{args['start']}`", "",
         f"Command: `python benchmarks/valve_t0.py --from {Path(a.src).relative_to(ROOT) if Path(a.src).is_absolute() else a.src}"
         f"{' --no-refit' if a.no_refit else ''}` · commit {commit} · {platform.machine()} {os.cpu_count()} cores · "
         f"{wall / 60:.1f} min. The {n} fits are those of that file (`benchmarks/coverage.py`, commit {src['commit']}: "
         f"initial volumes `{args.get('initial_volumes', 'measured')}`, P_PAT(0) `{args.get('initial_p_pat', 'estimated')}`, "
         "no t = 0 valve check); the repairs below ran with this commit's code.", "",
         "At the truth (noise-free steady state, t = 0): "
         + "; ".join(f"{v} valve ΔP = {dp:+.4f} mmHg, flow {q:.1f} mL/s" for v, (dp, q) in truth_valves.items())
         + f". ΔP = upstream − downstream pressure; > 0 is open. A 3 % change of V_ra(0) moves P_ra(0) by "
         f"{dP_ra_3pct:.2f} mmHg there (e_ra(0) × 0.03 × V_ra(0), eq. 1).", ""]
    for v in ("ti", "mi"):
        groups = [("open", [f for f in fits if f["dp_t0"][v] >= 0]), ("closed", [f for f in fits if f["dp_t0"][v] < 0])]
        groups = [(g, fs) for g, fs in groups if fs]
        L += [f"## {'Tricuspid' if v == 'ti' else 'Mitral'} valve at t = 0 in the fitted model", "",
              "`above truth` = fits that ended above the cost at the truth (local minima). `misfit` = median |model − "
              "measured| t = 0 flow in noise SDs. `cond` = median condition number of the residual Jacobian. Per unknown: "
              "bias / error SD / stated SD (% of the truth) and how often the 95 % interval holds the truth.", "",
              "| side | fits | above truth | misfit (SDs) | cond | " + " | ".join(RIGHT) + " |",
              "|---" * (len(RIGHT) + 5) + "|"]
        for g, fs in groups:
            cells = []
            for nme in RIGHT:
                rows = [f["rows"][nme] for f in fs]
                err = np.array([100 * (r["estimate"] / r["truth"] - 1) for r in rows])
                sd = np.array([100 * (r["ci95"][1] - r["ci95"][0]) / 2 / 1.959963984540054 / abs(r["truth"]) for r in rows])
                cover = np.mean([r["ci95"][0] <= r["truth"] <= r["ci95"][1] for r in rows])
                cells.append(f"{err.mean():+.1f} / {err.std(ddof=1) if len(err) > 1 else 0:.1f} / {sd.mean():.1f}; {100 * cover:.0f} %")
            above = sum(f["cost"] > f["cost_truth"] * (1 + 1e-4) for f in fs)
            L.append(f"| {g} | {len(fs)} | {above} | {np.median([abs(f['misfit_sd'][v]) for f in fs]):.1f} | "
                     f"{np.median([f['condition'] for f in fs]):.0f} | " + " | ".join(cells) + " |")
        L.append("")
    rep = [f for f in fits if "repair" in f]
    if rep:
        L += ["## The repair (`cvfit estimate --valve-check repair`) from each stored fit that misses", "",
              f"Fits whose model t = 0 flow misses the first sample by more than {limit:g} noise SDs: the atrium's "
              "V(0) set from the valve law, then the method's last stage from there. Costs relative to the truth's.", "",
              "| seed | valves | cost before | after the V(0) step alone | after the refit | MAPE before → after | t = 0 misfit after (SDs) | iterations |",
              "|---|---|---|---|---|---|---|---|"]
        for f in rep:
            r = f["repair"]
            ct = f["cost_truth"]
            L.append(f"| {f['seed']} | {', '.join(r['valves'])} | {f['cost'] / ct:.3f} | {r['start_cost'] / ct:.3f} | "
                     f"{r['cost'] / ct:.3f} | {r['mape_before']:.1f} → {r['mape_after']:.1f} | "
                     + ", ".join(f"{v} {m:+.1f}" for v, m in r["misfit_sd_after"].items())
                     + f" | {r['iterations']} |")
        lower = sum(f["repair"]["cost"] < f["cost"] for f in rep)
        below = sum(f["repair"]["cost"] <= f["cost_truth"] for f in rep)
        L += ["", f"The refit lowered the cost in {lower} of {len(rep)} fits; {below} of {len(rep)} end at or below the "
              f"truth's cost (before: {sum(f['cost'] <= f['cost_truth'] for f in rep)}). Mean MAPE "
              f"{np.mean([f['repair']['mape_before'] for f in rep]):.1f} → {np.mean([f['repair']['mape_after'] for f in rep]):.1f} %.", ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "valve_t0.md").write_text("\n".join(L) + "\n")
    (out / "valve_t0.json").write_text(json.dumps({"commit": commit, "source": str(a.src), "source_commit": src["commit"],
                                                   "truth_valves": truth_valves, "dP_ra_3pct_mmHg": dP_ra_3pct,
                                                   "fits": fits}, indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
