"""Starting points: from the data (default), the registry's nominal values, the middle of the
bounds (the study's), a seeded random point, and a Latin hypercube for more starts.

**From the data** (``data``): the nominal point with the end-systolic elastance replaced by the
single-beat estimate ``E_lv_s = P_es / (ESV - V_lv0)`` (Suga and Sagawa's end-systolic
pressure-volume relation through the unstressed volume): ``ESV`` the smallest V_lv sample, else
EDV - SV (the first V_lv sample or EDV_lv, less SV_lv or the integral of Q_ao); ``P_es`` the
arterial pressure at the end of ejection (the V_lv minimum, else the first sample after the
aortic flow's peak below 5 % of it), else 0.9 x the systolic pressure. Closed-form starts of the
Windkessel (R_SAT from MAP / CO, C_SAT from SV / PP) were measured and dropped: with the
series resistances and the sinus compliance held at nominal values they were 26-112 % off
(docs/model.md "starting point"). The anchored unknowns (P_SAT(0), the initial volumes) start at
their measured values.
"""

from __future__ import annotations

import numpy as np

from .. import registry as reg
from ..schema import Patient
from .build import INITIAL_PRESSURE_START, n_anchored
from .problem import Z_EPS, Problem


def data_parameters(patient: Patient) -> dict[str, float]:
    """Parameter values computed from the measurements (module docstring)."""
    ch, sc, T = patient.channels, patient.scalars, patient.heart_period
    v0 = float(reg.vector(patient.known_parameters)[reg.index("V_lv0")])
    p = np.asarray(ch["P_SAT"].values)
    t_p = np.asarray(ch["P_SAT"].t)
    p_es, esv = 0.9 * float(np.max(p)), None
    if "V_lv" in ch:
        v = np.asarray(ch["V_lv"].values)
        esv, p_es = float(v.min()), float(np.interp(ch["V_lv"].t[int(np.argmin(v))], t_p, p))
    else:
        edv = float(sc["EDV_lv"]) if "EDV_lv" in sc else None
        sv = float(sc["SV_lv"]) if "SV_lv" in sc else float(np.mean(ch["Q_ao"].values) * T) if "Q_ao" in ch else None
        if edv is not None and sv is not None:
            esv = edv - sv
        if "Q_ao" in ch:
            q = np.asarray(ch["Q_ao"].values)
            after = np.nonzero((np.arange(q.size) > np.argmax(q)) & (q < 0.05 * q.max()))[0]
            if after.size:
                p_es = float(np.interp(ch["Q_ao"].t[after[0]], t_p, p))
    if esv is None or not esv > v0:
        return {}
    return {"E_lv_s": p_es / (esv - v0)}


def start_point(patient: Patient, pr: Problem, how: str, seed: int | None) -> np.ndarray:
    """The scaled start of rule ``how`` (``data``, ``nominal``, ``mid``, ``random``)."""
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    k, na = pr.k, n_anchored(pr)
    if how in ("data", "nominal"):
        over = data_parameters(patient) if how == "data" else {}
        theta = np.array([over.get(n, reg.BY_NAME[n].nominal) if n in reg.BY_NAME
                          else INITIAL_PRESSURE_START.get(n, 0.5 * (lo[i] + hi[i])) for i, n in enumerate(pr.names)])
        z = (theta - lo) / (hi - lo)
    elif how == "mid":
        z = np.full(k, 0.5)
    elif how == "random":
        z = np.random.default_rng(seed).uniform(0.2, 0.8, size=k)
    else:
        raise ValueError(f"unknown start {how!r}")
    z[k - na:] = 0.5  # the anchored unknowns at their measured values
    return np.clip(z, 0.01, 0.99) if how == "data" else np.clip(z, Z_EPS, 1 - Z_EPS)


def starting_points(patient: Patient, pr: Problem, how: str, seed: int | None, n: int) -> np.ndarray:
    """(n, k): ``how``'s start, then a seeded Latin hypercube over [0.05, 0.95] (anchored unknowns
    at their measured values)."""
    z0 = start_point(patient, pr, how, seed)
    if n == 1:
        return z0[None]
    from scipy.stats import qmc

    k = pr.k - n_anchored(pr)
    lhs = qmc.LatinHypercube(d=k, seed=0 if seed is None else seed).random(n - 1)
    return np.vstack([z0, np.hstack([0.05 + 0.9 * lhs, np.tile(z0[k:], (n - 1, 1))])])
