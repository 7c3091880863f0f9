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
    # guards, each only when its trigger fires; every refit keeps the lower cost
    bad, zr = refine.valve_proposal(patient, pr, f.z, f.at[1])
    if bad and config.valve_check == "repair":
        f.refit_keep_lower("t = 0 valve repair", zr, detail=f"{', '.join(bad)} more than "
                           f"{refine.VALVE_T0_LIMIT:g} noise SDs off at t = 0: atrial V(0) from the valve law")
    sd = intervals.linearised(patient, pr, ic, f.z, f.at).sd
    for name, zs in refine.release_proposals(pr, f.z, f.at, sd):
        f.refit_keep_lower("release from a bound", zs, detail=f"{name} at a bound that does not hold it: refitted "
                           "from mid-range", max_iterations=refine.SEARCH_ITERATIONS)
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
    if gof is not None and not gof["passed"] and gof["chi_square"] < refine.RESCUE_RATIO * gof["dof"]:
        # near the noise floor, not far above it: a local minimum, not a model that misses the data
        for j, z0 in enumerate(starting_points(patient, pr, "nominal", 0, refine.RESCUE_STARTS + 1)[1:]):
            f.refit_keep_lower(f"rescue start {j + 1}", z0, whole=True,
                               detail=f"chi-square {gof['chi_square']:.5g} on {gof['dof']} degrees of freedom: "
                                      "a local minimum; the method from a Latin-hypercube start")
            gof = _gof(f)
            if gof["passed"]:
                break
    # intervals from the final Jacobian, widened by the residuals' scale under misfit
    t = time.perf_counter()
    scale = 1.0 if gof is None or gof["passed"] else float(np.sqrt(gof["chi_square"] / max(gof["dof"], 1)))
    unc = intervals.linearised(patient, pr, ic, f.z, f.at, scale)
    f.stages.append(Stage("linearised intervals", 0, 0, 0.0, time.perf_counter() - t, f.cost, f.cost, True, ""))
    prof = {}
    which = intervals.pick(config.profile, unc, pr.names)
    if which:
        t, s0, c0 = time.perf_counter(), f.jac.solves, f.cost
        prof = intervals.profiles(f, unc, which, scale)
        if f.cost < c0:  # a lower minimum was adopted: intervals again, from there
            unc = intervals.linearised(patient, pr, ic, f.z, f.at, scale)
            prof = {}
        f.stages.append(Stage("profile likelihood", 0, f.jac.solves - s0, 0.0, time.perf_counter() - t, c0, f.cost,
                              bool(prof), "", f"{len(prof)} unknowns profiled"))
    return _result(patient, config, pr, ic, f, Z0, unc, gof, scale, prof, t_all)


def _gof(f: Fitter) -> dict | None:
    return uncertainty.goodness_of_fit(f.cost, f.pr.n_residuals, f.pr.k) if f.pr.weights == "noise" else None


def _none(v):
    v = float(v)
    return v if np.isfinite(v) else None


def _result(patient, config, pr, ic, f: Fitter, Z0, unc, gof, scale, prof, t_all) -> EstimateResult:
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
        noise_model=unc.noise_model, goodness_of_fit=None if gof is None else GoodnessOfFit(**gof),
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
