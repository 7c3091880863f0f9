"""Recordings in: ``cvfit import`` then ``cvfit estimate`` on multi-beat recordings.

For each bundled case, dataset (D2: pressure + flows, the end-diastolic volumes as scalars with
3 % SDs; D3: pressure + flows + one gated beat of volumes, their noise stated as 3 %), heart
period and seed: ``cvfit.recordings`` (40 beats of pressure at 250 Hz with 2 ectopic beats, 10
of flows at 200 Hz at 1.05 T, RR SD 3 %, each starting at a random moment; CSV), imported and
fitted with the defaults. Reports per fit the E_lv_s / E_lv_d APE, whether the chi-square test
passed, the measured noise SD against the noise added, and the seconds of the import and the fit.

    python benchmarks/recordings.py          # about 10 minutes on 2 cores

Writes benchmarks/results/recordings.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CASES = ("healthy", "aortic_stenosis", "mitral_regurgitation")


def one(case: str, dataset: str, T: float, seed: int) -> dict:
    import cvfit
    from cvfit import recording as R

    c = cvfit.load_case(case).model_copy(update={"heart_period": T})
    rec, truth, sds = cvfit.recordings(c, dataset, seed, beats=40, ectopic=2)
    with tempfile.TemporaryDirectory() as d:
        files = []
        for mod, (t, cols) in rec.items():
            R.write_csv(Path(d) / f"{mod}.csv", t, cols)
            files.append(str(Path(d) / f"{mod}.csv"))
        scalars = {}
        if dataset == "D2":
            rng = np.random.default_rng(seed)
            for sc, st in (("EDV_lv", "V_lv"), ("EDV_rv", "V_rv"), ("V_la_ed", "V_la"), ("V_ra_ed", "V_ra")):
                v = truth.initial_state[st]
                scalars[sc] = (float(v * (1 + 0.03 * rng.standard_normal())), 0.03 * v)
        t0 = time.perf_counter()
        p = cvfit.import_recordings(files, cvfit.ImportConfig(noise_sd={"V_*": "3%"} if dataset == "D3" else {},
                                                              scalars=scalars))
        t_import = time.perf_counter() - t0
    p = p.model_copy(update={"known_parameters": {n: truth.parameters[n] for n in c.known_parameters}})
    res = cvfit.estimate(p, cvfit.EstimateConfig())
    ape = {n: 100 * abs(res.elastances[n] / truth.parameters[n] - 1) for n in ("E_lv_s", "E_lv_d")}
    ratio = {n: s / sds[n] for n, s in p.recording.sample_noise_sd.items()}
    return dict(case=case, dataset=dataset, T=T, seed=seed, heart_period=p.heart_period,
                E_lv_s_ape=ape["E_lv_s"], E_lv_d_ape=ape["E_lv_d"],
                chi2_passed=bool(res.goodness_of_fit and res.goodness_of_fit.passed),
                noise_ratio_min=min(ratio.values()), noise_ratio_max=max(ratio.values()),
                rejected=sum(f.rejected_rr + f.rejected_shape for f in p.recording.files),
                import_s=t_import, fit_s=res.timing.total_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--periods", default="0.8,1.0")
    args = ap.parse_args()
    rows = []
    for case in CASES:
        for dataset in ("D2", "D3"):
            for T in (float(x) for x in args.periods.split(",")):
                for seed in range(args.seeds):
                    r = one(case, dataset, T, 10 + seed)
                    rows.append(r)
                    print(f"{case:22s} {dataset} T={T:.2f} s{seed}: E_lv_s {r['E_lv_s_ape']:5.2f} %  E_lv_d "
                          f"{r['E_lv_d_ape']:5.2f} %  chi2 {'pass' if r['chi2_passed'] else 'FAIL'}  noise x "
                          f"{r['noise_ratio_min']:.2f}-{r['noise_ratio_max']:.2f}  import {r['import_s']:.1f} s  "
                          f"fit {r['fit_s']:.1f} s", flush=True)
    es, ed = np.array([r["E_lv_s_ape"] for r in rows]), np.array([r["E_lv_d_ape"] for r in rows])
    summary = dict(fits=len(rows), E_lv_s_ape_median=float(np.median(es)), E_lv_s_ape_max=float(es.max()),
                   E_lv_d_ape_median=float(np.median(ed)), E_lv_d_ape_max=float(ed.max()),
                   within_2_percent=int(np.sum((es <= 2) & (ed <= 2))),
                   chi2_passed=int(sum(r["chi2_passed"] for r in rows)),
                   noise_ratio_range=[min(r["noise_ratio_min"] for r in rows), max(r["noise_ratio_max"] for r in rows)],
                   import_s_median=float(np.median([r["import_s"] for r in rows])),
                   fit_s_median=float(np.median([r["fit_s"] for r in rows])))
    print(json.dumps(summary, indent=1))
    out = HERE / "results" / "recordings.json"
    out.write_text(json.dumps({"command": "python benchmarks/recordings.py", "summary": summary, "rows": rows,
                               "machine": platform.platform(),
                               "cores": __import__("os").cpu_count()}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
