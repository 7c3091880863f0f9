"""The README's first command, timed: `cvfit estimate` on the bundled healthy D2 file.

    python benchmarks/first_command.py [--cvfit PATH/TO/cvfit]

Runs ``cvfit estimate cases/patients/healthy_D2_seed0.json --plot <tmp>.png -o <tmp>.json`` in a
subprocess with an empty persistent compilation cache (``CVFIT_CACHE_DIR`` set to a fresh
temporary directory), as a newcomer's first run would, and records the exit code, the wall
time, and from the JSON the cost, the truth's cost, the iterations, the goodness of fit, the
rescue, the profiles and the time by stage. Writes ``benchmarks/results/first_command.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cvfit", default=str(Path(sys.executable).with_name("cvfit")),
                    help="the cvfit executable (default: the one beside this Python)")
    a = ap.parse_args()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="cvfit-first-"))
    try:
        cmd = [a.cvfit, "estimate", "cases/patients/healthy_D2_seed0.json", "--plot", str(tmp / "fit.png"),
               "-o", str(tmp / "fit.json")]
        env = dict(os.environ, CVFIT_CACHE_DIR=str(tmp / "cache"))
        t = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
        r = json.loads((tmp / "fit.json").read_text()) if p.returncode == 0 else None
        png = (tmp / "fit.png").exists()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rec = {"commit": commit, "command": "cvfit estimate cases/patients/healthy_D2_seed0.json --plot fit.png",
           "machine": f"{platform.machine()} {os.cpu_count()} cores", "exit_code": p.returncode, "wall_s": wall,
           "png_written": png, "stderr_tail": p.stderr[-2000:]}
    if r is not None:
        rows = {x["name"]: x for x in r["parameters"]}
        rec.update({k: r[k] for k in ("cost", "cost_at_truth", "iterations", "function_evaluations", "goodness_of_fit",
                                      "rescue", "stopped_by")},
                   profile=None if not r.get("profile") else {k: r["profile"].get(k) for k in
                                                                ("profiled", "rounds", "fits", "seconds")},
                   profiled={x["name"]: {"estimate": x["estimate"], "ci95": x["ci95"],
                                         "ci95_linearised": x["ci95_linearised"], "points": x["profile"]["points"]}
                             for x in r["parameters"] if x.get("interval") == "profile"},
                   timing_s=r["timing_s"], elastances=r["elastances"],
                   ape={n: rows[n].get("ape_percent") for n in ("E_lv_s", "E_lv_d")})
    L = ["# The README's first command, timed", "",
         f"Command: `python benchmarks/first_command.py` (runs `{rec['command']}` with an empty compilation cache) · "
         f"commit {commit} · {rec['machine']}.", "",
         f"Exit code {p.returncode}, wall {wall:.1f} s, plot written: {'yes' if png else 'no'}."]
    if r is not None:
        g = r["goodness_of_fit"]
        st = r["timing_s"]["by_stage"]
        L += ["", f"Cost {r['cost']:.2f} (the truth's {r['cost_at_truth']:.2f}), {r['iterations']} iterations, "
              f"{r['function_evaluations']} model solves; E_lv_s / E_lv_d APE {rec['ape']['E_lv_s']:.2f} / "
              f"{rec['ape']['E_lv_d']:.2f} %.",
              "" if g is None else f"Goodness of fit: chi-square {g['chi_square']:.2f} on {g['dof']} degrees of freedom, "
              f"p = {g['p_value']:.2g} ({'passed' if g['passed'] else 'failed'}); rescue: "
              f"{'none' if r['rescue'] is None else r['rescue']['reported']}.",
              "" if not rec["profile"] else
              f"Profiles: {', '.join(rec['profile']['profiled']) or 'none'} ({rec['profile']['fits']} fits, "
              f"{rec['profile']['seconds']:.1f} s); lower minima found: "
              + (", ".join(f"{x['lower_minimum']['unknown']} {x['cost']:.2f} -> {x['lower_minimum']['refit_cost']:.2f}"
                           for x in rec["profile"]["rounds"] if x.get("lower_minimum")) or "none") + "; "
              + "; ".join(f"{n} {v['estimate']:.4g}: profile ({v['ci95'][0]:.4g}, {v['ci95'][1]:.4g}), linearised "
                          f"({v['ci95_linearised'][0]:.4g}, {v['ci95_linearised'][1]:.4g})"
                          for n, v in rec["profiled"].items()) + ".",
              f"Time: compile {r['timing_s']['compile']:.1f} s, run {r['timing_s']['run']:.1f} s; by stage: "
              + ", ".join(f"{k} {v:.1f} s" for k, v in st.items() if v > 0) + "."]
    out = ROOT / "benchmarks" / "results"
    (out / "first_command.md").write_text("\n".join(L) + "\n")
    (out / "first_command.json").write_text(json.dumps(rec, indent=1) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
