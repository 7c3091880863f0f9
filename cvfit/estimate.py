"""Parameter estimation from one measured beat (paper sec. 2.2.2-2.3), pure JAX at its core.

**Unknowns.** ``z`` in [0, 1]^k: the estimated parameters and initial pressures min-max scaled
by their bounds (eq. 21), ``theta = lb + z (ub - lb)``. Adam works on ``z`` with projection onto
the box; L-BFGS and Levenberg-Marquardt (unconstrained solvers) work on ``u = logit(z)``, so
their iterates stay strictly inside the bounds.

**Residuals** (eq. 19-22): for each measured channel c, ``(y_c(t_i; theta) - yhat_c(t_i)) /
(max yhat_c - min yhat_c)``, the simulated beat started from the initial state built from the
data (:func:`initial_state`). Cost = sum of squares (= the study's sum of per-channel SSE of the
min-max scaled channels); MSE = cost / number of residuals.

**Derivatives.** :func:`residuals` is a ``jax.custom_jvp`` whose rule runs one forward-
sensitivity solve (:func:`cvfit.solve.beat_sensitivities`) along all k directions and returns
``J dz``; ``J`` depends only on the primal point, so ``jax.jacfwd``, ``jax.grad``, optax and
optimistix all get the error-controlled sensitivities instead of differentiating through the
adaptive solver.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import model, solve
from . import registry as reg
from .schema import InputError, Patient

#: Starting values of the four estimated initial pressures: eq. 29's last four entries.
INITIAL_PRESSURE_START = {"P_PVN": 10.0, "P_SVN": 10.0, "P_PS": 25.0, "P_PAT": 25.0}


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
    scale: jax.Array  # (d,) max - min of each measured channel
    opts: solve.SolverOptions = eqx.field(static=True, default=solve.SolverOptions())
    #: how Q_SAT(0), Q_PAT(0) are set: see :data:`INITIAL_FLOWS`
    flows: str = eqx.field(static=True, default="quasi-steady")


#: Rules for the arterial flows at t = 0. ``quasi-steady`` (default): from the momentum equation
#: with dQ/dt = 0 at the current unknowns (:func:`cvfit.model.quasi_steady_arterial_flows`).
#: ``paper``: mean flows SV / T (sec. 2.2.2), which at the healthy steady state are 22 % (Q_SAT)
#: and 226 % (Q_PAT) above the true t = 0 flows (docs/model.md choice 22a).
INITIAL_FLOWS = ("quasi-steady", "paper")


def check_flows(flows: str) -> None:
    """InputError unless ``flows`` is one of :data:`INITIAL_FLOWS`."""
    if flows not in INITIAL_FLOWS:
        raise InputError(f"--initial-flows: unknown rule {flows!r}; choose one of {', '.join(INITIAL_FLOWS)}")


def unknown_names(params) -> tuple[str, ...]:
    return tuple(params) + reg.PAPER_INITIAL_PRESSURES


def point(z, pr: Problem, x_base=None):
    """(p, x0) for scaled unknowns ``z`` (and the data-derived initial state ``x_base``, by
    default the problem's)."""
    theta = pr.lower + z * (pr.upper - pr.lower)
    kp = pr.p_index.shape[0]
    p = pr.p_base.at[pr.p_index].set(theta[:kp])
    x0 = (pr.x_base if x_base is None else x_base).at[pr.x_index].set(theta[kp:])
    if pr.flows == "quasi-steady":
        x0 = model.quasi_steady_arterial_flows(x0, p)
    return p, x0


def _scaled_residuals(ys, pr: Problem):
    sim = ys[:, pr.out_index].T  # (d, n_t)
    return ((sim - pr.data) / pr.scale[:, None]).ravel()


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
    return _ok(tr.result, _scaled_residuals(tr.ys, pr))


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


def build_problem(patient: Patient, params, opts: solve.SolverOptions = solve.SolverOptions(),
                  flows: str = "quasi-steady") -> tuple[Problem, InitialState]:
    names = list(patient.channels)
    t0 = patient.channels[names[0]].t
    for n in names[1:]:
        if patient.channels[n].t != t0:
            raise InputError(f"channels.{n}.t: all channels must share one set of sample times (those of {names[0]})")
    for n in params:
        if n not in reg.BY_NAME:
            raise InputError(f"--params: unknown parameter {n!r}")
        if n in patient.known_parameters:
            raise InputError(f"--params: {n} is in the patient's known_parameters and cannot be estimated")
        if n == "T":
            raise InputError("--params: T is the measured heart period, not an estimated parameter")
    if len(set(params)) != len(params):
        raise InputError("--params: a parameter is listed twice")
    data = np.array([patient.channels[n].values for n in names], dtype=float)
    scale = data.max(axis=1) - data.min(axis=1)
    for n, s in zip(names, scale):
        if not s > 0:
            raise InputError(f"channels.{n}.values: constant channel (max = min) cannot be min-max scaled")
    ic = initial_state(patient, flows)
    opts = opts._replace(max_steps=min(opts.max_steps, ESTIMATE_MAX_STEPS))
    p = reg.vector({**patient.known_parameters, "T": patient.heart_period})
    lo_p, hi_p = reg.bounds(params)
    lo_x, hi_x = reg.initial_pressure_bounds(reg.PAPER_INITIAL_PRESSURES)
    pr = Problem(
        p_base=jnp.asarray(p),
        x_base=jnp.asarray(ic.x0),
        p_index=jnp.asarray([reg.index(n) for n in params], dtype=jnp.int32),
        x_index=jnp.asarray([reg.STATE_INDEX[n] for n in reg.PAPER_INITIAL_PRESSURES], dtype=jnp.int32),
        lower=jnp.asarray(np.concatenate([lo_p, lo_x])),
        upper=jnp.asarray(np.concatenate([hi_p, hi_x])),
        ts=jnp.asarray(t0, dtype=jnp.float64),
        out_index=jnp.asarray([model.OUTPUT_INDEX[n] for n in names], dtype=jnp.int32),
        data=jnp.asarray(data),
        scale=jnp.asarray(scale),
        opts=opts,
        flows=flows,
    )
    return pr, ic


def start_point(pr: Problem, params, how: str, seed: int | None) -> np.ndarray:
    """Scaled starting point: ``nominal`` (registry values; eq. 29's initial pressures), ``mid``
    (the middle of every bound), or ``random`` (uniform in [0.2, 0.8] per entry, seeded)."""
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    k = lo.size
    if how == "nominal":
        theta = np.array([reg.BY_NAME[n].nominal for n in params]
                         + [INITIAL_PRESSURE_START[n] for n in reg.PAPER_INITIAL_PRESSURES])
        z = (theta - lo) / (hi - lo)
    elif how == "mid":
        z = np.full(k, 0.5)
    elif how == "random":
        z = np.random.default_rng(seed).uniform(0.2, 0.8, size=k)
    else:
        raise InputError(f"--start: unknown start {how!r}; choose nominal, mid or random")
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
    r = _ok(sr.result, _scaled_residuals(sr.ys, pr))
    J = (sr.dys[:, :, pr.out_index] / pr.scale).transpose(2, 0, 1).reshape(-1, k + m)
    return sr.ys, r, J[:, :k], J[:, k:], sr.result


def at_estimate(patient: Patient, pr: Problem, names, theta, z, ic: InitialState):
    """Outputs at the estimate and its confidence intervals / identifiability
    (:mod:`cvfit.uncertainty`), including the error of the measured initial state where its SDs
    are known -- all from one sensitivity solve. Returns (ys (n_t, n_out), Uncertainty)."""
    from . import uncertainty

    dirs = np.array([d for d, _ in ic.errors]).reshape(-1, len(reg.STATES))
    ys, r, J, J_ic, result = jax.jit(jacobians_at)(jnp.asarray(z), pr, jnp.asarray(dirs))
    solve.check(result, "model solve at the estimate")
    sd_ic = np.array([sd for _, sd in ic.errors])
    d, n_t = pr.data.shape
    chans = list(patient.channels)
    stated = None
    if all(patient.channels[c].noise_sd is not None for c in chans):
        stated = np.array([patient.channels[c].noise_sd for c in chans]) / np.asarray(pr.scale)
    unc = uncertainty.analyse(list(names), np.asarray(theta), np.asarray(pr.lower), np.asarray(pr.upper),
                              np.asarray(z), np.asarray(J), np.asarray(r), np.repeat(np.arange(d), n_t), stated,
                              J_nuisance=np.asarray(J_ic), sd_nuisance=sd_ic)
    return np.asarray(ys), unc


def starting_points(pr: Problem, params, start: str, seed: int | None, starts: int) -> np.ndarray:
    """(starts, k) scaled starting points: ``start`` first, then a seeded Latin hypercube over
    [0.05, 0.95]^k (scipy.stats.qmc)."""
    z0 = start_point(pr, params, start, seed)
    if starts == 1:
        return z0[None]
    from scipy.stats import qmc

    lhs = qmc.LatinHypercube(d=z0.size, seed=0 if seed is None else seed).random(starts - 1)
    return np.vstack([z0, 0.05 + 0.9 * lhs])


#: Two starts reached "the same minimum" when their costs agree to this relative tolerance and
#: their scaled estimates to SAME_Z.
SAME_COST, SAME_Z = 1e-3, 0.02


def run_estimate(patient: Patient, params, method: str, start: str = "nominal", seed: int | None = None,
                 opts: solve.SolverOptions = solve.SolverOptions(), progress=None, starts: int = 1,
                 batch: str = "sequential", flows: str = "quasi-steady") -> dict:
    import time

    from . import fit as F

    if method not in F.METHODS:
        raise InputError(f"--method: unknown method {method!r}; choose one of {', '.join(F.METHODS)}")
    t_all = time.perf_counter()
    params = list(params)
    if starts < 1:
        raise InputError(f"--starts: must be >= 1, got {starts}")
    pr, ic = build_problem(patient, params, opts, flows)
    Z0 = starting_points(pr, params, start, seed, starts)
    res = F.fit_starts(pr, Z0, method, progress, batch)
    final = res.history[-1] if len(res.history) else np.full(starts, np.nan)
    best = int(np.nanargmin(final))
    z, z0 = res.z[best], Z0[best]
    same = [j for j in range(starts) if abs(final[j] - final[best]) <= SAME_COST * final[best]
            and np.max(np.abs(res.z[j] - z)) <= SAME_Z]
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta = lo + z * (hi - lo)
    theta0 = lo + z0 * (hi - lo)
    # at the estimate: fitted channels, inferred LV pressure, intervals (one sensitivity solve)
    p, x0 = point(jnp.asarray(z), pr)
    truth = patient.truth
    names = unknown_names(params)
    ys, unc = at_estimate(patient, pr, names, theta, z, ic)
    rows = []
    for i, n in enumerate(names):
        is_par = i < len(params)
        row = {
            "name": n,
            "kind": "parameter" if is_par else "initial pressure",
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
        }
        if truth is not None:
            tv = truth.parameters[n] if is_par else truth.initial_state[n]
            row["truth"] = float(tv)
            row["ape_percent"] = float(100 * abs(theta[i] - tv) / abs(tv)) if tv != 0 else None
        rows.append(row)
    apes = [r["ape_percent"] for r in rows if r.get("ape_percent") is not None]
    n_res = int(pr.data.size)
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
        "cost": float(final[best]),
        "mse": float(final[best] / n_res),
        "cost_history": [float(c) for c in res.history[:, best]],
        "phases": [{"name": ph.name, "iterations": int(ph.iterations[best]), "evaluations": int(ph.evaluations[best]),
                    "stopped_by": ph.stopped_by[best], "compile_s": ph.compile_s, "run_s": ph.run_s}
                   for ph in res.phases],
        "iterations": int(sum(ph.iterations[best] for ph in res.phases)),
        "function_evaluations": int(sum(ph.evaluations[best] for ph in res.phases)),
        "stopped_by": [ph.stopped_by[best] for ph in res.phases if ph.stopped_by[best] != "not needed"][-1],
        "multistart": {
            "starts": starts,
            "batch": batch,
            "best": best,
            "reached_best_minimum": len(same),
            "same_minimum_rule": f"cost within {SAME_COST:g} relative and scaled estimates within {SAME_Z:g}",
            "final_costs": [_finite_or_none(c) for c in final],
            "scaled_starts": [[float(v) for v in row] for row in Z0],
        },
        "timing_s": {
            "compile": float(sum(ph.compile_s for ph in res.phases)),
            "run": float(sum(ph.run_s for ph in res.phases)),
        },
        "initial_state": {s: float(v) for s, v in zip(reg.STATES, np.asarray(x0))},
        "initial_state_source": ic.source,
        "initial_flows": flows,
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
    out["timing_s"]["total"] = time.perf_counter() - t_all
    return out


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
