"""``cvfit estimate``'s contracts: one-line errors with exit 2 and no output, the JSON as the
result object's dump, pipes, several patients."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import cvfit
from cvfit.cli import app
from cvfit.estimator import EstimateResult
from cvfit.schema import load_case
from cvfit.synth import synthesize

runner = CliRunner()


@pytest.fixture(scope="module")
def noisy_d2():
    return synthesize(load_case("healthy"), "D2", 0)


def _mutate(pat, f):
    d = pat.model_dump(mode="json", exclude_none=True)
    f(d)
    return json.dumps(d)


def _set_val(d, ch, i, v):
    d["channels"][ch]["values"][i] = v


BAD_PATIENTS = [
    (lambda d: d["channels"].update(P_XYZ=d["channels"]["P_SAT"]), "channels: unknown channel 'P_XYZ'"),
    (lambda d: d["channels"]["P_SAT"].update(unit="kPa"), "P_SAT.unit is 'kPa', expected 'mmHg'"),
    (lambda d: d["channels"]["Q_ao"]["values"].pop(), "t has 100 samples but values has 99"),
    (lambda d: d["channels"]["Q_ao"]["t"].reverse(), "t must be strictly increasing"),
    (lambda d: d["channels"].pop("P_SAT"), "channels: P_SAT (arterial pressure) is required"),
    (lambda d: d["scalars"].pop("EDV_lv"), "scalars: EDV_lv is required"),
    (lambda d: _set_val(d, "P_SAT", 0, -5.0), "channels.P_SAT.values: the value at t = 0 (-5 mmHg) must be > 0"),
    (lambda d: d["scalars"].update(EF=0.6), "scalars: unknown scalar 'EF'"),
    (lambda d: d["known_parameters"].update(C_XX=1.0), "known_parameters: unknown parameter 'C_XX'"),
    (lambda d: d["known_parameters"].update(E_lv_s=2.0), "known_parameters.E_lv_s: a known parameter cannot also"),
    (lambda d: d.update(heart_period=5.0), "heart_period: Input should be less than or equal to 3"),
    (lambda d: d.update(extra=1), "extra: Extra inputs are not permitted"),
    (lambda d: d["channels"]["Q_ao"].update(t=[x + 0.02 for x in d["channels"]["Q_ao"]["t"]]),
     "channels.Q_ao.t: last sample 1.01 s is not inside one heart period"),
    (lambda d: d["channels"]["Q_ao"].update(resampled_s=0.5),
     "channels.Q_ao.resampled_s: 0.5 s is more than an eighth of the 1 s beat"),
    (lambda d: d["channels"]["Q_ao"].update(resampled_s=-0.005), "resampled_s: Input should be greater than 0"),
    (lambda d: d["channels"]["Q_mi"].update(values=[40.0] * len(d["channels"]["Q_mi"]["values"])),
     "channels.Q_mi.values: constant channel (max = min) cannot be min-max scaled"),
]


@pytest.mark.parametrize("mutate,needle", BAD_PATIENTS)
def test_bad_patient_file_exit_2_one_line_no_output(tmp_path, noisy_d2, mutate, needle):
    f = tmp_path / "bad.json"
    f.write_text(_mutate(noisy_d2, mutate))
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["estimate", str(f), "--out", str(out), "-q"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--method", "sgd"], "--method: Input should be 'lm', 'adam-lbfgs', 'adam' or 'fd-adam'"),
    (["--params", "E_lv_s,E_zz"], "--params: unknown parameter 'E_zz'"),
    (["--params", "E_lv_s,E_lv_s"], "--params: a name is listed twice"),
    (["--start", "random"], "--seed: required with start random"),
    (["--start", "far"], "--start: Input should be 'nominal', 'data', 'mid' or 'random'"),
    (["--rtol", "0.5"], "--rtol: Input should be less than 0.01"),
    (["--starts", "0"], "--starts: Input should be greater than or equal to 1"),
    (["--initial-flows", "mean"], "--initial-flows: Input should be 'quasi-steady' or 'paper'"),
    (["--initial-volumes", "free"], "--initial-volumes: Input should be 'estimated' or 'measured'"),
    (["--valve-check", "fix"], "--valve-check: Input should be 'repair' or 'report'"),
    (["--weights", "flat"], "--weights: Input should be 'auto', 'noise' or 'range'"),
    (["--profile", "E_lv_s,E_zz"], "profile: E_zz is not an unknown of this estimate"),
    (["--plot", "x.jpg"], "--plot: x.jpg must end in .png"),
    (["--plot", "/nonexistent/dir/x.png"], "--plot: directory /nonexistent/dir does not exist"),
])
def test_bad_options_exit_2(tmp_path, noisy_d2, args, needle):
    f = tmp_path / "p.json"
    f.write_text(noisy_d2.model_dump_json(exclude_none=True))
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["estimate", str(f), *args, "--out", str(out), "-q", "--max-iterations", "1"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()


def test_bad_out_path_fails_before_any_work(tmp_path, noisy_d2):
    f = tmp_path / "p.json"
    f.write_text(noisy_d2.model_dump_json(exclude_none=True))
    png = tmp_path / "fit.png"
    r = runner.invoke(app, ["estimate", str(f), "--out", str(tmp_path / "missing" / "o.json"), "--plot", str(png), "-q"])
    assert r.exit_code == 2 and "--out: directory" in r.stderr
    assert not png.exists()


def test_schema_result_is_the_result_objects_schema():
    r = runner.invoke(app, ["schema", "result"])
    assert r.exit_code == 0
    assert json.loads(r.stdout) == json.loads(json.dumps(EstimateResult.model_json_schema()))


def test_pipe_synth_into_estimate(tmp_path):
    """``cvfit synth | cvfit estimate -``: the JSON is the EstimateResult's dump, with the
    provenance; the table on stderr; the plot written."""
    synth = subprocess.run([sys.executable, "-m", "cvfit", "synth", "healthy", "-d", "D2", "-s", "0", "-q"],
                           capture_output=True, text=True, check=True)
    out, png = tmp_path / "fit.json", tmp_path / "fit.png"
    r = subprocess.run([sys.executable, "-m", "cvfit", "estimate", "-", "--params", "paper", "-o", str(out),
                        "--plot", str(png)],
                       input=synth.stdout, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = EstimateResult.model_validate_json(out.read_text())
    assert res.patient == "healthy-D2-seed0" and res.config.method == "lm" and res.config.params == "paper"
    assert res.provenance["cvfit"] == cvfit.__version__
    for n in ("E_lv_s", "E_lv_d"):
        row = res.row(n)
        assert row.ape_percent < 1 and row.ci95[0] <= row.truth <= row.ci95[1], row
    assert res.goodness_of_fit.passed and res.misfit.described and res.misfit.interval_scale == 1.0
    assert res.stages[0].name.startswith("fit") and res.model_solves >= res.iterations > 0
    assert [v.valve for v in res.valve_check] == ["mi", "ti"]
    assert png.read_bytes()[:4] == b"\x89PNG" and "E_lv_s =" in r.stderr


@pytest.mark.slow
def test_several_patients_write_one_result_each_and_a_summary(tmp_path):
    files = []
    for case in ("healthy", "aortic_stenosis"):
        f = tmp_path / f"{case}.json"
        f.write_text(synthesize(load_case(case), "D2", 2).model_dump_json(exclude_none=True))
        files.append(str(f))
    outdir = tmp_path / "results"
    outdir.mkdir()
    r = runner.invoke(app, ["estimate", *files, "--out", str(outdir)])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in outdir.iterdir()) == ["aortic_stenosis.json", "healthy.json", "summary.csv",
                                                         "summary.json", "summary.parquet"]
    doc = json.loads((outdir / "summary.json").read_text())
    assert [s["patient"] for s in doc["summary"]] == ["healthy-D2-seed2", "aortic_stenosis-D2-seed2"]
    assert all(s["E_lv_s_ci_low"] <= s["E_lv_s"] <= s["E_lv_s_ci_high"] for s in doc["summary"])
    prov = EstimateResult.model_validate_json((outdir / "healthy.json").read_text()).provenance
    assert prov["cvfit"] == doc["provenance"]["cvfit"] and len(prov["input_sha256"]) == 64
    assert "2 patients, 2 done" in r.stderr


def test_several_patients_bad_file_fails_before_any_fit(tmp_path, noisy_d2):
    good = tmp_path / "good.json"
    good.write_text(noisy_d2.model_dump_json(exclude_none=True))
    bad = tmp_path / "bad.json"
    bad.write_text(_mutate(noisy_d2, lambda d: d["channels"]["Q_ao"].update(
        t=[x + 0.02 for x in d["channels"]["Q_ao"]["t"]])))
    outdir = tmp_path / "o"
    outdir.mkdir()
    r = runner.invoke(app, ["estimate", str(good), str(bad), "--out", str(outdir), "-q"])
    assert r.exit_code == 2 and "channels.Q_ao.t" in r.stderr and list(outdir.iterdir()) == []
    r = runner.invoke(app, ["estimate", str(good), str(good), "--out", str(good), "-q"])
    assert r.exit_code == 2 and "must be an existing directory" in r.stderr
