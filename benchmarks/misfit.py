"""Model-form error: data the fitted model cannot reproduce, fitted with the study's cosine
activation (``--activation cosine``, the default) and with ``auto`` (the flexible activation where
the chi-square test fails and it lowers the BIC).

Generators, each a model the fit does not have (or, marked *, one inside the flexible family):

- ``hill-other``: a double-Hill ventricular activation with other constants than cvfit's
  (tau1 0.303 T, tau2 0.508 T, m1 1.32, m2 21.9) in place of eq. 4;
- ``valve-law``: valve flow ~ |dP|^0.6 instead of the square root (CQ scaled to agree at 10 mmHg);
- ``inertance``: the four vessel inertances (L_AS, L_SAT, L_PS, L_PAT) x 4, held nominal by the fit;
- ``double-hill`` *: cvfit's own double-Hill (``w_hill = 1``);
- ``timing`` *: eq. 4 with a longer systole (``T1_frac`` 0.36, ``T2_frac`` 0.52).

``hill-other`` and ``valve-law`` replace a function of ``cvfit.model`` in a separate process that
only writes the files (a benchmark's generator, never the product's code). For each generator,
case x dataset and seed, study noise: E_lv_s / E_lv_d APE, whether each 95 % interval covers the
truth, chi-square / dof, the activation chosen and the seconds of the fit (compilation included).

    python benchmarks/misfit.py            # about 40 minutes on 2 cores

Writes benchmarks/results/misfit.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GENERATORS = ("hill-other", "valve-law", "inertance", "double-hill", "timing")
IN_FAMILY = ("double-hill", "timing")
CASES = (("healthy", "D3"), ("healthy", "D2"), ("aortic_stenosis", "D2"), ("mitral_regurgitation", "D3"))
OTHER_HILL = ((0.303, 0.508), (1.32, 21.9))
VALVE_EXPONENT = 0.6


def _patch(gen: str) -> dict:
    """Replace the model's function for ``gen``; the case parameters it needs."""
    from cvfit import model

    if gen == "hill-other":
        model.HILL_TAU, model.HILL_M = OTHER_HILL
        model._HILL_PEAK = float(np.max(model._hill(np.linspace(0.0, 1.0, 200_001), np)))
        return {"w_hill": 1.0}
    if gen == "valve-law":
        e = VALVE_EXPONENT
        model.signed_sqrt = lambda dp, delta=model.VALVE_DELTA: (
            10.0 ** (0.5 - e) * dp * (dp * dp + delta * delta) ** ((e - 1.0) / 2.0))
        return {}
    if gen == "double-hill":
        return {"w_hill": 1.0}
    if gen == "timing":
        return {"T1_frac": 0.36, "T2_frac": 0.52}
    if gen == "inertance":
        return {n: 4.0 * model.reg.BY_NAME[n].nominal for n in ("L_AS", "L_SAT", "L_PS", "L_PAT")}
    raise ValueError(gen)


def write(gen: str, seeds: int, out: Path) -> None:
    """The patient files of one generator (its own process: a patch must precede every trace)."""
    import cvfit

    over = _patch(gen)
    for case, dataset in CASES:
        c = cvfit.load_case(case)
        c = c.model_copy(update={"parameters": {**c.parameters, **over}})
        for seed in range(seeds):
            p = cvfit.synthesize(c, dataset, seed)
            # the fit is not told of the generator's parameters (w_hill stays an unknown's business)
            p = p.model_copy(update={"known_parameters": {k: v for k, v in p.known_parameters.items() if k not in over}})
            (out / f"{gen}_{case}_{dataset}_{seed}.json").write_text(p.model_dump_json())


def one(p, activation: str) -> dict:
    import cvfit

    res = cvfit.estimate(p, cvfit.EstimateConfig(activation=activation))
    row = {}
    for n in ("E_lv_s", "E_lv_d"):
        r, tv = res.row(n), p.truth.parameters[n]
        row[f"{n}_ape"] = 100 * abs(r.estimate / tv - 1)
        row[f"{n}_covered"] = bool(r.ci95[0] <= tv <= r.ci95[1])
        row[n] = dict(truth=tv, estimate=r.estimate, ci95=list(r.ci95))
    g = res.goodness_of_fit
    row.update(chi2_per_dof=g.chi_square / g.dof, activation=res.activation.split(":")[0], fit_s=res.timing.total_s)
    return row


def _summary(rows) -> dict:
    ape = np.array([[r["E_lv_s_ape"], r["E_lv_d_ape"]] for r in rows])
    cov = np.array([[r["E_lv_s_covered"], r["E_lv_d_covered"]] for r in rows])
    return dict(fits=len(rows), E_lv_s_ape_median=float(np.median(ape[:, 0])),
                E_lv_d_ape_median=float(np.median(ape[:, 1])), E_lv_s_ape_max=float(ape[:, 0].max()),
                E_lv_d_ape_max=float(ape[:, 1].max()), coverage=float(cov.mean()),
                flexible_chosen=sum(r["activation"] == "flexible" for r in rows),
                fit_s_median=float(np.median([r["fit_s"] for r in rows])),
                fit_s_max=float(max(r["fit_s"] for r in rows)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--generators", default=",".join(GENERATORS))
    ap.add_argument("--activations", default="cosine,auto")
    ap.add_argument("--write", metavar="DIR", help=argparse.SUPPRESS)  # the generator's process
    args = ap.parse_args()
    gens = args.generators.split(",")
    if args.write:
        write(gens[0], args.seeds, Path(args.write))
        return
    import cvfit

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for gen in gens:
            subprocess.run([sys.executable, __file__, "--write", d, "--generators", gen, "--seeds", str(args.seeds)],
                           check=True)
        for gen in gens:
            for case, dataset in CASES:
                for seed in range(args.seeds):
                    p = cvfit.load_patient(str(Path(d) / f"{gen}_{case}_{dataset}_{seed}.json"))
                    for act in args.activations.split(","):
                        r = dict(generator=gen, in_family=gen in IN_FAMILY, case=case, dataset=dataset, seed=seed,
                                 fitted=act, **one(p, act))
                        rows.append(r)
                        print(f"{gen:11s} {case:20s} {dataset} s{seed} {act:7s}: E_lv_s {r['E_lv_s_ape']:6.1f} % "
                              f"{'in ' if r['E_lv_s_covered'] else 'OUT'}  E_lv_d {r['E_lv_d_ape']:6.1f} % "
                              f"{'in ' if r['E_lv_d_covered'] else 'OUT'}  chi2/dof {r['chi2_per_dof']:8.1f}  "
                              f"{r['activation']:8s} {r['fit_s']:5.1f} s", flush=True)
    summary = {}
    for act in args.activations.split(","):
        summary[act] = _summary([r for r in rows if r["fitted"] == act])
        outside = [r for r in rows if r["fitted"] == act and not r["in_family"]]
        if outside:
            summary[act + " (outside the flexible family)"] = _summary(outside)
    print(json.dumps(summary, indent=1))
    out = HERE / "results" / "misfit.json"
    out.write_text(json.dumps({"command": "python benchmarks/misfit.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items() if k != "write"), "summary": summary, "rows": rows,
        "machine": platform.platform(), "cores": os.cpu_count()}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
