"""From a patient file and an :class:`EstimateConfig` to a :class:`Problem` (the edge: numpy and
one-line :class:`InputError`s naming the patient file's field)."""

from __future__ import annotations

from typing import NamedTuple

from .. import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import jax.numpy as jnp
import numpy as np

from .. import model, solve
from .. import registry as reg
from ..schema import InputError, Patient
from .config import EstimateConfig
from .problem import Problem

#: Starting values of the estimated initial pressures: eq. 29's last four entries.
INITIAL_PRESSURE_START = {"P_PVN": 10.0, "P_SVN": 10.0, "P_PS": 25.0, "P_PAT": 25.0}
#: An estimated P_SAT(0) or initial volume is bounded by its measured value x (1 -+ this).
ANCHOR_RANGE = 0.25
#: Step limit of a solve inside a fit: a trial point that needs 20x a beat's 1,000-2,500 steps is
#: rejected as a failed solve instead of costing seconds.
ESTIMATE_MAX_STEPS = 50_000
CHAMBERS = ("V_la", "V_lv", "V_ra", "V_rv")
#: Default unknowns held at their nominal value unless the channel that informs them is measured:
#: without Q_ao (D1) C_AS ran to its bound, where the aortic sinus made each solve 3-4x as long.
NEEDS_CHANNEL = {"C_AS": "Q_ao"}


class InitialState(NamedTuple):
    x0: np.ndarray
    source: dict  # state -> where its value came from
    #: measurement errors of the data-derived states held in the fit: (direction in state space, SD)
    errors: list


def initial_state(patient: Patient, flows: str = "quasi-steady") -> InitialState:
    """Initial conditions from the measurements (sec. 2.2.2), a channel's value at t = 0 being
    :func:`value_at_0`: chamber volumes from their channel, else the end-diastolic scalar;
    P_AS = P_SAT = the arterial pressure; Q_AS, Q_PS the semilunar valve flows, else 0 (closed at
    end-diastole); Q_SAT, Q_PAT quasi-steady at the unknowns, or (``paper``) SV / T; the venous
    and pulmonary pressures start at eq. 29's values."""
    ch, sc, T = patient.channels, patient.scalars, patient.heart_period
    ssd = patient.scalar_noise_sd
    x, src, errors = {}, {}, []

    def error(states, sd):
        if sd is not None:
            d = np.zeros(len(reg.STATES))
            d[[reg.STATE_INDEX[s] for s in states]] = 1.0
            errors.append((d, float(sd)))

    if "P_SAT" not in ch:
        raise InputError("channels: P_SAT (arterial pressure) is required: it sets P_AS and P_SAT at t = 0")
    v, how = value_at_0(ch["P_SAT"], T)
    x["P_SAT"] = x["P_AS"] = v
    src["P_SAT"] = src["P_AS"] = f"channels.P_SAT{how}"
    error(("P_SAT", "P_AS"), ch["P_SAT"].noise_sd)
    for state, scalar in (("V_lv", "EDV_lv"), ("V_la", "V_la_ed"), ("V_rv", "EDV_rv"), ("V_ra", "V_ra_ed")):
        if state in ch:
            v, how = value_at_0(ch[state], T)
            x[state], src[state] = v, f"channels.{state}{how}"
            error((state,), ch[state].noise_sd)
        elif scalar in sc:
            x[state], src[state] = float(sc[scalar]), f"scalars.{scalar}"
            error((state,), ssd.get(scalar))
        else:
            raise InputError(f"scalars: {scalar} is required (no {state} channel to take {state}(0) from)")
    for state, valve in (("Q_AS", "Q_ao"), ("Q_PS", "Q_po")):
        if valve in ch:
            v, how = value_at_0(ch[valve], T)
            x[state], src[state] = v, f"channels.{valve}{how}"
            error((state,), ch[valve].noise_sd)
        else:
            x[state], src[state] = 0.0, f"0 (no {valve} channel; valve closed at end-diastole)"
    for state, scalar, valve, vol in (("Q_SAT", "SV_lv", "Q_ao", "V_lv"), ("Q_PAT", "SV_rv", "Q_po", "V_rv")):
        if flows == "quasi-steady":
            x[state], src[state] = 0.0, "quasi-steady at the unknowns"
            continue
        if scalar in sc:
            sv, how = float(sc[scalar]), f"scalars.{scalar} / T"
        elif valve in ch:
            c = ch[valve]
            t, q = np.r_[c.t, c.t[0] + T], np.r_[c.values, c.values[0]]  # the beat's periodic trapezoid
            sv, how = float(np.sum((t[1:] - t[:-1]) * (q[1:] + q[:-1]) / 2)), f"integral of channels.{valve} / T"
        elif vol in ch:
            sv, how = float(np.ptp(ch[vol].values)), f"range of channels.{vol} / T"
        else:
            raise InputError(f"scalars: {scalar} is required (no {valve} or {vol} channel to derive it from)")
        x[state], src[state] = sv / T, how
    for state, v in INITIAL_PRESSURE_START.items():
        x[state], src[state] = v, "estimated"
    return InitialState(np.array([x[s] for s in reg.STATES]), src, errors)


def stated_noise(patient: Patient, scale) -> np.ndarray | None:
    """Each channel's stated noise SD in scaled residual units, or None unless all state one."""
    chans = list(patient.channels.values())
    if any(c.noise_sd is None for c in chans):
        return None
    return np.array([c.noise_sd for c in chans]) / np.asarray(scale)


#: A resampled channel's smoothing kernel is integrated on this many nodes per sample interval.
KERNEL_NODES = 4
#: The model grid that a resampled channel's smoothing reads: at most this many points a beat, at
#: least 8 per sample interval (saving 1,600 points costs a sensitivity solve nothing measurable).
FINE_POINTS = 1600


def _catmull_rom(u):
    """The cubic-convolution (Catmull-Rom) kernel: the weight of a sample u intervals away."""
    a = np.abs(u)
    return np.where(a <= 1, 1.5 * a ** 3 - 2.5 * a ** 2 + 1, np.where(a < 2, -0.5 * a ** 3 + 2.5 * a ** 2 - 4 * a + 2, 0.0))


def sample_grid(patient: Patient):
    """Where the model is saved and how each sample reads it: ``ts`` (the union of the channels'
    own times and, for a resampled channel, a fine grid), ``data`` (n,) and ``channel`` (n,)
    channel by channel, ``taps`` and ``tap_weights`` (n, K) into the flattened (d, len(ts))
    outputs. A resampled channel's sample at t reads ``int K(u) y(t + u h) du`` (trapezoid on
    :data:`KERNEL_NODES` nodes per interval h, each node linearly between fine-grid points, the
    beat periodic)."""
    chans = list(patient.channels.values())
    T = patient.heart_period
    hs = [c.resampled_s for c in chans if c.resampled_s is not None]
    fine = np.zeros(0)
    if hs:
        n_f = int(min(FINE_POINTS, np.ceil(8 * T / min(hs))))
        fine = np.arange(n_f) * (T / n_f)
    ts = np.unique(np.concatenate([fine] + [c.t for c in chans if c.resampled_s is None]))
    n_t = ts.size
    at = np.searchsorted(ts, fine)  # the fine grid's places in ts
    u = np.arange(-2 * KERNEL_NODES, 2 * KERNEL_NODES + 1) / KERNEL_NODES
    ku = _catmull_rom(u) / KERNEL_NODES
    ku /= ku.sum()
    rows = []
    for c, ch in enumerate(chans):
        if ch.resampled_s is None:
            rows += [{c * n_t + int(i): 1.0} for i in np.searchsorted(ts, ch.t)]
            continue
        g = T / fine.size
        for t in ch.t:
            x = ((t + u * ch.resampled_s) % T) / g
            j = np.floor(x).astype(int)
            f = x - j
            row: dict[int, float] = {}
            for jj, ff, kk in zip(j, f, ku):
                for q, wq in ((jj % fine.size, 1 - ff), ((jj + 1) % fine.size, ff)):
                    key = c * n_t + int(at[q])
                    row[key] = row.get(key, 0.0) + kk * wq
            rows.append(row)
    K = max(len(r) for r in rows)
    taps = np.zeros((len(rows), K), dtype=np.int32)
    weights = np.zeros((len(rows), K))
    for i, r in enumerate(rows):
        taps[i, :len(r)] = list(r)
        weights[i, :len(r)] = list(r.values())
    data = np.concatenate([ch.values for ch in chans])
    channel = np.repeat(np.arange(len(chans)), [len(ch.t) for ch in chans])
    return ts, data, channel, taps, weights


def channel_slices(patient: Patient) -> dict[str, slice]:
    """Where each channel's residuals lie in the residual vector."""
    ends = np.cumsum([len(c.t) for c in patient.channels.values()])
    return {n: slice(int(e - len(c.t)), int(e)) for (n, c), e in zip(patient.channels.items(), ends)}


def value_at_0(ch, T: float) -> tuple[float, str]:
    """A channel's value at t = 0: its first sample there, else interpolated across the beat's
    wrap between its last sample (at t - T) and its first. Returns (value, how)."""
    if ch.t[0] == 0.0:
        return float(ch.values[0]), "[0]"
    return float(np.interp(0.0, [ch.t[-1] - T, ch.t[0]], [ch.values[-1], ch.values[0]])), " at t = 0 (interpolated)"


def resolve_weights(patient: Patient, rule: str) -> str:
    missing = [n for n, c in patient.channels.items() if c.noise_sd is None]
    if rule == "auto":
        return "range" if missing else "noise"
    if rule == "noise" and missing:
        raise InputError(f"channels.{missing[0]}.noise_sd: required by noise weights; state it or use range weights")
    return rule


def held_parameters(patient: Patient, cfg: EstimateConfig) -> dict[str, str]:
    """The default unknowns held at their nominal value because the channel that informs them is
    not measured (:data:`NEEDS_CHANNEL`), each with why."""
    if cfg.params != "default":
        return {}
    return {n: f"held at its nominal {reg.nominal_vector()[reg.index(n)]:g}: no {c} channel informs it"
            for n, c in NEEDS_CHANNEL.items()
            if n in cfg.parameter_names() and c not in patient.channels and n not in patient.known_parameters}


def activation_unknowns(patient: Patient, cfg: EstimateConfig) -> tuple[str, ...]:
    """What the flexible activation adds to the unknowns: its timing and its shape (the
    registry's extensions), less those known or already estimated."""
    listed = cfg.parameter_names()
    return tuple(n for n in reg.ACTIVATION_TIMING + reg.EXTENSIONS
                 if n not in listed and n not in patient.known_parameters)


def build_problem(patient: Patient, cfg: EstimateConfig, flexible: bool | None = None) -> tuple[Problem, InitialState]:
    """The least-squares problem and the data-derived initial state. Unknowns in ``z`` order:
    parameters (with :func:`activation_unknowns` where ``flexible``, by default where
    ``cfg.activation`` is flexible), initial pressures, P_SAT(0) (rule ``estimated``), initial
    volumes (rule ``estimated``: those from a channel, and those from a scalar with a stated SD,
    which adds one residual weighted as one sample of the channels' noise)."""
    held = held_parameters(patient, cfg)
    flexible = cfg.activation == "flexible" if flexible is None else flexible
    params = tuple(n for n in cfg.parameter_names() if n not in held)
    params += activation_unknowns(patient, cfg) if flexible else ()
    pressures = cfg.initial_pressures()
    weights = resolve_weights(patient, cfg.weights)
    names_ch = list(patient.channels)
    ts, data, channel, taps, tap_weights = sample_grid(patient)
    for n in params:
        if n in patient.known_parameters:
            raise InputError(f"known_parameters.{n}: a known parameter cannot also be estimated")
    rng = np.array([np.ptp(patient.channels[n].values) for n in names_ch], dtype=float)
    for n, s in zip(names_ch, rng):
        if not s > 0:
            raise InputError(f"channels.{n}.values: constant channel (max = min) cannot be min-max scaled")
    scale = np.array([patient.channels[n].noise_sd for n in names_ch], dtype=float) if weights == "noise" else rng
    ic = initial_state(patient, cfg.initial_flows)
    stated = stated_noise(patient, scale)
    vols, priors = [], {}
    if cfg.initial_volumes == "estimated":
        for v in CHAMBERS:
            src = ic.source[v]
            if src.startswith("channels."):
                vols.append(v)
            else:
                sc = src.removeprefix("scalars.")
                sd = patient.scalar_noise_sd.get(sc)
                if stated is not None and sd is not None:
                    vols.append(v)
                    priors[v] = (float(patient.scalars[sc]), float(sd))
    vols = tuple(vols)
    sat = ("P_SAT",) if cfg.initial_p_sat == "estimated" else ()
    anchored = sat + vols
    source = dict(ic.source)
    for v in anchored:
        source[v] = f"estimated (start {ic.source[v]}, bounds x (1 -+ {ANCHOR_RANGE:g}))"
    if sat:
        source["P_AS"] = "tied: = P_SAT(0)"
    if cfg.initial_p_pat == "tied":
        source["P_PAT"] = "tied: = P_PS(0)"
    iv = [reg.STATE_INDEX[v] for v in anchored]
    errors = [(d, sd) for d, sd in ic.errors if not np.any(d[iv])]  # an estimated input is no fixed input
    ic = InitialState(ic.x0, source, errors)
    meas = np.array([ic.x0[reg.STATE_INDEX[v]] for v in anchored])
    if sat and not meas[0] > 0:
        raise InputError(f"channels.P_SAT.values: the value at t = 0 ({meas[0]:g} mmHg) must be > 0 to bound P_SAT(0) "
                         "by it; hold P_SAT(0) at the measured value instead")
    lo_p, hi_p = reg.bounds(params)
    lo_x, hi_x = reg.initial_pressure_bounds(pressures)
    names = tuple(params) + tuple(pressures) + anchored
    sigma = float(np.sqrt(np.mean(stated ** 2))) if stated is not None else 1.0
    p_base = reg.vector({**patient.known_parameters, "T": patient.heart_period})
    opts = solve.SolverOptions(rtol=cfg.rtol, atol=cfg.atol, max_steps=ESTIMATE_MAX_STEPS,
                               flexible=bool(set(params) & set(reg.EXTENSIONS)) or model.uses_extensions(p_base))
    pr = Problem(
        p_base=jnp.asarray(p_base),
        x_base=jnp.asarray(ic.x0),
        p_index=jnp.asarray([reg.index(n) for n in params], dtype=jnp.int32),
        x_index=jnp.asarray([reg.STATE_INDEX[n] for n in tuple(pressures) + anchored], dtype=jnp.int32),
        lower=jnp.asarray(np.concatenate([lo_p, lo_x, meas * (1 - ANCHOR_RANGE)])),
        upper=jnp.asarray(np.concatenate([hi_p, hi_x, meas * (1 + ANCHOR_RANGE)])),
        ts=jnp.asarray(ts, dtype=jnp.float64),
        out_index=jnp.asarray([model.OUTPUT_INDEX[n] for n in names_ch], dtype=jnp.int32),
        data=jnp.asarray(data),
        channel=jnp.asarray(channel, dtype=jnp.int32),
        taps=jnp.asarray(taps, dtype=jnp.int32),
        tap_weights=jnp.asarray(tap_weights),
        scale=jnp.asarray(scale),
        prior_index=jnp.asarray([names.index(v) for v in priors], dtype=jnp.int32),
        prior_mean=jnp.asarray([m for m, _ in priors.values()], dtype=jnp.float64),
        prior_weight=jnp.asarray([sigma / sd for _, sd in priors.values()], dtype=jnp.float64),
        noise_weighted=jnp.asarray(weights == "noise"),
        opts=opts,
        flows=cfg.initial_flows,
        p_pat=cfg.initial_p_pat,
        names=names,
        volumes=vols,
    )
    if pr.n_residuals <= pr.k:
        raise InputError(f"channels: {data.size} samples give {pr.n_residuals} residuals for {pr.k} unknowns; "
                         "a fit needs more residuals than unknowns")
    return pr, ic


def n_anchored(pr: Problem) -> int:
    """Unknowns anchored to a measurement (P_SAT(0), initial volumes): the last ones of ``z``."""
    return sum(1 for n in pr.names if n in reg.STATE_INDEX and n not in INITIAL_PRESSURE_START)


def truth_point(patient: Patient, pr: Problem) -> np.ndarray:
    """Scaled unknowns of a synthetic file's truth."""
    t = patient.truth
    th = np.array([t.parameters[n] if n in reg.BY_NAME else t.initial_state[n] for n in pr.names])
    return (th - np.asarray(pr.lower)) / np.asarray(pr.upper - pr.lower)
