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

import jax.numpy as jnp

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


def ventricular_activation(t, T, T1_frac, T2_frac):
    """Bozkurt's ventricular activation f(t) in [0, 2] (eq. 4), periodic in T."""
    tau = jnp.mod(t, T)
    T1 = T1_frac * T
    T2 = T2_frac * T
    rise = 1.0 - jnp.cos(jnp.pi * tau / T1)
    fall = 1.0 + jnp.cos(jnp.pi * (tau - T1) / (T2 - T1))
    return jnp.where(tau < T1, rise, jnp.where(tau < T2, fall, 0.0))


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


def elastances(t, p):
    """Time-varying elastances (e_lv, e_la, e_rv, e_ra) at time t [mmHg/mL]."""
    T = p[_I["T"]]
    f = ventricular_activation(t, T, p[_I["T1_frac"]], p[_I["T2_frac"]])
    fa = atrial_activation(t, T, p[_I["Ta_frac"]], p[_I["D"]])

    def ventricle(d, s):
        return p[_I[d]] + 0.5 * (p[_I[s]] - p[_I[d]]) * f

    def atrium(lo, hi):
        return p[_I[lo]] + 0.5 * (p[_I[hi]] - p[_I[lo]]) * fa

    return (
        ventricle("E_lv_d", "E_lv_s"),
        atrium("E_la_min", "E_la_max"),
        ventricle("E_rv_d", "E_rv_s"),
        atrium("E_ra_min", "E_ra_max"),
    )


def algebraic(t, x, p):
    """Every algebraic quantity at (t, x): chamber pressures and all flows, as a dict."""
    e_lv, e_la, e_rv, e_ra = elastances(t, p)
    P0 = p[_I["P_0"]]
    V_lv, V_la, V_rv, V_ra = x[_S["V_lv"]], x[_S["V_la"]], x[_S["V_rv"]], x[_S["V_ra"]]
    P_lv = P0 + e_lv * (V_lv - p[_I["V_lv0"]])
    P_la = P0 + e_la * (V_la - p[_I["V_la0"]])
    P_rv = P0 + e_rv * (V_rv - p[_I["V_rv0"]])
    P_ra = P0 + e_ra * (V_ra - p[_I["V_ra0"]])
    P_AS, P_SVN, P_PS, P_PVN = x[_S["P_AS"]], x[_S["P_SVN"]], x[_S["P_PS"]], x[_S["P_PVN"]]

    def valve(name, p_in, p_ex):
        return valve_flow(p_in, p_ex, p[_I[f"CQ_{name}"]], p[_I[f"AR_{name}_max"]], p[_I[f"AR_{name}_min"]])

    return {
        "P_lv": P_lv, "P_la": P_la, "P_rv": P_rv, "P_ra": P_ra,
        "Q_mi": valve("mi", P_la, P_lv),
        "Q_ao": valve("ao", P_lv, P_AS),
        "Q_ti": valve("ti", P_ra, P_rv),
        "Q_po": valve("po", P_rv, P_PS),
        "Q_SVN": (P_SVN - P_ra) / p[_I["R_SVN"]],
        "Q_PVN": (P_PVN - P_la) / p[_I["R_PVN"]],
    }


def vector_field(t, x, p):
    """Right-hand side dx/dt of the 14 model ODEs (diffrax signature ``f(t, y, args)``)."""
    a = algebraic(t, x, p)
    q = {s: x[i] for s, i in _S.items()}
    P = lambda n: p[_I[n]]  # noqa: E731
    dx = {
        "V_lv": a["Q_mi"] - a["Q_ao"],
        "V_la": a["Q_PVN"] - a["Q_mi"],
        "P_AS": (a["Q_ao"] - q["Q_AS"]) / P("C_AS"),
        "Q_AS": (q["P_AS"] - q["P_SAT"] - P("R_AS") * q["Q_AS"]) / P("L_AS"),
        "P_SAT": (q["Q_AS"] - q["Q_SAT"]) / P("C_SAT"),
        "Q_SAT": (q["P_SAT"] - q["P_SVN"] - (P("R_SAT") + P("R_SAR") + P("R_SCP")) * q["Q_SAT"]) / P("L_SAT"),
        "P_SVN": (q["Q_SAT"] - a["Q_SVN"]) / P("C_SVN"),
        "V_rv": a["Q_ti"] - a["Q_po"],
        "V_ra": a["Q_SVN"] - a["Q_ti"],
        "P_PS": (a["Q_po"] - q["Q_PS"]) / P("C_PS"),
        "Q_PS": (q["P_PS"] - q["P_PAT"] - P("R_PS") * q["Q_PS"]) / P("L_PS"),
        "P_PAT": (q["Q_PS"] - q["Q_PAT"]) / P("C_PAT"),
        "Q_PAT": (q["P_PAT"] - q["P_PVN"] - (P("R_PAT") + P("R_PAR") + P("R_PCP")) * q["Q_PAT"]) / P("L_PAT"),
        "P_PVN": (q["Q_PAT"] - a["Q_PVN"]) / P("C_PVN"),
    }
    return jnp.stack([dx[s] for s in reg.STATES])


def outputs(t, x, p):
    """All observables (:data:`OUTPUTS`) at one time as a vector."""
    a = algebraic(t, x, p)
    q = {s: x[i] for s, i in _S.items()}
    allv = {**q, **a}
    return jnp.stack([allv[o] for o in OUTPUTS])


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
