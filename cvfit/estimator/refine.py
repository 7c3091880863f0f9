"""The guards after a fit, each run only when its trigger fires, and the one rule they share:
refit from a proposed point and keep the lower cost (:func:`refit_keep_lower`).

- **t = 0 valve check** (docs/model.md "valves at t = 0"): t = 0 is end-diastole, when the mitral
  and tricuspid valves close; a fit can end with one shut there, its first flow sample ~18 noise
  SDs off (the cost is flat in the shut valve's direction). Trigger: a misfit above
  :data:`VALVE_T0_LIMIT` noise SDs. Proposal: the atrium's V(0) from the valve law (closed form).
- **Release from a bound**: on ``u = logit(z)`` an unknown that drifted to a bound sees a
  gradient ``z (1 - z)`` times smaller and stays. Trigger: an unknown within :data:`RELEASE_Z` of a
  bound that the data pin (a narrow linearised interval) or whose cost gradient points steeply off
  it; a flat, unidentifiable unknown at a bound is the data's, not the optimiser's. Proposal: that
  unknown at mid-range.
- **Coordinate scan**: the cost has cliffs where a valve opens across a sample time, and a fit can
  stop on a plateau beside one. Trigger: the goodness-of-fit test failed. Proposal: the best of
  :data:`SCAN_POINTS` values of each unknown in turn, the others held (plain solves); a fixed
  budget of k x SCAN_POINTS solves, whatever the data.
- **Rescue**: where the test still fails but the chi-square is near its degrees of freedom
  (:data:`RESCUE_RATIO`), the fit is in a local minimum: the whole method from up to
  :data:`RESCUE_STARTS` Latin-hypercube starts, the lowest cost kept, stopping at the first that passes.
"""

from __future__ import annotations

from .. import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import model
from .. import registry as reg
from ..schema import Patient
from .build import channel_slices
from .problem import Z_EPS, Problem, accurate_cost, point

#: Misfit of a valve's t = 0 flow, in noise SDs, above which the repair runs (noise alone exceeds
#: 4 SDs with probability 6e-5).
VALVE_T0_LIMIT = 4.0
#: Scaled distance from a bound below which an unknown is released, and the most released per fit.
RELEASE_Z, RELEASE_MAX = 1e-3, 2
#: Values per unknown of the coordinate scan, over the scaled range SCAN_Z; a scan point must lower
#: the cost by SCAN_GAIN relative to start a refit (above the solver's cost noise, ~1e-5).
SCAN_POINTS, SCAN_Z, SCAN_GAIN = 8, (0.02, 0.98), 1e-3
#: Iteration limit of each refit after a failed goodness-of-fit test: the searches' fixed budget.
SEARCH_ITERATIONS = 15
#: A fit of eq. 4 that still fails the test with chi-square below RESCUE_RATIO x its degrees of
#: freedom is in a local minimum (those measured sat at 1.2-1.7 x dof; a model that misses the data
#: at 2.5-1,800 x): it is fitted again from up to RESCUE_STARTS Latin-hypercube starts, until one passes.
RESCUE_RATIO, RESCUE_STARTS = 2.0, 4
_AV_VALVES = (("Q_mi", "mi", "la", "lv"), ("Q_ti", "ti", "ra", "rv"))  # (channel, valve, upstream, downstream)
_CH_POS = {"lv": 0, "la": 1, "rv": 2, "ra": 3}  # order of model.pressures_and_flows' pressures
_VALVES = ("mi", "ao", "ti", "po")  # order of its valve flows


@eqx.filter_jit
def at_t0(z, pr: Problem):
    """(parameters, initial state, chamber pressures, valve flows, chamber elastances) at t = 0:
    one compiled call (op by op it took ~0.5 s)."""
    p, x0 = point(z, pr)
    P_ch, F = model.pressures_and_flows(0.0, x0, p)
    return p, x0, P_ch, F, model.elastances(0.0, p)


def valve_checks(patient: Patient, pr: Problem, z, r=None) -> list[dict]:
    """The model's atrioventricular flows at t = 0 against each flow channel's first sample:
    ``misfit_sd`` = (model - measured) / noise SD (the stated one, else the RMS of the channel's
    residuals ``r``), and the valve's pressure difference ``dp_mmHg`` (> 0: open)."""
    names_ch = list(patient.channels)
    todo = [v for v in _AV_VALVES if v[0] in patient.channels and patient.channels[v[0]].t[0] == 0.0]
    if not todo:
        return []
    _, _, P_ch, F, _ = at_t0(jnp.asarray(z), pr)
    out = []
    for chan, valve, up, down in todo:
        c = patient.channels[chan]
        sd = c.noise_sd
        if sd is None and r is not None:
            sd = float(np.sqrt(np.mean(r[channel_slices(patient)[chan]] ** 2)) * float(pr.scale[names_ch.index(chan)]))
        q = float(F[_VALVES.index(valve)])
        out.append({"valve": valve, "channel": chan, "model_flow": q, "measured": float(c.values[0]),
                    "dp_mmHg": float(P_ch[_CH_POS[up]] - P_ch[_CH_POS[down]]), "noise_sd": sd,
                    "misfit_sd": (q - float(c.values[0])) / sd if sd else None, "atrium": f"V_{up}"})
    return out


def valve_repaired(pr: Problem, z, check: dict) -> np.ndarray | None:
    """``z`` with the atrium's V(0) set so that the valve law at t = 0 gives the measured flow
    ``q``: ``P_a(0) = P_v(0) + dP``, ``dP = (q / (CQ AR_max))^2`` (``-(q / (CQ AR_min))^2`` for
    backward flow through a leaking valve, the present difference mirrored for a competent one),
    ``V_a(0) = V_a0 + (P_a(0) - P_0) / e_a(0)`` (eq. 1), clipped to its bounds. None where the
    atrium's V(0) is not an unknown."""
    if check["atrium"] not in pr.volumes:
        return None
    z = np.array(z, dtype=float)
    p, _, P_ch, _, e = at_t0(jnp.asarray(z), pr)
    p, e = np.asarray(p), np.asarray(e)
    valve, up = check["valve"], check["atrium"][2:]
    down = next(d for _, v, _, d in _AV_VALVES if v == valve)
    P = lambda n: float(p[reg.index(n)])  # noqa: E731
    q, cq = check["measured"], P(f"CQ_{valve}")
    if q >= 0:
        dp = (q / (cq * P(f"AR_{valve}_max"))) ** 2
    elif P(f"AR_{valve}_min") > 0:
        dp = -((q / (cq * P(f"AR_{valve}_min"))) ** 2)
    else:
        dp = -abs(check["dp_mmHg"])
    V = P(f"V_{up}0") + (float(P_ch[_CH_POS[down]]) + dp - P("P_0")) / e[_CH_POS[up]]
    j = pr.names.index(check["atrium"])
    lo, hi = float(pr.lower[j]), float(pr.upper[j])
    z[j] = np.clip((V - lo) / (hi - lo), Z_EPS, 1 - Z_EPS)
    return z


def valve_proposal(patient: Patient, pr: Problem, z, r=None):
    """(the valves whose t = 0 misfit exceeds :data:`VALVE_T0_LIMIT`, ``z`` with each repaired --
    None where there is nothing to repair)."""
    bad, zr = [], np.array(z, dtype=float)
    for c in valve_checks(patient, pr, z, r):
        if c["misfit_sd"] is not None and abs(c["misfit_sd"]) > VALVE_T0_LIMIT:
            zn = valve_repaired(pr, zr, c)
            if zn is not None:
                bad.append(c["valve"])
                zr = zn
    return bad, (zr if bad else None)


def release_proposals(pr: Problem, z, at, sd) -> list[tuple[str, np.ndarray]]:
    """(name, ``z`` with that unknown at mid-range) for the unknowns within :data:`RELEASE_Z` of a
    bound that the data do not leave there: their linearised 95 % half-width (``sd``, physical
    units) is under half the estimate -- the data pin them, so the bound is suspect -- or the cost's
    gradient ``2 J^T r`` points off the bound and would lower the cost by more than one unit of
    chi-square over a tenth of the range. Steepest first, at most :data:`RELEASE_MAX`."""
    from .methods import chi2_unit

    _, r, J, _ = at
    g = 2 * J.T @ r
    theta = np.asarray(pr.theta(z))
    near = np.minimum(z, 1 - z) < RELEASE_Z
    off = ((z < 0.5) & (g < 0)) | ((z > 0.5) & (g > 0))
    steep = off & (0.1 * np.abs(g) > chi2_unit(pr, float(r @ r)))
    narrow = np.isfinite(sd) & (1.96 * np.asarray(sd) < 0.5 * np.abs(theta))
    out = []
    for i in np.argsort(-np.abs(g)):
        if near[i] and (steep[i] or narrow[i]) and len(out) < RELEASE_MAX:
            zs = np.array(z, dtype=float)
            zs[i] = 0.5
            out.append((pr.names[int(i)], zs))
    return out


def scan_costs(Z, pr: Problem):
    """:func:`accurate_cost` at each row of ``Z``, one batched program (cost-only solves: batched,
    they took 2.7 s for 200 points against 5.3 s one after another on one thread)."""
    return jax.vmap(accurate_cost, in_axes=(0, None))(Z, pr)


def scan_proposal(pr: Problem, z):
    """The coordinate scan (module docstring): (name, its scaled value, the scan's best cost, the
    cost at ``z``, plain solves), or None where no point lowers the cost by :data:`SCAN_GAIN`."""
    from .methods import compiled

    z = np.asarray(z, dtype=float)
    k = z.size
    grid = np.linspace(*SCAN_Z, SCAN_POINTS)
    Z = np.repeat(z[None], k * SCAN_POINTS + 1, axis=0)  # the last row: z itself
    Z[np.arange(k * SCAN_POINTS), np.repeat(np.arange(k), SCAN_POINTS)] = np.tile(grid, k)
    run, _ = compiled("scan-costs", scan_costs, jnp.asarray(Z), pr, export=True)
    costs = np.asarray(run(jnp.asarray(Z), pr), dtype=float)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    c0, costs, Z = costs[-1], costs[:-1], Z[:-1]
    j = int(np.argmin(costs))
    if not costs[j] < c0 * (1 - SCAN_GAIN):
        return None
    zs = z.copy()
    zs[j // SCAN_POINTS] = grid[j % SCAN_POINTS]
    return pr.names[j // SCAN_POINTS], zs, float(costs[j]), c0, len(Z) + 1
