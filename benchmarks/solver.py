"""Solver benchmark: compile time, one beat, one 16-direction sensitivity solve, accuracy.

    python benchmarks/solver.py [--repeats 20] [--out benchmarks/results/solver.json]

Prints a table and writes a JSON results file (machine, versions, commit, figures). The
compile times are measured with the persistent compilation cache disabled (cold) and, in a
second process, enabled and warm.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except Exception:
        return "unknown"


def _timed(f, repeats):
    import jax

    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f())
        best = min(best, time.perf_counter() - t)
    return best


def measure(repeats: int) -> dict:
    import jax
    import numpy as np

    import cvfit  # noqa: F401
    from cvfit import model, solve
    from cvfit import registry as reg
    from cvfit.schema import load_case

    case = load_case("healthy")
    p = case.parameter_vector()
    ts = solve.sample_times(case.heart_period)
    ss = solve.steady_state(case.state_vector(), p, ts)
    x0 = ss.x0
    names = list(reg.PAPER_SUBSET) + list(reg.PAPER_INITIAL_PRESSURES)
    dx0, dp = solve.directions(names)
    res = {"directions": len(names)}
    ref = np.asarray(solve.beat(x0, p, ts, solve.SolverOptions(rtol=1e-12, atol=1e-12)).ys)
    rows = []
    for rtol, atol in ((1e-4, 1e-6), (1e-5, 1e-7), (1e-6, 1e-6), (1e-7, 1e-7)):
        opts = solve.SolverOptions(rtol=rtol, atol=atol)
        t = time.perf_counter()
        tr = solve.beat(x0, p, ts, opts)
        jax.block_until_ready(tr)
        c_beat = time.perf_counter() - t
        t = time.perf_counter()
        sr = solve.beat_sensitivities(x0, p, dx0, dp, ts, opts)
        jax.block_until_ready(sr)
        c_sens = time.perf_counter() - t
        t_beat = _timed(lambda: solve.beat(x0, p, ts, opts), repeats)
        t_sens = _timed(lambda: solve.beat_sensitivities(x0, p, dx0, dp, ts, opts), repeats)
        ys = np.asarray(tr.ys)
        err = {c: float(np.max(np.abs(ys[:, model.OUTPUT_INDEX[c]] - ref[:, model.OUTPUT_INDEX[c]]))
                        / np.ptp(ref[:, model.OUTPUT_INDEX[c]]))
               for c in ("P_SAT", "V_lv", "Q_ao", "Q_mi", "Q_ti", "P_lv")}
        rows.append({
            "rtol": rtol, "atol": atol,
            "first_call_beat_s": c_beat, "first_call_sens_s": c_sens,
            "beat_ms": t_beat * 1e3, "beat_steps": int(tr.steps),
            "sens_ms": t_sens * 1e3, "sens_steps": int(sr.steps),
            "max_error_fraction_of_range": err,
            "default": (rtol, atol) == (solve.SolverOptions().rtol, solve.SolverOptions().atol),
        })
    res["tolerances"] = rows
    t = time.perf_counter()
    solve.steady_state(case.state_vector(), p, ts)
    res["steady_state_s"] = time.perf_counter() - t
    res["steady_state_beats_from_case_guess"] = ss.beats
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "solver.json"))
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        print(json.dumps(measure(a.repeats)))
        return
    runs = {}
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        for label, env in (("cold (no cache)", {"CVFIT_CACHE_DIR": ""}),
                           ("fill cache", {"CVFIT_CACHE_DIR": cache}),
                           ("warm cache", {"CVFIT_CACHE_DIR": cache})):
            out = subprocess.run([sys.executable, __file__, "--_child", "--repeats", str(a.repeats)],
                                 env={**os.environ, **env}, capture_output=True, text=True, check=True)
            runs[label] = json.loads(out.stdout.strip().splitlines()[-1])
    import jax

    import cvfit

    result = {
        "command": "python benchmarks/solver.py " + " ".join(sys.argv[1:]),
        "commit": _commit(),
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
        "versions": {"cvfit": cvfit.__version__, "jax": jax.__version__},
        "runs": runs,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=1) + "\n")

    from rich.console import Console
    from rich.table import Table

    cold, warm = runs["cold (no cache)"], runs["warm cache"]
    t = Table(title=f"cvfit solver, healthy steady state, {cold['directions']} sensitivity directions ({result['machine']})")
    for col in ("rtol/atol", "compile+1st beat s (cold/warm)", "compile+1st sens s (cold/warm)", "beat ms", "steps",
                "sens ms", "sens steps", "max err / range (flows, P_SAT, V_lv)"):
        t.add_column(col, justify="right")
    for rc, rw in zip(cold["tolerances"], warm["tolerances"]):
        e = rc["max_error_fraction_of_range"]
        t.add_row(f"{rc['rtol']:.0e}/{rc['atol']:.0e}{' *' if rc['default'] else ''}",
                  f"{rc['first_call_beat_s']:.2f}/{rw['first_call_beat_s']:.2f}",
                  f"{rc['first_call_sens_s']:.2f}/{rw['first_call_sens_s']:.2f}",
                  f"{rw['beat_ms']:.1f}", str(rw["beat_steps"]), f"{rw['sens_ms']:.1f}", str(rw["sens_steps"]),
                  f"Q_ao {e['Q_ao']:.1e} Q_mi {e['Q_mi']:.1e} Q_ti {e['Q_ti']:.1e} P {e['P_SAT']:.1e} V {e['V_lv']:.1e}")
    Console(width=180).print(t)
    print(f"* default. Steady state (healthy, from the case guess): {warm['steady_state_s']:.2f} s, "
          f"{warm['steady_state_beats_from_case_guess']} beats. Results: {a.out}")


if __name__ == "__main__":
    main()
