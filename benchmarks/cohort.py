"""A cohort on Dask against the same patients one after another in one process.

32 synthetic patients (the three bundled cases x D2, D3 x seeds), default options:

1. **sequential**: ``cvfit.estimate`` on each in one warm process (its programs compiled first);
2. **cohort**: ``cvfit estimate DIR -o OUT -q`` (a LocalCluster of one worker per core), wall time
   from the command's start to its summary, the workers' start and compiles included.

Throughput is patients per second (one process already keeps ``cores_busy`` cores busy, which
bounds the speed-up at ``workers / cores_busy``); the engine's overhead per patient is what the cohort's wall
time holds beyond the fits it ran, ``(wall x workers - sum of fit seconds) / N``, as a share of the
mean fit.

    python benchmarks/cohort.py            # about 10 minutes on 2 cores

Writes benchmarks/results/cohort.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CASES = ("healthy", "aortic_stenosis", "mitral_regurgitation")


def write_patients(d: Path, n: int) -> list[Path]:
    import cvfit

    files = []
    for i in range(n):
        case, dataset, seed = CASES[i % 3], ("D2", "D3")[(i // 3) % 2], 100 + i
        p = d / f"{i:02d}_{case}_{dataset}_s{seed}.json"
        p.write_text(cvfit.synthesize(cvfit.load_case(case), dataset, seed).model_dump_json(exclude_none=True))
        files.append(p)
    return files


def sequential(files: list[Path]) -> dict:
    import cvfit

    cfg = cvfit.EstimateConfig()
    for f in files[:6]:  # every case x dataset: each shape compiled before the clock starts
        cvfit.estimate(cvfit.load_patient(str(f)), cfg)
    t, cpu = time.perf_counter(), time.process_time()
    fits = [cvfit.estimate(cvfit.load_patient(str(f)), cfg).timing.total_s for f in files]
    wall = time.perf_counter() - t
    return {"wall_s": wall, "cores_busy": (time.process_time() - cpu) / wall, "fit_s": fits}


def cohort(files: list[Path], out: Path, workers: int) -> dict:
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "cvfit", "estimate", str(files[0].parent), "-o", str(out), "-q",
                        "--workers", str(workers)], cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"the cohort failed: {p.stderr}")
    rows = json.loads((out / "summary.json").read_text())["summary"]
    return {"wall_s": wall, "fit_s": [r["seconds"] for r in rows], "statuses": [r["status"] for r in rows]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--patients", type=int, default=32)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default=str(HERE / "results" / "cohort.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src, out = Path(tmp) / "in", Path(tmp) / "out"
        src.mkdir()
        out.mkdir()
        files = write_patients(src, args.patients)
        seq = sequential(files)
        coh = cohort(files, out, args.workers)
    n = args.patients
    mean_fit = sum(coh["fit_s"]) / n
    overhead = (coh["wall_s"] * args.workers - sum(coh["fit_s"])) / n
    res = {"command": "python benchmarks/cohort.py " + " ".join(sys.argv[1:]), "patients": n,
           "workers": args.workers, "cpu_count": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "sequential": seq, "cohort": coh,
           "throughput_sequential_per_s": n / seq["wall_s"], "throughput_cohort_per_s": n / coh["wall_s"],
           "speedup": seq["wall_s"] / coh["wall_s"], "overhead_per_patient_s": overhead,
           "overhead_share_of_fit": overhead / mean_fit, "mean_fit_s_cohort": mean_fit,
           "mean_fit_s_sequential": sum(seq["fit_s"]) / n}
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"| {n} patients | wall s | patients / min | mean fit s |")
    print("|---|---|---|---|")
    print(f"| one process, one after another | {seq['wall_s']:.1f} | {60 * n / seq['wall_s']:.1f} | "
          f"{res['mean_fit_s_sequential']:.2f} |")
    print(f"| cohort, LocalCluster of {args.workers} workers | {coh['wall_s']:.1f} | {60 * n / coh['wall_s']:.1f} | "
          f"{mean_fit:.2f} |")
    print(f"speed-up {res['speedup']:.2f}x (one process keeps {seq['cores_busy']:.2f} cores busy); engine overhead {overhead:.2f} s a patient "
          f"({100 * res['overhead_share_of_fit']:.1f} % of a fit)")


if __name__ == "__main__":
    main()
