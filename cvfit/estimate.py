"""Parameter estimation from one measured beat (paper sec. 2.2.2-2.3), pure JAX at its core.

**Unknowns.** ``z`` in [0, 1]^k: the estimated parameters and initial pressures min-max scaled
by their bounds (eq. 21), ``theta = lb + z (ub - lb)``. Adam works on ``z`` with projection onto
the box; L-BFGS and Levenberg-Marquardt (unconstrained solvers) work on ``u = logit(z)``, so
their iterates stay strictly inside the bounds.

**Residuals** (eq. 19-22): for each measured channel c, ``(y_c(t_i; theta) - yhat_c(t_i)) /
s_c``, the simulated beat started from the initial state built from the data
(:func:`initial_state`), with ``s_c`` the channel's stated noise SD (``--weights noise``: the
cost is the chi-square, its minimum the maximum-likelihood estimate) or its measured range
``max yhat_c - min yhat_c`` (``--weights range``: the study's sum of per-channel SSE of the
min-max scaled channels; :data:`RESIDUAL_WEIGHTS`). Cost = sum of squares; MSE = cost / number
of residuals.

**Derivatives.** :func:`residuals` is a ``jax.custom_jvp`` whose rule runs one forward-
sensitivity solve (:func:`cvfit.solve.beat_sensitivities`) along all k directions and returns
``J dz``; ``J`` depends only on the primal point, so ``jax.jacfwd``, ``jax.grad``, optax and
optimistix all get the error-controlled sensitivities instead of differentiating through the
adaptive solver.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import model, solve, uncertainty
from . import registry as reg
from .schema import InputError, Patient

#: Starting values of the estimated initial pressures: eq. 29's last four entries.
INITIAL_PRESSURE_START = {"P_PVN": 10.0, "P_SVN": 10.0, "P_PS": 25.0, "P_PAT": 25.0}

#: Rules for the pulmonary artery pressure at t = 0 (``--initial-p-pat``). ``tied`` (default):
#: P_PAT(0) = P_PS(0), one unknown reported as P_PS. At end-diastole the pulmonary valve has
#: been closed all diastole and the sinus, joined to the artery by R_PS and L_PS only (decay time
#: 2 L_PS / R_PS = 0.05 s), is in equilibrium with it: P_PS - P_PAT = R_PS Q_PS + L_PS dQ_PS/dt,
#: 0.002 mmHg at the healthy steady state. It is the pulmonary counterpart of the study's
#: P_AS(0) = P_SAT(0). With ``--params paper`` the unknowns are then table 4's 15 rows.
#: ``estimated``: P_PAT(0) is one more unknown (eq. 28 as written: 16; docs/model.md choice 19).
INITIAL_P_PAT = ("tied", "estimated")
_I_PS, _I_PAT = reg.STATE_INDEX["P_PS"], reg.STATE_INDEX["P_PAT"]

#: Rules for the arterial pressure at t = 0 (``--initial-p-sat``); P_AS(0) = P_SAT(0) under
#: both (the study's sec. 2.2.2). ``estimated`` (default): P_SAT(0) is an unknown, started at
#: the first P_SAT sample and bounded by it x (1 -+ INITIAL_P_SAT_RANGE) -- the channel's
#: samples, its first one included, are what fix it. ``measured``: held at the first sample (the
#: study's rule). The first sample carries the channel's noise, and the aortic valve opens when
#: P_lv reaches P_AS, so a P_AS(0) off by that noise moves the opening: at the truth of healthy
#: D2 seed 3 (first sample 2.11 mmHg high, 2.0 noise SDs) Q_ao's sample 10 misses by more
#: than 20 noise SDs and the cost is above 0.2; with P_SAT(0) estimated, at its true value, by
#: less than 5 and below 0.1 (tests/test_estimate.py; docs/model.md choice 22f).
INITIAL_P_SAT = ("estimated", "measured")
INITIAL_P_SAT_RANGE = 0.25
_I_SAT, _I_AS = reg.STATE_INDEX["P_SAT"], reg.STATE_INDEX["P_AS"]


def check_p_sat(rule: str) -> None:
    """InputError unless ``rule`` is one of :data:`INITIAL_P_SAT`."""
    if rule not in INITIAL_P_SAT:
        raise InputError(f"--initial-p-sat: unknown rule {rule!r}; choose one of {', '.join(INITIAL_P_SAT)}")


#: How each channel's residuals are scaled (``--weights``). ``noise``: divided by the channel's
#: stated ``noise_sd``, so the cost is the chi-square of the data and its minimum the maximum-
#: likelihood estimate under Gaussian noise. ``range``: divided by the channel's measured range
#: (max - min), the study's eq. 20 -- an unweighted sum over channels of different noise: on
#: healthy D2 P_SAT's noise SD is 0.026 of its range and the flows' 0.0024-0.0036 of theirs,
#: so against the flows the range cost gives the pressure channel 53-119x the weight the
#: likelihood gives it. ``auto`` (default): ``noise`` when every channel states ``noise_sd``,
#: else ``range`` (docs/model.md choice 23a).
RESIDUAL_WEIGHTS = ("auto", "noise", "range")


def check_weights(rule: str) -> None:
    """InputError unless ``rule`` is one of :data:`RESIDUAL_WEIGHTS`."""
    if rule not in RESIDUAL_WEIGHTS:
        raise InputError(f"--weights: unknown rule {rule!r}; choose one of {', '.join(RESIDUAL_WEIGHTS)}")


def resolve_weights(patient: Patient, rule: str) -> str:
    """``noise`` or ``range`` for this patient under ``rule`` (:data:`RESIDUAL_WEIGHTS`);
    ``noise`` needs every channel's ``noise_sd``."""
    check_weights(rule)
    missing = [n for n, c in patient.channels.items() if c.noise_sd is None]
    if rule == "auto":
        return "range" if missing else "noise"
    if rule == "noise" and missing:
        raise InputError(f"channels.{missing[0]}.noise_sd: required by --weights noise (the residuals are divided "
                         "by it); state it or use --weights range")
    return rule


def check_p_pat(rule: str) -> None:
    """InputError unless ``rule`` is one of :data:`INITIAL_P_PAT`."""
    if rule not in INITIAL_P_PAT:
        raise InputError(f"--initial-p-pat: unknown rule {rule!r}; choose one of {', '.join(INITIAL_P_PAT)}")


def initial_pressures(rule: str) -> tuple[str, ...]:
    """The initial pressures estimated under P_PAT(0) rule ``rule``."""
    check_p_pat(rule)
    return reg.TABLE4_INITIAL_PRESSURES if rule == "tied" else reg.PAPER_INITIAL_PRESSURES


class Problem(eqx.Module):
    """Everything the residual needs: arrays (shapes fix the compiled program) and the static
    solver options."""

    p_base: jax.Array  # (n_par,) full parameter vector: nominal + known + T
    x_base: jax.Array  # (14,) initial state from the data
    p_index: jax.Array  # (k_p,) positions of estimated parameters in p
    x_index: jax.Array  # (k_x,) positions of estimated initial states in x
    lower: jax.Array  # (k,) bounds of all estimated entries (parameters, then states)
    upper: jax.Array
    ts: jax.Array  # (n_t,) sample times
    out_index: jax.Array  # (d,) output index of each channel
    data: jax.Array  # (d, n_t)
    scale: jax.Array  # (d,) divisor of each channel's residuals: its noise_sd or its max - min (``weights``)
    opts: solve.SolverOptions = eqx.field(static=True, default=solve.SolverOptions())
    #: how Q_SAT(0), Q_PAT(0) are set: see :data:`INITIAL_FLOWS`
    flows: str = eqx.field(static=True, default="quasi-steady")
    #: P_PAT(0) rule (:data:`INITIAL_P_PAT`): ``tied`` sets P_PAT(0) = P_PS(0) in :func:`point`
    p_pat: str = eqx.field(static=True, default="tied")
    #: P_SAT(0) rule (:data:`INITIAL_P_SAT`): ``estimated`` puts P_SAT(0) in ``x_index`` after
    #: the initial pressures and before the volumes; :func:`point` sets P_AS(0) = P_SAT(0)
    p_sat: str = eqx.field(static=True, default="measured")
    #: initial chamber volumes estimated after the initial pressures (see
    #: :func:`estimated_volumes`); their entries are the last ones of ``x_index``
    volumes: tuple = eqx.field(static=True, default=())
    #: scalar measurements of estimated unknowns, as extra residuals
    #: ``prior_weight * (theta[prior_index] - prior_mean)`` (see :data:`INITIAL_VOLUMES`)
    prior_index: jax.Array = eqx.field(default_factory=lambda: jnp.zeros((0,), jnp.int32))
    prior_mean: jax.Array = eqx.field(default_factory=lambda: jnp.zeros((0,)))
    prior_weight: jax.Array = eqx.field(default_factory=lambda: jnp.zeros((0,)))
    #: whether ``scale`` is the channels' noise SDs (``--weights noise``) or their ranges: an
    #: array, not a static field, so that both passes of a noise-weighted fit
    #: (:func:`fit_problem`) run the same compiled programs
    noise_weighted: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(False))

    @property
    def weights(self) -> str:
        """``noise`` or ``range`` (:data:`RESIDUAL_WEIGHTS`, resolved)."""
        return "noise" if bool(self.noise_weighted) else "range"


#: Rules for the arterial flows at t = 0. ``quasi-steady`` (default): from the momentum equation
#: with dQ/dt = 0 at the current unknowns (:func:`cvfit.model.quasi_steady_arterial_flows`).
#: ``paper``: mean flows SV / T (sec. 2.2.2), which at the healthy steady state are 22 % (Q_SAT)
#: and 226 % (Q_PAT) above the true t = 0 flows (docs/model.md choice 22a).
INITIAL_FLOWS = ("quasi-steady", "paper")


def check_flows(flows: str) -> None:
    """InputError unless ``flows`` is one of :data:`INITIAL_FLOWS`."""
    if flows not in INITIAL_FLOWS:
        raise InputError(f"--initial-flows: unknown rule {flows!r}; choose one of {', '.join(INITIAL_FLOWS)}")


#: Rules for the chamber volumes at t = 0 (``--initial-volumes``). ``estimated`` (default): each
#: chamber's V(0) taken from a channel's first sample is an unknown -- the channel's samples,
#: its first one included, are what fix it. One taken from a scalar (``EDV_lv``, ...) is an
#: unknown too when the scalar's SD is stated and every channel states ``noise_sd``: the scalar
#: then enters the cost as one more residual, ``sigma * (V(0) - scalar) / sd_scalar``, with
#: ``sigma`` the RMS of the channels' noise SDs in scaled units (so it weighs as one sample of
#: the same noise would); otherwise it stays at the scalar. Estimated volumes start at their
#: measured value and are bounded by it x (1 -+ INITIAL_VOLUME_RANGE). ``measured``: every V(0)
#: is held at the data's value (the study's sec. 2.2.2).
INITIAL_VOLUMES = ("estimated", "measured")
INITIAL_VOLUME_RANGE = 0.25
CHAMBERS = ("V_la", "V_lv", "V_ra", "V_rv")


def check_volumes(volumes: str) -> None:
    """InputError unless ``volumes`` is one of :data:`INITIAL_VOLUMES`."""
    if volumes not in INITIAL_VOLUMES:
        raise InputError(f"--initial-volumes: unknown rule {volumes!r}; choose one of {', '.join(INITIAL_VOLUMES)}")


def estimated_volumes(patient: Patient, source: dict, volumes: str, stated) -> tuple[tuple[str, ...], dict]:
    """The initial chamber volumes that rule ``volumes`` makes unknowns, given where each came
    from (``InitialState.source``) and the channels' stated noise (:func:`stated_noise`, None
    when not all state one), and {volume: (scalar value, scalar SD)} for those measured by a
    scalar (the extra residuals)."""
    check_volumes(volumes)
    if volumes == "measured":
        return (), {}
    out, priors = [], {}
    for v in CHAMBERS:
        if source[v].startswith("channels."):
            out.append(v)
        elif source[v].startswith("scalars."):
            sc = source[v].removeprefix("scalars.")
            sd = patient.scalar_noise_sd.get(sc)
            if stated is not None and sd is not None:
                out.append(v)
                priors[v] = (float(patient.scalars[sc]), float(sd))
    return tuple(out), priors


def unknown_names(params, pr: Problem) -> tuple[str, ...]:
    """Names of the unknowns of problem ``pr`` (built for ``params``) in ``z`` order:
    parameters, the estimated initial pressures, P_SAT(0) where estimated, then the estimated
    initial volumes."""
    return tuple(params) + initial_pressures(pr.p_pat) + anchored(pr)


def anchored(pr: Problem) -> tuple[str, ...]:
    """The unknowns anchored to a measurement, the last ones of ``z``: P_SAT(0) where estimated,
    then the estimated initial volumes. Every start puts them at their measured value."""
    return (("P_SAT",) if pr.p_sat == "estimated" else ()) + tuple(pr.volumes)


def volumes_fixed(pr: Problem) -> Problem:
    """The same problem with every initial volume held at its measured value (stage 1 of a fit
    with estimated volumes)."""
    k = pr.lower.shape[0] - len(pr.volumes)
    nx = pr.x_index.shape[0] - len(pr.volumes)
    return dataclasses.replace(pr, x_index=pr.x_index[:nx], lower=pr.lower[:k], upper=pr.upper[:k], volumes=(),
                               prior_index=pr.prior_index[:0], prior_mean=pr.prior_mean[:0],
                               prior_weight=pr.prior_weight[:0])


def range_weighted(pr: Problem) -> Problem:
    """The same problem with each channel's residuals divided by its measured range instead of
    its noise SD (``--weights range``, the study's eq. 20), a volume scalar's residual weighted
    as one sample of that noise (:data:`INITIAL_VOLUMES`): what :func:`build_problem` returns
    with ``weights="range"``. The problem itself if it is range-weighted already."""
    if pr.weights == "range":
        return pr
    rng = jnp.max(pr.data, axis=1) - jnp.min(pr.data, axis=1)
    sigma = jnp.sqrt(jnp.mean((pr.scale / rng) ** 2))  # the channels' noise SDs in range units, RMS
    return dataclasses.replace(pr, scale=rng, noise_weighted=jnp.asarray(False), prior_weight=pr.prior_weight * sigma)


def n_residuals(pr: Problem) -> int:
    """Length of the residual vector: every channel sample, then the scalar residuals."""
    return int(pr.data.size + pr.prior_index.shape[0])


def point(z, pr: Problem, x_base=None):
    """(p, x0) for scaled unknowns ``z`` (and the data-derived initial state ``x_base``, by
    default the problem's)."""
    theta = pr.lower + z * (pr.upper - pr.lower)
    kp = pr.p_index.shape[0]
    p = pr.p_base.at[pr.p_index].set(theta[:kp])
    x0 = (pr.x_base if x_base is None else x_base).at[pr.x_index].set(theta[kp:])
    if pr.p_pat == "tied":
        x0 = x0.at[_I_PAT].set(x0[_I_PS])
    x0 = x0.at[_I_AS].set(x0[_I_SAT])  # P_AS(0) = P_SAT(0), sec. 2.2.2 (a no-op when held)
    if pr.flows == "quasi-steady":
        x0 = model.quasi_steady_arterial_flows(x0, p)
    return p, x0


def _scaled_residuals(ys, pr: Problem, z):
    sim = ys[:, pr.out_index].T  # (d, n_t)
    theta = pr.lower + z * (pr.upper - pr.lower)
    prior = pr.prior_weight * (theta[pr.prior_index] - pr.prior_mean)
    return jnp.concatenate([((sim - pr.data) / pr.scale[:, None]).ravel(), prior])


def _prior_jacobian(pr: Problem, k: int):
    """d (scalar residuals) / d z: (m, k)."""
    m = pr.prior_index.shape[0]
    rows = jnp.zeros((m, k)).at[jnp.arange(m), pr.prior_index].set(1.0)
    return rows * (pr.prior_weight * (pr.upper - pr.lower)[pr.prior_index])[:, None]


def _directions(z, pr: Problem):
    """Tangents (dx0 (k, 14), dp (k, n_par)) of the unknowns: the Jacobian of :func:`point`
    (the initial state can depend on parameters, through the quasi-steady flows)."""
    dp, dx0 = jax.jacfwd(point)(z, pr)
    return dx0.T, dp.T


def _ok(result, r):
    """Residuals, or inf where the solve failed (so line searches reject the point)."""
    return jnp.where(result == 0, r, jnp.inf)


@jax.custom_jvp
def residuals(z, pr: Problem):
    """Scaled residual vector (d * n_t,) at scaled unknowns ``z``."""
    p, x0 = point(z, pr)
    tr = solve.beat(x0, p, pr.ts, pr.opts)
    return _ok(tr.result, _scaled_residuals(tr.ys, pr, z))


def residuals_and_jacobian(z, pr: Problem):
    """(r, J): residuals and their Jacobian d r / d z (d * n_t, k) from one sensitivity solve
    (:func:`jacobians_at` with no extra directions); J is zero where the solve failed."""
    _, r, J, _, result = jacobians_at(z, pr, jnp.zeros((0, len(reg.STATES))))
    return r, jnp.where(result == 0, J, 0.0)


@residuals.defjvp
def _residuals_jvp(primals, tangents):
    z, pr = primals
    dz, _ = tangents  # the problem data are never differentiated
    r, J = residuals_and_jacobian(z, pr)
    return r, J @ dz


def cost(z, pr: Problem):
    r = residuals(z, pr)
    return jnp.sum(r * r)


#: Tolerance of the plain solves that compare costs with a fit's (:func:`accurate_cost`),
#: relative to the fit's own. A plain solve at the fit's tolerance does not control the error
#: of the sensitivities, and its steps are fewer than the sensitivity solve's: on aortic
#: stenosis D2 seed 7 (noise weights) at the lm estimate, 927 steps and cost 431.94 at rtol =
#: atol = 1e-6, against 428.28 from the sensitivity solve the fit's cost comes from and 428.264 /
#: 428.267 from plain solves at 1e-8 / 1e-10 (at the truth: 448.59 against 447.61, 447.57,
#: 447.58) -- 0.9 % off, nine times the coordinate scan's threshold. At 1e-8: 1,897 steps, 19 ms
#: against 8 ms.
PLAIN_TOL_FACTOR = 1e-2


def accurate_cost(z, pr: Problem):
    """:func:`cost` from a plain solve at :data:`PLAIN_TOL_FACTOR` times the problem's
    tolerances, so that it agrees with the cost of the sensitivity solve a fit reports (to
    ~1e-4 relative where the plain solve at the fit's tolerance is off by up to ~1e-2)."""
    o = pr.opts
    return cost(z, dataclasses.replace(pr, opts=o._replace(rtol=o.rtol * PLAIN_TOL_FACTOR,
                                                             atol=o.atol * PLAIN_TOL_FACTOR)))


#: The accurate cost jitted once, shared by :func:`truth_cost` and :func:`coordinate_scan`.
_COST = jax.jit(accurate_cost)


# --------------------------------------------------------------------------------------------
# Building the problem from a patient file (the edge: plain numpy and clear errors)


class InitialState(NamedTuple):
    x0: np.ndarray
    source: dict[str, str]  # state -> where its value came from
    #: measurement errors of the data-derived states: (direction in state space, SD); a source
    #: without a stated SD (channel ``noise_sd`` / ``scalar_noise_sd``) is not listed.
    errors: list


def initial_state(patient: Patient, flows: str = "quasi-steady") -> InitialState:
    """Initial conditions from the measurements (paper sec. 2.2.2).

    Chamber volumes: first sample of their channel, else the scalar at t = 0. P_AS = P_SAT =
    first arterial pressure sample. Q_AS, Q_PS: first aortic / pulmonary valve flow sample, else
    0 (t = 0 is end-diastole: the semilunar valves are closed). Q_SAT, Q_PAT: with ``flows =
    "quasi-steady"`` they follow the unknowns (:func:`point`) and need no input here; with
    ``"paper"`` Q_SAT = SV_lv / T and Q_PAT = SV_rv / T, SV from the scalar, else the integral of
    the valve flow channel, else the ventricular volume channel's range. The four
    venous/pulmonary initial pressures are estimated; their starting values are eq. 29's (10,
    10, 25, 25 mmHg)."""
    check_flows(flows)
    ch, sc, T = patient.channels, patient.scalars, patient.heart_period
    ssd = patient.scalar_noise_sd
    x, src, errors = {}, {}, []

    def first(name):
        return float(ch[name].values[0])

    def error(states, sd):
        if sd is not None:
            d = np.zeros(len(reg.STATES))
            d[[reg.STATE_INDEX[s] for s in states]] = 1.0
            errors.append((d, float(sd)))

    if "P_SAT" not in ch:
        raise InputError("channels: P_SAT (arterial pressure) is required: it sets P_AS and P_SAT at t = 0")
    x["P_SAT"] = x["P_AS"] = first("P_SAT")
    src["P_SAT"] = src["P_AS"] = "channels.P_SAT[0]"
    error(("P_SAT", "P_AS"), ch["P_SAT"].noise_sd)
    for state, scalar in (("V_lv", "EDV_lv"), ("V_la", "V_la_ed"), ("V_rv", "EDV_rv"), ("V_ra", "V_ra_ed")):
        if state in ch:
            x[state], src[state] = first(state), f"channels.{state}[0]"
            error((state,), ch[state].noise_sd)
        elif scalar in sc:
            x[state], src[state] = float(sc[scalar]), f"scalars.{scalar}"
            error((state,), ssd.get(scalar))
        else:
            raise InputError(f"scalars: {scalar} is required (no {state} channel to take {state}(0) from)")
    for state, valve in (("Q_AS", "Q_ao"), ("Q_PS", "Q_po")):
        if valve in ch:
            x[state], src[state] = first(valve), f"channels.{valve}[0]"
            error((state,), ch[valve].noise_sd)
        else:
            x[state], src[state] = 0.0, f"0 (no {valve} channel; valve closed at end-diastole)"
    for state, scalar, valve, vol in (("Q_SAT", "SV_lv", "Q_ao", "V_lv"), ("Q_PAT", "SV_rv", "Q_po", "V_rv")):
        if flows == "quasi-steady":
            up, dn, rs = ("P_SAT", "P_SVN", "R_SAT + R_SAR + R_SCP") if state == "Q_SAT" else ("P_PAT", "P_PVN", "R_PAT + R_PAR + R_PCP")
            x[state], src[state] = 0.0, f"quasi-steady: ({up} - {dn}) / ({rs}) at the unknowns"
            continue
        if scalar in sc:
            sv, how = float(sc[scalar]), f"scalars.{scalar} / T"
            sd = ssd.get(scalar)
        elif valve in ch:
            c = ch[valve]
            sv, how = float(np.sum(c.values) * (T / len(c.values))), f"integral of channels.{valve} / T"
            sd = None if c.noise_sd is None else c.noise_sd * T / np.sqrt(len(c.values))
        elif vol in ch:
            sv, how = float(np.ptp(ch[vol].values)), f"range of channels.{vol} / T"
            sd = None if ch[vol].noise_sd is None else np.sqrt(2.0) * ch[vol].noise_sd
        else:
            raise InputError(f"scalars: {scalar} is required (no {valve} or {vol} channel to derive it from)")
        x[state], src[state] = sv / T, how
        error((state,), None if sd is None else sd / T)
    for state, v in INITIAL_PRESSURE_START.items():
        x[state], src[state] = v, "estimated (start: eq. 29)"
    return InitialState(np.array([x[s] for s in reg.STATES]), src, errors)


#: Step limit of a solve inside a fit. A beat takes ~1,000-2,500 steps; a trial point of a line
#: search or trust region that needs 20x that is rejected as a failed solve instead of costing
#: seconds (the general limit, ``SolverOptions.max_steps``, is 200,000).
ESTIMATE_MAX_STEPS = 50_000


def stated_noise(patient: Patient, scale) -> np.ndarray | None:
    """Each channel's stated noise SD in scaled residual units (noise_sd / scale), or None
    unless every channel states one."""
    chans = list(patient.channels.values())
    if any(c.noise_sd is None for c in chans):
        return None
    return np.array([c.noise_sd for c in chans]) / np.asarray(scale)


def scalar_residual_sd(stated: np.ndarray) -> float:
    """Noise SD of a scalar residual in scaled units: the RMS of the channels' stated SDs (the
    scalar is weighted to count as one sample of that noise, :data:`INITIAL_VOLUMES`)."""
    return float(np.sqrt(np.mean(np.asarray(stated) ** 2)))


def build_problem(patient: Patient, params, opts: solve.SolverOptions = solve.SolverOptions(),
                  flows: str = "quasi-steady", volumes: str = "estimated",
                  p_pat: str = "tied", p_sat: str = "estimated", weights: str = "auto") -> tuple[Problem, InitialState]:
    """The least-squares problem and the data-derived initial state. An estimated initial
    volume's or P_SAT(0)'s measurement error leaves ``InitialState.errors`` (it is no longer a
    fixed input). ``weights``: :data:`RESIDUAL_WEIGHTS`."""
    pressures = initial_pressures(p_pat)
    check_p_sat(p_sat)
    weights = resolve_weights(patient, weights)
    names_ch = list(patient.channels)
    t0 = patient.channels[names_ch[0]].t
    for n in names_ch[1:]:
        if patient.channels[n].t != t0:
            raise InputError(f"channels.{n}.t: all channels must share one set of sample times (those of {names_ch[0]})")
    for n in params:
        if n not in reg.BY_NAME:
            raise InputError(f"--params: unknown parameter {n!r}")
        if n in patient.known_parameters:
            raise InputError(f"--params: {n} is in the patient's known_parameters and cannot be estimated")
        if n == "T":
            raise InputError("--params: T is the measured heart period, not an estimated parameter")
    if len(set(params)) != len(params):
        raise InputError("--params: a parameter is listed twice")
    data = np.array([patient.channels[n].values for n in names_ch], dtype=float)
    rng = data.max(axis=1) - data.min(axis=1)
    for n, s in zip(names_ch, rng):  # noise weights too: their first pass is range-weighted (fit_problem)
        if not s > 0:
            raise InputError(f"channels.{n}.values: constant channel (max = min) cannot be min-max scaled")
    scale = np.array([patient.channels[n].noise_sd for n in names_ch], dtype=float) if weights == "noise" else rng
    ic = initial_state(patient, flows)
    stated = stated_noise(patient, scale)
    vols, priors = estimated_volumes(patient, ic.source, volumes, stated)
    if vols:
        iv = [reg.STATE_INDEX[v] for v in vols]
        ic = ic._replace(errors=[(d, sd) for d, sd in ic.errors if not np.any(d[iv])],
                         source={**ic.source, **{v: f"estimated (start and bounds: {ic.source[v]} x (1 -+ "
                                                    f"{INITIAL_VOLUME_RANGE:g})"
                                                    + (f"; {ic.source[v]} is a residual, SD {priors[v][1]:g} mL)"
                                                       if v in priors else ")") for v in vols}})
    sat = ("P_SAT",) if p_sat == "estimated" else ()
    if sat:
        ic = ic._replace(errors=[(d, sd) for d, sd in ic.errors if not d[_I_SAT]],
                         source={**ic.source, "P_SAT": f"estimated (start and bounds: {ic.source['P_SAT']} x (1 -+ "
                                                       f"{INITIAL_P_SAT_RANGE:g}); --initial-p-sat)",
                                 "P_AS": "tied: = P_SAT(0)"})
    if p_pat == "tied":
        ic = ic._replace(source={**ic.source, "P_PAT": "tied: = P_PS(0) (estimated; --initial-p-pat)"})
    opts = opts._replace(max_steps=min(opts.max_steps, ESTIMATE_MAX_STEPS))
    p = reg.vector({**patient.known_parameters, "T": patient.heart_period})
    lo_p, hi_p = reg.bounds(params)
    lo_x, hi_x = reg.initial_pressure_bounds(pressures)
    v_meas = np.array([ic.x0[reg.STATE_INDEX[v]] for v in vols])  # > 0: the schema checks volumes
    s_meas = np.array([ic.x0[_I_SAT] for _ in sat])
    if sat and not s_meas[0] > 0:
        raise InputError(f"channels.P_SAT.values: the first sample ({s_meas[0]:g} mmHg) must be > 0 to bound "
                         "P_SAT(0) by it (--initial-p-sat estimated); use --initial-p-sat measured")
    lo_x = np.concatenate([lo_x, s_meas * (1 - INITIAL_P_SAT_RANGE), v_meas * (1 - INITIAL_VOLUME_RANGE)])
    hi_x = np.concatenate([hi_x, s_meas * (1 + INITIAL_P_SAT_RANGE), v_meas * (1 + INITIAL_VOLUME_RANGE)])
    names = tuple(params) + pressures + sat + vols
    prior_index = np.array([names.index(v) for v in priors], dtype=np.int32)
    prior_mean = np.array([m for m, _ in priors.values()])
    prior_weight = np.array([scalar_residual_sd(stated) / sd for _, sd in priors.values()])
    pr = Problem(
        p_base=jnp.asarray(p),
        x_base=jnp.asarray(ic.x0),
        p_index=jnp.asarray([reg.index(n) for n in params], dtype=jnp.int32),
        x_index=jnp.asarray([reg.STATE_INDEX[n] for n in pressures + sat + vols], dtype=jnp.int32),
        lower=jnp.asarray(np.concatenate([lo_p, lo_x])),
        upper=jnp.asarray(np.concatenate([hi_p, hi_x])),
        ts=jnp.asarray(t0, dtype=jnp.float64),
        out_index=jnp.asarray([model.OUTPUT_INDEX[n] for n in names_ch], dtype=jnp.int32),
        data=jnp.asarray(data),
        scale=jnp.asarray(scale),
        opts=opts,
        flows=flows,
        p_pat=p_pat,
        p_sat=p_sat,
        volumes=vols,
        prior_index=jnp.asarray(prior_index),
        prior_mean=jnp.asarray(prior_mean),
        prior_weight=jnp.asarray(prior_weight),
        noise_weighted=jnp.asarray(weights == "noise"),
    )
    return pr, ic


def truth_point(patient: Patient, pr: Problem, params) -> np.ndarray:
    """Scaled unknowns of a synthetic file's truth (its parameters, initial pressures and, where
    estimated, initial volumes): where a fit would ideally end."""
    names = unknown_names(params, pr)
    t = np.array([patient.truth.parameters[n] if i < len(params) else patient.truth.initial_state[n]
                  for i, n in enumerate(names)])
    return (t - np.asarray(pr.lower)) / np.asarray(pr.upper - pr.lower)


def truth_cost(patient: Patient, pr: Problem, params) -> float:
    """The cost (eq. 19-22) at a synthetic file's truth (:func:`truth_point`), one plain solve
    at the tighter tolerance of :func:`accurate_cost`.
    A fit that ends above it is in a local minimum or unfinished; below it, the rest of its
    error is the noise's. Jitted, as the fits' costs are: on healthy D2 seed 0 the un-jitted
    value paper_tables stored before ``--refresh-truth-costs`` was 0.067740, this one 0.067633
    (1.6e-3 relative), the adaptive solve turning round-off in the initial state into a
    different step sequence."""
    return float(_COST(jnp.asarray(truth_point(patient, pr, params)), pr))


def start_point(pr: Problem, params, how: str, seed: int | None) -> np.ndarray:
    """Scaled starting point: ``nominal`` (registry values; eq. 29's initial pressures), ``mid``
    (the middle of every bound), or ``random`` (uniform in [0.2, 0.8] per entry, seeded).
    The unknowns anchored to a measurement (:func:`anchored`: P_SAT(0), initial volumes) start
    at their measured value (z = 0.5) whatever the rule."""
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    k = lo.size
    nv = len(anchored(pr))
    if how == "nominal":
        theta = np.array([reg.BY_NAME[n].nominal for n in params]
                         + [INITIAL_PRESSURE_START[n] for n in initial_pressures(pr.p_pat)]
                         + [0.5 * (lo[i] + hi[i]) for i in range(k - nv, k)])
        z = (theta - lo) / (hi - lo)
    elif how == "mid":
        z = np.full(k, 0.5)
    elif how == "random":
        z = np.random.default_rng(seed).uniform(0.2, 0.8, size=k)
    else:
        raise InputError(f"--start: unknown start {how!r}; choose nominal, mid or random")
    z[k - nv:] = 0.5
    return np.clip(z, Z_EPS, 1 - Z_EPS)


#: Scaled unknowns are kept in [Z_EPS, 1 - Z_EPS] so that logit(z) is finite.
Z_EPS = 1e-6


# --------------------------------------------------------------------------------------------
# The whole estimate, as a JSON-ready dict (what ``cvfit estimate`` writes)


def default_parameters() -> tuple[str, ...]:
    """The subset ``cvfit sensitivity`` selects for the healthy nominal case (its default run),
    stored in ``cvfit/default_subset.json`` by ``python -m cvfit.estimate --write-default-subset``
    and checked against a fresh analysis by the tests."""
    import json
    from importlib import resources

    return tuple(json.loads(resources.files("cvfit").joinpath("default_subset.json").read_text())["subset"])


def _finite_or_none(v):
    v = float(v)
    return v if np.isfinite(v) else None


def jacobians_at(z, pr: Problem, ic_dirs):
    """One sensitivity solve at the estimate along the k unknowns *and* m fixed initial-state
    directions ``ic_dirs`` (m, 14): the sampled outputs, the residuals, ``J`` (n, k) and
    ``J_ic`` (n, m), and the solver's result code."""
    p, x0 = point(z, pr)
    dx0, dp = _directions(z, pr)
    # a fixed input's error moves x0 directly and through the quasi-steady flows
    ic_dirs = jax.vmap(lambda d: jax.jvp(lambda xb: point(z, pr, xb)[1], (pr.x_base,), (d,))[1])(ic_dirs)
    k, m = dx0.shape[0], ic_dirs.shape[0]
    DX0 = jnp.concatenate([dx0, ic_dirs])
    DP = jnp.concatenate([dp, jnp.zeros((m, pr.p_base.shape[0]))])
    sr = solve.beat_sensitivities(x0, p, DX0, DP, pr.ts, pr.opts)
    r = _ok(sr.result, _scaled_residuals(sr.ys, pr, z))
    J = (sr.dys[:, :, pr.out_index] / pr.scale).transpose(2, 0, 1).reshape(-1, k + m)
    Jp = _prior_jacobian(pr, k)  # the scalar residuals: fixed inputs do not move them
    return (sr.ys, r, jnp.concatenate([J[:, :k], Jp]),
            jnp.concatenate([J[:, k:], jnp.zeros((Jp.shape[0], m))]), sr.result)


def residual_channels(patient: Patient, pr: Problem):
    """(stated noise SD per channel in scaled units, the scalar residuals' appended -- None
    unless every channel states one; the channel of each residual). Each scalar residual is a
    channel of its own."""
    d, n_t = pr.data.shape
    m = pr.prior_index.shape[0]
    stated = stated_noise(patient, pr.scale)
    if stated is not None:
        stated = np.concatenate([stated, np.full(m, scalar_residual_sd(stated))])
    return stated, np.concatenate([np.repeat(np.arange(d), n_t), d + np.arange(m)])


def at_estimate(patient: Patient, pr: Problem, names, theta, z, ic: InitialState):
    """Outputs at the estimate and its confidence intervals / identifiability
    (:mod:`cvfit.uncertainty`), including the error of the measured initial state where its SDs
    are known -- all from one sensitivity solve. Returns (ys (n_t, n_out), Uncertainty)."""
    dirs = np.array([d for d, _ in ic.errors]).reshape(-1, len(reg.STATES))
    ys, r, J, J_ic, result = jax.jit(jacobians_at)(jnp.asarray(z), pr, jnp.asarray(dirs))
    solve.check(result, "model solve at the estimate")
    sd_ic = np.array([sd for _, sd in ic.errors])
    stated, channel_of = residual_channels(patient, pr)
    unc = uncertainty.analyse(list(names), np.asarray(theta), np.asarray(pr.lower), np.asarray(pr.upper),
                              np.asarray(z), np.asarray(J), np.asarray(r), channel_of, stated,
                              J_nuisance=np.asarray(J_ic), sd_nuisance=sd_ic)
    return np.asarray(ys), unc


#: How a fit treats the atrioventricular valves at t = 0 (``--valve-check``, docs/model.md 22d).
#: t = 0 is the onset of ventricular activation, end-diastole, when the mitral and tricuspid
#: valves close: at the healthy truth the tricuspid is still open by 0.013 mmHg, carrying
#: 45.8 mL/s. Whether it is open at t = 0 is set by the initial atrial volume (a 3 % change of
#: V_ra(0) moves P_ra(0) by 0.33 mmHg), and a fit can end with it closed, the model's first
#: Q_ti sample 0 against ~44 mL/s measured (about 18 noise SDs): on healthy D2, 20 of 50 lm fits
#: from `mid` did, 7 of them above the truth's cost (of 9 such fits in all), and their
#: right-heart initial state is biased (P_SVN +2.7 %; benchmarks/valve_t0.py). ``repair``
#: (default): when the model's t = 0 flow of a valve with a flow channel misses the channel's
#: first sample by more than VALVE_T0_LIMIT noise SDs and its atrium's V(0) is estimated, set
#: that V(0) so that the valve law gives the measured flow (closed form), refit from there with
#: the method's last stage and keep the lower cost. ``report``: only report the check.
VALVE_CHECKS = ("repair", "report")
#: Misfit of a valve's t = 0 flow, in noise SDs, above which ``repair`` refits. Noise alone
#: exceeds 4 SDs with probability 6e-5; a needless refit costs time, never the estimate (the
#: lower cost is kept).
VALVE_T0_LIMIT = 4.0
#: (flow channel, valve, upstream chamber, downstream chamber): the atrioventricular valves.
_AV_VALVES = (("Q_mi", "mi", "la", "lv"), ("Q_ti", "ti", "ra", "rv"))
_CH_POS = {"lv": 0, "la": 1, "rv": 2, "ra": 3}  # order of model.pressures_and_flows' pressures
_VALVES = ("mi", "ao", "ti", "po")  # order of its valve flows


def check_valve_check(rule: str) -> None:
    """InputError unless ``rule`` is one of :data:`VALVE_CHECKS`."""
    if rule not in VALVE_CHECKS:
        raise InputError(f"--valve-check: unknown rule {rule!r}; choose one of {', '.join(VALVE_CHECKS)}")


def av_pressure_differences(p, x0) -> dict[str, float]:
    """Upstream - downstream pressure of each atrioventricular valve at t = 0 [mmHg] (> 0: open)
    for parameters ``p`` and initial state ``x0``."""
    P_ch, _ = model.pressures_and_flows(0.0, x0, p)
    return {v: float(P_ch[_CH_POS[up]] - P_ch[_CH_POS[down]]) for _, v, up, down in _AV_VALVES}


def valve_checks(patient: Patient, pr: Problem, z) -> list[dict]:
    """The model's atrioventricular valve flows at t = 0 against each flow channel's first
    sample: ``misfit_sd`` = (model - measured) / noise SD, the SD the channel states, else the
    RMS of the channel's residuals at ``z`` (one solve; None if that is 0); ``dp_mmHg``: the
    valve's pressure difference (:func:`av_pressure_differences`). ``repairable``: the atrium's
    V(0) is an unknown. Channels sampled from t > 0 are not checked."""
    names_ch = list(patient.channels)
    todo = [v for v in _AV_VALVES if v[0] in patient.channels and patient.channels[v[0]].t[0] == 0.0]
    if not todo:
        return []
    p, x0 = point(jnp.asarray(z), pr)
    _, F = model.pressures_and_flows(0.0, x0, p)
    dp = av_pressure_differences(p, x0)
    r = None
    out = []
    for chan, valve, up, down in todo:
        c = patient.channels[chan]
        q_model = float(F[_VALVES.index(valve)])
        sd = c.noise_sd
        how = "stated noise_sd"
        if sd is None:
            if r is None:
                r = np.asarray(jax.jit(residuals)(jnp.asarray(z), pr))
            i = names_ch.index(chan)
            n_t = pr.data.shape[1]
            sd = float(np.sqrt(np.mean(r[i * n_t:(i + 1) * n_t] ** 2)) * float(pr.scale[i]))
            how = "RMS of the channel's residuals"
        out.append({"valve": valve, "channel": chan, "model_flow": q_model, "dp_mmHg": dp[valve],
                    "measured": float(c.values[0]),
                    "noise_sd": sd, "noise_sd_from": how,
                    "misfit_sd": (q_model - float(c.values[0])) / sd if sd > 0 else None,
                    "atrium": f"V_{up}", "ventricle": f"V_{down}", "repairable": f"V_{up}" in pr.volumes})
    return out


def valve_repaired(pr: Problem, z, check: dict, through: str = "atrium") -> np.ndarray:
    """``z`` with the atrium's V(0) set so that the valve law at t = 0 gives the measured flow
    ``q``: ``P_a(0) = P_v(0) + dP``, ``dP = (q / (CQ AR_max))^2`` for ``q >= 0``, ``-(q / (CQ
    AR_min))^2`` for a leaking valve (AR_min > 0), and for a competent one (no backward flow)
    the present pressure difference mirrored to the closed side; then ``V_a(0) = V_a0 + (P_a(0)
    - P_0) / e_a(0)`` (eq. 1, linear in V_a), clipped to its bounds. ``through="ventricle"``
    sets the ventricle's V(0) instead, ``P_v(0) = P_a(0) - dP`` (a profile point that holds the
    atrium's V(0): :func:`valve_repair_point`). (The exact square root is inverted; the model's
    regularised one differs by < (delta / dP)^2 / 4.)"""
    z = np.array(z, dtype=float)
    p, x0 = point(jnp.asarray(z), pr)
    P_ch, _ = model.pressures_and_flows(0.0, x0, p)
    e = np.asarray(model.elastances(0.0, p))
    valve, up = check["valve"], check["atrium"][2:]
    down = next(d for _, v, _, d in _AV_VALVES if v == valve)
    ia, iv = _CH_POS[up], _CH_POS[down]
    P = lambda n: float(p[reg.index(n)])
    q, cq = check["measured"], P(f"CQ_{valve}")
    if q >= 0:
        dp = (q / (cq * P(f"AR_{valve}_max"))) ** 2
    elif P(f"AR_{valve}_min") > 0:
        dp = -((q / (cq * P(f"AR_{valve}_min"))) ** 2)
    else:
        dp = -abs(av_pressure_differences(p, x0)[valve])
    if through == "atrium":
        V, name = P(f"V_{up}0") + (float(P_ch[iv]) + dp - P("P_0")) / e[ia], check["atrium"]
    else:
        V, name = P(f"V_{down}0") + (float(P_ch[ia]) - dp - P("P_0")) / e[iv], f"V_{down}"
    j = pr.lower.shape[0] - len(pr.volumes) + pr.volumes.index(name)  # volumes come last in z
    lo, hi = float(pr.lower[j]), float(pr.upper[j])
    z[j] = np.clip((V - lo) / (hi - lo), Z_EPS, 1 - Z_EPS)
    return z


def valve_repair_start(pr: Problem, z, checks: list[dict], held: int | None = None):
    """The checks (:func:`valve_checks`) that call for the repair -- misfit above
    :data:`VALVE_T0_LIMIT`, and a V(0) to set -- and ``z`` with each of them repaired by
    :func:`valve_repaired` (None when there are none): through the atrium's V(0) where it is an
    unknown (``repairable``). ``held``: the index of the unknown a profile or check point holds
    (:func:`valve_repair_point`); its V(0) is never set, and where it is the atrium's the
    ventricle's is set instead (the valve law fixes their pressure difference, not which of the
    two moves)."""
    k = pr.lower.shape[0]
    free = lambda name: name in pr.volumes and k - len(pr.volumes) + pr.volumes.index(name) != held  # noqa: E731
    todo = []
    for c in checks:
        if c["misfit_sd"] is None or abs(c["misfit_sd"]) <= VALVE_T0_LIMIT:
            continue
        through = "atrium" if free(c["atrium"]) else "ventricle" if held is not None and free(c["ventricle"]) else None
        if through is not None:
            todo.append(c)
            z = valve_repaired(pr, z, c, through)
    return todo, (z if todo else None)


def valve_repair_point(patient: Patient, pr: Problem, z, i: int):
    """The valve repair of a profile or check point (:func:`cvfit.profile.point_rise`), where
    ``pr`` holds unknown ``i``: :func:`valve_repair_start`'s start at the point's end ``z`` with
    ``held=i`` (through the atrium's V(0), or the ventricle's where the atrium's is held), None
    where no valve calls for it or neither V(0) is a free unknown. On the stored lm D2 / D3 fits
    the ``check`` rule's point fits from the estimate shut the tricuspid at t = 0 at 133 of 168
    and 128 of 128 ends where the cost jumped (rises 310-418); from the atrium's repair, those not
    held at V_ra rose 3.75-4.18 and 3.82-3.89 (``benchmarks/results/check_jumps_D*_lm.md``); held
    at V_ra, healthy D2 seed 0's two ends rose 332.3 / 351.1 without a repair and 3.87 / 3.83 from
    V_rv's (``profile_check_D2_lm_point-repair_wide-again.json``)."""
    return valve_repair_start(pr, z, valve_checks(patient, pr, z), held=i)[1]


#: Coordinate scan after the fit (``--scan``, docs/model.md 22e). The cost has cliffs where a
#: valve opens or closes across a sample time: one flow sample jumps between ~0 and the
#: opening flow. A fit can stop on a plateau beside one: on healthy D2 seed 6, lm and adam-lbfgs
#: ended at cost 0.1058 with the model's tricuspid opening after t = 0.38 s, sample 38 of Q_ti
#: missing by 57 noise SDs, while R_PAT alone at a lower value gives 0.0692, and refitted from
#: there 0.0685 (the truth's: 0.0981). Each unknown in turn is set to SCAN_POINTS values spread
#: over its bounds, the others held (k x SCAN_POINTS plain solves); where the best such point
#: is lower than the estimate by more than SCAN_GAIN relative, the method's last stage refits
#: from it and the lower cost is kept, up to SCAN_ROUNDS times.
SCAN_POINTS = 16
#: Relative gain a scan point needs to start a refit: above the cost's solver noise (~1e-5) and
#: the distance of an unpolished L-BFGS end from its minimum (~1e-3, choice 26c).
SCAN_GAIN = 1e-3
SCAN_ROUNDS = 3
#: An unknown that a fit leaves within this (scaled) distance of a bound: refit from the
#: middle of its bounds (RELEASE_TO), the others held where they are, and keep the lower cost.
#: The fits work on u = logit(z) (docs/model.md 21), where d z / d u = z (1 - z): there the
#: cost's gradient along it is a thousandth of what it is mid-range, so a fit that drifts to a
#: bound stays. On aortic stenosis D3 seed 7, two-pass lm from `mid` (noise weights) ended
#: with C_AS at 0.7997 (bounds 0.008-0.8; truth 0.08) and C_SAT at 0.92 (truth 1.6), cost
#: 917.3 against the truth's 804.4; C_AS alone at mid-range costs 3737.6, so the coordinate
#: scan never refits from there, but lm from that point reaches 786.12 (C_AS 0.0831, C_SAT
#: 1.608), adam-lbfgs's minimum. Each unknown is released at most once per fit.
RELEASE_Z = 1e-3
RELEASE_TO = 0.5
#: Valve check, scan and release, in turn, at most this many times: a scan or release refit
#: that moves the estimate can leave a valve wrong at t = 0 that the repair before it did not
#: (or could not) mend -- on healthy D2 seed 7, two-pass lm from `mid` ended its noise pass
#: with R_PAT at its upper bound and the tricuspid shut at t = 0 (cost 4173.5); the repair's
#: refit from there did not lower it, the scan took R_PAT back (809.6) with the tricuspid
#: still shut (-19.6 noise SDs) and the truth's cost at 447.6. So after a scan or release that
#: moved the estimate the check runs again, and after a repair it adopts (or a release) the
#: scan runs again.
REPAIR_SCAN_CYCLES = 3
SCAN_Z = (0.01, 0.99)  # the grid's ends, in scaled units


def check_scan(points: int) -> None:
    """InputError unless ``points`` is 0 (no scan) or in 2..64."""
    if points != 0 and not 2 <= points <= 64:
        raise InputError(f"--scan: must be 0 (no scan) or in 2..64, got {points}")


def coordinate_scan(pr: Problem, z, points: int, batch: str = "parallel"):
    """Each unknown of ``z`` in turn at ``points`` scaled values evenly spaced over
    :data:`SCAN_Z`, the others held: (cost at ``z``, lowest scan cost, its unknown's index, its
    scaled value, plain solves, each at the tolerance of :func:`accurate_cost`). The solves run
    as many at once as the CPU has cores unless
    ``batch`` is ``sequential``; a failed solve counts as an infinite cost."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    z = np.asarray(z, dtype=float)
    k = z.size
    grid = np.linspace(*SCAN_Z, points)
    Z = np.repeat(z[None], k * points, axis=0)
    Z[np.arange(k * points), np.repeat(np.arange(k), points)] = np.tile(grid, k)

    def one(zz):
        return float(_COST(jnp.asarray(zz), pr))

    c0 = one(z)  # compiles once, before any threads
    if batch == "sequential":
        costs = np.array([one(zz) for zz in Z])
    else:
        with ThreadPoolExecutor(os.cpu_count() or 1) as ex:
            costs = np.array(list(ex.map(one, Z)))
    costs = np.where(np.isfinite(costs), costs, np.inf)
    j = int(np.argmin(costs))
    return c0, float(costs[j]), j // points, float(grid[j % points]), len(Z) + 1


def starting_points(pr: Problem, params, start: str, seed: int | None, starts: int) -> np.ndarray:
    """(starts, k) scaled starting points: ``start`` first, then a seeded Latin hypercube over
    [0.05, 0.95]^k (scipy.stats.qmc)."""
    z0 = start_point(pr, params, start, seed)
    if starts == 1:
        return z0[None]
    from scipy.stats import qmc

    k = z0.size - len(anchored(pr))  # P_SAT(0) and the initial volumes start at their measured values
    lhs = qmc.LatinHypercube(d=k, seed=0 if seed is None else seed).random(starts - 1)
    return np.vstack([z0, np.hstack([0.05 + 0.9 * lhs, np.tile(z0[k:], (starts - 1, 1))])])


#: Starts fitted to the end after the multi-start screen unless ``--keep`` says otherwise (see
#: :data:`cvfit.fit.SCREEN_ITERATIONS`): the ``--start`` point and the best other, so that more
#: starts never end above what ``--starts 1`` finds (test). Keeping the 2 lowest screen costs
#: whatever they were lost the `mid` fit's basin on healthy D2 seed 7 (cost 0.0595, below the
#: truth's 0.0638, became 0.1003: benchmarks/results/multistart_screen_best2.jsonl, lm/16k2 at
#: c53d3e6).
DEFAULT_KEEP = 2

#: Two starts reached "the same minimum" when their costs agree to this relative tolerance and
#: their scaled estimates to SAME_Z.
SAME_COST, SAME_Z = 1e-3, 0.02


def fit_problem(pr: Problem, Z0, method: str, progress=None, batch: str = "parallel"):
    """Fit from starts ``Z0``. With estimated initial volumes, in two stages
    (:data:`cvfit.fit.STAGES`): with every volume held at its measured value, then, from there,
    with them free -- for ``lm`` the whole method twice, for ``adam-lbfgs`` the Adam warm-up
    held and L-BFGS free. (Freeing them from the first step sent LM from ``mid`` to worse local
    minima on healthy D2: docs/model.md choice 22b.)

    Under noise weights, in two passes: the whole fit on the range-weighted cost
    (:func:`range_weighted`, the study's), then the method's last stage on the noise-weighted
    cost from where it ended -- the maximum-likelihood refinement. From ``mid`` the
    noise-weighted cost alone sent adam-lbfgs into a local minimum on all 10 aortic stenosis D2
    files (docs/model.md choice 23a). The history is the second pass's (noise-weighted costs);
    ``first_pass`` holds the first."""
    from . import fit as F

    if pr.weights == "noise":
        r0 = fit_problem(range_weighted(pr), Z0, method, progress, batch)
        r = F.fit_starts(pr, r0.z, F.STAGES[method][1], progress, batch)
        return F.FitResult(r.z, r.history, [ph._replace(name=ph.name + " (range weights)") for ph in r0.phases]
                           + [ph._replace(name=ph.name + " (noise weights)") for ph in r.phases], r0)
    if not pr.volumes:
        return F.fit_starts(pr, Z0, method, progress, batch)
    pr1 = volumes_fixed(pr)
    k1 = pr1.lower.shape[0]
    first, then = F.STAGES[method]
    r1 = F.fit_starts(pr1, Z0[:, :k1], first, progress, batch)
    r2 = F.fit_starts(pr, np.hstack([r1.z, Z0[:, k1:]]), then, progress, batch)
    return F.FitResult(r2.z, np.vstack([r1.history, r2.history]),
                       list(r1.phases) + [ph._replace(name=ph.name + " (initial volumes free)") for ph in r2.phases])


def check_keep(starts: int, keep: int | None) -> None:
    """InputError unless ``keep`` (None: :data:`DEFAULT_KEEP`) can be used with ``starts``: with
    several starts the ``--start`` point and at least one other are fitted."""
    if keep is not None and (keep < 1 or (starts > 1 and keep < 2)):
        raise InputError(f"--keep: must be >= 2 with --starts > 1 (the --start point and at least one other), got {keep}")


def screen_starts(pr: Problem, Z0, keep: int, progress=None, batch: str = "parallel"):
    """The multi-start screen: :data:`cvfit.fit.SCREEN_ITERATIONS` Levenberg-Marquardt
    iterations from every start in ``Z0`` with the initial volumes held, on the range-weighted
    cost that the fit's first pass minimises (:func:`fit_problem`), then the ``keep``
    starts to fit: start 0 (the ``--start`` point) and the ``keep`` - 1 others with the lowest
    cost (a non-finite cost ranks last). Returns (kept start indices, ascending; the screen's
    FitResult). The screen only chooses: :func:`run_estimate` fits the kept starts from their
    starting points, so start 0's fit is the one-start fit and more starts never end above it."""
    from . import fit as F

    pr1 = range_weighted(pr)  # the cost the fit's first pass minimises (fit_problem)
    pr1 = volumes_fixed(pr1) if pr1.volumes else pr1
    k1 = pr1.lower.shape[0]
    r = F.fit_starts(pr1, Z0[:, :k1], "screen", progress, batch)
    c = r.history[-1] if len(r.history) else np.full(Z0.shape[0], np.inf)
    others = 1 + np.argsort(np.where(np.isfinite(c[1:]), c[1:], np.inf), kind="stable")[:keep - 1]
    kept = np.sort(np.concatenate([[0], others]).astype(int))
    return kept, r


def refit_last_stage(pr: Problem, z0, method: str, progress=None, batch: str = "parallel"):
    """The method's last stage (:data:`cvfit.fit.STAGES`) from one point ``z0``: the refit of
    the t = 0 valve repair and of the coordinate scan. Returns (FitResult, its final cost --
    inf if it has none --, its model solves, its last stopping reason)."""
    from . import fit as F

    rr = F.fit_starts(pr, np.asarray(z0)[None], F.STAGES[method][1], progress, batch)
    c = float(rr.history[-1, 0]) if len(rr.history) else float("inf")
    stop = [ph.stopped_by[0] for ph in rr.phases if ph.stopped_by[0] != "not needed"][-1]
    return rr, c, sum(int(np.sum(ph.evaluations)) for ph in rr.phases), stop


def check_profile_rule(rule: str, names, weights: str):
    """The ``--profile`` rule resolved (:func:`cvfit.profile.check_profile`); a list of names or
    ``all`` under range weights is an InputError (the cost is then no chi-square, so it has no
    threshold), ``wide`` there profiles nothing."""
    from . import profile as P

    r = P.check_profile(rule, names)
    if weights != "noise" and r not in ("wide", "none"):
        raise InputError("--profile: profile intervals need noise weights (--weights noise, every channel's "
                         "noise_sd stated): under range weights the cost is no chi-square")
    return r


#: Methods whose refit from a profile's lower minimum (:func:`refit_last_stage`) is followed, where
#: it ends above the profile point's cost, by a Levenberg-Marquardt fit from the profile point,
#: the lower of the two kept (:func:`profiles`). Adam at the study's learning rate (0.005 a step in scaled units) does not
#: stay in the minimum a profile finds: in the 25 stored adam / fd-adam fits where a profile
#: found one (317-434 below the estimate's cost in 23, within 0.1 % of the lowest adam-lbfgs / lm
#: fit of the file in 24), its refit climbed back above the estimate's cost
#: (benchmarks/results/paper_tables.md, "Profile lower minima the refit did not keep"; docs/model.md
#: §32d). adam-lbfgs's L-BFGS and lm's LM only step down.
RELEASE_METHODS = ("adam", "fd-adam")


def profiles(patient: Patient, pr: Problem, names, z, cost: float, ys, unc, ic: InitialState, rule, method: str,
             batch: str = "parallel", valve_check: str = "repair") -> dict:
    """Profile-likelihood intervals (:mod:`cvfit.profile`) of the unknowns ``rule`` picks at the
    estimate ``z`` (noise weights only). Where a profile finds a point below the estimate's cost
    by :data:`cvfit.profile.PROFILE_GAIN`, the method's last stage refits every unknown from
    there, the estimate moves to it (its intervals computed again) and the profiles start over,
    at most :data:`cvfit.profile.PROFILE_ROUNDS` times; the valve check, scan and release are
    not run again. Where that refit ends above the profile point's cost (it climbed out: Adam's
    fixed step does) and the method is one of :data:`RELEASE_METHODS`, Levenberg-Marquardt
    refits every unknown from the profile point too (:func:`cvfit.fit.release_fit`; it never
    ends above the point's cost, so below the estimate's), and the lower of the two fits is the
    one the estimate moves to (``lower_minimum.adopted_fit``: ``refit`` or ``release``; before
    0.1.0's forty-first round only the refit ran). Where neither ends below, the estimate stays and
    the unknowns not yet profiled (or checked) are profiled (or checked) from it, in a further
    round record at the same cost (before 0.1.0's fortieth round they were left linearised). Under ``valve_check``
    ``repair`` each profile or check point whose fit ends with an atrioventricular valve wrong at
    t = 0 is fitted again from a valve repair
    (:func:`valve_repair_point`), the lower cost kept. Returns a dict: ``record`` (the JSON ``profile``: None when nothing was
    profiled), ``final`` (name -> Profile of the reported estimate), ``checks`` (name -> Check of
    the ``check`` rule's tests there, :func:`cvfit.profile.check_unknown`: an unknown whose
    check fails is profiled too), ``moved`` and, if so, the
    new ``z``, ``cost``, ``ys``, ``unc``, ``histories``, ``stopped_by``; ``phases`` of the
    refits, ``profile_s`` and ``at_estimate_s`` (the intervals computed again)."""
    import time

    from . import fit as F
    from . import profile as P

    out = {"record": None, "final": {}, "checks": {}, "moved": False, "phases": [], "histories": [], "profile_s": 0.0,
           "at_estimate_s": 0.0}
    if rule == "none" or pr.weights != "noise":
        if rule != "none":
            out["record"] = {"rule": rule, "profiled": [], "skipped": "range weights: the cost is no chi-square"}
        return out
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    repair = functools.partial(valve_repair_point, patient) if valve_check == "repair" else None
    rounds, solves, fits, gates, inward_fits, repair_fits = [], 0, 0, 0, 0, 0
    # profiles and checks kept at the current estimate from a round whose lower minimum's refit
    # was not adopted: the next round (same estimate) does the rest
    kept, kept_checks, moves = {}, {}, 0
    while True:
        theta = lo + z * (hi - lo)
        wide = ~np.isfinite(unc.sd) | (uncertainty.Z95 * unc.sd > uncertainty.REL_WIDTH * np.abs(theta))
        todo = [j for j in P.selected(rule, list(names), wide, unc.bound_active) if names[j] not in kept]
        # `check`: every other unknown with a finite SD is checked at its linearised ends, and
        # profiled where the cost does not rise there as a quadratic would (but not across a jump)
        to_check = [] if rule != "check" else [j for j in range(len(names)) if j not in todo and names[j] not in kept
                                               and names[j] not in kept_checks and np.isfinite(unc.sd[j])]
        if kept and not todo and not to_check:
            out["final"], out["checks"] = kept, kept_checks
            break
        done, checks, better = {}, {}, None
        for kind, i in [("profile", j) for j in todo] + [("check", j) for j in to_check]:
            if kind == "check":
                sd_data = float(np.sqrt(max(unc.sd[i] ** 2 - unc.sd_inputs[i] ** 2, 0.0)))
                ck = P.check_unknown(pr, z, cost, i, uncertainty.Z95 * sd_data, names[i], batch, repair=repair)
                checks[names[i]] = ck
                out["profile_s"] += ck.seconds
                solves, fits = solves + ck.solves, fits + ck.fits
                gates, inward_fits = gates + ck.gates, inward_fits + ck.inward_fits
                repair_fits += ck.repair_fits
                if ck.better is not None:
                    better = (i, ck.better)
                    break
                if not ck.profile:  # it agrees, or an end off the band is a jump: linearised (flagged)
                    continue
            pf = P.profile_unknown(pr, z, cost, i, (unc.ci_low[i], unc.ci_high[i]), names[i], batch, repair=repair)
            done[names[i]] = pf
            out["profile_s"] += pf.seconds
            solves += pf.lower.solves + pf.upper.solves
            fits += pf.lower.fits + pf.upper.fits
            gates += pf.lower.gates + pf.upper.gates
            inward_fits += pf.lower.inward_fits + pf.upper.inward_fits
            repair_fits += pf.lower.repair_fits + pf.upper.repair_fits
            if pf.better is not None:
                better = (i, pf.better)
                break  # the others are profiled from the lower minimum
        rec = {"cost": cost, "profiled": list(done), "lower_minimum": None}
        if rule == "check":  # every check at this estimate, those of a round before at the same estimate too
            rec["checked"] = {n: ck.to_json() for n, ck in {**kept_checks, **checks}.items()}
        rounds.append(rec)
        if better is None:
            out["final"], out["checks"] = {**kept, **done}, {**kept_checks, **checks}
            break
        i, (v, c, zv) = better
        zs = np.array(zv, dtype=float)
        zs[i] = (v - lo[i]) / (hi[i] - lo[i])
        rr, c_new, n, stop = refit_last_stage(pr, zs, method, None, batch)
        solves += n
        out["phases"] += list(rr.phases)
        z_new, hist_new, c_refit, release = np.asarray(rr.z[0], dtype=float), rr.history[:, 0], c_new, None
        by = "refit" if c_new < cost else None
        if method in RELEASE_METHODS and not c_new <= c:
            # the refit ended above the point it started from: Adam at the study's fixed step
            # climbs out of the lower minimum (docs/model.md 32d). Levenberg-Marquardt from the
            # profile point, which never ends above its start; the lower of the two is kept
            zl, hl, ph = F.release_fit(pr, zs)
            c_l = float(np.asarray(hl[-1])[0]) if hl else float("inf")
            solves += int(np.sum(ph.evaluations))
            out["phases"].append(ph)
            release = c_l
            if c_l < cost and not c_l >= c_new:
                z_new, hist_new, c_new, stop = np.asarray(zl[0], dtype=float), np.asarray(hl)[:, 0], c_l, ph.stopped_by[0]
                by = "release"
        rec["lower_minimum"] = {"unknown": names[i], "value": float(v), "profile_cost": float(c),
                                "refit_cost": _finite_or_none(c_refit), "release_cost": None if release is None else _finite_or_none(release),
                                "adopted": by is not None, "adopted_fit": by}
        if by is None:  # neither fit ended below the estimate's cost: the profiles stand,
            kept.update(done)  # and the unknowns not yet profiled are, at the same estimate
            kept_checks.update(checks)
            continue
        kept, kept_checks, moves = {}, {}, moves + 1
        z, cost = z_new, c_new
        out.update(moved=True, z=z, cost=cost, stopped_by=stop)
        out["histories"].append(hist_new)
        t_s = time.perf_counter()
        ys, unc = at_estimate(patient, pr, names, lo + z * (hi - lo), z, ic)
        out["at_estimate_s"] += time.perf_counter() - t_s
        out.update(ys=ys, unc=unc)
        if moves > P.PROFILE_ROUNDS:
            break
    final = rounds[-1]["lower_minimum"] is None or not rounds[-1]["lower_minimum"]["adopted"]
    out["record"] = {
        "rule": rule if isinstance(rule, str) else ",".join(rule), "threshold": P.PROFILE_DELTA,
        "profiled": list(out["final"]), "rounds": rounds, "fits": fits, "model_solves": solves,
        "gates": gates, "inward_fits": inward_fits, "valve_repair": repair is not None, "repair_fits": repair_fits,
        "seconds": out["profile_s"],
        "checked": list(out["checks"]), "final": final,
        "note": None if final else ("the last round's profile found a lower minimum: the estimate moved there and "
                                    "its intervals are the linearised ones"),
    }
    return out


def _checked_row(row: dict, ck) -> None:
    """Put the ``check`` rule's test ``ck`` (:class:`cvfit.profile.Check`) into an output row,
    after :func:`_profiled_row` where the unknown was profiled: ``linearised_check``, and at an end
    where the cost jumped, the linearised end (``linearised_ends``) and a flag."""
    row["linearised_check"] = ck.to_json()
    ends = [s for s, j in zip(("lower", "upper"), ck.jumps) if j]
    if not ends:
        return
    if row.get("interval") == "profile":
        for s in ends:
            row["ci95"][0 if s == "lower" else 1] = row["ci95_linearised"][0 if s == "lower" else 1]
    row["linearised_ends"] = ends
    rs = " / ".join("a failed fit" if not np.isfinite(d) else f"{d:.3g}" for d in ck.rises)
    row["flags"] = row["flags"] + [f"check: the cost refitted at the linearised interval's ends rose by {rs}; "
                                   f"{' and '.join(ends)} end linearised (a jump of the cost; docs/model.md §32d)"]


def _profiled_row(row: dict, pf, lower: float, upper: float, sd_inputs: float) -> None:
    """Put profile ``pf``'s interval into an output row: ``ci95`` becomes it (each side widened in
    quadrature by the part of the linearised SD due to the measured inputs held in the fit,
    ``sd_inputs``, and clipped to the bounds), ``ci95_linearised`` keeps the other, ``profile``
    the points; the width flag is the profile interval's, and a side that reaches its bound is
    flagged."""
    from . import profile as P

    est = row["estimate"]
    lo_p, hi_p = pf.interval
    w = (uncertainty.Z95 * sd_inputs) ** 2 if np.isfinite(sd_inputs) else 0.0
    lo_c = lo_p if not pf.lower.crossed else max(lower, est - np.sqrt((est - lo_p) ** 2 + w))
    hi_c = hi_p if not pf.upper.crossed else min(upper, est + np.sqrt((hi_p - est) ** 2 + w))
    row["ci95_linearised"] = row["ci95"]
    row["ci95"] = [float(min(lo_c, est)), float(max(hi_c, est))]
    row["interval"] = "profile"
    row["profile"] = pf.to_json(P.PROFILE_DELTA)
    row["bound_active"] = bool(not pf.lower.crossed or not pf.upper.crossed)
    # the width flag is the reported interval's: the linearised one's is replaced
    row["flags"] = [f for f in row["flags"] if not f.startswith("95 % interval half-width")]
    reach = max(est - row["ci95"][0], row["ci95"][1] - est)
    if est != 0 and reach > uncertainty.REL_WIDTH * abs(est):
        row["flags"] = row["flags"] + [f"95 % profile interval reaches {100 * reach / abs(est):.0f} % from the estimate"]
    for s, side in (("lower", pf.lower), ("upper", pf.upper)):
        if not side.crossed:
            row["flags"] = row["flags"] + [f"profile: the data do not bound it from {'below' if s == 'lower' else 'above'} "
                                           f"(the profile stays within {P.PROFILE_DELTA:.2f} of the minimum up to its "
                                           f"{s} bound)"]
    if pf.lower.dip or pf.upper.dip:
        row["flags"] = row["flags"] + ["profile: rises above the threshold and falls back below it further out "
                                       "(the interval spans both)"]
    row["identifiable"] = not row["flags"]


#: Latin-hypercube starts the rescue screens (``--rescue-starts``; 0: no rescue) and the most of
#: them it fits, in the screen's order, until one passes the goodness-of-fit test
#: (:func:`rescue`). On the 6 mitral regurgitation D2 files whose lm fit from `mid` fails it
#: (seeds 22, 26, 30, 36, 38, 47, noise weights), with 16 the first fit passed on all 6, with
#: 8 on 5 (the second on the sixth); every reported fit below the truth's cost, 36 s a file
#: either way (benchmarks/results/rescue_mitral_regurgitation_D2_lm.md; the 50-seed coverage
#: run of that file with the rescue averaged 23 s a file).
RESCUE_STARTS = 16
RESCUE_FITS = 4


def check_rescue(starts: int) -> None:
    """InputError unless ``starts`` is 0 (no rescue) or in 2..256."""
    if starts != 0 and not 2 <= starts <= 256:
        raise InputError(f"--rescue-starts: must be 0 (no rescue) or in 2..256, got {starts}")


def run_estimate(patient: Patient, params, method: str, start: str = "nominal", seed: int | None = None,
                 opts: solve.SolverOptions = solve.SolverOptions(), progress=None, starts: int = 1,
                 batch: str = "parallel", flows: str = "quasi-steady", volumes: str = "estimated",
                 p_pat: str = "tied", keep: int | None = None, valve_check: str = "repair",
                 scan: int = SCAN_POINTS, p_sat: str = "estimated", weights: str = "auto",
                 rescue_starts: int = RESCUE_STARTS, profile: str = "wide") -> dict:
    """The whole estimate as a JSON-ready dict. ``starts`` > 1: ``start`` then a Latin
    hypercube (:func:`starting_points`); with ``keep`` < ``starts`` (default: 2) only the
    ``keep`` chosen by the screen (:func:`screen_starts`) are fitted, each from its starting
    point, ``keep`` >= ``starts`` fits every start. ``valve_check``: :data:`VALVE_CHECKS`.
    ``scan``: points per unknown of the coordinate scan after the fit (:data:`SCAN_POINTS`; 0:
    none). ``weights``: :data:`RESIDUAL_WEIGHTS`. Under noise weights the fit gets the
    chi-square test (:func:`cvfit.uncertainty.goodness_of_fit`, ``goodness_of_fit`` in the
    output); one that fails it with fewer than ``rescue_starts`` starts is rescued
    (:func:`rescue`; 0: never). ``profile``: which unknowns get a profile-likelihood interval
    (:data:`cvfit.profile.PROFILE_RULES` or a comma-separated list of names; noise weights only,
    :func:`profiles`)."""
    import time

    t_all = time.perf_counter()
    check_rescue(rescue_starts)
    kw = dict(start=start, seed=seed, opts=opts, progress=progress, batch=batch, flows=flows, volumes=volumes,
              p_pat=p_pat, valve_check=valve_check, scan=scan, p_sat=p_sat, weights=weights, profile=profile)
    out = _estimate_once(patient, params, method, starts=starts, keep=keep, **kw)
    gof = out["goodness_of_fit"]
    if gof is None or gof["passed"] or rescue_starts <= starts:
        out["rescue"] = None
        return out
    return rescue(patient, params, method, out, rescue_starts, t_all, **kw)


def rescue(patient: Patient, params, method: str, first: dict, n_starts: int, t_all: float, **kw) -> dict:
    """A fit that failed the goodness-of-fit test, fitted again from other starts: the
    multi-start screen (:func:`screen_starts`) over ``--start`` and ``n_starts`` Latin-hypercube
    points (:func:`starting_points`), then the whole estimate (fit, valve repair, scan,
    release) from each screened point in the screen's order -- the ``--start`` point excepted,
    ``first`` is its fit -- until one passes the test, at most :data:`RESCUE_FITS`. The output
    is the lowest-cost estimate's, with ``rescue`` saying what was tried; its ``phases``,
    iterations, solves and times count every fit."""
    import time

    from . import fit as F

    params = list(params)
    pr, _ = build_problem(patient, params, kw["opts"], kw["flows"], kw["volumes"], kw["p_pat"], kw["p_sat"],
                          kw["weights"])
    Z0 = starting_points(pr, params, kw["start"], kw["seed"], n_starts + 1)
    t_s = time.perf_counter()
    _, scr = screen_starts(pr, Z0, 2, kw["progress"], kw["batch"])
    screen_wall = time.perf_counter() - t_s
    c = scr.history[-1] if len(scr.history) else np.full(Z0.shape[0], np.inf)
    c = np.where(np.isfinite(c), c, np.inf)
    order = 1 + np.argsort(c[1:], kind="stable")
    runs, attempts = [first], []
    for j in order[:RESCUE_FITS]:
        j = int(j)
        r = _estimate_once(patient, params, method, starts=1, keep=None, z_start=Z0[j], **kw)
        g = r["goodness_of_fit"]
        attempts.append({"start": j, "screen_cost": _finite_or_none(c[j]), "cost": r["cost"], "p_value": g["p_value"],
                         "passed": g["passed"], "seconds": r["timing_s"]["total"]})
        runs.append(r)
        if g["passed"]:
            break
    b = int(np.argmin([r["cost"] for r in runs]))
    out = dict(runs[b])
    screen_s = {"compile": sum(ph.compile_s for ph in scr.phases), "run": sum(ph.run_s for ph in scr.phases)}
    out["rescue"] = {
        "trigger": {"cost": first["cost"], "p_value": first["goodness_of_fit"]["p_value"],
                    "p_limit": first["goodness_of_fit"]["p_limit"]},
        "starts_screened": n_starts, "screen_iterations": F.SCREEN_ITERATIONS, "screen_wall_s": screen_wall,
        "screen_costs": [_finite_or_none(v) for v in c], "scaled_starts": [[float(v) for v in row] for row in Z0],
        "max_fits": RESCUE_FITS, "attempts": attempts, "adopted": b > 0,
        "reported": "the --start fit" if b == 0 else f"the fit from rescue start {attempts[b - 1]['start']}",
        "cost_before": first["cost"], "cost_after": out["cost"],
    }
    # every fit's phases and time: the reported one's own first, then the others'
    order_runs = [b] + [i for i in range(len(runs)) if i != b]
    out["phases"] = [dict(ph, name=("" if i == 0 else f"rescue start {attempts[i - 1]['start']}: ") + ph["name"])
                     for i in order_runs for ph in runs[i]["phases"]]
    out["iterations"] = int(sum(ph["iterations"] for ph in out["phases"]))
    out["function_evaluations"] = int(sum(ph["evaluations"] for ph in out["phases"]))
    out["multistart"] = dict(out["multistart"], model_solves_all_starts=int(
        sum(r["multistart"]["model_solves_all_starts"] for r in runs)
        + sum(int(np.sum(ph.evaluations)) for ph in scr.phases)))
    stages = {k: sum(r["timing_s"]["by_stage"].get(k, 0.0) for r in runs) for k in runs[b]["timing_s"]["by_stage"]}
    stages["screen"] += screen_s["compile"] + screen_s["run"]
    out["timing_s"] = {"compile": float(sum(r["timing_s"]["compile"] for r in runs) + screen_s["compile"]),
                       "run": float(sum(r["timing_s"]["run"] for r in runs) + screen_s["run"]),
                       "by_stage": stages, "total": time.perf_counter() - t_all}
    return out


def _estimate_once(patient: Patient, params, method: str, start: str = "nominal", seed: int | None = None,
                   opts: solve.SolverOptions = solve.SolverOptions(), progress=None, starts: int = 1,
                   batch: str = "parallel", flows: str = "quasi-steady", volumes: str = "estimated",
                   p_pat: str = "tied", keep: int | None = None, valve_check: str = "repair",
                   scan: int = SCAN_POINTS, p_sat: str = "estimated", weights: str = "auto",
                   z_start=None, profile: str = "wide") -> dict:
    """:func:`run_estimate` without the rescue; ``z_start``: one scaled starting point to fit
    from instead of ``start``'s (``starts`` must be 1)."""
    import time

    from . import fit as F

    if method not in F.METHODS:
        raise InputError(f"--method: unknown method {method!r}; choose one of {', '.join(F.METHODS)}")
    t_all = time.perf_counter()
    params = list(params)
    if starts < 1:
        raise InputError(f"--starts: must be >= 1, got {starts}")
    check_keep(starts, keep)
    check_valve_check(valve_check)
    check_scan(scan)
    keep = min(DEFAULT_KEEP if keep is None else keep, starts)
    pr, ic = build_problem(patient, params, opts, flows, volumes, p_pat, p_sat, weights)
    names = unknown_names(params, pr)
    profile_rule = check_profile_rule(profile, names, pr.weights)
    Z0 = starting_points(pr, params, start, seed, starts) if z_start is None else np.asarray(z_start, float)[None]
    kept, scr = np.arange(starts), None
    if keep < starts:
        kept, scr = screen_starts(pr, Z0, keep, progress, batch)
    # each kept start is fitted from its own starting point, exactly as a fit of that start
    # alone would be: continuing from the screened point instead (LM restarted with its initial
    # damping) took healthy D2 seed 7's `mid` fit from cost 0.0595 to 0.1003
    res = fit_problem(pr, Z0[kept], method, progress, batch)
    final = res.history[-1] if len(res.history) else np.full(len(kept), np.nan)
    b = int(np.nanargmin(final))  # among the fitted starts
    best = int(kept[b])  # among all starts
    z, z0 = res.z[b], Z0[best]
    same = [int(kept[j]) for j in range(len(kept)) if abs(final[j] - final[b]) <= SAME_COST * final[b]
            and np.max(np.abs(res.z[j] - z)) <= SAME_Z]
    history = res.history[:, b]
    first_pass = None if res.first_pass is None else {
        "weights": "range", "cost": _finite_or_none(res.first_pass.history[-1, b]),
        "z": [float(v) for v in res.first_pass.z[b]],
        "cost_history": [float(c) for c in res.first_pass.history[:, b]]}
    phases = [(ph, b) for ph in res.phases]
    final_cost = float(final[b])
    stopped_by = [ph.stopped_by[b] for ph in res.phases if ph.stopped_by[b] != "not needed"][-1]
    # the atrioventricular valves at t = 0 against the flow channels' first samples (VALVE_CHECKS),
    # then the coordinate scan (SCAN_POINTS) and the release of unknowns left at a bound
    # (RELEASE_Z); an estimate they moved is checked again (REPAIR_SCAN_CYCLES)
    checks = valve_checks(patient, pr, z)
    repairs = []
    scan_rec, scan_solves, extra_solves, scan_time = None, 0, 0, 0.0
    if scan:
        scan_rec = {"points": scan, "gain": SCAN_GAIN, "scaled_before": [float(v) for v in z], "rounds": [],
                    "release_z": RELEASE_Z, "releases": []}
    released_names, released_prev = set(), False
    for cycle in range(REPAIR_SCAN_CYCLES):
        repaired = False
        todo, zr = valve_repair_start(pr, z, checks)
        if valve_check == "repair" and todo:
            rr, c_new, n, stop = refit_last_stage(pr, zr, method, progress, batch)
            extra_solves += n
            adopted = bool(c_new < final_cost)
            repairs.append({"valves": [c["valve"] for c in todo], "cost_before": final_cost,
                            "cost_after": _finite_or_none(c_new), "adopted": adopted,
                            "scaled_start": [float(v) for v in zr], "cycle": cycle, "checks_before": checks})
            label = REPAIR_LABEL if cycle == 0 else REPAIR_AFTER_SCAN_LABEL
            phases += [(ph._replace(name=ph.name + label), 0) for ph in rr.phases]
            if adopted:
                z, final_cost, repaired = rr.z[0], c_new, True
                history = np.concatenate([history, rr.history[:, 0]])
                stopped_by = stop
                checks = valve_checks(patient, pr, z)
        if cycle > 0 and not (repaired or released_prev):
            break  # the scan has already been run from this estimate
        moved = False
        for _ in range(SCAN_ROUNDS if scan else 0):
            t_s = time.perf_counter()
            c0, c_best, i, v, n = coordinate_scan(pr, z, scan, batch)
            scan_time += time.perf_counter() - t_s
            scan_solves += n
            rnd = {"cost_at_estimate": _finite_or_none(c0), "best_cost": _finite_or_none(c_best), "solves": n,
                   "unknown": names[i], "scaled_from": float(z[i]), "scaled_to": v, "refit": None, "cycle": cycle}
            scan_rec["rounds"].append(rnd)
            if not c_best < c0 * (1 - SCAN_GAIN):
                break
            zs = np.array(z, dtype=float)
            zs[i] = v
            rs, c_new, n, stop = refit_last_stage(pr, zs, method, progress, batch)
            scan_solves += n
            phases += [(ph._replace(name=ph.name + SCAN_REFIT_LABEL), 0) for ph in rs.phases]
            rnd["refit"] = {"cost_before": final_cost, "cost_after": _finite_or_none(c_new), "adopted": bool(c_new < final_cost)}
            if not c_new < final_cost:
                break
            z, final_cost, moved = rs.z[0], c_new, True
            history = np.concatenate([history, rs.history[:, 0]])
            stopped_by = stop
            checks = valve_checks(patient, pr, z)  # at the estimate the scan moved to
        released_prev = False
        near = np.minimum(z, 1 - z)
        for i in (np.argsort(near) if scan else []):
            i = int(i)
            if min(z[i], 1 - z[i]) >= RELEASE_Z or names[i] in released_names:
                continue
            released_names.add(names[i])  # once per fit: from where it was left, the refit is the same
            zs = np.array(z, dtype=float)
            zs[i] = RELEASE_TO
            rs, c_new, n, stop = refit_last_stage(pr, zs, method, progress, batch)
            scan_solves += n
            phases += [(ph._replace(name=ph.name + RELEASE_LABEL), 0) for ph in rs.phases]
            ok = bool(c_new < final_cost)
            scan_rec["releases"].append({"unknown": names[i], "scaled_from": float(z[i]), "scaled_to": RELEASE_TO,
                                         "cost_before": final_cost, "cost_after": _finite_or_none(c_new),
                                         "adopted": ok, "cycle": cycle})
            if ok:
                # another cycle only for a real move: a release that refinds its minimum (D1's
                # unidentified C_AS, R_AS: gains < 1e-5) would rerun the scan for nothing
                gain = c_new < final_cost * (1 - SCAN_GAIN)
                z, final_cost, moved, released_prev = rs.z[0], c_new, moved or gain, released_prev or gain
                history = np.concatenate([history, rs.history[:, 0]])
                stopped_by = stop
                checks = valve_checks(patient, pr, z)
        if not moved:
            break
    repair = next((x for x in repairs if x["cycle"] == 0), None)
    final_all = np.full(starts, np.nan)
    final_all[kept] = final
    solves_all = sum(int(np.sum(ph.evaluations)) for ph in res.phases) + (
        0 if scr is None else sum(int(np.sum(ph.evaluations)) for ph in scr.phases)) + (
        extra_solves) + scan_solves
    screen_time = {"compile": 0.0, "run": 0.0} if scr is None else {
        "compile": sum(ph.compile_s for ph in scr.phases), "run": sum(ph.run_s for ph in scr.phases)}
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta = lo + z * (hi - lo)
    theta0 = lo + z0 * (hi - lo)
    # at the estimate: fitted channels, inferred LV pressure, intervals (one sensitivity solve)
    truth = patient.truth
    t_s = time.perf_counter()
    ys, unc = at_estimate(patient, pr, names, theta, z, ic)
    at_estimate_time = time.perf_counter() - t_s
    # the profiles of the unknowns the rule picks; a lower minimum one finds is refitted from
    prof = profiles(patient, pr, names, z, final_cost, ys, unc, ic, profile_rule, method, batch, valve_check)
    if prof["moved"]:
        z, final_cost, ys, unc = prof["z"], prof["cost"], prof["ys"], prof["unc"]
        theta = lo + z * (hi - lo)
        history = np.concatenate([history, *prof["histories"]])
        stopped_by = prof["stopped_by"]
        checks = valve_checks(patient, pr, z)
    phases += [(ph._replace(name=ph.name + PROFILE_LABEL), 0) for ph in prof["phases"]]
    solves_all += prof["record"].get("model_solves", 0) if prof["record"] else 0
    p, x0 = point(jnp.asarray(z), pr)
    rows = []
    for i, n in enumerate(names):
        is_par = i < len(params)
        row = {
            "name": n,
            "kind": "parameter" if is_par else "initial volume" if n in pr.volumes else "initial pressure",
            "unit": reg.BY_NAME[n].unit if is_par else reg.STATE_UNITS[n],
            "estimate": float(theta[i]),
            "start": float(theta0[i]),
            "lower": float(lo[i]),
            "upper": float(hi[i]),
            "at_bound": bool(z[i] < 1e-4 or z[i] > 1 - 1e-4),
            "sd": _finite_or_none(unc.sd[i]),
            "ci95": [float(unc.ci_low[i]), float(unc.ci_high[i])],
            "bound_active": bool(unc.bound_active[i]),
            "identifiable": not unc.flags[i],
            "flags": unc.flags[i],
            "interval": "linearised",
        }
        if n in prof["final"]:
            _profiled_row(row, prof["final"][n], lo[i], hi[i], unc.sd_inputs[i])
        if n in prof["checks"]:
            _checked_row(row, prof["checks"][n])
        if truth is not None:
            tv = truth.parameters[n] if is_par else truth.initial_state[n]
            row["truth"] = float(tv)
            row["ape_percent"] = float(100 * abs(theta[i] - tv) / abs(tv)) if tv != 0 else None
        rows.append(row)
    # MAPE over the parameters and initial pressures: the unknowns anchored to a measurement
    # (P_SAT(0), the initial volumes) start at their measured values, so counting them would
    # flatter it
    apes = [r["ape_percent"] for r in rows if r.get("ape_percent") is not None and r["name"] not in anchored(pr)]
    n_res = n_residuals(pr)
    channels = list(patient.channels)
    out = {
        "patient": patient.id,
        "method": method,
        "start": start,
        "seed": seed,
        "estimated": list(names),
        "elastances": {n: float(theta[names.index(n)]) if n in names else float(p[reg.index(n)])
                       for n in ("E_lv_s", "E_lv_d")},
        "parameters": rows,
        "mape_percent": float(np.mean(apes)) if apes else None,
        "noise_model": unc.noise_model,
        "correlation": {"names": list(names),
                        "matrix": [[_finite_or_none(v) for v in row] for row in unc.correlation]},
        "cost": final_cost,
        "mse": final_cost / n_res,
        "n_residuals": n_res,
        "goodness_of_fit": uncertainty.goodness_of_fit(final_cost, n_res, len(names)) if pr.weights == "noise" else None,
        "cost_at_truth": None,
        "cost_history": [float(c) for c in history],
        "phases": [{"name": ph.name, "iterations": int(ph.iterations[j]), "evaluations": int(ph.evaluations[j]),
                    "stopped_by": ph.stopped_by[j], "compile_s": ph.compile_s, "run_s": ph.run_s}
                   for ph, j in phases],
        "iterations": int(sum(ph.iterations[j] for ph, j in phases)),
        "function_evaluations": int(sum(ph.evaluations[j] for ph, j in phases)),
        "stopped_by": stopped_by,
        "valve_check": {"rule": valve_check, "limit_sd": VALVE_T0_LIMIT, "at_t0": checks, "repair": repair,
                        "repairs_after_scan": [x for x in repairs if x["cycle"] > 0]},
        "scan": scan_rec,
        "profile": prof["record"],
        "multistart": {
            "starts": starts,
            "batch": batch,
            "kept": [int(j) for j in kept],
            "screen_iterations": None if scr is None else F.SCREEN_ITERATIONS,
            "screen_costs": None if scr is None else [_finite_or_none(c) for c in scr.history[-1]],
            "best": best,
            "reached_best_minimum": len(same),
            "same_minimum_rule": f"cost within {SAME_COST:g} relative and scaled estimates within {SAME_Z:g}",
            "final_costs": [_finite_or_none(c) for c in final_all],
            "model_solves_all_starts": solves_all,
            "scaled_starts": [[float(v) for v in row] for row in Z0],
        },
        "timing_s": {
            "compile": float(screen_time["compile"] + sum(ph.compile_s for ph, _ in phases)),
            "run": float(screen_time["run"] + sum(ph.run_s for ph, _ in phases)),
            "by_stage": stage_times(screen_time, phases, scan_time, at_estimate_time + prof["at_estimate_s"],
                                    prof["profile_s"]),
        },
        "initial_state": {s: float(v) for s, v in zip(reg.STATES, np.asarray(x0))},
        "initial_state_source": ic.source,
        "initial_flows": flows,
        "initial_volumes": volumes,
        "initial_p_pat": p_pat,
        "initial_p_sat": p_sat,
        "weights": pr.weights,
        "first_pass": first_pass,
        "estimated_initial_volumes": list(pr.volumes),
        "known_parameters": dict(patient.known_parameters),
        "solver": {"rtol": opts.rtol, "atol": opts.atol},
        "fit": {
            "t": [float(t) for t in np.asarray(pr.ts)],
            "channels": {c: {"measured": [float(v) for v in patient.channels[c].values],
                             "fitted": [float(v) for v in ys[:, model.OUTPUT_INDEX[c]]]} for c in channels},
            "P_lv": [float(v) for v in ys[:, model.OUTPUT_INDEX["P_lv"]]],
            "V_lv": [float(v) for v in ys[:, model.OUTPUT_INDEX["V_lv"]]],
        },
    }
    if truth is not None:
        t_s = time.perf_counter()
        out["cost_at_truth"] = truth_cost(patient, pr, params)
        out["timing_s"]["by_stage"]["cost at the truth"] = time.perf_counter() - t_s
    out["timing_s"]["total"] = time.perf_counter() - t_all
    return out


#: What :func:`run_estimate` appends to the names of its refits' phases.
REPAIR_LABEL = " (t = 0 valve repair)"
REPAIR_AFTER_SCAN_LABEL = " (t = 0 valve repair after the scan)"
SCAN_REFIT_LABEL = " (scan refit)"
RELEASE_LABEL = " (release from a bound)"
PROFILE_LABEL = " (refit from a profile's lower minimum)"
#: The refit stages of :func:`run_estimate`, by the label its phases' names end with.
REFIT_STAGES = {REPAIR_LABEL: "valve repair", REPAIR_AFTER_SCAN_LABEL: "valve repair",
                SCAN_REFIT_LABEL: "scan refit", RELEASE_LABEL: "release from a bound",
                PROFILE_LABEL: "profile refit"}


def stage_times(screen_time: dict, phases, scan_s: float, at_estimate_s: float,
                profile_s: float = 0.0) -> dict[str, float]:
    """Seconds (compile + run) of each stage of an estimate: ``screen`` (the screened starts),
    ``fit`` (the method's own phases), each refit stage of :data:`REFIT_STAGES`, ``scan solves``
    (the coordinate scan's plain solves), ``at the estimate`` (its sensitivity solve and
    intervals) and ``profiles`` (their fits' wall time, :func:`profiles`). :func:`run_estimate` adds ``cost at the truth`` when the file has one; the rest
    of ``total`` is building the problem, the valve checks and the output. A stage that runs
    several starts at once (the screen; the fit with ``--starts`` and ``--batch parallel``)
    counts each start's seconds, so on 2 cores it can exceed its wall time."""
    out = {"screen": float(screen_time["compile"] + screen_time["run"]), "fit": 0.0}
    out.update({v: 0.0 for v in REFIT_STAGES.values()})
    for ph, _ in phases:
        stage = next((v for k, v in REFIT_STAGES.items() if ph.name.endswith(k)), "fit")
        out[stage] += float(ph.compile_s + ph.run_s)
    out["scan solves"] = float(scan_s)
    out["at the estimate"] = float(at_estimate_s)
    out["profiles"] = float(profile_s)
    return out


def run_estimates(patients, params, method: str, batch: str = "parallel", progress=None, **kw) -> list[dict]:
    """:func:`run_estimate` for several patients, the compiled programs shared (same shapes
    compile once). ``batch`` ``parallel``: as many patients at once as the CPU has cores
    (threads), else one after the other; it is passed on for each patient's starts too."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    def one(p):
        return run_estimate(p, params, method, progress=progress, batch=batch, **kw)

    if batch == "parallel" and len(patients) > 1:
        with ThreadPoolExecutor(min(os.cpu_count() or 1, len(patients))) as ex:
            return list(ex.map(one, patients))
    return [one(p) for p in patients]


if __name__ == "__main__":  # pragma: no cover - maintenance entry point
    import json
    import sys
    from pathlib import Path

    if sys.argv[1:] == ["--write-default-subset"]:
        from .schema import load_case
        from .sensitivity import run_sensitivity

        r = run_sensitivity(load_case("healthy"))
        keep = {k: r[k] for k in ("source", "mode", "method", "threshold", "subset", "subset_merged",
                                  "subset_share_P_percent", "subset_share_V_percent")}
        keep["command"] = "python -m cvfit.estimate --write-default-subset (= cvfit sensitivity healthy)"
        Path(__file__).with_name("default_subset.json").write_text(json.dumps(keep, indent=1) + "\n")
        print(keep["subset"])
