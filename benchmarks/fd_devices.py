"""fd-adam's finite-difference gradient on one host device and on one per core.

    python benchmarks/fd_devices.py [--devices 1,2] [--starts 1,4] [--calls 5] [--xla-flags F] [--out STEM]

fd-adam's gradient is 2k + 1 plain solves (``cvfit.fit._fd_value_and_grad``). XLA runs a
computation on one CPU core per device, so with one host device the batch runs on one core;
``cvfit.fit.over_devices`` splits it over the host devices cvfit asks for
(``CVFIT_CPU_DEVICES``; default 1, one per core when the results file was written). For each
device count this runs, in a fresh
process (XLA reads the count once), the jitted gradient on the bundled healthy D2 file
(``cases/patients/healthy_D2_seed0.json``, the study's parameters, ``random`` starts, seed 3)
for a batch of N starts (``jax.vmap`` over starts, as ``fit`` steps N starts), times ``--calls``
calls after the compiling one and keeps the gradients; then it compares each count's
gradients with the first count's. Writes ``benchmarks/results/fd_devices.md`` and ``.json``
(``--out``: another stem, for another machine). ``--xla-flags`` is the children's ``XLA_FLAGS``
(e.g. ``--xla_cpu_max_isa=AVX2``; the device count is cvfit's). On an AVX2 CPU the counts
agree to the last bit; on an AVX-512 one the share each device vmaps changes the vector code
and with it the last bits (docs/model.md 9b).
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

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "fd_devices"

CHILD = """
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
import cvfit
from cvfit import estimate as E, fit as F, registry as reg
from cvfit.schema import Patient, load
starts, calls, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
params = list(reg.PAPER_SUBSET)
pr, _ = E.build_problem(load(Patient, "cases/patients/healthy_D2_seed0.json"), params)
Z = jnp.asarray(np.stack([E.start_point(pr, params, "random", 3 + j) for j in range(starts)]))
f = jax.jit(jax.vmap(F._fd_value_and_grad, in_axes=(0, None)))
t = time.perf_counter(); c, g = jax.block_until_ready(f(Z, pr)); first = time.perf_counter() - t
ts = []
for _ in range(calls):
    t = time.perf_counter(); jax.block_until_ready(f(Z, pr)); ts.append(time.perf_counter() - t)
np.save(out, np.asarray(g))
print(json.dumps({"devices": len(jax.devices()), "first_call_s": first, "call_s": ts, "cost": np.asarray(c).tolist(),
                  "solves": 2 * Z.shape[1] + 1}))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--devices", default="1,2", help="host device counts to compare (the first is the reference)")
    ap.add_argument("--starts", default="1,4", help="batch sizes (starts stepped at once)")
    ap.add_argument("--calls", type=int, default=5, help="timed calls after the compiling one")
    ap.add_argument("--xla-flags", default="", help="XLA_FLAGS for the children (e.g. --xla_cpu_max_isa=AVX2)")
    ap.add_argument("--out", default=str(OUT), help="results stem (.md and .json are added)")
    a = ap.parse_args()
    out_stem = Path(a.out)
    from cvfit.provenance import provenance

    prov = provenance()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    devs = [int(d) for d in a.devices.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(s) for s in a.starts.split(",")):
            ref = None
            for d in devs:
                env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"CVFIT_CPU_DEVICES": str(d)}
                if a.xla_flags:
                    env["XLA_FLAGS"] = a.xla_flags
                out = os.path.join(tmp, f"g_{n}_{d}.npy")
                p = subprocess.run([sys.executable, "-c", CHILD, str(n), str(a.calls), out], cwd=ROOT, env=env,
                                   capture_output=True, text=True, check=True)
                r = json.loads(p.stdout.strip().splitlines()[-1])
                g = np.load(out)
                ref = g if ref is None else ref
                r.update(starts=n, asked=d, median_call_s=float(np.median(r["call_s"])),
                         max_abs_diff_vs_first=float(np.max(np.abs(g - ref))), max_abs_grad=float(np.max(np.abs(g))))
                rows.append(r)
                print(f"starts {n} devices {r['devices']}: {r['median_call_s']:.3f} s a gradient "
                      f"(first call {r['first_call_s']:.1f} s), max |diff| {r['max_abs_diff_vs_first']:.3g}", flush=True)
    base = {r["starts"]: r["median_call_s"] for r in rows if r["asked"] == devs[0]}
    flags = f" --xla-flags={a.xla_flags}" if a.xla_flags else ""
    outarg = f" --out {a.out}" if out_stem != OUT else ""
    L = ["# fd-adam's finite-difference gradient over host devices (`benchmarks/fd_devices.py`)", "",
         f"`python benchmarks/fd_devices.py --devices {a.devices} --starts {a.starts} --calls {a.calls}{flags}{outarg}` · commit {commit} · "
         f"{platform.machine()} {os.cpu_count()} cores, {prov['cpu']} ({', '.join(prov['cpu_flags'] or [])}), "
         f"XLA_FLAGS {a.xla_flags or 'unset'}, nothing else running (the script does not check). The bundled "
         "healthy D2 file, the study's parameters, `random` starts (seeds 3, 4, …): one jitted call is fd-adam's "
         f"gradient for every start of the batch, 2k + 1 = {rows[0]['solves']} plain solves each at 1/100 of the fit's tolerance, "
         "split over the devices by `cvfit.fit.over_devices`. Time: median of the timed calls after the compiling one.",
         "", "| starts | host devices | s a gradient | speed-up | first call s (compiling) | max abs diff vs "
         f"{devs[0]} device(s) | max abs gradient |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['starts']} | {r['devices']} | {r['median_call_s']:.3f} | {base[r['starts']] / r['median_call_s']:.2f}× | "
                 f"{r['first_call_s']:.1f} | {r['max_abs_diff_vs_first']:.3g} | {r['max_abs_grad']:.4g} |")
    out_stem.with_suffix(".md").write_text("\n".join(L) + "\n")
    out_stem.with_suffix(".json").write_text(json.dumps({"commit": commit, "machine": f"{platform.machine()} {os.cpu_count()} cores",
                                                         "cpu": prov["cpu"], "cpu_flags": prov["cpu_flags"],
                                                         "xla_flags": a.xla_flags or None, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out_stem.with_suffix('.md')}")


if __name__ == "__main__":
    main()
