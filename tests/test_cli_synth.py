"""cvfit synth / schema end to end: output format, reproducibility, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from cvfit import registry as reg
from cvfit.cli import app
from cvfit.schema import DATASETS, Patient

runner = CliRunner()


def _synth(*args):
    return runner.invoke(app, ["synth", *args, "--quiet"])


@pytest.fixture(scope="module")
def d3():
    r = _synth("healthy", "--dataset", "D3", "--seed", "7")
    assert r.exit_code == 0, r.output
    return r.stdout


def test_synth_writes_a_valid_patient_file(d3):
    pat = Patient.model_validate_json(d3)
    assert set(pat.channels) == set(DATASETS["D3"])
    for ch in pat.channels.values():
        assert len(ch.t) == 100 and ch.t[0] == 0.0 and ch.t[-1] == pytest.approx(0.99)
    assert pat.truth is not None and pat.truth.parameters["E_lv_s"] == 2.5
    assert set(pat.truth.initial_state) == set(reg.STATES)
    assert {"EDV_lv", "SV_lv", "SV_rv", "EDV_rv", "V_la_ed", "V_ra_ed"} <= set(pat.scalars)


def test_noise_has_the_studys_size(d3):
    noisy = Patient.model_validate_json(d3)
    r = _synth("healthy", "--dataset", "D3", "--noise-free")
    clean = Patient.model_validate_json(r.stdout)
    for name, ch in noisy.channels.items():
        c = np.array(clean.channels[name].values)
        resid = np.array(ch.values) - c
        frac = 0.01 if name == "P_SAT" else 0.03
        sd = frac * abs(c.mean())
        assert ch.noise_sd == pytest.approx(sd)
        # 100 samples: the sample SD is within 30 % of the true SD with overwhelming probability
        assert 0.7 * sd < resid.std() < 1.3 * sd, name


def test_same_seed_same_bytes_and_datasets_share_noise(d3):
    again = _synth("healthy", "--dataset", "D3", "--seed", "7").stdout
    assert again == d3
    other = _synth("healthy", "--dataset", "D3", "--seed", "8").stdout
    assert other != d3
    d2 = Patient.model_validate_json(_synth("healthy", "--dataset", "D2", "--seed", "7").stdout)
    full = Patient.model_validate_json(d3)
    assert set(d2.channels) == set(DATASETS["D2"])
    assert d2.channels["Q_ao"].values == full.channels["Q_ao"].values


def test_disease_case_records_its_known_valve(tmp_path):
    out = tmp_path / "as.json"
    r = _synth("aortic_stenosis", "--dataset", "D2", "--seed", "0", "--out", str(out))
    assert r.exit_code == 0 and r.stdout == ""
    assert out.stat().st_mode & 0o044  # readable by others as umask allows, not mkstemp's 0600
    pat = Patient.model_validate_json(out.read_text())
    assert pat.known_parameters == {"AR_ao_max": 0.222}
    assert pat.truth.physiology["LV_peak_pressure_mmHg"] > pat.truth.physiology["systolic_pressure_mmHg"] + 20


def test_case_file_path_is_accepted(tmp_path):
    from cvfit.schema import bundled_cases

    d = json.loads(bundled_cases()["healthy"])
    d["name"] = "faster"
    d["heart_period"] = 0.8
    f = tmp_path / "faster.json"
    f.write_text(json.dumps(d))
    r = _synth(str(f), "--dataset", "D1", "--seed", "1")
    assert r.exit_code == 0, r.output
    pat = Patient.model_validate_json(r.stdout)
    assert pat.heart_period == 0.8 and len(pat.channels["V_lv"].t) == 80
    assert pat.truth.physiology["heart_rate_bpm"] == pytest.approx(75.0)


def _bad_case(tmp_path, mutate):
    from cvfit.schema import bundled_cases

    d = json.loads(bundled_cases()["healthy"])
    mutate(d)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(d))
    return str(f)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["nosuchcase"], "unknown case 'nosuchcase'"),
        (["healthy", "--dataset", "D4"], "--dataset: unknown dataset 'D4'"),
        (["healthy", "--seed", "-1"], "--seed: must be >= 0"),
        (["/nonexistent/case.json"], "no such file"),
        (["/tmp"], "is a directory"),
    ],
)
def test_bad_input_one_line_exit_2_no_output(tmp_path, args, needle):
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["synth", *args, "--out", str(out), "--quiet"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind either


@pytest.mark.parametrize(
    "mutate,needle",
    [
        (lambda d: d["initial_state"].pop("P_SVN"), "initial_state: missing state(s) P_SVN"),
        (lambda d: d["parameters"].update(E_lv_z=1.0), "parameters: unknown parameter 'E_lv_z'"),
        (lambda d: d["parameters"].update(C_AS=-0.1), "parameters.C_AS: -0.1 is outside its range [0.008, 0.8]"),
        (lambda d: d.update(colour="red"), "colour: Extra inputs are not permitted"),
        (lambda d: d["initial_state"].update(V_lv=-5), "initial_state.V_lv: -5 must be > 0"),
        (lambda d: d.update(heart_period=0.0), "heart_period: Input should be greater than 0.2"),
    ],
)
def test_bad_case_file_names_the_field(tmp_path, mutate, needle):
    f = _bad_case(tmp_path, mutate)
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["synth", f, "--out", str(out), "--quiet"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()


def test_invalid_json_case(tmp_path):
    f = tmp_path / "broken.json"
    f.write_text("{not json")
    r = runner.invoke(app, ["synth", str(f), "--quiet"])
    assert r.exit_code == 2 and "not valid JSON" in r.stderr


def test_solver_failure_is_exit_1(tmp_path, monkeypatch):
    """A beat the integrator cannot finish (a step limit of 20) gives a clear message, code 1.
    (Every admissible case integrates: the step limit stands in for a stiff circulation.)"""
    from cvfit import solve

    monkeypatch.setattr(solve.steady_state, "__defaults__", (solve.SolverOptions(rtol=1e-9, atol=1e-9, max_steps=20),
                                                             1e-5, 500))
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["synth", "healthy", "--out", str(out), "--quiet"])
    assert r.exit_code == 1, r.output
    assert "solver:" in r.stderr and not out.exists()


def test_schema_and_version():
    r = runner.invoke(app, ["schema"])
    assert r.exit_code == 0
    s = json.loads(r.stdout)
    assert s["title"] == "Patient" and "channels" in s["properties"]
    assert runner.invoke(app, ["schema", "case"]).exit_code == 0
    assert runner.invoke(app, ["schema", "nope"]).exit_code == 2
    assert runner.invoke(app, ["--version"]).stdout.startswith("cvfit ")


def test_console_script_pipes_to_stdout():
    r = subprocess.run([sys.executable, "-m", "cvfit", "synth", "healthy", "--dataset", "D2", "--seed", "0", "-q"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert Patient.model_validate_json(r.stdout).id == "healthy-D2-seed0"


@pytest.mark.parametrize("name,case", [("healthy_D2_seed0", "healthy"), ("aortic_stenosis_D2_seed0", "aortic_stenosis")])
def test_bundled_patient_files_are_what_synth_writes(name, case):
    """cases/patients/*.json (the README's first command reads one) stay reproducible."""
    from pathlib import Path

    bundled = json.loads((Path(__file__).resolve().parents[1] / "cases" / "patients" / f"{name}.json").read_text())
    _assert_same_json(json.loads(_synth(case, "--dataset", "D2", "--seed", "0").stdout), bundled)


def _assert_same_json(a, b, path="$"):
    """``a`` and ``b`` the same JSON tree: the same keys, strings, integers and list lengths,
    floats within 1e-9 relative. Not byte for byte: XLA's CPU code depends on the CPU (the
    2026-12-18 machine, an AMD EPYC with AVX2, moves the last digit of a few samples of the
    files an earlier machine wrote), while a changed model, noise draw or schema moves them by
    far more."""
    assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, f"{path}: {a!r} against {b!r}"
    if isinstance(a, dict):
        assert list(a) == list(b), f"{path}: keys {list(a)} against {list(b)}"
        for k in a:
            _assert_same_json(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), f"{path}: {len(a)} items against {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_json(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert np.isclose(a, b, rtol=1e-9, atol=0.0), f"{path}: {a!r} against {b!r}"
    else:
        assert a == b, f"{path}: {a!r} against {b!r}"
