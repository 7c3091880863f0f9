"""Seconds a user waits for ``cvfit estimate``, as a user runs it (one process per command, wall
time), beside the study's 40 s:

1. the README's first command, cold (an empty compilation cache) and warm, with its stages;
2. every bundled case x D1, D2, D3 (seed 0), default options, warm;
3. a file the model cannot reproduce (the ventricles' activation ending at 0.33 T where the fitted
   model holds 0.3 T) against the same case's well-fitting file;
4. the study's method as the study ran it (``--method adam-lbfgs --start mid --params paper``).

    python benchmarks/speed.py            # about 5 minutes on 2 cores

Writes benchmarks/results/speed.md (the table) and speed.json (every run's timing record).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
FIRST = ["cases/patients/healthy_D2_seed0.json", "--plot"]
STUDY_S = 40.0  # the study's Adam + L-BFGS fit, about 200 iterations on a 2020 laptop


def run(args: list[str], cache: str, tmp: Path) -> dict:
    out = tmp / "r.json"
    env = {**os.environ, "CVFIT_CACHE_DIR": cache}
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "cvfit", "estimate", *args, "-q", "-o", str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"cvfit estimate {' '.join(args)} failed: {p.stderr}")
    res = json.loads(out.read_text())
    rows = {r["name"]: r for r in res["parameters"]}
    return {"args": args, "wall_s": wall, "timing": res["timing"], "iterations": res["iterations"],
            "solves": res["model_solves"], "cost": res["cost"], "cost_at_truth": res["cost_at_truth"],
            "passed": None if res["goodness_of_fit"] is None else res["goodness_of_fit"]["passed"],
            "misfit": res["misfit"]["summary"],
            "ape": {n: rows[n]["ape_percent"] for n in ("E_lv_s", "E_lv_d") if n in rows},
            "stages": [{k: s[k] for k in ("name", "iterations", "model_solves", "compile_s", "run_s", "adopted")}
                       for s in res["stages"]]}


def synth(case: str, dataset: str, path: Path, overrides: dict | None = None) -> str:
    import cvfit

    c = cvfit.load_case(case)
    if overrides:
        c = c.model_copy(update={"parameters": {**c.parameters, **overrides}, "name": c.name + "-misfit"})
    pat = cvfit.synthesize(c, dataset, 0)
    path.write_text(pat.model_dump_json(exclude_none=True))
    return str(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(HERE / "results" / "speed.md"))
    args = ap.parse_args(argv)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        tmp, cache = Path(d), str(Path(d) / "cache")
        first = FIRST + [str(tmp / "fit.png")]
        out["first_cold"] = run(first, cache, tmp)
        out["first_warm"] = run(first, cache, tmp)
        out["cells"] = {}
        for case in ("healthy", "aortic_stenosis", "mitral_regurgitation"):
            for ds in ("D1", "D2", "D3"):
                f = synth(case, ds, tmp / f"{case}_{ds}.json")
                run([f], cache, tmp)  # compiles this dataset's shapes once
                out["cells"][f"{case} {ds}"] = run([f], cache, tmp)
        f = synth("healthy", "D2", tmp / "misfit.json", {"T1_frac": 0.33})
        run([f], cache, tmp)
        out["misfit"] = run([f], cache, tmp)
        study = ["cases/patients/healthy_D2_seed0.json", "--method", "adam-lbfgs", "--start", "mid", "--params", "paper"]
        run(study, cache, tmp)
        out["study_method"] = run(study, cache, tmp)
    Path(args.out).with_suffix(".json").write_text(json.dumps(out, indent=1))
    L = ["# Seconds per estimate (`python benchmarks/speed.py`)", "",
         f"{time.strftime('%Y-%m-%d')} · {os.cpu_count()} cores · wall time of one `cvfit estimate` process, "
         "start-up and output included; the study's Adam + L-BFGS took about 40 s (about 200 iterations).", "",
         "## The README's first command (`cvfit estimate cases/patients/healthy_D2_seed0.json --plot fit.png`)", "",
         "| run | wall s | compile s | iterations | solves | E_lv_s APE % | E_lv_d APE % |", "|---|---|---|---|---|---|---|"]
    for k in ("first_cold", "first_warm"):
        r = out[k]
        L.append(f"| {'cold (empty cache)' if k == 'first_cold' else 'warm'} | {r['wall_s']:.1f} | "
                 f"{r['timing']['compile_s']:.1f} | {r['iterations']} | {r['solves']} | {r['ape']['E_lv_s']:.2f} | "
                 f"{r['ape']['E_lv_d']:.2f} |")
    L += ["", "Stages (cold / warm): compile and run seconds, iterations, model solves", "",
          "| stage | cold compile + run s | warm compile + run s | iterations | solves |", "|---|---|---|---|---|"]
    for sc, sw in zip(out["first_cold"]["stages"], out["first_warm"]["stages"]):
        L.append(f"| {sc['name']} | {sc['compile_s']:.2f} + {sc['run_s']:.2f} | {sw['compile_s']:.2f} + "
                 f"{sw['run_s']:.2f} | {sw['iterations']} | {sw['model_solves']} |")
    L.append(f"| compiling the Jacobian program (loaded from the cache when warm) | "
             f"{out['first_cold']['timing']['by_stage']['compile']:.2f} | "
             f"{out['first_warm']['timing']['by_stage']['compile']:.2f} | | |")
    L += ["", "## Every bundled case x dataset, seed 0, default options, warm", "",
          "| file | wall s | iterations | solves | E_lv_s APE % | E_lv_d APE % | test |", "|---|---|---|---|---|---|---|"]
    for k, r in out["cells"].items():
        L.append(f"| {k} | {r['wall_s']:.1f} | {r['iterations']} | {r['solves']} | {r['ape']['E_lv_s']:.2f} | "
                 f"{r['ape']['E_lv_d']:.2f} | {'passed' if r['passed'] else 'failed'} |")
    m, w = out["misfit"], out["cells"]["healthy D2"]
    L += ["", "## A file the model cannot reproduce", "",
          f"healthy D2 seed 0 generated with T1_frac = 0.33 (the fitted model holds 0.3): {m['wall_s']:.1f} s against "
          f"{w['wall_s']:.1f} s for the well-fitting file ({m['wall_s'] / w['wall_s']:.1f}x); E_lv_s / E_lv_d APE "
          f"{m['ape']['E_lv_s']:.1f} / {m['ape']['E_lv_d']:.1f} %; reported: \"{m['misfit']}\"", "",
          "## The study's method as the study ran it", "",
          f"`--method adam-lbfgs --start mid --params paper` on healthy D2 seed 0: {out['study_method']['wall_s']:.1f} s "
          f"({out['study_method']['iterations']} iterations) against the study's ~{STUDY_S:.0f} s; E_lv_s / E_lv_d APE "
          f"{out['study_method']['ape']['E_lv_s']:.2f} / {out['study_method']['ape']['E_lv_d']:.2f} %"]
    Path(args.out).write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
