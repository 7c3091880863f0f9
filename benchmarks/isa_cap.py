"""What capping XLA's instruction set changes, on this machine (docs/model.md 9b).

    python benchmarks/isa_cap.py [--caps none,AVX512,AVX2,AVX] [--out STEM]

XLA compiles every solve for the host CPU; ``XLA_FLAGS=--xla_cpu_max_isa=<tier>`` caps the
instructions it may use. For each cap, in a fresh process (XLA reads its flags once):

- ``synth``: the numbers of ``synthesize(healthy, D2, seed 0)`` (what ``cvfit synth healthy -d
  D2 -s 0`` writes) against the uncapped run's and against the bundled
  ``cases/patients/healthy_D2_seed0.json``: how many differ, the largest relative difference;
- ``truth cost``: the cost at the truth of healthy D3 seed 1 under the paper tables' rules
  (table 4's unknowns, :func:`cvfit.estimate.truth_cost`), to the last digit;
- ``batch vs shares``: fd-adam's 2k + 1 costs at ``random`` start 3 of the bundled healthy D2
  file, one vmap of all rows against one vmap per share of 2 and of 3 devices (the shares
  :func:`cvfit.fit.over_devices` makes, run one after another on one device): rows that differ,
  the largest relative difference, and the central-difference gradient's largest difference.

Writes ``benchmarks/results/isa_cap.md`` and ``.json`` (``--out``: another stem).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "isa_cap"

CHILD = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
from cvfit import estimate as E, fit as F, registry as reg
from cvfit.provenance import provenance
from cvfit.schema import Patient, load, load_case
from cvfit.synth import synthesize

def numbers(x):
    if isinstance(x, dict):
        return [v for k in x for v in numbers(x[k])]
    if isinstance(x, list):
        return [v for e in x for v in numbers(e)]
    return [float(x)] if isinstance(x, (int, float)) and not isinstance(x, bool) else []

params = list(reg.PAPER_SUBSET)
syn = numbers(json.loads(synthesize(load_case("healthy"), "D2", 0, noise=True).model_dump_json()))
bundled = numbers(json.loads(open("cases/patients/healthy_D2_seed0.json").read()))
pat = synthesize(load_case("healthy"), "D3", 1, noise=True)
pr, _ = E.build_problem(pat, params, flows="quasi-steady", volumes="estimated", p_pat="tied",
                        p_sat="estimated", weights="noise")
truth = E.truth_cost(pat, pr, params)
pr, _ = E.build_problem(load(Patient, "cases/patients/healthy_D2_seed0.json"), params)
z = jnp.asarray(E.start_point(pr, params, "random", 3))
k, h = z.shape[0], F.FD_STEP
pts = jnp.concatenate([z[None], z + h * jnp.eye(k), z - h * jnp.eye(k)])
v = jax.jit(jax.vmap(lambda zz: F.FD_COST(zz, pr)))
full = np.asarray(v(pts))
grad = lambda c: (c[1:k + 1] - c[k + 1:]) / (2 * h)
shares = {}
for d in (2, 3):
    n = pts.shape[0]
    pad = jnp.concatenate([pts, jnp.repeat(pts[:1], -n % d, axis=0)])
    m = pad.shape[0] // d
    cs = np.concatenate([np.asarray(v(pad[i * m:(i + 1) * m])) for i in range(d)])[:n]
    shares[d] = {"rows": int(n), "rows_differing": int(np.sum(cs != full)),
                 "max_rel": float(np.max(np.abs(cs - full) / np.abs(full))),
                 "grad_max_abs_diff": float(np.max(np.abs(grad(cs) - grad(full)))),
                 "grad_max_abs": float(np.max(np.abs(grad(full))))}
prov = provenance()
print(json.dumps({"synth": syn, "bundled": bundled, "truth_cost": truth, "shares": shares,
                  "cpu": prov["cpu"], "cpu_flags": prov["cpu_flags"]}))
"""


def compare(a: list[float], b: list[float]) -> dict:
    if len(a) != len(b):
        return {"numbers": len(a), "differing": None, "max_rel": None}
    diff = [(x, y) for x, y in zip(a, b) if x != y]
    return {"numbers": len(a), "differing": len(diff),
            "max_rel": max((abs(x - y) / abs(y) for x, y in diff if y), default=0.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--caps", default="none,AVX512,AVX2,AVX", help="XLA ISA caps to run (`none`: no cap)")
    ap.add_argument("--out", default=str(OUT), help="results stem (.md and .json are added)")
    a = ap.parse_args()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    runs = {}
    for cap in a.caps.split(","):
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "CVFIT_CPU_DEVICES")}
        if cap != "none":
            env["XLA_FLAGS"] = f"--xla_cpu_max_isa={cap}"
        p = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, env=env, capture_output=True, text=True,
                           check=True)
        runs[cap] = json.loads(p.stdout.strip().splitlines()[-1])
        print(f"{cap}: truth cost {runs[cap]['truth_cost']!r}", flush=True)
    ref = runs[a.caps.split(",")[0]]
    first = a.caps.split(",")[0]
    rows = []
    for cap, r in runs.items():
        rows.append({"cap": cap, "synth_vs_first": compare(r["synth"], ref["synth"]),
                     "synth_vs_bundled": compare(r["synth"], r["bundled"]), "truth_cost": r["truth_cost"],
                     "shares": r["shares"]})
    L = ["# Capping XLA's instruction set (`benchmarks/isa_cap.py`)", "",
         f"`python benchmarks/isa_cap.py --caps {a.caps}` · commit {commit} · {ref['cpu']} "
         f"({', '.join(ref['cpu_flags'] or [])}), {os.cpu_count()} cores. `synth`: the numbers of `cvfit synth healthy "
         f"-d D2 -s 0` against cap `{first}`'s and the bundled file's (differing / all, largest relative difference); "
         "truth cost: healthy D3 seed 1, the paper tables' rules; batch vs shares: fd-adam's 2k + 1 costs at `random` "
         "start 3 of the bundled healthy D2 file, one vmap against the 2 / 3 device shares of `over_devices` "
         "(rows differing, largest relative difference, gradient's largest difference / its largest component).", "",
         f"| cap | synth vs {first} | synth vs bundled | truth cost | 2 shares | 3 shares |", "|---|---|---|---|---|---|"]

    def c(x):
        return "length differs" if x["differing"] is None else f"{x['differing']} / {x['numbers']}, {x['max_rel']:.2g}"

    def s(x):
        return (f"{x['rows_differing']} / {x['rows']}, {x['max_rel']:.2g}; "
                f"{x['grad_max_abs_diff']:.3g} / {x['grad_max_abs']:.3g}")

    for r in rows:
        L.append(f"| {r['cap']} | {c(r['synth_vs_first'])} | {c(r['synth_vs_bundled'])} | {r['truth_cost']!r} | "
                 f"{s(r['shares']['2'])} | {s(r['shares']['3'])} |")
    out = Path(a.out)
    out.with_suffix(".md").write_text("\n".join(L) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"commit": commit, "cpu": ref["cpu"], "cpu_flags": ref["cpu_flags"],
                                                    "rows": rows}, indent=1) + "\n")
    print(f"wrote {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
