"""Cohorts on Dask (cvfit/cohort.py): a bad file among good ones, resumption without refits, a
worker killed mid-run, an interrupted run resumed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cvfit import cohort
from cvfit.cli import app
from cvfit.estimator import EstimateConfig, EstimateResult

runner = CliRunner()
BUNDLED = Path(__file__).parents[1] / "cases" / "patients"
#: A cheap fit: range weights (no guards), two iterations a pass, the study's unknowns (the programs
#: test_cli_estimate's fit of the same shapes left in the compilation cache).
QUICK = ["--weights", "range", "--max-iterations", "2", "--valve-check", "report", "--params", "paper"]


def _cohort_dir(tmp_path, n: int = 2, bad: bool = True) -> Path:
    d = tmp_path / "in"
    d.mkdir()
    for i in range(n):  # one shape, so the workers compile once: the healthy file, its pressure moved
        doc = json.loads((BUNDLED / "healthy_D2_seed0.json").read_text())
        doc["id"] = f"p{i}"
        doc["channels"]["P_SAT"]["values"] = [v + 0.2 * i for v in doc["channels"]["P_SAT"]["values"]]
        (d / f"p{i}.json").write_text(json.dumps(doc))
    if bad:
        (d / "zz_bad.json").write_text('{"format": "cvfit.patient/1", "heart_period": "1.0"}')
    return d


def _summary(out: Path) -> list[dict]:
    rows = pq.read_table(out / "summary.parquet").to_pylist()
    assert rows == json.loads((out / "summary.json").read_text())["summary"]
    assert pacsv.read_csv(out / "summary.csv").num_rows == len(rows)
    return rows


def _bad_file_cohort(tmp_path):
    src, out = _cohort_dir(tmp_path), tmp_path / "out"
    out.mkdir()
    args = ["estimate", str(src), "-o", str(out), "-k", "--workers", "2", "-q", *QUICK]
    r = runner.invoke(app, args)
    assert r.exit_code == 1, (r.stderr, r.exception)
    lines = r.stderr.strip().splitlines()
    assert lines[0].startswith(f"error: {src / 'zz_bad.json'}: heart_period: Input should be a valid number")
    assert lines[-1].startswith("error: 1 of 3 patients failed (bad input)")
    rows = _summary(out)
    assert [(x["patient"], x["status"]) for x in rows] == [("p0", "done"), ("p1", "done"), ("zz_bad", "bad input")]
    for x in rows[:2]:
        assert x["E_lv_s_ci_low"] <= x["E_lv_s"] <= x["E_lv_s_ci_high"] and x["error"] is None
        res = EstimateResult.model_validate_json((out / f"{x['patient']}.json").read_text())
        assert res.provenance["input_sha256"] == cohort.entries([x["file"]], EstimateConfig())[0].input_sha256
    assert json.loads((out / "zz_bad.error.json").read_text())["status"] == "bad input"
    return src, out, args


def test_a_cohort_with_a_bad_file(tmp_path):
    _bad_file_cohort(tmp_path)


@pytest.mark.slow
def test_a_rerun_fits_only_what_changed(tmp_path):
    src, out, args = _bad_file_cohort(tmp_path)
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("p*.json")}
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and {p.name: p.stat().st_mtime_ns for p in out.glob("p*.json")} == mtimes
    p1 = json.loads((src / "p1.json").read_text())
    p1["channels"]["P_SAT"]["values"][5] += 0.5
    (src / "p1.json").write_text(json.dumps(p1))
    r = runner.invoke(app, args)
    assert r.exit_code == 1
    after = {p.name: p.stat().st_mtime_ns for p in out.glob("p*.json")}
    assert after["p0.json"] == mtimes["p0.json"] and after["p1.json"] != mtimes["p1.json"]
    assert [x["status"] for x in _summary(out)] == ["done", "done", "bad input"]


def test_a_bad_file_stops_a_batch_before_any_fit_without_keep_going(tmp_path):
    src, out = _cohort_dir(tmp_path), tmp_path / "out"
    out.mkdir()
    r = runner.invoke(app, ["estimate", str(src), "-o", str(out), "-q", *QUICK])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "zz_bad.json" in r.stderr
    assert list(out.iterdir()) == []


def test_a_directory_is_its_patient_files():
    files = cohort.patient_files([str(BUNDLED)])
    assert [Path(f).name for f in files] == ["aortic_stenosis_D2_seed0.json", "healthy_D2_seed0.json"]


def test_manifest_lists_relative_paths(tmp_path):
    (tmp_path / "m.txt").write_text("# two patients\na.json\n\n/abs/b.json\n")
    assert cohort.patient_files([str(tmp_path / "m.txt")]) == [str(tmp_path / "a.json"), "/abs/b.json"]


@pytest.mark.slow
def test_a_killed_worker_does_not_lose_a_patient(tmp_path):
    """A worker process killed mid-fit: its task is retried elsewhere, every patient done once."""
    import logging

    from distributed import Client, LocalCluster

    src, out = _cohort_dir(tmp_path, n=4, bad=False), tmp_path / "out"
    out.mkdir()
    cfg = EstimateConfig(weights="range", max_iterations=2, valve_check="report")
    todo = cohort.entries(cohort.patient_files([str(src)]), cfg)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.CRITICAL) as cluster, Client(cluster) as client:
        client.wait_for_workers(2)
        pids = client.run(os.getpid)  # worker address -> its process
        killed = []

        def kill():  # a worker with a fit under way, half a second into it
            while not killed:
                busy = [a for a, w in cluster.scheduler.workers.items() if w.processing]
                if busy:
                    time.sleep(0.5)
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    killed.append(busy[0])
                time.sleep(0.02)

        t = threading.Thread(target=kill)
        t.start()
        rows = cohort.run_cohort(todo, cfg, str(out), scheduler=cluster.scheduler_address)
        t.join()
    assert killed and [r["status"] for r in rows] == ["done"] * 4, rows
    assert sorted(p.name for p in out.iterdir()) == [f"p{i}.json" for i in range(4)]
    for i in range(4):
        EstimateResult.model_validate_json((out / f"p{i}.json").read_text())


@pytest.mark.slow
def test_an_interrupted_cohort_resumes_where_it_stopped(tmp_path):
    src, out = _cohort_dir(tmp_path, n=6, bad=False), tmp_path / "out"
    out.mkdir()
    cmd = [sys.executable, "-m", "cvfit", "estimate", str(src), "-o", str(out), "--workers", "2", "-q", *QUICK]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not list(out.glob("p*.json")) and time.time() < deadline:
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    first = {x.name: x.stat().st_mtime_ns for x in out.glob("p*.json")}
    assert 1 <= len(first) < 6 and not list(out.glob(".*"))
    for x in out.glob("p*.json"):
        EstimateResult.model_validate_json(x.read_text())  # complete, not cut off
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    after = {x.name: x.stat().st_mtime_ns for x in out.glob("p*.json")}
    assert len(after) == 6 and all(after[n] == m for n, m in first.items())  # none fitted twice
    assert [x["status"] for x in _summary(out)] == ["done"] * 6
    shutil.rmtree(src)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and 2 CPUs")
def test_no_thread_is_left_pinned_to_one_core():
    """XLA's pool starts with one thread, but every thread may run on any allowed core: two worker
    processes whose pools were pinned to the same core each fitted at half speed."""
    code = """if True:
        import os, jax.numpy as jnp, cvfit.model
        x = jnp.ones((200, 200)); (x @ x).block_until_ready()
        for t in os.listdir("/proc/self/task"):
            status = open(f"/proc/self/task/{t}/status").read()
            mask = [line.split()[1] for line in status.splitlines() if line.startswith("Cpus_allowed_list")][0]
            print(open(f"/proc/self/task/{t}/comm").read().strip(), mask)"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    masks = {line.rsplit(" ", 1)[1] for line in p.stdout.splitlines()}
    full = open("/proc/self/status").read().split("Cpus_allowed_list:")[1].split()[0]
    assert masks == {full}, p.stdout
    assert sum(line.startswith("tf_XLAEigen") for line in p.stdout.splitlines()) <= 1, p.stdout


@pytest.mark.parametrize("quiet", [True, False])
def test_the_resource_tracker_does_not_warn_of_what_it_cleans_up(quiet):
    """An interrupted cohort leaves semaphores to multiprocessing's resource tracker, which warned
    of them on stderr after the one line; a tracker started by the cohort does not."""
    code = ("import os\n"
            + ("from cvfit.cohort import quiet_resource_tracker; quiet_resource_tracker()\n" if quiet else "")
            + "from multiprocessing import resource_tracker\n"
            "resource_tracker.register('/cvfit-test-not-a-semaphore', 'semaphore')\n"
            "os._exit(0)\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 0, p.stderr
    assert ("leaked semaphore" in p.stderr) is not quiet, p.stderr
