"""An independent NumPy/SciPy implementation of the paper's equations (1-17), for tests only.

Written from the paper, not from cvfit.model: plain Python floats, a dict of parameters, and
``scipy.integrate.solve_ivp``. Only the parameter *values* come from the registry (data).
The valve square root carries the same regularisation as cvfit (delta = 1e-3 mmHg), because
it is part of the model cvfit solves; ``delta=0`` gives the paper's exact law.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

STATES = ["V_lv", "V_la", "P_AS", "Q_AS", "P_SAT", "Q_SAT", "P_SVN",
          "V_rv", "V_ra", "P_PS", "Q_PS", "P_PAT", "Q_PAT", "P_PVN"]


def f_vent(t, T, t1f, t2f, a_rise=0.0, a_fall=0.0, w_hill=0.0):
    """Eq. 4 on warped time x -> x + a x (1 - x), blended with Stergiopulos et al.'s double-Hill
    curve (tau1 0.269 T, tau2 0.452 T, m1 1.32, m2 27.4), whose peak is found here by bisection
    of its derivative's sign."""
    tau = t % T
    T1, T2 = t1f * T, t2f * T
    if tau < T1:
        x = tau / T1
        f = 1 - math.cos(math.pi * (x + a_rise * x * (1 - x)))
    elif tau < T2:
        y = (tau - T1) / (T2 - T1)
        f = 1 + math.cos(math.pi * (y + a_fall * y * (1 - y)))
    else:
        f = 0.0
    return (1 - w_hill) * f + w_hill * 2 * _hill(tau / T) / _HILL_MAX if w_hill else f


def _hill(u):
    a, b = (u / 0.269) ** 1.32, (u / 0.452) ** 27.4
    return a / (1 + a) / (1 + b)


def _hill_max():
    lo, hi = 0.2, 0.5  # the peak lies between onset and relaxation
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _hill(mid + 1e-12) > _hill(mid - 1e-12) else (lo, mid)
    return _hill(lo)


_HILL_MAX = _hill_max()


def f_atr(t, T, taf, D):
    tau = (t - D) % T
    Ta = taf * T
    return 0.0 if tau < Ta else 1 - math.cos(2 * math.pi * (tau - Ta) / (T - Ta))


def valve(p_in, p_ex, cq, armax, armin, delta):
    dp = p_in - p_ex
    ar = armax if dp >= 0 else armin
    if delta == 0:
        root = math.copysign(math.sqrt(abs(dp)), dp)
    else:
        root = dp / (dp * dp + delta * delta) ** 0.25
    return cq * ar * root


def rhs(t, x, P, delta=1e-3):
    (V_lv, V_la, P_AS, Q_AS, P_SAT, Q_SAT, P_SVN,
     V_rv, V_ra, P_PS, Q_PS, P_PAT, Q_PAT, P_PVN) = x
    T = P["T"]
    fv = f_vent(t, T, P["T1_frac"], P["T2_frac"], P.get("a_rise", 0.0), P.get("a_fall", 0.0), P.get("w_hill", 0.0))
    fa = f_atr(t, T, P["Ta_frac"], P["D"])
    e_lv = P["E_lv_d"] + (P["E_lv_s"] - P["E_lv_d"]) / 2 * fv
    e_rv = P["E_rv_d"] + (P["E_rv_s"] - P["E_rv_d"]) / 2 * fv
    e_la = P["E_la_min"] + (P["E_la_max"] - P["E_la_min"]) / 2 * fa
    e_ra = P["E_ra_min"] + (P["E_ra_max"] - P["E_ra_min"]) / 2 * fa
    p_lv = P["P_0"] + e_lv * (V_lv - P["V_lv0"])
    p_la = P["P_0"] + e_la * (V_la - P["V_la0"])
    p_rv = P["P_0"] + e_rv * (V_rv - P["V_rv0"])
    p_ra = P["P_0"] + e_ra * (V_ra - P["V_ra0"])
    q_mi = valve(p_la, p_lv, P["CQ_mi"], P["AR_mi_max"], P["AR_mi_min"], delta)
    q_ao = valve(p_lv, P_AS, P["CQ_ao"], P["AR_ao_max"], P["AR_ao_min"], delta)
    q_ti = valve(p_ra, p_rv, P["CQ_ti"], P["AR_ti_max"], P["AR_ti_min"], delta)
    q_po = valve(p_rv, P_PS, P["CQ_po"], P["AR_po_max"], P["AR_po_min"], delta)
    # arterioles and capillaries: pure resistances in series with the artery (eq. 12-13)
    p_sar = P_SVN + Q_SAT * (P["R_SAR"] + P["R_SCP"])
    p_par = P_PVN + Q_PAT * (P["R_PAR"] + P["R_PCP"])
    q_svn = (P_SVN - p_ra) / P["R_SVN"]
    q_pvn = (P_PVN - p_la) / P["R_PVN"]
    return [
        q_mi - q_ao,
        q_pvn - q_mi,
        (q_ao - Q_AS) / P["C_AS"],
        (P_AS - P_SAT - P["R_AS"] * Q_AS) / P["L_AS"],
        (Q_AS - Q_SAT) / P["C_SAT"],
        (P_SAT - p_sar - P["R_SAT"] * Q_SAT) / P["L_SAT"],
        (Q_SAT - q_svn) / P["C_SVN"],
        q_ti - q_po,
        q_svn - q_ti,
        (q_po - Q_PS) / P["C_PS"],
        (P_PS - P_PAT - P["R_PS"] * Q_PS) / P["L_PS"],
        (Q_PS - Q_PAT) / P["C_PAT"],
        (P_PAT - p_par - P["R_PAT"] * Q_PAT) / P["L_PAT"],
        (Q_PAT - q_pvn) / P["C_PVN"],
    ]


def beat(x0, P, ts, rtol=1e-9, atol=1e-9, method="LSODA"):
    """One beat [0, T] from x0; returns (states at ts (n_t, 14), state at T)."""
    T = P["T"]
    sol = solve_ivp(rhs, (0.0, T), np.asarray(x0, float), method=method, t_eval=np.append(ts, T),
                    args=(P,), rtol=rtol, atol=atol)
    assert sol.success, sol.message
    return sol.y[:, :-1].T, sol.y[:, -1]


def steady_state(x0, P, ts, tol=1e-6, max_beats=200, **kw):
    x = np.asarray(x0, float)
    for n in range(1, max_beats + 1):
        xs, x1 = beat(x, P, ts, **kw)
        rng = np.maximum(np.ptp(xs, axis=0), 1e-9)
        if np.max(np.abs(x1 - x) / rng) < tol:
            return x, xs, n
        x = x1
    raise RuntimeError("reference steady state did not converge")
