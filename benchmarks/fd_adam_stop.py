"""Why ``fd-adam`` ended so far from the study's FD baseline: its finite-difference step.

    python benchmarks/fd_adam_stop.py [--cases healthy,aortic_stenosis,mitral_regurgitation]
                                      [--datasets D2] [--seeds 0] [--runs adam,fd-adam,...]
                                      [--limit-s 1800] [--tables-only]

The study's FD baseline is 1000 Adam steps on central-difference gradients (sec. 2.3, 3.2).
For each file this runs, from the paper tables' start and on the problem of their first stage
(the study's range weights, initial volumes held: ``estimate.fit_problem``'s first fit), Adam
at the study's learning rate (``cvfit.fit._adam``) for at most ``ADAM_ITERS`` steps, on the
sensitivity gradient or on central differences of each kind in :data:`RUNS`: step 1e-2 (fd-adam
until the twenty-fourth round) or 1e-4 (now), of plain solves at the fit's tolerance or at
``estimate.PLAIN_TOL_FACTOR`` times it, with cvfit's early stop (cost down by less than
``ADAM_FTOL`` relative over ``ADAM_WINDOW`` steps) or for the study's 1000 steps. The problem
is that of a stored current-rules adam fit of the paper tables (``paper_tables.problem_of``),
so its file and rules are theirs. Reports each run's steps, stop, final and lowest cost against
the truth's on the same problem, MAPE over table 4's rows, E_lv_s / E_lv_d APE, wall time, the
slowest 50 steps and the costs at steps 50, 100, 200, 500 and 1000; then the differences
against the sensitivity gradient (:func:`gradient_check`) at the start, where the ``adam`` run
ended and at the truth on the whole fit's problem. A run past ``--limit-s`` stops after the step
that crosses it. Writes ``benchmarks/results/fd_adam_stop.md``, ``.runs.json`` and
``.checks.json`` (the runs of other files and other runs kept).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paper_tables as PT  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "fd_adam_stop"
STORE = PT.OUT / "paper_tables.cells.jsonl"
RUNS_FILE, CHECKS_FILE = OUT.with_suffix(".runs.json"), OUT.with_suffix(".checks.json")
STEPS = (50, 100, 200, 500, 1000)
#: key: (label, the differenced cost ("plain": the fit's tolerance; "accurate": ``estimate.
#: accurate_cost``), step in scaled units, early stop); ``None``: the sensitivity gradient
RUNS = {
    "adam": ("adam: the sensitivity gradient, early stop", None, None, True),
    "fd-adam": ("differences, step 1e-2, plain solves, early stop (fd-adam before the 24th round)", "plain", 1e-2, True),
    "fd-adam-1000": ("differences, step 1e-2, plain solves, 1000 steps (the study's count)", "plain", 1e-2, False),
    "fd-adam-accurate": ("differences, step 1e-2, accurate solves, 1000 steps", "accurate", 1e-2, False),
    "fd-adam-accurate-small": ("differences, step 1e-4, accurate solves, 1000 steps", "accurate", 1e-4, False),
    "fd-adam-accurate-small-stop": ("differences, step 1e-4, accurate solves, early stop", "accurate", 1e-4, True),
}
#: the steps and costs of the gradient check
CHECK_STEPS = (1e-2, 1e-3, 1e-4)


class TimeLimit(Exception):
    """A run past ``--limit-s``: stopped there, its cost so far reported."""


def run_file(r: dict, which_runs: list[str], limit_s: float) -> tuple[list[dict], list[dict]]:
    """The runs ``which_runs`` on stored fit ``r``'s file and the gradient check: (runs, checks)."""
    import jax

    from cvfit import estimate as E
    from cvfit import fit as F

    pat, params, pr, _ = PT.problem_of(r)
    pr1 = E.range_weighted(pr)
    pr1 = E.volumes_fixed(pr1) if pr1.volumes else pr1
    k1 = pr1.lower.shape[0]
    names = E.unknown_names(params, pr1)
    lo, hi = np.asarray(pr1.lower), np.asarray(pr1.upper)
    z0 = E.starting_points(pr, params, r["start"], 0, 1)[:, :k1]
    zt = E.truth_point(pat, pr1, params)
    c_truth = float(E._COST(jax.numpy.asarray(zt), pr1))
    truth = zt * (hi - lo) + lo
    costs_of = {"plain": E.cost, "accurate": E.accurate_cost}
    out, ends = [], {}
    for which in which_runs:
        label, how, h, stop = RUNS[which]
        grad = (jax.value_and_grad(E.cost) if how is None
                else functools.partial(F._fd_value_and_grad, cost_fn=costs_of[how], step=h))
        costs, secs = [], []
        t = time.perf_counter()

        def progress(name, i, c):  # every step's cost and time; the time limit
            costs.append(c)
            secs.append(time.perf_counter() - t)
            if i % 50 == 0:
                print(f"  {label}: step {i}, cost {c:.4g}, {secs[-1]:.0f} s", flush=True)
            if secs[-1] > limit_s:
                raise TimeLimit

        try:
            Z, _, ph = F._adam(pr1, z0, F.ADAM_ITERS, grad, label, progress, early_stop=stop)
            stopped = ph.stopped_by[0]
            ends[which] = np.asarray(Z)[0]
            theta = np.asarray(Z)[0] * (hi - lo) + lo
            ape = {n: float(100 * abs(theta[i] - truth[i]) / abs(truth[i])) for i, n in enumerate(names)}
        except TimeLimit:
            stopped, ape = f"time limit ({limit_s:g} s)", None
        wall = time.perf_counter() - t
        h = np.asarray(costs)
        per50 = np.diff(np.concatenate([[0.0], np.asarray(secs)[49::50]]))
        out.append({"case": r["case"], "dataset": r["dataset"], "seed": r["seed"], "run": label, "key": which,
                    "steps": int(len(h)), "stopped_by": stopped, "cost": float(h[-1]),
                    "cost_truth": c_truth, "lowest": float(np.min(h)), "lowest_at": int(np.argmin(h)) + 1,
                    "mape_table4": None if ape is None else float(np.mean([ape[n] for n in PT.TABLE4_ROWS if n in ape])),
                    "ape": ape, "wall_s": wall, "slowest_50_steps_s": float(np.max(per50)) if per50.size else None,
                    "cost_at": {s: float(h[s - 1]) for s in STEPS if s <= len(h)}})
        print(f"{r['case']} {r['dataset']} seed {r['seed']} {label}: {len(h)} steps ({stopped}), cost {h[-1]:.4g} "
              f"(truth {c_truth:.4g}), MAPE {out[-1]['mape_table4']}, {wall:.0f} s", flush=True)
    points = [("start", pr1, z0[0]), ("adam's end", pr1, ends.get("adam")),
              ("the truth, the whole fit's problem", pr, E.truth_point(pat, pr, params))]
    checks = [dict(case=r["case"], dataset=r["dataset"], seed=r["seed"], point=p, **x)
              for p, prob, z in points if z is not None for x in gradient_check(prob, z)]
    return out, checks


def gradient_check(pr1, z) -> list[dict]:  # pr1: the problem at z
    """The central-difference gradient at ``z`` for each step of :data:`CHECK_STEPS`, of the
    plain and the accurate cost, against the sensitivity gradient: max error over the largest
    component, median relative error, components of the wrong sign."""
    import jax
    import jax.numpy as jnp

    from cvfit import estimate as E
    from cvfit import fit as F

    z = jnp.asarray(z)
    g = np.asarray(jax.jit(jax.grad(E.cost))(z, pr1))
    rows = []
    for name, fn in (("plain", E.cost), ("accurate", E.accurate_cost)):
        for h in CHECK_STEPS:
            _, gf = jax.jit(functools.partial(F._fd_value_and_grad, cost_fn=fn, step=h))(z, pr1)
            gf = np.asarray(gf)
            rows.append({"cost": name, "step": h, "max_error": float(np.max(np.abs(gf - g)) / np.max(np.abs(g))),
                         "median_relative_error": float(np.median(np.abs(gf - g) / np.abs(g))),
                         "wrong_sign": int(np.sum(np.sign(gf) != np.sign(g))), "k": int(g.size)})
    return rows


def check_table(checks: list[dict]) -> list[str]:
    L = ["| case | dataset | seed | at | solves | step | max error / max abs gradient | median relative error | "
         "components of the wrong sign |", "|---|---|---|---|---|---|---|---|---|"]
    for x in checks:
        L.append(f"| {x['case']} | {x['dataset']} | {x['seed']} | {x['point']} | {x['cost']} | {x['step']:g} | "
                 f"{x['max_error']:.3g} | {x['median_relative_error']:.3g} | {x['wrong_sign']} of {x['k']} |")
    return L


def table(runs: list[dict]) -> list[str]:
    """One row per run: steps, stop, costs over the truth's, MAPE, E_lv APEs, time."""
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    L = ["| case | dataset | seed | run | steps | stopped by | cost / truth's | lowest / truth's (step) | MAPE % | "
         "E_lv_s / E_lv_d APE % | wall s | slowest 50 steps s | cost / truth's at step " + ", ".join(map(str, STEPS)) + " |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in runs:
        ct = x["cost_truth"]
        at = ", ".join(f"{x['cost_at'][str(s)] / ct:.2f}" if str(s) in x["cost_at"] else "-" for s in STEPS)
        el = "-" if x["ape"] is None else f"{x['ape']['E_lv_s']:.2f} / {x['ape']['E_lv_d']:.2f}"
        L.append(f"| {x['case']} | {x['dataset']} | {x['seed']} | {RUNS[x['key']][0]} | {x['steps']} | {x['stopped_by']} | "
                 f"{x['cost'] / ct:.2f} | {x['lowest'] / ct:.2f} ({x['lowest_at']}) | {f(x['mape_table4'], '.2f')} | "
                 f"{el} | {x['wall_s']:.0f} | {f(x['slowest_50_steps_s'], '.1f')} | {at} |")
    return L


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="healthy,aortic_stenosis,mitral_regurgitation")
    ap.add_argument("--datasets", default="D2")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--limit-s", type=float, default=1800.0, help="wall-time limit of one run")
    ap.add_argument("--tables-only", action="store_true", help="write the tables from the stored runs, run nothing")
    a = ap.parse_args()

    import cvfit
    from cvfit import estimate as E
    from cvfit import fit as F

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()  # the code that runs, read before the run
    cmd = " ".join(["python", "benchmarks/fd_adam_stop.py"] + sys.argv[1:])
    rules = PT.parser().parse_args([])
    store = [json.loads(x) for x in STORE.read_text().splitlines() if x.strip()]
    want = [] if a.tables_only else [(c, d, int(s)) for c in a.cases.split(",") for d in a.datasets.split(",")
                                     for s in a.seeds.split(",")]
    def stored(path: Path) -> list[dict]:  # read again before each write: another run may have added files
        return json.loads(path.read_text()) if path.exists() else []

    for c, d, s in want:
        rec = next((r for r in store if (r["case"], r["dataset"], r["seed"], r["method"]) == (c, d, s, "adam")
                    and r.get("subset") == "paper" and PT.covered(r, rules)), None)
        if rec is None:
            raise SystemExit(f"no current-rules adam fit of {c} {d} seed {s} in {STORE}")
        new, checks = run_file(rec, a.runs.split(","), a.limit_s)
        for x in new + checks:
            x["commit"], x["command"] = commit, cmd
        for x in new:
            x["cost_at"] = {str(k): v for k, v in x["cost_at"].items()}
        done = {(x["case"], x["dataset"], x["seed"], x["key"]) for x in new}
        runs = [x for x in stored(RUNS_FILE) if (x["case"], x["dataset"], x["seed"], x["key"]) not in done] + new
        runs.sort(key=lambda x: (PT.CASES.index(x["case"]), x["dataset"], x["seed"], list(RUNS).index(x["key"])))
        RUNS_FILE.write_text(json.dumps(runs, indent=1) + "\n")
        if checks:
            old = [x for x in stored(CHECKS_FILE) if (x["case"], x["dataset"], x["seed"]) != (c, d, s)]
            CHECKS_FILE.write_text(json.dumps(old + checks, indent=1) + "\n")
    runs, checks = stored(RUNS_FILE), stored(CHECKS_FILE)
    lines = ["# fd-adam: why its fits end far from the study's FD baseline", "",
             "Commands: " + "; ".join(f"`{c}`" for c in dict.fromkeys(x["command"] for x in runs)) + " · commits "
             f"{', '.join(sorted({x['commit'] for x in runs + checks}))} · {platform.machine()} {os.cpu_count()} cores · "
             f"cvfit {cvfit.__version__} · {time.strftime('%Y-%m-%d')}.", "",
             "The first stage of every fit (range weights, initial volumes held) from the paper tables' start, on the "
             "problem of a stored current-rules fit, by Adam at the study's learning rate: on the sensitivity gradient, "
             "or on central differences `(c(z + h e_i) - c(z - h e_i)) / 2h` of the cost from plain solves at the fit's "
             f"tolerance (`plain`) or at {E.PLAIN_TOL_FACTOR:g} times it (`accurate`, `estimate.accurate_cost`), "
             f"with the early stop of cvfit's Adam (cost down < {F.ADAM_FTOL:g} relative over {F.ADAM_WINDOW} steps, "
             "which also fires where the cost has risen over the window) or for the study's 1000 steps. `cost / "
             "truth's`: the run's last cost over the cost at the truth on the same problem (> 1: the run ended above a "
             "point the data prefer); a run past `--limit-s` is stopped after the step that crosses it (`time limit`, "
             "no estimate; `slowest 50 steps s` shows where the steps slow down). MAPE over table 4's rows of this stage's estimate (the whole fit goes on from it).", ""]
    lines += table(runs)
    if checks:
        lines += ["", "The central-difference gradient against the sensitivity gradient: at the start and where the "
                  "`adam` run ended (the first stage's problem), and at the truth on the whole fit's problem (noise "
                  "weights, every unknown):", ""] + check_table(checks)
    OUT.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
