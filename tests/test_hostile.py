"""Hostile and careless inputs: one line on stderr, the right exit code, no output file, never a
traceback (issue 55's 26 inputs and their kind)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from cvfit.cli import app
from cvfit.schema import bundled_cases, load_case
from cvfit.synth import synthesize

runner = CliRunner()


@pytest.fixture(scope="module")
def d2():
    return synthesize(load_case("healthy"), "D2", 0).model_dump(mode="json", exclude_none=True)


def _text(d, f=None) -> str:
    d = json.loads(json.dumps(d))
    if f is not None:
        f(d)
    return json.dumps(d)


def _one_line(r, code: int, needle: str):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == code, (r.exit_code, r.stderr, r.exception)
    assert len(lines) == 1, r.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in r.output


def _set(path, value):
    def f(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return f


def _replace_raw(old: str, new: str):
    """A mutation of the JSON text itself (what json.dumps cannot write)."""
    return ("raw", old, new)


PATIENTS = [
    # 2: values or noise SDs that no fit can turn into a finite cost
    (_set(("channels", "Q_ao", "values", 10), 1e308), "channels.Q_ao.values[10]: 1e+308 mL/s is outside"),
    (_replace_raw(r'"noise_sd": [0-9.e+-]+', '"noise_sd": Infinity'), "Infinity is not a number"),
    (_set(("channels", "Q_ao", "noise_sd"), 1e-300), "channels.Q_ao.noise_sd: 1e-300 mL/s is below"),
    (lambda d: [c.update(t=c["t"][:2], values=c["values"][:2]) for c in d["channels"].values()],
     "channels.P_SAT.t: the samples leave"),
    (_set(("scalar_noise_sd", "EDV_lv"), 1e-300), "scalar_noise_sd.EDV_lv: 1e-300 mL is outside [0.1, 1000] mL"),
    (_set(("scalar_noise_sd", "EDV_lv"), 1e4), "scalar_noise_sd.EDV_lv: 10000 mL is outside [0.1, 1000] mL"),
    (_set(("scalars", "EDV_lv"), 1e300), "scalars.EDV_lv: 1e+300 mL is outside [0, 1000] mL"),
    (_set(("known_parameters", "AR_ao_max"), 5.0), "known_parameters.AR_ao_max: 5 is outside its range [0, 1]"),
    # 3: the truth block against the registry
    (_set(("truth", "parameters"), {}), "truth.parameters: missing parameter(s) E_la_max"),
    (_set(("truth", "initial_state"), {}), "truth.initial_state: missing state(s) V_lv, V_la, P_AS ..."),
    (_set(("truth", "parameters", "E_lv_s"), -100.0), "truth.parameters.E_lv_s: -100 is outside its range"),
    (_replace_raw(r'"E_lv_s": 2.5', '"E_lv_s": NaN'), "NaN is not a number"),
    # 4: syntax that is valid JSON in spirit only
    (lambda d: None, None),  # placeholder replaced below: deep nesting, huge integers
    # 6: known parameters against their bounds and each other; coverage of the beat
    (_set(("known_parameters", "T1_frac"), 50.0), "known_parameters.T1_frac: 50 is outside its range"),
    (lambda d: d["known_parameters"].update(T1_frac=0.5, T2_frac=0.2),
     "known_parameters: T1_frac (0.5) must be below T2_frac (0.2)"),
    (_set(("heart_period",), 3.0), "channels.P_SAT.t: the samples leave"),
    # 9: loose types
    (_set(("heart_period",), "1.0"), "heart_period: Input should be a valid number"),
    (_set(("heart_period",), True), "heart_period: Input should be a valid number"),
    (_set(("channels", "P_SAT", "values", 3), "80"), "channels.P_SAT.values.3: Input should be a valid number"),
    (_set(("channels", "P_SAT", "values", 3), False), "channels.P_SAT.values.3: Input should be a valid number"),
    (_replace_raw(r'"heart_period": 1.0', '"heart_period": 1.0, "heart_period": 0.8'),
     "duplicate key 'heart_period'"),
    (lambda d: d.pop("format"), "format: Field required"),
    # a key holding a line break (found by the fuzz): the field is named on the one line
    (_set(("\n\x1b[31m",), "x"), "\\n\\x1b[31m: Extra inputs are not permitted"),
    # 10: a NaN heart period is "not finite", not "<= 3"
    (_replace_raw(r'"heart_period": 1.0', '"heart_period": NaN'), "NaN is not a number"),
]
PATIENTS = [p for p in PATIENTS if p[1] is not None]


def _write(tmp_path, d2, mutate) -> str:
    if isinstance(mutate, tuple):
        _, old, new = mutate
        text, n = re.subn(old, new, _text(d2), count=1)
        assert n == 1, old
    else:
        text = _text(d2, mutate)
    f = tmp_path / "bad.json"
    f.write_text(text)
    return str(f)


@pytest.mark.parametrize("mutate,needle", PATIENTS)
def test_bad_patient_one_line_exit_2_no_file(tmp_path, d2, mutate, needle):
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["estimate", _write(tmp_path, d2, mutate), "-o", str(out)])
    _one_line(r, 2, needle)
    assert not out.exists()


@pytest.mark.parametrize("text,needle", [
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"heart_period": 1' + "0" * 5000 + "}", "<stdin>: an integer of 5001 digits"),
    ('{"format": "cvfit.patient/1"}' + " " * (33 << 20), "larger than 32 MiB"),
    ("", "not valid JSON"),
    ("[]", "<stdin>: Input should be a valid dictionary"),
])
def test_bad_syntax_one_line(text, needle):
    r = runner.invoke(app, ["estimate", "-", "-q"], input=text)
    _one_line(r, 2, needle)


def test_dev_zero_is_refused_not_read_to_the_end():
    r = runner.invoke(app, ["estimate", "/dev/zero", "-q"])
    _one_line(r, 2, "/dev/zero: larger than 32 MiB")


def test_the_file_is_named_once(tmp_path):
    f = tmp_path / "p.json"
    f.write_text("[1, 2]")
    r = runner.invoke(app, ["estimate", str(f)])
    _one_line(r, 2, f"{f}: Input should be a valid dictionary")
    assert r.stderr.count(str(f)) == 1


def test_truth_nan_through_the_python_api(d2):
    from cvfit.schema import Patient

    d = json.loads(_text(d2))
    d["truth"]["parameters"]["E_lv_s"] = float("nan")
    with pytest.raises(Exception, match="finite"):
        Patient.model_validate(d)


# 5: output paths proved writable before any work


@pytest.mark.parametrize("args,needle", [
    (["estimate", "{patient}", "--out", "/proc/x.json"], "--out: /proc/x.json cannot be written"),
    (["estimate", "{patient}", "--plot", "/proc/x.png"], "--plot: /proc/x.png cannot be written"),
    (["sensitivity", "healthy", "--plot", "/proc/p.png", "--out", "{dir}/s.json"], "--plot: /proc/p.png cannot be"),
    (["synth", "healthy", "--out", "/proc/p.json"], "--out: /proc/p.json cannot be written"),
])
def test_unwritable_outputs_refused_before_any_work(tmp_path, d2, args, needle):
    p = tmp_path / "p.json"
    p.write_text(_text(d2))
    args = [a.format(patient=p, dir=tmp_path) for a in args]
    r = runner.invoke(app, args)
    _one_line(r, 2, needle)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["p.json"]


# 6: case files against the registry


@pytest.mark.parametrize("mutate,needle", [
    (_set(("parameters", "E_lv_s"), 1e6), "parameters.E_lv_s: 1e+06 is outside its range [0.5, 5]"),
    (lambda d: d["parameters"].update(T1_frac=0.45, T2_frac=0.3), "parameters: T1_frac (0.45) must be below"),
    (_set(("name",), "[/x]"), None),
])
def test_case_files(tmp_path, mutate, needle):
    d = json.loads(bundled_cases()["healthy"])
    mutate(d)
    f = tmp_path / "case.json"
    f.write_text(json.dumps(d))
    out = tmp_path / "p.json"
    r = runner.invoke(app, ["synth", str(f), "-d", "D2", "-o", str(out)])
    if needle is None:  # 1: markup in a name is printed as text
        assert r.exit_code == 0, (r.stderr, r.exception)
        assert "[/x]" in r.stderr
        return
    _one_line(r, 2, needle)
    assert not out.exists()


@pytest.mark.slow  # the sensitivity command compiles its own solves
def test_markup_in_a_case_name_sensitivity(tmp_path):
    d = json.loads(bundled_cases()["healthy"])
    d["name"] = "[bold red]x[/]"
    f = tmp_path / "case.json"
    f.write_text(json.dumps(d))
    r = runner.invoke(app, ["sensitivity", str(f), "-o", str(tmp_path / "s.json")])
    assert r.exit_code == 0, (r.stderr, r.exception)
    assert "[bold red]x[/]" in r.stderr


def test_sensitivity_of_an_unknown_case_lists_the_bundled_ones():
    r = runner.invoke(app, ["sensitivity", "nosuchcase"])
    _one_line(r, 2, "unknown case 'nosuchcase'; bundled cases: aortic_stenosis, healthy, mitral_regurgitation")


# 7: every file of a batch checked before the first fit


def test_batch_checks_every_file_before_the_first_fit(tmp_path, d2):
    good = tmp_path / "a.json"
    good.write_text(_text(d2))
    bad = tmp_path / "b.json"
    bad.write_text(_text(d2, lambda d: d["channels"]["Q_ao"].update(t=[x + 0.02 for x in d["channels"]["Q_ao"]["t"]])))
    out = tmp_path / "out"
    out.mkdir()
    r = runner.invoke(app, ["estimate", str(good), str(bad), "-o", str(out)])
    _one_line(r, 2, f"{bad}: channels.Q_ao.t: last sample 1.01 s is not inside one heart period")
    assert list(out.iterdir()) == []


# 10: usage errors are one line too (the installed entry point, as a user runs it)


@pytest.mark.parametrize("args,needle", [
    (["estimate"], "Missing argument 'patients'"),
    (["estimate", "x.json", "--starts", "many"], "Invalid value for '--starts'"),
    (["nosuchcommand"], "No such command 'nosuchcommand'"),
    (["synth", "healthy", "--bogus"], "No such option: --bogus"),
])
def test_usage_errors_are_one_line(args, needle):
    r = subprocess.run([sys.executable, "-m", "cvfit", *args], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr


# 8: a run killed at any moment leaves only complete files, and stops promptly


def test_ctrl_c_in_process_is_exit_130_not_the_end_of_the_caller(tmp_path, d2, monkeypatch):
    """The CLI called in-process (no signal handlers of its own) turns a KeyboardInterrupt into
    exit 130 and one line, and leaves the calling process running."""
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("cvfit.estimator.estimate", interrupted)
    f = tmp_path / "p.json"
    f.write_text(_text(d2))
    out = tmp_path / "r.json"
    r = runner.invoke(app, ["estimate", str(f), "-o", str(out), "-q"])
    _one_line(r, 130, "interrupted (SIGINT)")
    assert not out.exists()


def _kill_run(tmp_path, d2, sig, several: bool, delay: float, extra: tuple = ()):
    import os
    import signal
    import time

    from cvfit.estimator import EstimateResult

    files = []
    for i in range(2 if several else 1):
        f = tmp_path / f"p{i}.json"
        f.write_text(_text(d2, _set(("id",), f"p{i}")))
        files.append(str(f))
    out = tmp_path / "out"
    out.mkdir()
    target = str(out) if several else str(out / "r.json")
    p = subprocess.Popen([sys.executable, "-m", "cvfit", "estimate", *files, "-o", target, "-q", *extra],
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    time.sleep(delay)
    t = time.perf_counter()
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    waited = time.perf_counter() - t
    code = {signal.SIGINT: 130, signal.SIGTERM: 143}[sig]
    assert p.returncode in (code, 0), err
    if p.returncode == code:
        assert err.strip().splitlines() == [f"error: interrupted ({signal.Signals(sig).name})"], err
        assert waited < 20, waited
    else:  # it had finished: an interrupt swallowed on the way is a failure too
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    left = sorted(out.iterdir())
    assert not [x for x in left if x.name.startswith(".")], left  # no temporary file survives
    for x in left:  # every file present is complete
        if x.suffix == ".parquet":
            import pyarrow.parquet as pq

            pq.read_table(x)
            continue
        if x.suffix == ".csv":
            assert x.read_text().endswith("\n"), x
            continue
        d = json.loads(x.read_text())
        if x.name != "summary.json" and not x.name.endswith(".error.json"):
            EstimateResult.model_validate(d)
    return p.returncode, waited


@pytest.mark.parametrize("sig_name,several,delay", [
    ("SIGTERM", False, 6.0),
    ("SIGINT", False, 0.3),  # while the modules load
    ("SIGTERM", False, 1.0),  # while JAX loads
    pytest.param("SIGINT", True, 5.0, marks=pytest.mark.slow),  # while the cluster starts
    pytest.param("SIGINT", True, 11.0, marks=pytest.mark.slow),  # while it fits
])
def test_a_killed_run_leaves_only_complete_files(tmp_path, d2, sig_name, several, delay):
    import signal

    # profiles of every unknown keep the work going well past the moment (a plain warm fit can end
    # before 6 s), so the signal lands inside it
    rc, waited = _kill_run(tmp_path, d2, getattr(signal, sig_name), several, delay, ("--profile", "all"))
    print(f"{sig_name} after {delay} s: exit {rc} {waited:.2f} s later")
    assert rc != 0  # the moments are inside the work: the run was cut short


@pytest.mark.slow
def test_runs_killed_at_random_moments(tmp_path, d2):
    import random
    import signal

    rng = random.Random(55)
    for i in range(12):
        sig = rng.choice([signal.SIGINT, signal.SIGTERM])
        d = tmp_path / str(i)
        d.mkdir()
        _kill_run(d, d2, sig, several=rng.random() < 0.5, delay=rng.uniform(0.5, 25.0))


def test_a_truth_of_zero_has_no_ape(tmp_path, d2):
    """The fuzz's find: a truth of 0 (inside E_lv_d's bounds) has no relative error; the report
    prints "-" for it instead of failing."""
    p = tmp_path / "p.json"
    p.write_text(_text(d2, _set(("truth", "parameters", "E_lv_d"), 0.0)))
    out = tmp_path / "r.json"
    r = runner.invoke(app, ["estimate", str(p), "--weights", "range", "--max-iterations", "1", "-o", str(out)])
    assert r.exit_code == 0, (r.stderr, r.exception)
    assert re.search(r"\(APE [0-9.]+ %, - %; MAPE [0-9.]+ %\)", r.stderr), r.stderr
    row = next(x for x in json.loads(out.read_text())["parameters"] if x["name"] == "E_lv_d")
    assert row["truth"] == 0.0 and row["ape_percent"] is None


def test_a_signal_during_the_teardown_is_ignored():
    """After the work is written the interpreter's teardown resets a handled signal to its default
    action, which killed a finished cohort with exit -2 and no line (5 of 10 runs signalled at
    11 s); the command now ignores SIGINT and SIGTERM from then on."""
    code = ("import atexit, signal, sys\n"
            "atexit.register(lambda: print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN,"
            " signal.getsignal(signal.SIGTERM) is signal.SIG_IGN))\n"
            "sys.argv = ['cvfit', '--version']\n"
            "from cvfit.__main__ import main\n"
            "main()\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[-2:] == ["True", "True"], p.stdout
