"""The one parameter registry: every model constant with its unit, nominal value, bounds.

Tables 1 and 2 of the study (Laubscher et al., ``../shared/reference/paper.tex``) plus the
valve constants of eq. 11-14, the unstressed chamber pressure of eq. 1 and the cardiac timing
of eq. 4-7. Everything else in cvfit (model, schema, sensitivity, estimation, reports) reads
names, units, nominal values and bounds from :data:`PARAMETERS` -- there is no second copy.

The parameter vector used by the numerical core is a flat float64 array ordered as
:data:`NAMES`; :func:`index` maps a name to its position.

The 14 model states are listed in :data:`STATES` in the paper's order (sec. 2.2.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Parameter:
    """One model parameter.

    ``lower``/``upper`` are the bounds used for sensitivity ranges (eq. 24-25) and for min-max
    scaling (eq. 21). ``source`` says where the numbers come from: ``"table1"``/``"table2"`` for
    the study's tables, ``"paper"`` for values stated in its text, ``"cvfit"`` for bounds the
    study does not give (see docs/model.md).
    """

    name: str
    unit: str
    nominal: float
    lower: float
    upper: float
    description: str
    source: str

    @property
    def width(self) -> float:
        return self.upper - self.lower


def _p(name, unit, nominal, lower, upper, description, source):
    return Parameter(name, unit, float(nominal), float(lower), float(upper), description, source)


_E = "mmHg/mL"
_R = "mmHg*s/mL"
_L = "mmHg*s^2/mL"
_C = "mL/mmHg"

PARAMETERS: tuple[Parameter, ...] = (
    # --- Table 1: heart chambers -------------------------------------------------------------
    _p("E_la_max", _E, 0.25, 0.0, 1.0, "left atrium maximal elastance", "table1"),
    _p("E_la_min", _E, 0.15, 0.0, 0.5, "left atrium minimal elastance", "table1"),
    _p("V_la0", "mL", 4.0, 1.0, 20.0, "left atrium unstressed volume", "table1"),
    _p("E_ra_max", _E, 0.15, 0.0, 1.0, "right atrium maximal elastance", "table1"),
    _p("E_ra_min", _E, 0.15, 0.0, 0.5, "right atrium minimal elastance", "table1"),
    _p("V_ra0", "mL", 4.0, 1.0, 20.0, "right atrium unstressed volume", "table1"),
    _p("E_lv_d", _E, 0.1, 0.0, 1.0, "left ventricle diastolic elastance", "table1"),
    _p("E_lv_s", _E, 2.5, 0.5, 5.0, "left ventricle systolic elastance", "table1"),
    _p("V_lv0", "mL", 5.0, 1.0, 20.0, "left ventricle unstressed volume", "table1"),
    _p("E_rv_d", _E, 0.1, 0.0, 0.5, "right ventricle diastolic elastance", "table1"),
    _p("E_rv_s", _E, 1.15, 0.5, 5.0, "right ventricle systolic elastance", "table1"),
    _p("V_rv0", "mL", 10.0, 1.0, 50.0, "right ventricle unstressed volume", "table1"),
    # --- Table 2: systemic loop -------------------------------------------------------------
    _p("R_AS", _R, 0.003, 3e-4, 0.03, "aortic sinus resistance", "table2"),
    _p("L_AS", _L, 6.2e-5, 1e-4, 1e-3, "aortic sinus inertance", "table2"),
    _p("C_AS", _C, 0.08, 0.008, 0.8, "aortic sinus compliance", "table2"),
    _p("R_SAT", _R, 0.05, 0.005, 1.0, "systemic artery resistance", "table2"),
    _p("L_SAT", _L, 0.0017, 1.7e-3, 0.017, "systemic artery inertance", "table2"),
    _p("C_SAT", _C, 1.6, 0.16, 3.2, "systemic artery compliance", "table2"),
    _p("R_SAR", _R, 0.5, 0.05, 1.0, "systemic arteriole resistance", "table2"),
    _p("R_SCP", _R, 0.52, 0.05, 1.0, "systemic capillary resistance", "table2"),
    _p("R_SVN", _R, 0.075, 0.0075, 0.75, "systemic vein resistance", "table2"),
    _p("C_SVN", _C, 20.5, 5.0, 50.0, "systemic vein compliance", "table2"),
    # --- Table 2: pulmonary loop ------------------------------------------------------------
    _p("R_PS", _R, 0.002, 2e-4, 0.002, "pulmonary sinus resistance", "table2"),
    _p("L_PS", _L, 5.2e-5, 1e-4, 1e-3, "pulmonary sinus inertance", "table2"),
    _p("C_PS", _C, 0.18, 0.018, 2.0, "pulmonary sinus compliance", "table2"),
    _p("R_PAT", _R, 0.01, 0.001, 0.1, "pulmonary artery resistance", "table2"),
    _p("L_PAT", _L, 0.0017, 1.7e-3, 0.017, "pulmonary artery inertance", "table2"),
    _p("C_PAT", _C, 3.8, 0.038, 6.0, "pulmonary artery compliance", "table2"),
    _p("R_PAR", _R, 0.05, 0.005, 1.0, "pulmonary arteriole resistance", "table2"),
    _p("R_PCP", _R, 0.05, 0.025, 2.0, "pulmonary capillary resistance", "table2"),
    _p("R_PVN", _R, 0.006, 6e-4, 0.01, "pulmonary vein resistance", "table2"),
    _p("C_PVN", _C, 20.5, 5.0, 50.0, "pulmonary vein compliance", "table2"),
    # --- Valves (eq. 11-14) -----------------------------------------------------------------
    _p("CQ_mi", "mL/(s*mmHg^0.5)", 400.0, 100.0, 1000.0, "mitral valve flow coefficient", "paper"),
    _p("CQ_ao", "mL/(s*mmHg^0.5)", 350.0, 100.0, 1000.0, "aortic valve flow coefficient", "paper"),
    _p("CQ_ti", "mL/(s*mmHg^0.5)", 400.0, 100.0, 1000.0, "tricuspid valve flow coefficient", "paper"),
    _p("CQ_po", "mL/(s*mmHg^0.5)", 350.0, 100.0, 1000.0, "pulmonary valve flow coefficient", "paper"),
    _p("AR_mi_max", "1", 1.0, 0.0, 1.0, "mitral opening fraction when open (stenosis < 1)", "paper"),
    _p("AR_mi_min", "1", 0.0, 0.0, 1.0, "mitral opening fraction when closed (regurgitation > 0)", "paper"),
    _p("AR_ao_max", "1", 1.0, 0.0, 1.0, "aortic opening fraction when open (stenosis < 1)", "paper"),
    _p("AR_ao_min", "1", 0.0, 0.0, 1.0, "aortic opening fraction when closed (regurgitation > 0)", "paper"),
    _p("AR_ti_max", "1", 1.0, 0.0, 1.0, "tricuspid opening fraction when open", "paper"),
    _p("AR_ti_min", "1", 0.0, 0.0, 1.0, "tricuspid opening fraction when closed", "paper"),
    _p("AR_po_max", "1", 1.0, 0.0, 1.0, "pulmonary opening fraction when open", "paper"),
    _p("AR_po_min", "1", 0.0, 0.0, 1.0, "pulmonary opening fraction when closed", "paper"),
    _p("P_0", "mmHg", 1.0, 0.0, 5.0, "unstressed chamber pressure, all four chambers (eq. 1)", "paper"),
    # --- Timing (eq. 4-7) -------------------------------------------------------------------
    _p("T", "s", 1.0, 0.3, 2.0, "heart period (an input: 60/heart rate)", "paper"),
    _p("T1_frac", "1", 0.3, 0.1, 0.5, "end of ventricular systole, T1 = T1_frac*T", "paper"),
    _p("T2_frac", "1", 0.45, 0.2, 0.7, "end of ventricular relaxation, T2 = T2_frac*T", "paper"),
    _p("Ta_frac", "1", 0.8, 0.5, 0.95, "onset of atrial contraction, Ta = Ta_frac*T", "paper"),
    _p("D", "s", 0.04, 0.0, 0.2, "atrial activation delay (eq. 6: f_a evaluated at t - D)", "paper"),
    # --- Ventricular activation beyond eq. 4 (cvfit; nominal values give the study's cosine) --
    _p("a_rise", "1", 0.0, -0.9, 0.9, "time warp of the ventricular activation's rise (0: eq. 4)", "cvfit"),
    _p("a_fall", "1", 0.0, -0.9, 0.9, "time warp of the ventricular activation's fall (0: eq. 4)", "cvfit"),
    _p("w_hill", "1", 0.0, 0.0, 1.0, "weight of Stergiopulos' double-Hill ventricular activation (0: eq. 4)",
       "cvfit"),
)

NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)
BY_NAME: dict[str, Parameter] = {p.name: p for p in PARAMETERS}
_INDEX: dict[str, int] = {n: i for i, n in enumerate(NAMES)}

#: The parameters of the study's tables 1 and 2: the candidates of the sensitivity analysis.
TABLE_PARAMETERS: tuple[str, ...] = tuple(p.name for p in PARAMETERS if p.source in ("table1", "table2"))

#: Parameters beyond the study whose nominal values give the study's model exactly: a file's
#: truth may omit them (they then hold those values).
EXTENSIONS: tuple[str, ...] = ("a_rise", "a_fall", "w_hill")
#: The activation's timing, measured by valve opening and closing where flows are recorded.
ACTIVATION_TIMING: tuple[str, ...] = ("T1_frac", "T2_frac")

#: The 14 states in the paper's order (sec. 2.2.2), with units.
STATES: tuple[str, ...] = (
    "V_lv", "V_la", "P_AS", "Q_AS", "P_SAT", "Q_SAT", "P_SVN",
    "V_rv", "V_ra", "P_PS", "Q_PS", "P_PAT", "Q_PAT", "P_PVN",
)
STATE_UNITS: dict[str, str] = {
    s: ("mL" if s.startswith("V") else "mmHg" if s.startswith("P") else "mL/s") for s in STATES
}
STATE_INDEX: dict[str, int] = {s: i for i, s in enumerate(STATES)}

#: The study's optimised parameter vector (eq. 28): 12 parameters + 4 initial pressures.
PAPER_SUBSET: tuple[str, ...] = (
    "E_lv_s", "E_lv_d", "E_rv_s", "E_rv_d", "E_la_max", "E_la_min", "V_lv0",
    "C_AS", "R_AS", "C_SAT", "R_SAT", "R_PAT",
)
PAPER_INITIAL_PRESSURES: tuple[str, ...] = ("P_PVN", "P_SVN", "P_PS", "P_PAT")
#: Table 4's three initial-pressure rows: what is estimated when P_PAT(0) is tied to P_PS(0)
#: (``EstimateConfig.initial_p_pat = "tied"``, the default; docs/model.md rule 16).
TABLE4_INITIAL_PRESSURES: tuple[str, ...] = ("P_PVN", "P_SVN", "P_PS")


def index(name: str) -> int:
    """Position of parameter ``name`` in the flat parameter vector."""
    try:
        return _INDEX[name]
    except KeyError:
        raise KeyError(f"unknown parameter {name!r}") from None


def nominal_vector() -> np.ndarray:
    """The nominal parameter vector (float64, ordered as :data:`NAMES`)."""
    return np.array([p.nominal for p in PARAMETERS], dtype=np.float64)


def vector(overrides: dict[str, float] | None = None) -> np.ndarray:
    """Nominal vector with ``overrides`` (name -> value) applied; unknown names raise KeyError."""
    v = nominal_vector()
    for k, val in (overrides or {}).items():
        v[index(k)] = float(val)
    return v


def admissible(name: str) -> tuple[float, float]:
    """The values a file may give parameter ``name``: its bounds, widened to hold its nominal value
    (the nominal L_AS and L_PS lie below their lower bounds)."""
    p = BY_NAME[name]
    return min(p.lower, p.nominal), max(p.upper, p.nominal)


def bounds(names: tuple[str, ...] | list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of ``names`` as two float64 arrays."""
    lo = np.array([BY_NAME[n].lower for n in names], dtype=np.float64)
    hi = np.array([BY_NAME[n].upper for n in names], dtype=np.float64)
    return lo, hi


def as_dict(vec) -> dict[str, float]:
    """Name -> value for a full parameter vector."""
    return {n: float(v) for n, v in zip(NAMES, np.asarray(vec))}


#: Bounds of the four initial pressures estimated with the parameters (eq. 28) [mmHg]; they
#: scale those unknowns like eq. 21 scales parameters. The study gives none: cvfit's choice,
#: wide around the healthy steady state (P_PVN 13, P_SVN 17, P_PS and P_PAT 16 mmHg).
INITIAL_PRESSURE_BOUNDS: dict[str, tuple[float, float]] = {
    "P_PVN": (0.0, 40.0),
    "P_SVN": (0.0, 40.0),
    "P_PS": (0.0, 60.0),
    "P_PAT": (0.0, 60.0),
}


def initial_pressure_bounds(names) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([INITIAL_PRESSURE_BOUNDS[n][0] for n in names], dtype=np.float64)
    hi = np.array([INITIAL_PRESSURE_BOUNDS[n][1] for n in names], dtype=np.float64)
    return lo, hi
