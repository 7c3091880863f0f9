"""``cvfit import`` against known answers: recordings synthesised from a known beat (at several
heart rates, with ectopic beats, each modality at its own rate, start and heart rate, as CSV and
as WFDB) give back that beat, its heart period and the noise added; every bad recording is one
line naming the file and channel, exit 2, no output."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cvfit import recording as R
from cvfit import registry as reg
from cvfit import model, solve
from cvfit.cli import app
from cvfit.schema import load_case
from cvfit.synth import ecg_wave, recordings

runner = CliRunner()


def _write(d: Path, rec, fmt: str, drop=()):
    for mod, (t, cols) in rec.items():
        cols = {k: v for k, v in cols.items() if k not in drop}
        if fmt == "csv":
            R.write_csv(d / f"{mod}.csv", t, cols)
        else:
            R.write_wfdb(d / mod, t, cols)
    return sorted(str(p) for p in d.iterdir() if p.suffix in (".csv", ".hea"))


@pytest.fixture(scope="module", params=[(1.0, "csv"), (0.75, "wfdb"), (1.25, "csv")],
                ids=["60bpm-csv", "80bpm-wfdb", "48bpm-csv"])
def imported(request, tmp_path_factory):
    """Recordings of the healthy case at heart period T (D3: pressure 250 Hz with 2 ectopic
    beats, flows 200 Hz at 1.05 T, volumes one gated beat at 0.97 T), imported."""
    T, fmt = request.param
    case = load_case("healthy").model_copy(update={"heart_period": T})
    rec, truth, sds = recordings(case, "D3", 3, beats=40, ectopic=2)
    d = tmp_path_factory.mktemp("rec")
    files = _write(d, rec, fmt)
    patient = R.import_recordings(files, R.ImportConfig(noise_sd={"V_*": "3%"}))
    return T, case, truth, sds, patient


def test_heart_period_ectopic_beats_and_alignment(imported):
    T, _, _, _, p = imported
    assert p.heart_period == pytest.approx(T, rel=0.02)
    files = {f.file.split(".")[0]: f for f in p.recording.files}
    assert files["pressure"].rejected_rr == 4 and files["pressure"].beats_used == files["pressure"].beats_found - 4
    assert files["flows"].heart_period_s == pytest.approx(1.05 * T, rel=0.03)
    assert files["volumes"].alignment == "the gating (one ECG-gated beat)"
    assert files["pressure"].timing_sd_s < 1e-4


def test_the_averaged_beat_is_the_recorded_one(imported):
    """Each channel against the generating beat at the imported times (phases x the truth's T):
    within 3 of its stated noise SDs RMS -- an alignment off by 2 ms would miss the flows by more."""
    T, case, truth, _, p = imported
    x0 = np.array([truth.initial_state[s] for s in reg.STATES])
    for name, ch in p.channels.items():
        ts = np.asarray(ch.t) / p.heart_period * T
        ys = np.asarray(solve.beat(x0, case.parameter_vector(), ts, solve.SolverOptions(rtol=1e-8, atol=1e-8)).ys)
        err = np.asarray(ch.values) - ys[:, model.OUTPUT_INDEX[name]]
        assert np.sqrt(np.mean(err ** 2)) < 3 * ch.noise_sd, (name, np.sqrt(np.mean(err ** 2)), ch.noise_sd)


def test_the_noise_sd_is_the_noise_added(imported):
    """The per-sample SD from the beats' scatter within 20 % of the noise added; the averaged
    channel's noise_sd that over sqrt(beats) (within the interpolation's weights)."""
    _, _, _, sds, p = imported
    used = {c: f.beats_used for f in p.recording.files for c in f.channels}
    for name, s in p.recording.sample_noise_sd.items():
        assert s == pytest.approx(sds[name], rel=0.2), (name, s, sds[name])
        assert p.channels[name].noise_sd < s / math.sqrt(used[name]) * 1.01
        assert p.channels[name].noise_sd > s / math.sqrt(used[name]) * 0.6
    assert set(p.recording.sample_noise_sd) == {"P_SAT", "Q_ao", "Q_mi", "Q_po", "Q_ti"}
    assert p.recording.noise_sd["V_lv"] == "stated: 3%"


@pytest.mark.parametrize("fs", [200.0, 250.0, 500.0])
@pytest.mark.parametrize("T", [0.55, 0.8, 1.2])
def test_r_peaks(fs, T):
    """R peaks within 0.5 ms (0.15 ms SD) in an ECG with noise and baseline wander, either polarity."""
    rng = np.random.default_rng(int(fs * T))
    rr = T * (1 + 0.05 * rng.standard_normal(20))
    r = 0.3 + np.r_[0.0, np.cumsum(rr)]
    t = np.arange(0, r[-1] + 0.3, 1 / fs)
    e = ecg_wave(t, r, np.r_[rr, rr[-1]]) + 0.1 * np.sin(2 * np.pi * 0.2 * t) + 0.02 * rng.standard_normal(t.size)
    for sign in (1, -1):
        found = R.r_peaks(sign * e, t)
        assert found.size == r.size
        err = found - r
        assert np.abs(err).max() < 5e-4 and err.std() < 1.5e-4, (np.abs(err).max(), err.std())


def test_no_ecg_upstroke_landmark(tmp_path):
    """Without an ECG the beats start at P_SAT's upstroke foot less the pre-ejection period: in
    the healthy case it is set from, each within 12 ms of the true onset (the generator stretches
    the pre-ejection period with each RR: 3 ms SD) and 5 ms on average, inside the 13 ms stated."""
    rec, _, _ = recordings(load_case("healthy"), "D1", 2, beats=8)
    t, cols = rec["pressure"]
    s = R.Signals("p.csv", t, {"P_SAT": cols["P_SAT"][1]}, None)
    b = R.beat_onsets(s, R.ImportConfig())
    truth = R.r_peaks(cols["ECG"][1], t)
    k = np.searchsorted(truth, b.onsets[0] - 0.1)
    n = min(b.onsets.size, truth.size - k)
    err = np.abs(b.onsets[:n] - truth[k:k + n])
    assert n >= 7 and err.max() < 0.012 and err.mean() < 0.005, err
    assert b.how == "P_SAT upstroke foot - 0.104 s" and b.timing_sd == R.LANDMARK_TIMING_SD
    R.write_csv(tmp_path / "p.csv", t, {"P_SAT": cols["P_SAT"]})
    f = R.import_recordings([tmp_path / "p.csv"]).recording.files[0]
    assert f.timing_sd_s == R.LANDMARK_TIMING_SD  # a common offset: averaging beats does not shrink it


def test_a_step_smeared_by_resampling_is_left_out():
    """A channel with a step (a valve shutting) sampled at random phases: the phases at the step,
    where the beats disagree beyond their noise, are left out; elsewhere every phase is kept."""
    rng = np.random.default_rng(0)
    rr = 1 + 0.03 * rng.standard_normal(12)
    r = 0.2 + np.r_[0.0, np.cumsum(rr)]
    t = np.arange(0, r[-1] + 0.2, 1 / 200)
    i = np.clip(np.searchsorted(r, t, side="right") - 1, 0, rr.size - 1)
    phase = (t - r[i]) / rr[i]
    q = np.where((phase > 0.1) & (phase < 0.4), 300.0, 0.0) + rng.normal(0, 2.0, t.size)
    s = R.Signals("f.csv", t, {"Q_ao": q}, ecg_wave(t, r, np.r_[rr, rr[-1]]))
    fb = R.select(s, R.beat_onsets(s, R.ImportConfig()), R.ImportConfig())
    a = R.average(fb, 1.0, R.ImportConfig())
    kept = np.asarray(a.channels["Q_ao"]["t"])
    gone = np.setdiff1d(np.arange(100) / 100, np.round(kept, 6))
    assert 2 <= gone.size <= 6 and all(min(abs(g - 0.1), abs(g - 0.4)) < 0.02 for g in gone), gone
    assert a.sample_sd["Q_ao"] == pytest.approx(2.0, rel=0.2)


def test_units_are_converted(tmp_path):
    """kPa and L/min in the headers give the same patient as mmHg and mL/s (pint)."""
    rec, _, _ = recordings(load_case("healthy"), "D2", 1, beats=8)
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    R.write_csv(a / "p.csv", *rec["pressure"])
    R.write_csv(a / "f.csv", *rec["flows"])
    t, cols = rec["pressure"]
    R.write_csv(b / "p.csv", t, {"P_SAT": ("kPa", cols["P_SAT"][1] * 0.133322387415), "ECG": cols["ECG"]})
    t, cols = rec["flows"]
    R.write_csv(b / "f.csv", t, {**{k: ("L/min", v * 0.06) for k, (u, v) in cols.items() if k != "ECG"},
                                 "ECG": cols["ECG"]})
    pa, pb = (R.import_recordings([d / "p.csv", d / "f.csv"]) for d in (a, b))
    for n in pa.channels:
        np.testing.assert_allclose(pb.channels[n].values, pa.channels[n].values, rtol=1e-9, atol=1e-9)


def test_cli_import_pipes_into_estimate_and_states_what_it_did(tmp_path):
    r = runner.invoke(app, ["synth", "healthy", "-d", "D2", "--beats", "8", "--ectopic", "1", "-o", str(tmp_path / "r")])
    assert r.exit_code == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["flows.csv", "pressure.csv", "truth.json"]
    out = tmp_path / "p.json"
    r = runner.invoke(app, ["import", str(tmp_path / "r"), "-o", str(out), "--scalar", "EDV_lv=130+-4",
                            "--scalar", "ESV_lv=50+-3", "--cuff", "125/82"])
    assert r.exit_code == 0, (r.stderr, r.exception)
    p = json.loads(out.read_text())
    assert p["scalars"] == {"EDV_lv": 130.0, "SV_lv": 80.0} and p["scalar_noise_sd"]["SV_lv"] == pytest.approx(5.0)
    v = p["channels"]["P_SAT"]["values"]
    assert max(v) == pytest.approx(125.0) and min(v) == pytest.approx(82.0)
    assert "ectopic" in r.stderr and "pressure.csv" in r.stderr and "calibrated to the cuff" in r.stderr


def _bad(tmp_path, rec, files_fn, args=(), needle=""):
    files = files_fn(tmp_path, rec)
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["import", *files, "-o", str(out), *args])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2, (r.exit_code, r.stderr, r.exception)
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()


def _csv(name, t, cols):
    def f(d, rec):
        R.write_csv(d / name, t, cols)
        return [str(d / name)]
    return f


@pytest.fixture(scope="module")
def d2rec():
    return recordings(load_case("healthy"), "D2", 4, beats=8)[0]


def _with(rec, mod, fn):
    t, cols = rec[mod]
    t, cols = fn(np.array(t), {k: (u, np.array(v)) for k, (u, v) in cols.items()})
    return t, cols


def _nan(t, c):
    c["P_SAT"][1][100:120] = np.nan
    return t, c


def _flat(t, c):
    c["P_SAT"][1][:] = 90.0
    return t, c


def _huge(t, c):
    c["ECG"][1][100] = -1e308
    return t, c


BAD = [
    ("no beat", lambda rec: _csv("p.csv", *_with(rec, "pressure", lambda t, c: (t[:200], {k: (u, v[:200]) for k, (u, v) in c.items()}))),
     (), "p.csv: ECG: no beat found (1 R peak; two delimit a beat)"),
    ("min beats", lambda rec: _csv("p.csv", *rec["pressure"]), ("--min-beats", "20"), "p.csv: ECG: 8 beats accepted, --min-beats asks for 20"),
    ("nan gap", lambda rec: _csv("p.csv", *_with(rec, "pressure", _nan)), (), "p.csv: P_SAT: 20 samples are not numbers (t = 0.400-0.476 s)"),
    ("flat", lambda rec: _csv("p.csv", *_with(rec, "pressure", _flat)), (), "p.csv: P_SAT: a flat line (every sample 90)"),
    ("huge", lambda rec: _csv("p.csv", *_with(rec, "pressure", _huge)), (), "p.csv: ECG: a sample of -1e+308 at t = 0.400 s is no"),
    ("unknown unit", lambda rec: _csv("p.csv", *_with(rec, "pressure", lambda t, c: (t, {**c, "P_SAT": ("mmHgg", c["P_SAT"][1])}))),
     (), "p.csv: P_SAT: unknown unit 'mmHgg'"),
    ("wrong unit", lambda rec: _csv("p.csv", *_with(rec, "pressure", lambda t, c: (t, {**c, "P_SAT": ("mL", c["P_SAT"][1])}))),
     (), "p.csv: P_SAT: unit 'mL' cannot be converted to 'mmHg'"),
    ("unknown column", lambda rec: _csv("p.csv", *_with(rec, "pressure", lambda t, c: (t, {"ABP": c["P_SAT"], "ECG": c["ECG"]}))),
     (), "p.csv: column 'ABP' is not a cvfit channel"),
]


@pytest.mark.parametrize("name,make,args,needle", BAD, ids=[b[0] for b in BAD])
def test_bad_recordings(tmp_path, d2rec, name, make, args, needle):
    _bad(tmp_path, d2rec, make(d2rec), args, needle)


def test_heart_rates_that_disagree(tmp_path, d2rec):
    t, cols = d2rec["flows"]
    def f(d, rec):
        R.write_csv(d / "p.csv", *rec["pressure"])
        R.write_csv(d / "f.csv", t * 1.3, cols)  # the flows at a heart rate 23 % lower
        return [str(d / "p.csv"), str(d / "f.csv")]
    _bad(tmp_path, d2rec, f, (), "f.csv: ECG: heart period 1.3")


def test_a_channel_in_two_files_and_a_renamed_column(tmp_path, d2rec):
    def f(d, rec):
        R.write_csv(d / "a.csv", *rec["pressure"])
        R.write_csv(d / "b.csv", *rec["pressure"])
        return [str(d / "a.csv"), str(d / "b.csv")]
    _bad(tmp_path, d2rec, f, (), "b.csv: P_SAT: recorded in")
    t, cols = d2rec["pressure"]
    R.write_csv(tmp_path / "abp.csv", t, {"ABP": cols["P_SAT"], "ECG": cols["ECG"]})
    r = runner.invoke(app, ["import", str(tmp_path / "abp.csv"), "--map", "ABP=P_SAT", "-q"])
    assert r.exit_code == 0 and json.loads(r.stdout)["channels"]["P_SAT"]["unit"] == "mmHg", r.stderr


@pytest.mark.parametrize("args,needle", [
    (["--scalar", "EDV=1"], "--scalar: unknown scalar 'EDV'"),
    (["--scalar", "EDV_lv=x"], "--scalar: EDV_lv=x is not VALUE or VALUE+-SD"),
    (["--cuff", "80/120"], "--cuff: '80/120' is not SYSTOLIC/DIASTOLIC"),
    (["--noise-sd", "V_*=-3%"], "--noise-sd: noise_sd.V_*: '-3%' must be > 0"),
    (["--map", "ABP"], "--map: 'ABP' is not NAME=VALUE"),
    (["--samples-per-beat", "5"], "--samples-per-beat: Input should be greater than or equal to 10"),
])
def test_bad_options(tmp_path, d2rec, args, needle):
    R.write_csv(tmp_path / "p.csv", *d2rec["pressure"])
    r = runner.invoke(app, ["import", str(tmp_path / "p.csv"), "-o", str(tmp_path / "o.json"), *args])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and needle in lines[0], r.stderr
    assert not (tmp_path / "o.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("case,dataset,T,fmt", [("healthy", "D3", 0.8, "wfdb"), ("healthy", "D2", 1.0, "csv"),
                                                ("aortic_stenosis", "D2", 1.0, "wfdb")])
def test_imported_recordings_estimate_to_2_percent(tmp_path, case, dataset, T, fmt):
    """Recordings (2 ectopic beats, each modality at its own rate, start and heart rate) imported
    and estimated with the defaults: E_lv_s and E_lv_d within 2 % of the truth. D2 takes the
    end-diastolic volumes as scalars with 3 % SDs, as a clinic reports them."""
    import cvfit

    c = load_case(case).model_copy(update={"heart_period": T})
    rec, truth, _ = recordings(c, dataset, 5, beats=40, ectopic=2)
    files = _write(tmp_path, rec, fmt)
    scalars = {}
    if dataset == "D2":
        rng = np.random.default_rng(5)
        for sc, st in (("EDV_lv", "V_lv"), ("EDV_rv", "V_rv"), ("V_la_ed", "V_la"), ("V_ra_ed", "V_ra")):
            v = truth.initial_state[st]
            scalars[sc] = (float(v * (1 + 0.03 * rng.standard_normal())), 0.03 * v)
    noise = {"V_*": "3%"} if dataset == "D3" else {}
    p = cvfit.import_recordings(files, cvfit.ImportConfig(noise_sd=noise, scalars=scalars))
    p = p.model_copy(update={"known_parameters": {n: truth.parameters[n] for n in c.known_parameters}})
    res = cvfit.estimate(p, cvfit.EstimateConfig())
    for n in ("E_lv_s", "E_lv_d"):
        assert res.elastances[n] == pytest.approx(truth.parameters[n], rel=0.02), (n, res.elastances[n])
    assert res.goodness_of_fit is not None


def test_a_csv_recording_on_stdin(d2rec, tmp_path):
    """``-`` reads one CSV recording from standard input (a pipe), named <stdin> in messages."""
    R.write_csv(tmp_path / "p.csv", *d2rec["pressure"])
    text = (tmp_path / "p.csv").read_text()
    r = runner.invoke(app, ["import", "-", "-q", "--id", "piped"], input=text)
    assert r.exit_code == 0, (r.stderr, r.exception)
    p = json.loads(r.stdout)
    assert p["id"] == "piped" and p["recording"]["files"][0]["file"] == "<stdin>"
    r = runner.invoke(app, ["import", "-", "-q"], input=text.replace("P_SAT [mmHg]", "P_SAT [mL]"))
    assert r.exit_code == 2 and r.stderr.strip() == "error: <stdin>: P_SAT: unit 'mL' cannot be converted to 'mmHg'"


def test_a_gated_file_at_another_heart_rate_names_its_channel(tmp_path, d2rec):
    """A gated beat whose length is far off the recordings' heart period: the line names the
    file and its channel, not a word of how its beats were found."""
    R.write_csv(tmp_path / "p.csv", *d2rec["pressure"])
    t = np.arange(25) * 0.06  # 25 frames over 1.5 s
    R.write_csv(tmp_path / "v.csv", t, {"V_lv": ("mL", 120 - 40 * np.sin(np.pi * t / 1.5))})
    _bad(tmp_path, d2rec, lambda d, rec: [str(d / "p.csv"), str(d / "v.csv")], (), "v.csv: V_lv: heart period 1.5")
