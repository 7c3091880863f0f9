"""Local sensitivity of mean LV pressure and volume (paper sec. 2.4, eq. 24-27).

For parameter i with bounds (lb_i, ub_i)::

    SI_P,i = | d mean_j P_lv(t_j) / d theta_i | (ub_i - lb_i)          (eq. 24)
    SI_V,i = | d mean_j V_lv(t_j) / d theta_i | (ub_i - lb_i)          (eq. 25)
    SP_P,i = 100 SI_P,i / sum_k SI_P,k,   SP_V,i likewise              (eq. 26-27)

the means taken over the 100 Hz samples of one beat. cvfit evaluates the derivatives on the
steady-state beat from its initial state held fixed (``mode="beat"``, the default: what a
one-beat fit sees, and the reading that reproduces the study), or of the periodic steady state
itself at constant blood volume (``mode="steady"``). ``method="ad"`` uses the forward sensitivities; ``"fd"`` central finite
differences with step ``FD_STEP`` x (ub - lb), re-converging the steady state each time.

**The subset** (:func:`select_subset`): the smallest set S of parameters with
``sum_{i in S} SP_P,i >= 100 thr`` *and* ``sum_{i in S} SP_V,i >= 100 thr`` -- both shares
must reach the threshold. Equivalently the largest excluded set whose pressure share and
volume share are each <= 100 (1 - thr); found exactly by branch and bound, ties broken by the
smaller excluded share (P + V). Parameters whose sensitivities are collinear over every output
(:func:`alias_groups`) are merged first: only their combination can be estimated, so the group
counts once, with its total share, under the name of its most influential member.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import model, solve
from . import registry as reg

FD_STEP = 1e-3


class Indices(NamedTuple):
    """Sensitivity indices for ``names``: SI (eq. 24-25) and SP in percent (eq. 26-27)."""

    names: tuple[str, ...]
    SI_P: np.ndarray
    SI_V: np.ndarray
    SP_P: np.ndarray
    SP_V: np.ndarray
    method: str
    mode: str
    aliases: tuple[tuple[str, ...], ...] = ()


def _percent(si: np.ndarray) -> np.ndarray:
    total = float(np.sum(si))
    return 100.0 * si / total if total > 0 else np.zeros_like(si)


def _indices(names, dmeanP, dmeanV, method, mode, aliases=()) -> Indices:
    si_p = np.abs(np.asarray(dmeanP, dtype=float))
    si_v = np.abs(np.asarray(dmeanV, dtype=float))
    return Indices(tuple(names), si_p, si_v, _percent(si_p), _percent(si_v), method, mode, aliases)


def alias_groups(names, dys, tol: float = 1e-8) -> tuple[tuple[str, ...], ...]:
    """Groups of parameters whose output sensitivities are collinear over every sampled output.

    ``dys`` (n_t, k, n_out). Parameters i, j are aliased when the cosine of their sensitivity
    vectors (each output channel scaled by its RMS over the directions) exceeds ``1 - tol``:
    the data can only ever see a combination of them. On this model R_SAT, R_SAR, R_SCP enter
    only as their sum (eq. 13-14), as do R_PAT, R_PAR, R_PCP."""
    d = np.asarray(dys, dtype=float)
    scale = np.sqrt(np.mean(d**2, axis=(0, 1))) + 1e-300
    g = (d / scale).transpose(1, 0, 2).reshape(d.shape[1], -1)
    norm = np.linalg.norm(g, axis=1)
    groups, seen = [], set()
    for i in range(len(names)):
        if i in seen or norm[i] == 0:
            continue
        grp = [i]
        for j in range(i + 1, len(names)):
            if j not in seen and norm[j] > 0 and abs(g[i] @ g[j]) / (norm[i] * norm[j]) > 1 - tol:
                grp.append(j)
        if len(grp) > 1:
            seen.update(grp)
            groups.append(tuple(names[k] for k in grp))
    return tuple(groups)


_P, _V = model.OUTPUT_INDEX["P_lv"], model.OUTPUT_INDEX["V_lv"]


def ad_indices(x_star, p, ts, names=reg.TABLE_PARAMETERS, mode: str = "steady",
               opts: solve.SolverOptions = solve.TIGHT) -> Indices:
    """Indices by forward-mode AD: one sensitivity beat with len(names) (+ 14) directions."""
    _, dp = solve.directions(names)
    if mode == "steady":
        r = solve.steady_state_sensitivities(x_star, p, dp, ts, opts)
        dys = r.dys
    elif mode == "beat":
        r = solve.beat_sensitivities(np.asarray(x_star), np.asarray(p), np.zeros((len(names), 14)), dp,
                                     np.asarray(ts), opts)
        solve.check(r.result, "sensitivity beat")
        dys = np.asarray(r.dys)
    else:
        raise ValueError(f"mode must be 'steady' or 'beat', got {mode!r}")
    return _indices(names, dys[:, :, _P].mean(axis=0), dys[:, :, _V].mean(axis=0), "ad", mode,
                    alias_groups(names, dys))


def fd_indices(x_star, p, ts, names=reg.TABLE_PARAMETERS, mode: str = "steady",
               opts: solve.SolverOptions = solve.TIGHT, step: float = FD_STEP) -> Indices:
    """Indices by central finite differences (2 solves per parameter; steady states at the
    same blood volume as ``x_star``)."""
    x_star = np.asarray(x_star, dtype=float)
    p = np.asarray(p, dtype=float)
    v0 = float(model.stressed_volume(x_star, p))
    _, dp = solve.directions(names)

    def means(q):
        if mode == "steady":
            x = solve.with_blood_volume(x_star, q, v0)
            ys = np.asarray(solve.steady_state(x, q, ts, opts, tol=1e-6).trajectory.ys)
        else:
            tr = solve.beat(x_star, q, np.asarray(ts), opts)
            solve.check(tr.result)
            ys = np.asarray(tr.ys)
        return ys[:, _P].mean(), ys[:, _V].mean()

    dP, dV = [], []
    for j in range(len(names)):
        hi, lo = means(p + step * dp[j]), means(p - step * dp[j])
        dP.append((hi[0] - lo[0]) / (2 * step))
        dV.append((hi[1] - lo[1]) / (2 * step))
    return _indices(names, dP, dV, "fd", mode)


class Subset(NamedTuple):
    names: tuple[str, ...]
    share_P: float  # percent of pressure variation the subset explains
    share_V: float
    threshold: float
    merged: tuple[tuple[str, ...], ...] = ()  # alias groups, each represented by its first name


def select_subset(names, sp_p, sp_v, threshold: float = 0.99, aliases=()) -> Subset:
    """Smallest subset whose pressure share and volume share both reach ``threshold``.

    Exact: maximises the excluded set E under sum SP_P(E) <= budget and sum SP_V(E) <= budget
    (budget = 100 (1 - threshold)) by depth-first branch and bound; the bound on how many more
    items fit is the smaller of the two single-budget greedy counts, which is exact for one
    budget and so an upper bound for two."""
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    names = list(names)
    sp_p = np.asarray(sp_p, dtype=float)
    sp_v = np.asarray(sp_v, dtype=float)
    merged = []
    if aliases:
        # An alias group acts as one item: its share is the group's total, and it is
        # represented by the member with the largest share (the widest range of the sum).
        items, ip, iv = [], [], []
        grouped = {n for g in aliases for n in g}
        for g in aliases:
            idx = [names.index(n) for n in g]
            rep = max(idx, key=lambda i: sp_p[i] + sp_v[i])
            items.append(names[rep])
            ip.append(sp_p[idx].sum())
            iv.append(sp_v[idx].sum())
            merged.append((names[rep], *[names[i] for i in idx if i != rep]))
        for i, n in enumerate(names):
            if n not in grouped:
                items.append(n)
                ip.append(sp_p[i])
                iv.append(sp_v[i])
        names, sp_p, sp_v = items, np.array(ip), np.array(iv)
    budget = 100.0 * (1.0 - threshold) + 1e-12
    cand = [i for i in range(len(names)) if sp_p[i] <= budget and sp_v[i] <= budget]
    cand.sort(key=lambda i: sp_p[i] + sp_v[i])
    best: list = [[], np.inf]  # excluded indices, their combined share

    def bound(start, bp, bv):
        rest = cand[start:]
        def greedy(vals, b):
            n = 0
            for v in sorted(vals):
                if v > b:
                    break
                b -= v
                n += 1
            return n
        return min(greedy([sp_p[i] for i in rest], bp), greedy([sp_v[i] for i in rest], bv))

    def dfs(start, chosen, bp, bv, share):
        if len(chosen) > len(best[0]) or (len(chosen) == len(best[0]) and share < best[1]):
            best[0], best[1] = list(chosen), share
        if start == len(cand) or len(chosen) + bound(start, bp, bv) < len(best[0]):
            return
        for k in range(start, len(cand)):
            i = cand[k]
            if sp_p[i] <= bp and sp_v[i] <= bv:
                chosen.append(i)
                dfs(k + 1, chosen, bp - sp_p[i], bv - sp_v[i], share + sp_p[i] + sp_v[i])
                chosen.pop()
                if len(chosen) + bound(k + 1, bp, bv) < len(best[0]):
                    break

    dfs(0, [], budget, budget, 0.0)
    excluded = set(best[0])
    keep = [i for i in range(len(names)) if i not in excluded]
    keep.sort(key=lambda i: -(sp_p[i] + sp_v[i]))
    return Subset(tuple(names[i] for i in keep), float(sp_p[keep].sum()), float(sp_v[keep].sum()), threshold,
                  tuple(g for g in merged if g[0] in {names[i] for i in keep}))


def operating_point(src):
    """(label, parameter vector, initial-state guess, sample times) for a Case or a Patient.

    A patient file with a ``truth`` block is analysed at its generating parameters and steady
    state; without one, at the registry's nominal values with its ``known_parameters`` and heart
    period, from the bundled healthy case's state guess (blood volume 1207 mL)."""
    from .schema import Case

    if isinstance(src, Case):
        return src.name, src.parameter_vector(), src.state_vector(), solve.sample_times(src.heart_period)
    T = src.heart_period
    if src.truth is not None:
        p = reg.vector({k: v for k, v in src.truth.parameters.items()})
        x = np.array([src.truth.initial_state[s] for s in reg.STATES])
    else:
        from .schema import load_case

        p = reg.vector({**src.known_parameters, "T": T})
        x = load_case("healthy").state_vector()
    return src.id, p, x, solve.sample_times(T)


def run_sensitivity(src, threshold: float = 0.99, method: str = "ad", mode: str = "beat") -> dict:
    """The whole analysis as a JSON-ready dict (what ``cvfit sensitivity`` writes)."""
    import time

    label, p, x_guess, ts = operating_point(src)
    t0 = time.perf_counter()
    ss = solve.steady_state(x_guess, p, ts)
    t1 = time.perf_counter()
    ad = ad_indices(ss.x0, p, ts, mode=mode) if method in ("ad", "both") else None
    t2 = time.perf_counter()
    fd = fd_indices(ss.x0, p, ts, mode=mode) if method in ("fd", "both") else None
    t3 = time.perf_counter()
    main = ad if ad is not None else fd
    aliases = main.aliases if ad is not None else ()
    sub = select_subset(main.names, main.SP_P, main.SP_V, threshold, aliases=aliases)
    rows = []
    for i, n in enumerate(main.names):
        b = reg.BY_NAME[n]
        row = {"name": n, "unit": b.unit, "value": float(p[reg.index(n)]), "lower": b.lower, "upper": b.upper}
        for tag, ind in (("ad", ad), ("fd", fd)):
            if ind is not None:
                row.update({f"SI_P_{tag}": float(ind.SI_P[i]), f"SI_V_{tag}": float(ind.SI_V[i]),
                            f"SP_P_{tag}": float(ind.SP_P[i]), f"SP_V_{tag}": float(ind.SP_V[i])})
        row["in_subset"] = n in sub.names
        rows.append(row)
    key = "ad" if ad is not None else "fd"
    rows.sort(key=lambda r: -(r[f"SP_P_{key}"] + r[f"SP_V_{key}"]))
    return {
        "source": label,
        "method": method,
        "mode": mode,
        "threshold": threshold,
        "steady_state_beats": ss.beats,
        "subset": list(sub.names),
        "subset_share_P_percent": sub.share_P,
        "subset_share_V_percent": sub.share_V,
        "aliases": [list(g) for g in aliases],
        "subset_merged": [list(g) for g in sub.merged],
        "estimate_initial_pressures": list(reg.TABLE4_INITIAL_PRESSURES),  # cvfit estimate's default
        "subset_rule": ("smallest set with pressure share >= threshold and volume share >= threshold; "
                        "alias groups (collinear sensitivities) count once under their most influential member"),
        "parameters": rows,
        "timing_s": {"steady_state": t1 - t0, "ad": t2 - t1 if ad is not None else None,
                     "fd": t3 - t2 if fd is not None else None},
    }
