"""Accuracy of ``cvfit.estimate`` on the study's protocol: tables 4-5 (MAPE per case x dataset),
the LV elastances' APE against the bars (median <= 2 % on D2, <= 5 % on D3), and how often the
95 % intervals of E_lv_s and E_lv_d hold the truth.

Every fit is one synthetic patient (``cvfit.synthesize``, the study's noise) estimated through the
public API with one :class:`cvfit.EstimateConfig`; fits are stored one JSON line each in
``--store`` and reused by a rerun with the same key (case, dataset, seed, config), so an
interrupted run continues. The tables are rendered to ``--out`` (Markdown) from the store.

    python benchmarks/accuracy.py --seeds 10                      # tables 4-5, default estimator
    python benchmarks/accuracy.py --seeds 50 --cases healthy,mitral_regurgitation --datasets D2 \\
        --out benchmarks/results/coverage.md                      # interval coverage
    python benchmarks/accuracy.py --seeds 10 --method adam-lbfgs --start mid   # the study's method

Takes about 10 s a fit on 2 cores (``--workers 2`` runs two processes).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CASES = ("healthy", "aortic_stenosis", "mitral_regurgitation")
#: The study's MAPE (table 5) and LV elastance APEs (table 4), where it gives them.
STUDY_MAPE = {("healthy", "D1"): 11.06, ("healthy", "D2"): 6.91, ("healthy", "D3"): 6.67,
              ("aortic_stenosis", "D2"): 7.68, ("aortic_stenosis", "D3"): 14.14,
              ("mitral_regurgitation", "D2"): 6.79, ("mitral_regurgitation", "D3"): 6.16}
BAR = {"D2": 2.0, "D3": 5.0}


def _config(args) -> dict:
    return {"method": args.method, "start": args.start, "params": args.params}


def _key(case, dataset, seed, cfg) -> str:
    return json.dumps([case, dataset, seed, cfg], sort_keys=True)


def fit_one(job):
    case, dataset, seed, cfg = job
    import cvfit

    pat = cvfit.synthesize(cvfit.load_case(case), dataset, seed)
    t = time.perf_counter()
    try:
        res = cvfit.estimate(pat, cvfit.EstimateConfig(**cfg))
    except Exception as e:  # a failed fit is a result too
        return {"key": _key(case, dataset, seed, cfg), "error": f"{type(e).__name__}: {e}"}
    rows = {r.name: r for r in res.parameters}
    return {
        "key": _key(case, dataset, seed, cfg), "case": case, "dataset": dataset, "seed": seed, "config": cfg,
        "seconds": time.perf_counter() - t, "compile_s": res.timing.compile_s, "iterations": res.iterations,
        "solves": res.model_solves, "cost": res.cost, "cost_at_truth": res.cost_at_truth,
        "passed": None if res.goodness_of_fit is None else res.goodness_of_fit.passed,
        "mape": res.mape_percent, "stages": [[s.name, s.adopted, s.run_s + s.compile_s] for s in res.stages],
        "rows": {n: {"ape": r.ape_percent, "covered": r.ci95[0] <= r.truth <= r.ci95[1], "ci95": r.ci95,
                     "estimate": r.estimate, "truth": r.truth} for n, r in rows.items()},
    }


def load(store: Path) -> dict:
    out = {}
    if store.exists():
        for line in store.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                out[rec["key"]] = rec
    return out


def _ms(v):
    return f"{np.mean(v):.2f} ± {np.std(v):.2f}" if len(v) else "-"


def render(recs: list[dict], title: str, command: str) -> str:
    lines = [f"# {title}", "", f"Command: `{command}` · {len(recs)} fits · "
             f"{time.strftime('%Y-%m-%d')} · {os.cpu_count()} cores", ""]
    cells = sorted({(r["case"], r["dataset"]) for r in recs}, key=lambda c: (CASES.index(c[0]), c[1]))
    lines += ["## MAPE % per case x dataset (table 5; the study's number in brackets)", "",
              "| case | dataset | fits | MAPE | study | met | E_lv_s APE median | E_lv_d APE median | bar | "
              "cost ≤ truth | test passed | s a fit (median, max) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        rs = [r for r in recs if (r["case"], r["dataset"]) == c and "error" not in r]
        mape = [r["mape"] for r in rs]
        es = [r["rows"]["E_lv_s"]["ape"] for r in rs]
        ed = [r["rows"]["E_lv_d"]["ape"] for r in rs]
        study = STUDY_MAPE.get(c)
        met = "-" if study is None else "yes" if np.mean(mape) <= study else "no"
        bar = BAR.get(c[1])
        bar_met = "-" if bar is None else "met" if max(np.median(es), np.median(ed)) <= bar else "missed"
        sec = [r["seconds"] for r in rs]
        lines.append(f"| {c[0]} | {c[1]} | {len(rs)} | {_ms(mape)} | {study or '-'} | {met} | {np.median(es):.2f} | "
                     f"{np.median(ed):.2f} | {bar_met} | {sum(r['cost'] <= r['cost_at_truth'] for r in rs)}/{len(rs)} | "
                     f"{sum(bool(r['passed']) for r in rs)}/{len(rs)} | {np.median(sec):.1f}, {np.max(sec):.1f} |")
    names = list(recs[0]["rows"]) if recs else []
    lines += ["", "## 95 % interval coverage of the truth (fraction of fits)", "",
              "| case | dataset | fits | E_lv_s | E_lv_d | all unknowns |", "|---|---|---|---|---|---|"]
    for c in cells:
        rs = [r for r in recs if (r["case"], r["dataset"]) == c and "error" not in r]
        cov = {n: np.mean([r["rows"][n]["covered"] for r in rs]) for n in names}
        lines.append(f"| {c[0]} | {c[1]} | {len(rs)} | {cov['E_lv_s']:.2f} | {cov['E_lv_d']:.2f} | "
                     f"{np.mean(list(cov.values())):.2f} |")
    lines += ["", "## APE % per unknown (table 4 layout, mean ± SD)", "",
              "| unknown | " + " | ".join(f"{a} {b}" for a, b in cells) + " |", "|---" * (len(cells) + 1) + "|"]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(_ms([r["rows"][n]["ape"] for r in recs if (r["case"], r["dataset"]) == c
                                                  and "error" not in r and r["rows"][n]["ape"] is not None])
                                              for c in cells) + " |")
    stages = {}
    for r in recs:
        for name, adopted, s in r.get("stages", []):
            k = name.split(":")[0]
            st = stages.setdefault(k, [0, 0, 0.0])
            st[0] += 1
            st[1] += bool(adopted) and k != "fit"
            st[2] += s
    lines += ["", "## Stages over all fits", "", "| stage | ran | adopted (refits) | seconds in all |", "|---|---|---|---|"]
    for k, (n, a, s) in stages.items():
        lines.append(f"| {k} | {n} | {a if k not in ('fit', 'linearised intervals') else '-'} | {s:.0f} |")
    errs = [r for r in recs if "error" in r]
    if errs:
        lines += ["", "## Failed fits", ""] + [f"- {r['key']}: {r['error']}" for r in errs]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--datasets", default="D1,D2,D3")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--method", default="lm")
    ap.add_argument("--start", default="nominal")
    ap.add_argument("--params", default="paper", help="paper (table 4's rows) or default")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rerun-failed", action="store_true",
                    help="fit again the stored fits that failed the goodness-of-fit test (after a change to what "
                         "runs only then)")
    ap.add_argument("--store", default=str(HERE / "results" / "accuracy.jsonl"))
    ap.add_argument("--out", default=str(HERE / "results" / "accuracy.md"))
    args = ap.parse_args(argv)
    cfg = _config(args)
    jobs = [(c, d, s, cfg) for c in args.cases.split(",") for d in args.datasets.split(",")
            for s in range(args.first_seed, args.first_seed + args.seeds)]
    store = Path(args.store)
    store.parent.mkdir(parents=True, exist_ok=True)
    done = load(store)
    todo = [j for j in jobs if _key(*j) not in done
            or (args.rerun_failed and done[_key(*j)].get("passed") is False)]
    print(f"{len(jobs)} fits, {len(jobs) - len(todo)} stored, {len(todo)} to run", file=sys.stderr)
    t = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex, store.open("a") as f:
        for rec in ex.map(fit_one, todo):
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done[rec["key"]] = rec
            what = rec.get("error") or f"MAPE {rec['mape']:.2f}, {rec['seconds']:.1f} s"
            print(f"  {rec['key']}: {what}", file=sys.stderr)
    print(f"wall {time.perf_counter() - t:.0f} s", file=sys.stderr)
    recs = [done[_key(*j)] for j in jobs]
    cmd = "python benchmarks/accuracy.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = render(recs, f"Accuracy of cvfit.estimate ({args.method}, start {args.start}, params {args.params})", cmd)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
