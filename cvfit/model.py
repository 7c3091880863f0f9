"""The 14-state lumped-parameter circulation model (paper eq. 1-17) as pure JAX kernels.

State ``x`` (paper order, see :data:`cvfit.registry.STATES`)::

    x = [V_lv, V_la, P_AS, Q_AS, P_SAT, Q_SAT, P_SVN, V_rv, V_ra, P_PS, Q_PS, P_PAT, Q_PAT, P_PVN]

Parameters ``p``: the flat registry vector (:data:`cvfit.registry.NAMES`).

Heart chambers (eq. 1-7), ``c`` in {lv, la, rv, ra}::

    P_c = P_0 + e_c(t) (V_c - V_c0)
    e_v(t) = E_v_d + (E_v_s - E_v_d)/2 * f(t mod T)                      ventricles
    e_a(t) = E_a_min + (E_a_max - E_a_min)/2 * f_a((t - D) mod T)        atria

Valves (eq. 11-14), ``Q = CQ * A_r * s(P_in - P_ex)`` with ``A_r = AR_max`` when
``P_in >= P_ex`` and ``AR_min`` otherwise. ``s(dp)`` is the signed square root
``sign(dp) sqrt|dp|`` regularised as ``dp / (dp^2 + delta^2)^(1/4)``
(:data:`VALVE_DELTA`), whose derivative is bounded by ``delta^(-1/2)``: the exact law has an
infinite derivative at ``dp = 0`` and would put inf/NaN into the forward sensitivities.

Vasculature (eq. 8-17), systemic loop (the pulmonary loop is the same with PS, PAT, PAR, PCP,
PVN and the left atrium as the sink)::

    L_AS  dQ_AS/dt  = P_AS - P_SAT - R_AS Q_AS
    C_AS  dP_AS/dt  = Q_ao - Q_AS
    L_SAT dQ_SAT/dt = P_SAT - P_SVN - (R_SAT + R_SAR + R_SCP) Q_SAT     (eq. 10, 12, 13)
    C_SAT dP_SAT/dt = Q_AS - Q_SAT
    C_SVN dP_SVN/dt = Q_SAT - Q_SVN,      Q_SVN = (P_SVN - P_ra) / R_SVN

Chamber volumes: ``dV_lv = Q_mi - Q_ao``, ``dV_la = Q_PVN - Q_mi``, ``dV_rv = Q_ti - Q_po``,
``dV_ra = Q_SVN - Q_ti``.
"""

from __future__ import annotations

from . import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import jax.numpy as jnp
import numpy as np

from . import registry as reg

#: Regularisation of the valve square root [mmHg]. The relative change of the flow is below
#: (delta/dp)^2 / 4, and the derivative is bounded by delta^(-1/2) = 31.6 mmHg^(-1/2). Measured
#: on the healthy steady state: outputs move by < 1e-4 of their range against delta = 1e-4,
#: while delta = 1e-2 moves Q_ti by 0.6 % (the atrioventricular valves run at dp of
#: hundredths of a mmHg in diastasis). See docs/model.md, "Valve law".
VALVE_DELTA = 1e-3

#: Observable outputs: every chamber pressure and volume, the four valve flows, the vascular
#: states. Names are the channel names of the patient file.
OUTPUTS: tuple[str, ...] = (
    "P_lv", "P_la", "P_rv", "P_ra",
    "V_lv", "V_la", "V_rv", "V_ra",
    "Q_mi", "Q_ao", "Q_ti", "Q_po",
    "P_AS", "P_SAT", "P_SVN", "P_PS", "P_PAT", "P_PVN",
    "Q_AS", "Q_SAT", "Q_SVN", "Q_PS", "Q_PAT", "Q_PVN",
)
OUTPUT_UNITS: dict[str, str] = {
    o: ("mL" if o[0] == "V" else "mmHg" if o[0] == "P" else "mL/s") for o in OUTPUTS
}
OUTPUT_INDEX: dict[str, int] = {o: i for i, o in enumerate(OUTPUTS)}

_I = {n: reg.index(n) for n in reg.NAMES}
_S = reg.STATE_INDEX


#: Stergiopulos et al. (1996) double-Hill activation: onset and relaxation times as fractions of
#: T, and steepness; its peak (computed once) is scaled to 2 like eq. 4's.
HILL_TAU = (0.269, 0.452)
HILL_M = (1.32, 27.4)


def _hill(u, xp=jnp):
    """``h(u)`` for u = tau / T in [0, 1); h(0) = 0 with finite derivatives there."""
    pos = u > 0.0
    lu = xp.log(xp.where(pos, u, 1.0))
    g1 = xp.exp(HILL_M[0] * (lu - np.log(HILL_TAU[0])))
    g2 = xp.exp(HILL_M[1] * (lu - np.log(HILL_TAU[1])))
    return xp.where(pos, g1 / (1.0 + g1) / (1.0 + g2), 0.0)


_HILL_PEAK = float(np.max(_hill(np.linspace(0.0, 1.0, 200_001), np)))


def cosine_activation(t, T, T1_frac, T2_frac):
    """Bozkurt's ventricular activation f(t) in [0, 2] (eq. 4), periodic in T."""
    tau = jnp.mod(t, T)
    T1 = T1_frac * T
    T2 = T2_frac * T
    rise = 1.0 - jnp.cos(jnp.pi * tau / T1)
    fall = 1.0 + jnp.cos(jnp.pi * (tau - T1) / (T2 - T1))
    return jnp.where(tau < T1, rise, jnp.where(tau < T2, fall, 0.0))


def ventricular_activation(t, T, T1_frac, T2_frac, a_rise=0.0, a_fall=0.0, w_hill=0.0):
    """Ventricular activation f(t) in [0, 2], periodic in T.

    The study's cosine (eq. 4) on warped time (a = 0: eq. 4 exactly; smooth in t inside each
    piece, flat at T1 and T2 as eq. 4)::

        f = 1 - cos(pi w(tau / T1, a_rise))                   tau < T1
        f = 1 + cos(pi w((tau - T1) / (T2 - T1), a_fall))     T1 <= tau < T2,    w(x, a) = x + a x (1 - x)

    blended with weight ``w_hill`` into Stergiopulos' double-Hill ``2 h(tau / T) / max h``,
    ``h(u) = g1 / (1 + g1) / (1 + g2)``, ``g_i = (u / tau_i) ** m_i`` (:data:`HILL_TAU`, :data:`HILL_M`)."""
    tau = jnp.mod(t, T)
    T1 = T1_frac * T
    T2 = T2_frac * T
    x, y = tau / T1, (tau - T1) / (T2 - T1)  # pi w(x) written as eq. 4's argument plus the warp's part
    rise = 1.0 - jnp.cos(jnp.pi * tau / T1 + jnp.pi * a_rise * x * (1.0 - x))
    fall = 1.0 + jnp.cos(jnp.pi * (tau - T1) / (T2 - T1) + jnp.pi * a_fall * y * (1.0 - y))
    f = jnp.where(tau < T1, rise, jnp.where(tau < T2, fall, 0.0))
    return (1.0 - w_hill) * f + w_hill * (2.0 / _HILL_PEAK) * _hill(tau / T)


def atrial_activation(t, T, Ta_frac, D):
    """Atrial activation f_a((t - D) mod T) in [0, 2] (eq. 6-7), periodic in T."""
    tau = jnp.mod(t - D, T)
    Ta = Ta_frac * T
    return jnp.where(tau < Ta, 0.0, 1.0 - jnp.cos(2.0 * jnp.pi * (tau - Ta) / (T - Ta)))


def signed_sqrt(dp, delta=VALVE_DELTA):
    """Smooth ``sign(dp) sqrt|dp|``: ``dp (dp^2 + delta^2)^(-1/4)``; finite derivative everywhere."""
    return dp * (dp * dp + delta * delta) ** -0.25


def valve_flow(p_in, p_ex, cq, ar_max, ar_min):
    """Orifice valve with diode opening (eq. 11-14): ``CQ A_r s(p_in - p_ex)``."""
    dp = p_in - p_ex
    ar = jnp.where(dp >= 0.0, ar_max, ar_min)
    return cq * ar * signed_sqrt(dp)


# Index tables: the model is evaluated on small vectors (4 chambers, 4 valves, 10 flows), which
# XLA compiles to ~11 fused kernels instead of ~30 for one scalar expression per equation; the
# solver's per-step cost is dominated by kernel launches (docs/model.md, "Vectorised kernels").
_CH = ("lv", "la", "rv", "ra")
_CH_V = np.array([_S["V_lv"], _S["V_la"], _S["V_rv"], _S["V_ra"]])
_CH_LO = np.array([_I[n] for n in ("E_lv_d", "E_la_min", "E_rv_d", "E_ra_min")])  # diastolic / minimal
_CH_HI = np.array([_I[n] for n in ("E_lv_s", "E_la_max", "E_rv_s", "E_ra_max")])  # systolic / maximal
_CH_V0 = np.array([_I[n] for n in ("V_lv0", "V_la0", "V_rv0", "V_ra0")])
_VALVES = ("mi", "ao", "ti", "po")
_CQ = np.array([_I[f"CQ_{v}"] for v in _VALVES])
_AR_MAX = np.array([_I[f"AR_{v}_max"] for v in _VALVES])
_AR_MIN = np.array([_I[f"AR_{v}_min"] for v in _VALVES])
# pressures pv = [P_lv, P_la, P_rv, P_ra, P_AS, P_PS]; valve inlet / outlet positions in pv
_SINUS = np.array([_S["P_AS"], _S["P_PS"]])
_V_IN = np.array([1, 0, 3, 2])  # mi: la->lv, ao: lv->AS, ti: ra->rv, po: rv->PS
_V_EX = np.array([0, 4, 2, 5])
_VEINS = np.array([_S["P_SVN"], _S["P_PVN"]])
_VEIN_SINK = np.array([3, 1])  # systemic veins drain into ra, pulmonary veins into la
_VEIN_R = np.array([_I["R_SVN"], _I["R_PVN"]])
# inertial vessels: sinus and artery of each loop (eq. 11, 13)
_L_Q = np.array([_S["Q_AS"], _S["Q_SAT"], _S["Q_PS"], _S["Q_PAT"]])
_L_UP = np.array([_S["P_AS"], _S["P_SAT"], _S["P_PS"], _S["P_PAT"]])
_L_DN = np.array([_S["P_SAT"], _S["P_SVN"], _S["P_PAT"], _S["P_PVN"]])
_L_L = np.array([_I[n] for n in ("L_AS", "L_SAT", "L_PS", "L_PAT")])
# flows F = [Q_mi, Q_ao, Q_ti, Q_po, Q_SVN, Q_PVN, Q_AS, Q_SAT, Q_PS, Q_PAT]
_C_P = np.array([_S[n] for n in ("P_AS", "P_SAT", "P_SVN", "P_PS", "P_PAT", "P_PVN")])
_C_C = np.array([_I[n] for n in ("C_AS", "C_SAT", "C_SVN", "C_PS", "C_PAT", "C_PVN")])
_C_IN = np.array([1, 6, 7, 3, 8, 9])  # into AS: Q_ao, SAT: Q_AS, SVN: Q_SAT, PS: Q_po, PAT: Q_PS, PVN: Q_PAT
_C_OUT = np.array([6, 7, 4, 8, 9, 5])  # out of AS: Q_AS, SAT: Q_SAT, SVN: Q_SVN, PS: Q_PS, PAT: Q_PAT, PVN: Q_PVN
_CH_IN = np.array([0, 5, 2, 4])  # into lv: Q_mi, la: Q_PVN, rv: Q_ti, ra: Q_SVN
_CH_OUT = np.array([1, 0, 3, 2])  # out of lv: Q_ao, la: Q_mi, rv: Q_po, ra: Q_ti
_STATE_ORDER = np.argsort(np.concatenate([_CH_V, _L_Q, _C_P]))
# outputs: positions of OUTPUTS in the vector [P_ch (4), x (14), F (10)]
_ALL = ([f"P_{c}" for c in _CH] + list(reg.STATES)
        + ["Q_mi", "Q_ao", "Q_ti", "Q_po", "Q_SVN", "Q_PVN", "Q_AS_flow", "Q_SAT_flow", "Q_PS_flow", "Q_PAT_flow"])
_OUT = np.array([_ALL.index(o) for o in OUTPUTS])


_EXT = np.array([_I[n] for n in reg.EXTENSIONS])
_EXT_NOMINAL = reg.nominal_vector()[_EXT]


def uses_extensions(p) -> bool:
    """Whether a concrete parameter vector moves the activation off eq. 4 (:data:`cvfit.registry.EXTENSIONS`)."""
    return bool(np.any(np.asarray(p)[_EXT] != _EXT_NOMINAL))


def elastances(t, p, flexible: bool = True):
    """Time-varying elastances [e_lv, e_la, e_rv, e_ra] at time t [mmHg/mL] (eq. 3, 5).
    ``flexible`` False: eq. 4's cosine, the extensions ignored (a sensitivity solve of the flexible
    form takes ~15 % longer: cvfit.solve compiles it only where they are used)."""
    T = p[_I["T"]]
    if flexible:
        f = ventricular_activation(t, T, p[_I["T1_frac"]], p[_I["T2_frac"]], p[_I["a_rise"]], p[_I["a_fall"]],
                                   p[_I["w_hill"]])
    else:
        f = cosine_activation(t, T, p[_I["T1_frac"]], p[_I["T2_frac"]])
    fa = atrial_activation(t, T, p[_I["Ta_frac"]], p[_I["D"]])
    lo = p[_CH_LO]
    return lo + 0.5 * (p[_CH_HI] - lo) * jnp.stack([f, fa, f, fa])


def pressures_and_flows(t, x, p, flexible: bool = True):
    """Chamber pressures ``[P_lv, P_la, P_rv, P_ra]`` (eq. 1) and the ten flows
    ``[Q_mi, Q_ao, Q_ti, Q_po, Q_SVN, Q_PVN, Q_AS, Q_SAT, Q_PS, Q_PAT]`` (valves eq. 8-10,
    veins eq. 17, and the four inertial flows, which are states)."""
    P_ch = p[_I["P_0"]] + elastances(t, p, flexible) * (x[_CH_V] - p[_CH_V0])
    pv = jnp.concatenate([P_ch, x[_SINUS]])
    Q_valve = valve_flow(pv[_V_IN], pv[_V_EX], p[_CQ], p[_AR_MAX], p[_AR_MIN])
    Q_vein = (x[_VEINS] - P_ch[_VEIN_SINK]) / p[_VEIN_R]
    return P_ch, jnp.concatenate([Q_valve, Q_vein, x[_L_Q]])


def _series_resistance(p):
    """R of each inertial vessel: sinus R_AS / R_PS; artery + arterioles + capillaries."""
    P = lambda n: p[_I[n]]  # noqa: E731
    return jnp.stack([P("R_AS"), P("R_SAT") + P("R_SAR") + P("R_SCP"), P("R_PS"), P("R_PAT") + P("R_PAR") + P("R_PCP")])


def vector_field(t, x, p, flexible: bool = True):
    """Right-hand side dx/dt of the 14 model ODEs (diffrax signature ``f(t, y, args)``).

    Chambers ``dV = Q_in - Q_out``; inertial vessels ``L dQ = P_up - P_down - R Q``;
    compliances ``C dP = Q_in - Q_out`` (module docstring); ``flexible``: :func:`elastances`."""
    _, F = pressures_and_flows(t, x, p, flexible)
    dV = F[_CH_IN] - F[_CH_OUT]
    dQ = (x[_L_UP] - x[_L_DN] - _series_resistance(p) * x[_L_Q]) / p[_L_L]
    dP = (F[_C_IN] - F[_C_OUT]) / p[_C_C]
    return jnp.concatenate([dV, dQ, dP])[_STATE_ORDER]


def outputs(t, x, p, flexible: bool = True):
    """All observables (:data:`OUTPUTS`) at one time as a vector."""
    P_ch, F = pressures_and_flows(t, x, p, flexible)
    return jnp.concatenate([P_ch, x, F])[_OUT]


def stressed_volume(x, p):
    """Total stressed blood volume [mL]: chamber volumes + sum C*P of the six compliances.

    This is conserved exactly by :func:`vector_field` (the circulation is closed), so the
    periodic steady state is a one-parameter family labelled by this volume.
    """
    q = {s: x[i] for s, i in _S.items()}
    P = lambda n: p[_I[n]]  # noqa: E731
    return (
        q["V_lv"] + q["V_la"] + q["V_rv"] + q["V_ra"]
        + P("C_AS") * q["P_AS"] + P("C_SAT") * q["P_SAT"] + P("C_SVN") * q["P_SVN"]
        + P("C_PS") * q["P_PS"] + P("C_PAT") * q["P_PAT"] + P("C_PVN") * q["P_PVN"]
    )


_ARTERIAL_Q = np.array([_S["Q_SAT"], _S["Q_PAT"]])


def quasi_steady_arterial_flows(x, p):
    """``x`` with the arterial flows at their quasi-steady values (momentum eq. with dQ/dt = 0)::

        Q_SAT = (P_SAT - P_SVN) / (R_SAT + R_SAR + R_SCP)
        Q_PAT = (P_PAT - P_PVN) / (R_PAT + R_PAR + R_PCP)

    The inertial time constants L/R are 1.6 ms (systemic) and 15 ms (pulmonary) at nominal
    values, so these flows track the pressure drop; at the healthy steady state's t = 0 the
    formula is within 0.2 % (Q_SAT) and 1 % (Q_PAT) of the true state (tests/test_estimate.py)."""
    R = _series_resistance(p)[np.array([1, 3])]
    return x.at[_ARTERIAL_Q].set((x[_L_UP[np.array([1, 3])]] - x[_L_DN[np.array([1, 3])]]) / R)
