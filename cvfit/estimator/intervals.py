"""Intervals at the estimate, where the model misses the data, and profiles on request.

**Linearised intervals** from the final Jacobian (:func:`cvfit.uncertainty.analyse`). **Under
misfit** (the goodness-of-fit test failed) the stated noise is not the error: the residuals' own
variance and lag-1 autocorrelation per channel take its place
(:func:`cvfit.uncertainty.misfit_covariance`), and the profile threshold becomes ``3.84 s^2``,
``s = sqrt(chi2 / dof)``.
"""

from __future__ import annotations

import numpy as np

from .. import profile as P
from .. import uncertainty
from ..schema import Patient
from .build import InitialState, channel_slices, stated_noise
from .methods import levenberg_marquardt
from .problem import Problem
from .result import ChannelMisfit, Misfit

WINDOWS = 10  # the beat is cut in this many windows to say where a channel is missed


def residual_channels(patient: Patient, pr: Problem):
    """(stated noise SD of each residual's channel in scaled units, each scalar residual its own
    channel -- None unless every channel states one; the channel of each residual)."""
    d, m = len(patient.channels), pr.prior_index.shape[0]
    stated = stated_noise(patient, pr.scale)
    if stated is not None:
        stated = np.concatenate([stated, np.full(m, float(np.sqrt(np.mean(stated ** 2))))])
    counts = [len(c.t) for c in patient.channels.values()]
    return stated, np.concatenate([np.repeat(np.arange(d), counts), d + np.arange(m)])


def linearised(patient: Patient, pr: Problem, ic: InitialState, z, at, misfit: bool = False):
    """:class:`cvfit.uncertainty.Uncertainty` at ``z`` from ``at`` = (outputs, r, J, J_ic); with
    ``misfit`` the data's part from the residuals themselves (module docstring)."""
    _, r, J, J_ic = at
    stated, channel_of = residual_channels(patient, pr)
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    return uncertainty.analyse(list(pr.names), lo + z * (hi - lo), lo, hi, np.asarray(z), J, np.asarray(r), channel_of,
                               stated, J_nuisance=J_ic, sd_nuisance=np.array([sd for _, sd in ic.errors]),
                               misfit=misfit)


def misfit(patient: Patient, pr: Problem, r, gof, scale: float) -> Misfit:
    """Per channel: the RMS residual (noise SDs under noise weights, channel ranges under range
    weights), its share of the cost, and the tenth of the beat where it is missed most."""
    T = patient.heart_period
    total = float(r @ r)
    rows = []
    for name, sl in channel_slices(patient).items():
        rc, ts = r[sl], np.asarray(patient.channels[name].t)
        win = np.minimum((ts / T * WINDOWS).astype(int), WINDOWS - 1)
        ms = [float(np.mean(rc[win == w] ** 2)) if np.any(win == w) else 0.0 for w in range(WINDOWS)]
        w = int(np.argmax(ms))
        rows.append(ChannelMisfit(channel=name, rms=float(np.sqrt(np.mean(rc ** 2))),
                                  cost_share=float(rc @ rc) / total if total > 0 else 0.0,
                                  worst_window_s=(w * T / WINDOWS, (w + 1) * T / WINDOWS),
                                  worst_window_rms=float(np.sqrt(ms[w]))))
    rows.sort(key=lambda m: -m.cost_share)
    if gof is None:
        summary = "range weights: no goodness-of-fit test (the channels state no noise SD)"
        described = True
    elif gof["passed"]:
        summary = f"the model describes these data (chi-square test p = {gof['p_value']:.2g})"
        described = True
    else:
        worst = rows[0]
        summary = (f"the model does not describe these data (chi-square {gof['chi_square']:.4g} on {gof['dof']} degrees "
                   f"of freedom, p = {gof['p_value']:.2g}): {worst.channel} carries {100 * worst.cost_share:.0f} % of "
                   f"the cost, RMS {worst.rms:.2g} noise SDs, worst at t = {worst.worst_window_s[0]:.2f}-"
                   f"{worst.worst_window_s[1]:.2f} s; intervals from the residuals' own variance and correlation")
        described = False
    return Misfit(described=described, summary=summary, interval_scale=scale, channels=rows)


def pick(rule, unc, names) -> list[int]:
    """The unknowns a profile rule names: ``flagged`` (a linearised flag or an interval reaching a
    bound), ``all``, or names (each must be an unknown)."""
    if rule == "none":
        return []
    if rule == "all":
        return list(range(len(names)))
    if rule == "flagged":
        return [i for i, f in enumerate(unc.flags) if f or unc.bound_active[i]]
    return [names.index(n) for n in rule]


def profiles(fitter, unc, which: list[int], scale: float) -> dict:
    """Profile-likelihood intervals (:mod:`cvfit.profile`) of unknowns ``which`` at the estimate,
    each point a Levenberg-Marquardt fit of the others (the estimate's compiled program). Returns
    {index: Profile}; a lower minimum a profile finds is refitted from (keep the lower)."""
    pr, z, c = fitter.pr, fitter.z, fitter.cost

    def fit_point(ph, z0):
        run, _ = levenberg_marquardt(fitter.jac.with_problem(ph), z0, fitter.max_iterations)
        return run.z, run.cost, run.solves

    def gradient(ph, zz):
        at = fitter.jac.with_problem(ph)(zz)
        return (np.zeros_like(zz) if at is None else 2 * at[2].T @ at[1]), 1

    out = {}
    for i in which:
        lin = (float(unc.ci_low[i]), float(unc.ci_high[i]))
        out[i] = P.profile_unknown(pr, z, c, i, lin, pr.names[i], threshold=P.PROFILE_DELTA * scale ** 2,
                                   fit_point=fit_point, gradient=gradient)
    better = [pf.better for pf in out.values() if pf.better is not None]
    if better:
        v, _, zb = min(better, key=lambda b: b[1])
        fitter.refit_keep_lower("refit from a profile's lower minimum", zb)
    return out
