"""Does asking XLA for more host devices slow what runs on one? pytest under 1 and 2 devices.

    python benchmarks/device_count_ab.py [--devices 1,2] [--reps 1] [--name NAME] [TARGET ...]

Everything cvfit runs, except fd-adam's difference batch (``cvfit.fit.over_devices``), runs on
the first host device, yet ``.ci/run`` with two host devices by default (09c83ae) took
1,211 s of tests against 933 s with one (25315c4), on the same machine. This runs the given
pytest targets (default: the whole suite) once per device count per repetition, each in a
fresh process with ``CVFIT_CPU_DEVICES`` set and an empty compilation cache, as CI runs them,
alternating the order from one repetition to the next (1, 2 then 2, 1 ...) so a drift of the
machine's speed falls on both. It keeps pytest's wall time and its per-test durations
(``--durations=0``: setup + call + teardown), and writes, per test, the median under each
count and their ratio, largest difference first, to ``benchmarks/results/device_count_ab[_NAME].md``
and ``.json``. Run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_DUR = re.compile(r"^\s*([\d.]+)s\s+(setup|call|teardown)\s+(\S+)")


def run_once(targets: list[str], devices: int) -> dict:
    """One pytest run in a fresh process: its wall time and each test's summed durations."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"CVFIT_CPU_DEVICES": str(devices)}
    with tempfile.TemporaryDirectory() as cache:
        env["CVFIT_CACHE_DIR"] = cache
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=0",
                            "--durations-min=0", *targets], cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
    tests: dict[str, float] = defaultdict(float)
    for line in p.stdout.splitlines():
        m = _DUR.match(line)
        if m:
            tests[m.group(3)] += float(m.group(1))
    summary = next((ln for ln in reversed(p.stdout.splitlines()) if " passed" in ln or " failed" in ln), "")
    return {"devices": devices, "wall_s": wall, "rc": p.returncode, "summary": summary.strip("= "),
            "tests": dict(tests)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("targets", nargs="*", default=[], help="pytest targets (default: the whole suite)")
    ap.add_argument("--devices", default="1,2", help="two host device counts to compare")
    ap.add_argument("--reps", type=int, default=1, help="repetitions of each count")
    ap.add_argument("--name", default="", help="suffix of the results files")
    a = ap.parse_args()
    devs = [int(d) for d in a.devices.split(",")]
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    runs = []
    for r in range(a.reps):
        for d in (devs if r % 2 == 0 else devs[::-1]):
            x = run_once(a.targets, d)
            x["rep"] = r
            runs.append(x)
            print(f"rep {r} devices {d}: {x['wall_s']:.1f} s, rc {x['rc']}, {x['summary']}", flush=True)
    names = sorted({t for x in runs for t in x["tests"]})
    def median(d, t):
        # over the runs in which the test ran; a test that ran in none of a setting's runs is NaN
        v = [x["tests"][t] for x in runs if x["devices"] == d and t in x["tests"]]
        return float(np.median(v)) if v else float("nan")

    med = {d: {t: median(d, t) for t in names} for d in devs}
    partial = [t for t in names if any(t not in x["tests"] for x in runs)]
    wall = {d: [x["wall_s"] for x in runs if x["devices"] == d] for d in devs}
    a0, a1 = devs
    # NaN differences (a test missing from every run of one setting) sort last, not arbitrarily
    rows = sorted(names, key=lambda t: (not np.isfinite(med[a1][t] - med[a0][t]), -(med[a1][t] - med[a0][t])))
    tot = {d: sum(v for v in med[d].values() if np.isfinite(v)) for d in devs}
    stem = "device_count_ab" + (f"_{a.name}" if a.name else "")
    out = ROOT / "benchmarks" / "results" / stem
    L = [f"# pytest on {a0} host device(s) against {a1} (`benchmarks/device_count_ab.py`)", "",
         f"Command: `python benchmarks/device_count_ab.py {' '.join(a.targets)} --devices {a.devices} --reps {a.reps}"
         + (f" --name {a.name}" if a.name else "") + f"`; commit {commit}; {platform.machine()}, "
         f"{os.cpu_count()} cores, {platform.python_version()}. Each run a fresh process with an empty "
         "compilation cache; order alternated per repetition.", "",
         "| run | devices | wall s | pytest |", "|---|---|---|---|"]
    L += [f"| {x['rep']} | {x['devices']} | {x['wall_s']:.1f} | {x['summary']} |" for x in runs]
    L += ["", f"Median wall: {a0} device(s) {np.median(wall[a0]):.1f} s, {a1} devices {np.median(wall[a1]):.1f} s "
          f"({np.median(wall[a1]) / np.median(wall[a0]):.3f}×). Sum of the tests' median durations: "
          f"{tot[a0]:.1f} s against {tot[a1]:.1f} s.", "",
          (f"Tests missing from at least one run (their medians are over the runs they ran in; "
           f"a setting with none reads nan): {', '.join(f'`{t}`' for t in partial)}." if partial
           else "Every test ran in every run."), "",
          f"Per test (setup + call + teardown, median over repetitions), largest increase with {a1} first:", "",
          f"| test | {a0} dev s | {a1} dev s | ratio | difference s |", "|---|---|---|---|---|"]
    for t in rows:
        x0, x1 = med[a0][t], med[a1][t]
        L.append(f"| `{t}` | {x0:.2f} | {x1:.2f} | {x1 / x0 if x0 > 0 else float('nan'):.2f} | {x1 - x0:+.2f} |")
    out.with_suffix(".md").write_text("\n".join(L) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"commit": commit, "targets": a.targets, "devices": devs,
                                                    "runs": runs}, indent=1) + "\n")
    print("\n".join(L[:12 + len(runs)]))
    print(f"wrote {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
