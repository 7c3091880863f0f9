"""``estimate(patient, config)``: start -> fit -> guards -> intervals -> result, on one screen."""

from __future__ import annotations

import time

from .. import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import jax.numpy as jnp
import numpy as np

from .. import model, uncertainty
from .. import registry as reg
from ..schema import InputError, Patient
from ..solve import SolverError
from . import intervals, refine
from .build import build_problem, channel_slices, held_parameters, n_anchored, truth_point
from .config import EstimateConfig
from .fit import Fitter, Stage
from .methods import ic_directions
from .result import (ChannelCurve, Correlation, EstimateResult, FitCurves, GoodnessOfFit, ParameterRow, StageRecord,
                     Timing, ValveCheck)
from .problem import Z_EPS
from .start import starting_points


def prepare(patient: Patient, config: EstimateConfig):
    """The problem and initial state, every check of the file against the configuration done
    (:class:`cvfit.schema.InputError` naming the field): what :func:`estimate` does before any solve."""
    pr, ic = build_problem(patient, config)
    if isinstance(config.profile, tuple):
        for n in config.profile:
            if n not in pr.names:
                raise InputError(f"profile: {n} is not an unknown of this estimate ({', '.join(pr.names)})")
    return pr, ic


def estimate(patient: Patient, config: EstimateConfig = EstimateConfig()) -> EstimateResult:
    """Estimate the unknowns of one patient. Raises :class:`cvfit.schema.InputError` for a file
    the configuration cannot fit and :class:`cvfit.solve.SolverError` where no fit has a finite cost."""
    t_all = time.perf_counter()
    pr, ic = prepare(patient, config)
    Z0 = starting_points(patient, pr, config.start, config.seed, config.starts)
    f = Fitter(pr, ic_directions(ic.errors), config.method, config.max_iterations)
    f.first_fit(Z0)
    if not np.isfinite(f.cost):
        raise SolverError("no fit reached a finite cost: the model solve failed at every point tried")
    activation = ("flexible: eq. 4's timing, time warps and double-Hill weight estimated" if config.activation == "flexible"
                  else "cosine: eq. 4 at its nominal timing")
    _guards(patient, config, pr, ic, f)
    gof = _gof(f)
    if config.activation == "auto" and gof is not None and not gof["passed"]:  # eq. 4 misses the data
        pr, f, Z0, activation = _flexible(patient, config, pr, ic, f, Z0)
        if activation.startswith("flexible"):  # its guards on the search's budget (a repair ran 33 s)
            _guards(patient, config, pr, ic, f, refine.SEARCH_ITERATIONS)
    gof = _gof(f)
    if gof is not None and not gof["passed"]:  # not at the noise floor: a search with a fixed budget
        t = time.perf_counter()
        scan = refine.scan_proposal(pr, f.z)
        if scan is None:
            f.stages.append(Stage("coordinate scan", 0, refine.SCAN_POINTS * pr.k + 1, 0.0, time.perf_counter() - t,
                                  f.cost, f.cost, False, "", "no scan point lowers the cost"))
        else:
            name, zs, c_scan, _, n = scan
            f.refit_keep_lower("coordinate scan", zs, detail=f"{name} -> {zs[pr.names.index(name)]:.2f} (scaled) "
                               f"lowers the cost to {c_scan:.6g}", extra_solves=n, max_iterations=refine.SEARCH_ITERATIONS,
                               started=t)
        gof = _gof(f)
    if (gof is not None and not gof["passed"] and gof["chi_square"] < refine.RESCUE_RATIO * gof["dof"]
            and activation.startswith("cosine")):
        # eq. 4 near the noise floor, not far above it: a local minimum, not a model that misses the data
        for j, z0 in enumerate(starting_points(patient, pr, "nominal", 0, refine.RESCUE_STARTS + 1)[1:]):
            f.refit_keep_lower(f"rescue start {j + 1}", z0, whole=True,
                               detail=f"chi-square {gof['chi_square']:.5g} on {gof['dof']} degrees of freedom: "
                                      "a local minimum; the method from a Latin-hypercube start")
            gof = _gof(f)
            if gof["passed"]:
                break
    # intervals from the final Jacobian; under misfit from the residuals' own variance and correlation
    t = time.perf_counter()
    missed = gof is not None and not gof["passed"]
    scale = float(np.sqrt(gof["chi_square"] / max(gof["dof"], 1))) if missed else 1.0
    unc = intervals.linearised(patient, pr, ic, f.z, f.at, missed)
    f.stages.append(Stage("linearised intervals", 0, 0, 0.0, time.perf_counter() - t, f.cost, f.cost, True, ""))
    prof = {}
    which = intervals.pick(config.profile, unc, pr.names)
    if which:
        t, s0, c0 = time.perf_counter(), f.jac.solves, f.cost
        prof = intervals.profiles(f, unc, which, scale)
        if f.cost < c0:  # a lower minimum was adopted: intervals again, from there
            unc = intervals.linearised(patient, pr, ic, f.z, f.at, missed)
            prof = {}
        f.stages.append(Stage("profile likelihood", 0, f.jac.solves - s0, 0.0, time.perf_counter() - t, c0, f.cost,
                              bool(prof), "", f"{len(prof)} unknowns profiled"))
    return _result(patient, config, pr, ic, f, Z0, unc, gof, scale, prof, t_all, activation)


def _guards(patient: Patient, config: EstimateConfig, pr, ic, f: Fitter, budget: int | None = None) -> None:
    """The t = 0 valve repair and the release from a bound, each only when its trigger fires, each a
    refit that keeps the lower cost (``budget``: the repair's iteration limit)."""
    bad, zr = refine.valve_proposal(patient, pr, f.z, f.at[1])
    if bad and config.valve_check == "repair":
        f.refit_keep_lower("t = 0 valve repair", zr, detail=f"{', '.join(bad)} more than "
                           f"{refine.VALVE_T0_LIMIT:g} noise SDs off at t = 0: atrial V(0) from the valve law",
                           max_iterations=budget)
    sd = intervals.linearised(patient, pr, ic, f.z, f.at).sd
    for name, zs in refine.release_proposals(pr, f.z, f.at, sd):
        f.refit_keep_lower("release from a bound", zs, detail=f"{name} at a bound that does not hold it: refitted "
                           "from mid-range", max_iterations=refine.SEARCH_ITERATIONS)


def _carry(z, pr, pr2) -> np.ndarray:
    """Scaled point ``z`` of ``pr`` in the unknowns of ``pr2`` (the new ones at their nominal values)."""
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta = dict(zip(pr.names, lo + np.asarray(z) * (hi - lo)))
    lo2, hi2 = np.asarray(pr2.lower), np.asarray(pr2.upper)
    th2 = np.array([theta.get(n, reg.BY_NAME[n].nominal if n in reg.BY_NAME else np.nan) for n in pr2.names])
    return np.clip((th2 - lo2) / (hi2 - lo2), Z_EPS, 1 - Z_EPS)


def _flexible(patient: Patient, config: EstimateConfig, pr, ic, f: Fitter, Z0):
    """``activation auto`` where the cosine misses the data: the flexible activation fitted from the
    start (from the cosine's estimate it stayed in the cosine's basin: docs/model.md), kept where its
    BIC ``chi2 + k ln n`` is below the guarded cosine's. Returns (pr, f, Z0, how)."""
    t = time.perf_counter()
    pr2, _ = build_problem(patient, config, flexible=True)
    if pr2.k == pr.k:
        return pr, f, Z0, "cosine: eq. 4 (its timing known or estimated: no flexible activation to try)"
    f2 = Fitter(pr2, ic_directions(ic.errors), config.method, config.max_iterations)
    Z02 = np.array([_carry(z, pr, pr2) for z in np.atleast_2d(Z0)])
    f2.refit_keep_lower("flexible activation", Z02[0], started=t, whole=True,
                        detail="the goodness-of-fit test failed: " + ", ".join(n for n in pr2.names if n not in pr.names)
                        + " estimated with the others, from the start")
    log_n = np.log(pr.n_residuals)
    bic = f.cost + pr.k * log_n
    if not f2.cost + pr2.k * log_n < bic:  # the start's basin is worse: from the cosine's estimate too
        f2.refit_keep_lower("flexible activation", _carry(f.z, pr, pr2), detail="from the cosine's estimate")
    bic2 = f2.cost + pr2.k * log_n
    verdict = f"BIC {bic2:.6g} against the cosine's {bic:.6g}"
    won = bool(bic2 < bic)
    tried = [st._replace(adopted=won and st.adopted) for st in f2.stages]
    tried[0] = tried[0]._replace(cost_before=f.cost, compile_s=f2.compile_s + tried[0].compile_s)
    tried[-1] = tried[-1]._replace(detail=tried[-1].detail + "; " + verdict)
    if not won:
        f.stages += tried
        return pr, f, Z0, f"cosine: eq. 4 at its nominal timing (the flexible activation's {verdict})"
    f2.stages = f.stages + tried
    f2.compile_s = f.compile_s
    return pr2, f2, Z02, (
        f"flexible: eq. 4's timing, time warps and double-Hill weight estimated (the goodness-of-fit test failed; {verdict})")


def _gof(f: Fitter) -> dict | None:
    return uncertainty.goodness_of_fit(f.cost, f.pr.n_residuals, f.pr.k) if f.pr.weights == "noise" else None


def _none(v):
    v = float(v)
    return v if np.isfinite(v) else None


def _result(patient, config, pr, ic, f: Fitter, Z0, unc, gof, scale, prof, t_all, activation) -> EstimateResult:
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    theta, theta0 = lo + f.z * (hi - lo), lo + Z0[0] * (hi - lo)
    truth = patient.truth
    zt = truth_point(patient, pr) if truth is not None else None
    rows = []
    for i, n in enumerate(pr.names):
        is_par = n in reg.BY_NAME
        ci = (float(unc.ci_low[i]), float(unc.ci_high[i]))
        kind = "parameter" if is_par else "initial volume" if n in pr.volumes else "initial pressure"
        if i in prof:
            ci = prof[i].interval
        tv = None if zt is None else float(lo[i] + zt[i] * (hi[i] - lo[i]))
        rows.append(ParameterRow(
            name=n, kind=kind, unit=reg.BY_NAME[n].unit if is_par else reg.STATE_UNITS[n],
            estimate=float(theta[i]), start=float(theta0[i]), lower=float(lo[i]), upper=float(hi[i]),
            at_bound=bool(f.z[i] < 1e-4 or f.z[i] > 1 - 1e-4), sd=_none(unc.sd[i]), ci95=ci,
            interval="profile" if i in prof else "linearised", identifiable=not unc.flags[i], flags=list(unc.flags[i]),
            truth=tv, ape_percent=None if tv in (None, 0.0) else float(100 * abs(theta[i] - tv) / abs(tv))))
    na = n_anchored(pr)
    apes = [r.ape_percent for r in rows[:pr.k - na] if r.ape_percent is not None]
    ys = f.at[0]
    p, x0, *_ = refine.at_t0(jnp.asarray(f.z), pr)
    cost_at_truth = None
    if zt is not None:
        at_t = f.jac(zt)
        cost_at_truth = None if at_t is None else float(at_t[1] @ at_t[1])
    by_stage = {}
    for s in f.stages:
        key = s.name.split(":")[0]
        by_stage[key] = by_stage.get(key, 0.0) + s.compile_s + s.run_s
    compile_s = f.compile_s + sum(s.compile_s for s in f.stages)
    total = time.perf_counter() - t_all
    return EstimateResult(
        patient=patient.id, config=config,
        elastances={n: float(theta[pr.names.index(n)]) if n in pr.names else float(p[reg.index(n)])
                    for n in ("E_lv_s", "E_lv_d")},
        parameters=rows, mape_percent=float(np.mean(apes)) if apes else None,
        cost=f.cost, mse=f.cost / pr.n_residuals, n_residuals=pr.n_residuals, weights=pr.weights,
        activation=activation, noise_model=unc.noise_model, goodness_of_fit=None if gof is None else GoodnessOfFit(**gof),
        misfit=intervals.misfit(patient, pr, f.at[1], gof, scale), cost_at_truth=cost_at_truth,
        iterations=f.iterations, model_solves=f.solves + (1 if zt is not None else 0),
        stopped_by=next((s.stopped_by for s in reversed(f.stages) if s.adopted and s.stopped_by), ""),
        stages=[StageRecord(name=s.name, iterations=s.iterations, model_solves=s.solves, compile_s=s.compile_s,
                            run_s=s.run_s, cost_before=s.cost_before, cost_after=s.cost_after, adopted=s.adopted,
                            stopped_by=s.stopped_by, detail=s.detail) for s in f.stages],
        valve_check=[ValveCheck(**c) for c in refine.valve_checks(patient, pr, f.z, f.at[1])],
        correlation=Correlation(names=list(pr.names),
                                matrix=[[_none(v) for v in row] for row in unc.correlation]),
        initial_state={s: float(v) for s, v in zip(reg.STATES, np.asarray(x0))},
        initial_state_source=ic.source, known_parameters=dict(patient.known_parameters),
        held_parameters=held_parameters(patient, config),
        timing=Timing(compile_s=compile_s, run_s=total - compile_s, total_s=total,
                      by_stage={"compile": f.compile_s, **by_stage}),
        fit=FitCurves(t=[float(t) for t in np.asarray(pr.ts)],
                      channels={c: ChannelCurve(t=list(ch.t), measured=list(ch.values),  # fitted: as measured
                                                fitted=[float(v) for v in np.asarray(ch.values) + np.asarray(
                                                    f.at[1])[sl] * float(pr.scale[i])])
                                for i, ((c, ch), sl) in enumerate(zip(patient.channels.items(),
                                                                      channel_slices(patient).values()))},
                      P_lv=[float(v) for v in ys[:, model.OUTPUT_INDEX["P_lv"]]],
                      V_lv=[float(v) for v in ys[:, model.OUTPUT_INDEX["V_lv"]]]))
