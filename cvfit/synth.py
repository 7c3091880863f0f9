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

