"""Synthetic patients (paper sec. 2.2.2 and 2.5): a steady-state beat, sampled and noised.

``synthesize(case, dataset, seed)`` runs the case to its periodic steady state
(:func:`cvfit.solve.steady_state`, tight tolerances), samples one beat at 100 Hz from t = 0
(onset of ventricular systole), and adds Gaussian noise with SD = 3 % of the channel's mean
(absolute value) for volumes and flows and 1 % for arterial pressure. Noise is drawn from
``numpy.random.default_rng(seed)`` for all nine channels of D3 in a fixed order, then the
dataset's channels are kept: the same seed gives D2 and D3 the same noise on shared channels.
The scalar measurements (:data:`cvfit.schema.SCALARS`) get 3 % noise from the same stream.
"""

from __future__ import annotations

import numpy as np

from . import model, solve
from . import registry as reg
from .schema import CHANNEL_UNITS, DATASETS, PATIENT_FORMAT, SCALARS, Case, Channel, InputError, Patient, Truth

#: Relative noise SD by channel kind (sec. 2.5).
NOISE_FRACTION = {"P": 0.01, "V": 0.03, "Q": 0.03}
_NOISE_ORDER = DATASETS["D3"]


def physiology(traj: solve.Trajectory, T: float) -> dict[str, float]:
    """Clinical summary of one sampled beat (noise-free)."""
    ys = np.asarray(traj.ys)
    O = model.OUTPUT_INDEX
    V = ys[:, O["V_lv"]]
    P = ys[:, O["P_SAT"]]
    dt = float(traj.ts[1] - traj.ts[0])
    sv_fwd = float(np.sum(ys[:, O["Q_ao"]]) * dt)
    return {
        "LV_EDV_mL": float(V.max()),
        "LV_ESV_mL": float(V.min()),
        "LV_stroke_volume_mL": float(V.max() - V.min()),
        "LV_forward_stroke_volume_mL": sv_fwd,
        "LV_ejection_fraction": float((V.max() - V.min()) / V.max()),
        "systolic_pressure_mmHg": float(P.max()),
        "diastolic_pressure_mmHg": float(P.min()),
        "mean_arterial_pressure_mmHg": float(P.mean()),
        "LV_peak_pressure_mmHg": float(ys[:, O["P_lv"]].max()),
        "cardiac_output_L_min": sv_fwd / T * 60.0 / 1000.0,
        "heart_rate_bpm": 60.0 / T,
    }


def synthesize(case: Case, dataset: str, seed: int | None, noise: bool = True,
               rate_hz: float = 100.0) -> Patient:
    """Generate a patient file for ``case`` with the channels of ``dataset`` (D1, D2, D3)."""
    if dataset not in DATASETS:
        raise InputError(f"dataset: unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    if seed is not None and seed < 0:
        raise InputError(f"seed: must be >= 0, got {seed}")
    if noise and seed is None:
        raise InputError("seed: a seed is required for noisy data (use --noise-free for none)")
    p = case.parameter_vector()
    T = case.heart_period
    ts = solve.sample_times(T, rate_hz)
    ss = solve.steady_state(case.state_vector(), p, ts)
    traj = ss.trajectory
    ys = np.asarray(traj.ys)
    O = model.OUTPUT_INDEX
    dt = 1.0 / rate_hz
    clean_scalars = {
        "EDV_lv": float(ss.x0[reg.STATE_INDEX["V_lv"]]),
        "EDV_rv": float(ss.x0[reg.STATE_INDEX["V_rv"]]),
        "V_la_ed": float(ss.x0[reg.STATE_INDEX["V_la"]]),
        "V_ra_ed": float(ss.x0[reg.STATE_INDEX["V_ra"]]),
        "SV_lv": float(np.sum(ys[:, O["Q_ao"]]) * dt),
        "SV_rv": float(np.sum(ys[:, O["Q_po"]]) * dt),
    }
    assert set(clean_scalars) == set(SCALARS)
    rng = np.random.default_rng(seed) if noise else None
    channels = {}
    for name in _NOISE_ORDER:
        clean = ys[:, O[name]]
        sd = NOISE_FRACTION[name[0]] * abs(float(clean.mean()))
        vals = clean + rng.normal(0.0, sd, size=clean.shape) if noise else clean
        if name in DATASETS[dataset]:
            channels[name] = Channel(unit=CHANNEL_UNITS[name], t=[float(t) for t in ts],
                                     values=[float(v) for v in vals], noise_sd=sd if noise else None)
    scalars, scalar_sd = {}, {}
    for name, val in clean_scalars.items():
        scalars[name] = float(val + rng.normal(0.0, NOISE_FRACTION["V"] * val)) if noise else val
        if noise:
            scalar_sd[name] = NOISE_FRACTION["V"] * val
    truth = Truth(
        case=case.name, dataset=dataset, seed=seed, noise=noise,
        parameters=reg.as_dict(p),
        initial_state={s: float(v) for s, v in zip(reg.STATES, ss.x0)},
        beats_to_steady_state=ss.beats,
        physiology=physiology(traj, T),
    )
    tag = f"seed{seed}" if noise else "noisefree"
    return Patient(
        format=PATIENT_FORMAT,
        id=f"{case.name}-{dataset}-{tag}",
        heart_period=T,
        channels=channels,
        scalars=scalars,
        scalar_noise_sd=scalar_sd,
        known_parameters={n: float(p[reg.index(n)]) for n in case.known_parameters},
        truth=truth,
    )



#: What ``cvfit synth --beats`` records per modality: rate [Hz] (None: one ECG-gated beat at
#: FRAMES frames), beats (a share of ``--beats``), heart period against the case's, ECG or not.
MODALITIES = {
    "pressure": dict(channels=("P_SAT",), rate=250.0, share=1.0, rr=1.0, ecg=True),
    "flows": dict(channels=("Q_ao", "Q_mi", "Q_po", "Q_ti"), rate=200.0, share=0.25, rr=1.05, ecg=True),
    "volumes": dict(channels=("V_la", "V_lv", "V_ra", "V_rv"), rate=None, share=0.0, rr=0.97, ecg=False),
}
FRAMES = 25


def ecg_wave(t: np.ndarray, r: np.ndarray, rr: np.ndarray) -> np.ndarray:
    """An ECG-like trace [mV]: P, Q, R, S and T waves as Gaussians about each R time ``r``."""
    y = np.zeros_like(t)
    for ri, T in zip(r, rr):
        for off, a, w in ((-0.16, 0.15, 0.025), (-0.025, -0.12, 0.008), (0.0, 1.2, 0.01), (0.025, -0.25, 0.008),
                          (0.3 * T, 0.3, 0.05)):
            y += a * np.exp(-0.5 * ((t - ri - off) / w) ** 2)
    return y


def recordings(case: Case, dataset: str, seed: int | None, beats: int = 20, ectopic: int = 0,
               rate_variation: float = 0.03, amplitude_variation: float = 0.0, noise: bool = True):
    """Multi-beat recordings of ``case``'s steady state, one per modality of ``dataset``
    (:data:`MODALITIES`): beat i lasts ``RR_i = T_m (1 + rate_variation N(0, 1))`` and is the
    steady-state beat stretched linearly onto it, its pulse scaled by ``1 + amplitude_variation
    N(0, 1)``; each recording starts at a random moment of a beat; ``ectopic`` premature beats
    (RR 0.65 T, pulse x 0.7, then a 1.35 T pause) go into the pressure recording. Noise per
    sample as :func:`synthesize`'s, the ECG's 0.02 mV plus a 0.1 mV, 0.2 Hz baseline wander.
    Returns ({modality: (t, {column: (unit, values)})}, truth, {channel: noise SD per sample})."""
    clean = synthesize(case, dataset, None, noise=False)
    rng = np.random.default_rng(seed)
    T = clean.heart_period
    x0 = np.array([clean.truth.initial_state[s] for s in reg.STATES])
    fine = np.arange(0.0, T, 1e-3)
    ys = np.asarray(solve.beat(x0, case.parameter_vector(), fine, solve.SolverOptions(rtol=1e-8, atol=1e-8)).ys)
    out, sds = {}, {}
    for mod, m in MODALITIES.items():
        chans = [c for c in m["channels"] if c in DATASETS[dataset]]
        if not chans:
            continue
        clean_c = {c: ys[:, model.OUTPUT_INDEX[c]] for c in chans}
        sd = {c: NOISE_FRACTION[c[0]] * abs(float(v.mean())) if noise else 0.0 for c, v in clean_c.items()}
        sds.update(sd)
        if m["rate"] is None:  # one gated beat, frames from the R wave
            rr = T * m["rr"]
            t = np.arange(FRAMES) * rr / FRAMES
            cols = {c: (CHANNEL_UNITS[c], np.interp(t / rr * T, fine, v) + rng.normal(0, sd[c], t.size) if noise
                        else np.interp(t / rr * T, fine, v)) for c, v in clean_c.items()}
            out[mod] = (t, cols)
            continue
        n = max(3, int(round(beats * m["share"])))
        Tm = T * m["rr"]
        rr = Tm * (1 + rate_variation * rng.standard_normal(n + 2))
        amp = 1 + amplitude_variation * rng.standard_normal(n + 2)
        if mod == "pressure" and ectopic:
            for i in rng.choice(np.arange(2, n - 1, 3), size=min(ectopic, len(range(2, n - 1, 3))), replace=False):
                rr[i], rr[i + 1], amp[i] = 0.65 * Tm, 1.35 * Tm, 0.7
        r = np.concatenate([[0.0], np.cumsum(rr)]) - rng.uniform(0.2, 0.8) * rr[0]
        t = np.arange(0.0, r[n + 1] + 0.3 * rr[n + 1], 1.0 / m["rate"])  # n whole beats, both R peaks inside
        i = np.clip(np.searchsorted(r, t, side="right") - 1, 0, n + 1)
        phase = (t - r[i]) / rr[i]
        cols = {}
        for c, v in clean_c.items():
            mean = float(v.mean())
            y = mean + amp[i] * (np.interp(phase * T, fine, v, period=T) - mean)
            cols[c] = (CHANNEL_UNITS[c], y + (rng.normal(0, sd[c], t.size) if noise else 0.0))
        e = ecg_wave(t, r, np.r_[rr, rr[-1]]) + 0.1 * np.sin(2 * np.pi * 0.2 * t)
        cols["ECG"] = ("mV", e + (rng.normal(0, 0.02, t.size) if noise else 0.0))
        keep = t >= 0
        out[mod] = (t[keep] - t[keep][0], {k: (u, v[keep]) for k, (u, v) in cols.items()})
    return out, clean.truth, sds
