"""Profile-likelihood intervals of single unknowns, and the lower minima a profile finds.

Under noise weights the cost is the chi-square, ``-2 log L`` up to a constant. The profile of
unknown ``i`` is the cost minimised over the others with ``theta_i`` held at ``v``,

    PL_i(v) = min { cost(theta) : theta_i = v },        d_i(v) = PL_i(v) - cost(theta_hat),

and its 95 % interval is ``{v : d_i(v) <= chi2_{1, 0.95} = 3.841}`` (Wilks; Raue et al. 2009).
Unlike the linearised interval it follows the cost's shape where the model is far from linear in
the unknown, and it can reach a bound (the data do not bound it there) or be lopsided.

**Tracing** (:func:`profile_unknown`). Each side in turn: ``theta_i`` at the linearised interval's
end, then at the points of a grid of :data:`PROFILE_POINTS` values over its bounds (log-spaced for
a positive lower bound), each a fit of the others (``fit_point``) from the previous point's optimum;
a side stops once ``d`` exceeds :data:`PROFILE_STOP`, a fit fails, or the bound is reached. A
crossing of the threshold is refined by the secant rule on the signed root ``sqrt(d)`` (linear in
the unknown for a linear model), by bisection at a cliff, up to :data:`PROFILE_REFINE` fits. The two
sides run on two threads.

**A lower minimum**: a point below the estimate's cost by more than :data:`PROFILE_GAIN` (relative)
is a better fit that the unknowns could only reach together; the caller refits from it.

**Unknowns at a bound** (:data:`PROFILE_INWARD`): the fits run on ``u = logit(z)``, where an unknown
at a bound hardly moves, so a point whose fit ends with another unknown within PROFILE_INWARD of a
bound *and the gradient pointing off it* (:func:`off_bound`) is fitted again from there with such
unknowns moved inward, the lower cost kept. **A valve wrong at t = 0** (``repair``): a point whose
fit ends with a valve repair proposed is fitted again from it, the lower cost kept.

A held unknown gets equal lower and upper bounds, so the profile's fits have the estimate's shapes
and run its compiled program.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

#: chi2_{1, 0.95}: the profile's rise at the ends of its 95 % interval.
PROFILE_DELTA = 3.841458820694124
#: Grid of each unknown's bounds the profile steps through beyond the linearised interval.
PROFILE_POINTS = 16
#: A side stops once the profile has risen this far above the estimate's cost (4 standard
#: errors in the signed root): a second minimum behind a higher barrier is not looked for.
PROFILE_STOP = 16.0
#: Fits that refine each crossing of the threshold; they stop once a point's rise is within
#: PROFILE_CROSS_TOL of the threshold (1.3 % of the half-width of a linear model's interval).
PROFILE_REFINE = 3
PROFILE_CROSS_TOL = 0.1
#: Relative gain a profile point needs over the estimate to count as a lower minimum.
PROFILE_GAIN = 1e-3
#: A profile point whose fit ends with an unknown (other than the held one) within this of a
#: bound (scaled), its cost gradient pointing off the bound, is fitted again from there with
#: such unknowns moved to it (module docstring).
PROFILE_INWARD = 0.02
#: :func:`check_unknown` keeps a linearised interval where the cost, refitted at its ends, rises
#: by this band x PROFILE_DELTA (a quadratic cost's half-width within 1/sqrt(2)..sqrt(2) of it).
CHECK_BAND = (0.5, 2.0)


class Side(NamedTuple):
    """One side of a profile: the points (value, d) from the estimate outward."""

    values: list
    rises: list
    end: float  # the interval's end on this side
    crossed: bool  # False: the profile stays below the threshold up to the bound (or the fits failed)
    dip: bool  # the profile rose above the threshold and fell back below it further out
    fits: int
    solves: int
    better: tuple | None  # (value, cost, z) of a point below the estimate's cost by PROFILE_GAIN
    gates: int = 0  # gradient gates evaluated (PROFILE_INWARD: a fit ended near a bound)
    inward_fits: int = 0  # points fitted a second time, from the inward start
    repair_fits: int = 0  # points fitted again from a valve repair (an atrioventricular valve wrong at t = 0)


class Check(NamedTuple):
    """The ``check`` rule's two fits of an unknown (:func:`check_unknown`): held at ``values``
    (lower, upper), the ends of its data-only linearised 95 % interval, the cost rose by
    ``rises`` above the estimate's."""

    name: str
    values: tuple
    rises: tuple
    fits: int
    solves: int
    better: tuple | None  # (value, cost, z) of a point below the estimate's cost by PROFILE_GAIN
    seconds: float
    gates: int = 0
    inward_fits: int = 0
    repair_fits: int = 0

    @property
    def agrees(self) -> bool:
        """Both rises finite and inside :data:`CHECK_BAND` x :data:`PROFILE_DELTA`."""
        lo, hi = CHECK_BAND[0] * PROFILE_DELTA, CHECK_BAND[1] * PROFILE_DELTA
        return all(np.isfinite(d) and lo <= d <= hi for d in self.rises)

    @property
    def jumps(self) -> tuple:
        """Per end (lower, upper): a rise above :data:`PROFILE_STOP` or a failed fit -- the refit
        crossed a jump of the cost, not a smooth curve; ``check`` keeps that end linearised."""
        return tuple(not (np.isfinite(d) and d <= PROFILE_STOP) for d in self.rises)

    @property
    def jump(self) -> bool:
        return any(self.jumps)

    @property
    def profile(self) -> bool:
        """Whether ``check`` profiles the unknown: an end's rise outside the band, not a jump
        (the interval then takes the profile's end on such a side, the linearised end where the
        cost jumped)."""
        lo, hi = CHECK_BAND[0] * PROFILE_DELTA, CHECK_BAND[1] * PROFILE_DELTA
        return any(not j and not lo <= d <= hi for d, j in zip(self.rises, self.jumps))

    def to_json(self) -> dict:
        return {"points": [[float(v), None if not np.isfinite(d) else float(d)] for v, d in zip(self.values, self.rises)],
                "expected_rise": PROFILE_DELTA, "band": [CHECK_BAND[0] * PROFILE_DELTA, CHECK_BAND[1] * PROFILE_DELTA],
                "agrees": self.agrees, "jump": list(self.jumps), "profiled": self.profile, "fits": self.fits,
                "model_solves": self.solves, "repair_fits": self.repair_fits, "seconds": self.seconds}


class Profile(NamedTuple):
    name: str
    lower: Side
    upper: Side
    seconds: float

    @property
    def interval(self) -> tuple[float, float]:
        return (self.lower.end, self.upper.end)

    @property
    def better(self):
        cands = [s.better for s in (self.lower, self.upper) if s.better is not None]
        return min(cands, key=lambda b: b[1]) if cands else None

    def to_json(self, threshold: float = PROFILE_DELTA) -> dict:
        pts = sorted(zip(self.lower.values + self.upper.values, self.lower.rises + self.upper.rises))
        return {
            "ci95": [float(self.lower.end), float(self.upper.end)],
            "threshold": threshold,
            "lower_crossed": self.lower.crossed, "upper_crossed": self.upper.crossed,
            "dip_beyond_crossing": self.lower.dip or self.upper.dip,
            "points": [[float(v), None if not np.isfinite(d) else float(d)] for v, d in pts],
            "fits": self.lower.fits + self.upper.fits,
            "model_solves": self.lower.solves + self.upper.solves,
            "gates": self.lower.gates + self.upper.gates,
            "inward_fits": self.lower.inward_fits + self.upper.inward_fits,
            "repair_fits": self.lower.repair_fits + self.upper.repair_fits,
            "seconds": self.seconds,
        }


def held(pr, i: int, value: float):
    """``pr`` with unknown ``i`` held at ``value`` (equal lower and upper bounds)."""
    return dataclasses.replace(pr, lower=pr.lower.at[i].set(value), upper=pr.upper.at[i].set(value))


def near_bound(z, i: int, inward: float = PROFILE_INWARD):
    """Which unknowns but ``i`` lie within ``inward`` (scaled) of a bound."""
    near = np.minimum(z, 1 - z) < inward
    near[i] = False
    return near


def inward_start(z0, i: int, inward: float = PROFILE_INWARD):
    """``z0`` with every unknown but ``i`` that lies within ``inward`` (scaled) of a bound moved to
    ``inward`` from it; None where there is none (or ``inward`` is 0)."""
    z0 = np.asarray(z0, dtype=float)
    near = near_bound(z0, i, inward)
    return np.where(near, np.clip(z0, inward, 1 - inward), z0) if near.any() else None


def off_bound(z, g, i: int, inward: float = PROFILE_INWARD):
    """Which unknowns but ``i`` lie within ``inward`` (scaled) of a bound with the cost gradient
    ``g = d cost / d z`` pointing off it (< 0 at a lower bound, > 0 at an upper)."""
    z, g = np.asarray(z, dtype=float), np.asarray(g, dtype=float)
    return near_bound(z, i, inward) & (((z < 0.5) & (g < 0)) | ((z > 0.5) & (g > 0)))


def _coord(v, positive: bool):
    return np.log(v) if positive else v


def _uncoord(x, positive: bool):
    return float(np.exp(x)) if positive else float(x)


def point_rise(pr, i: int, v: float, zw, cost: float, fit_point, gradient, inward: float, repair=None):
    """One profile point, ``theta_i = v``: the others fitted from ``zw`` by ``fit_point`` (again
    from the inward start where :data:`PROFILE_INWARD`'s rule asks, the lower cost kept; module
    docstring); then, where ``repair(pr_held, z, i)`` returns a start (an atrioventricular valve
    wrong at t = 0 at the point's end, its atrium's V(0) -- or, the atrium's held, its
    ventricle's -- set from the valve law: :func:`cvfit.estimate.valve_repair_point`), once more
    from it, the lower cost kept. Returns
    (rise of its cost above ``cost`` -- inf if the fits failed --, its scaled point, model
    solves, gradient gates evaluated, inward second fits, repair fits)."""
    ph = held(pr, i, v)
    zv, c, n = fit_point(ph, zw)
    zv = np.asarray(zv, dtype=float)
    zi, gates = None, 0
    if inward > 0 and np.isfinite(c):
        zi = inward_start(zv, i, inward)
        if zi is not None:  # an unknown ended near a bound: is it held there by the bound?
            g, m = gradient(ph, zv)
            n, gates = n + m, 1
            if not off_bound(zv, g, i, inward).any():
                zi = None
    elif inward > 0:  # the fit failed: once more from a start with the unknowns off their bounds
        zi = inward_start(zw, i, inward)
    if zi is not None:
        zg, cg, m = fit_point(ph, zi)
        n += m
        if cg < c or not np.isfinite(c):
            zv, c = np.asarray(zg, dtype=float), cg
    zr = repair(ph, zv, i) if repair is not None and np.isfinite(c) else None
    if zr is not None:  # a valve shut (or open) at t = 0 that the data say is not
        zg, cg, m = fit_point(ph, zr)
        n += m
        if cg < c:
            zv, c = np.asarray(zg, dtype=float), cg
    return ((c - cost if np.isfinite(c) else float("inf")), zv, n, gates, int(zi is not None),
            int(zr is not None))


def _hooks(fit_point, gradient, inward):
    """The point fit and gradient gate a profile or check uses, and the inward distance
    (:data:`PROFILE_INWARD` where not given); a gradient is needed only where a point ends near a bound."""
    if fit_point is None:
        raise ValueError("a profile needs its fit_point")

    def no_gradient(pr, z):
        raise ValueError("this profile's inward rule needs a gradient")

    return fit_point, gradient or no_gradient, PROFILE_INWARD if inward is None else inward


def _both(f, items, batch: str) -> list:
    """``[f(x) for x in items]`` for the two sides of an estimate, on two threads unless
    ``batch`` is ``sequential`` (the sides run at once on a 2-core CPU)."""
    if batch == "sequential":
        return [f(x) for x in items]
    with ThreadPoolExecutor(min(2, os.cpu_count() or 1)) as ex:
        return list(ex.map(f, items))


def profile_unknown(pr, z, cost: float, i: int, linear_interval, name: str = "",
                    batch: str = "parallel", threshold: float = PROFILE_DELTA, fit_point=None,
                    inward: float | None = None, gradient=None, repair=None) -> Profile:
    """The profile of unknown ``i`` of problem ``pr`` (bounds as built, not held) at the scaled
    estimate ``z`` of cost ``cost``; ``linear_interval`` (lo, hi): the linearised 95 % interval,
    where each side's first point goes. ``fit_point(pr_held, z0) -> (z, cost, model solves)``
    fits the others with unknown ``i`` held (default :func:`cvfit.fit.profile_point_fit`);
    ``gradient(pr_held, z) -> (d cost / d z, model solves)`` gates the second fit (default
    :func:`cvfit.fit.profile_point_gradient`); ``inward``: default :data:`PROFILE_INWARD` (0:
    each point fitted once); ``repair(pr_held, z, i) -> z0 | None``: a start to fit a point
    again from, where its end has a valve wrong at t = 0 (None: never; :func:`point_rise`). See
    the module docstring."""
    fit_point, gradient, inward = _hooks(fit_point, gradient, inward)
    lo_b, hi_b = float(pr.lower[i]), float(pr.upper[i])
    z = np.asarray(z, dtype=float)
    theta = lo_b + z[i] * (hi_b - lo_b)
    positive = lo_b > 0
    grid = np.geomspace(lo_b, hi_b, PROFILE_POINTS) if positive else np.linspace(lo_b, hi_b, PROFILE_POINTS)
    gain = PROFILE_GAIN * cost

    def fit_at(v, zw):
        return point_rise(pr, i, v, zw, cost, fit_point, gradient, inward, repair)

    def side(sign: int) -> Side:
        first = float(np.clip(linear_interval[0] if sign < 0 else linear_interval[1], lo_b, hi_b))
        # outward from the estimate: the linearised end and the grid points on this side
        seq = sorted({v for v in [first, *map(float, grid)] if sign * (v - theta) > 1e-9 * abs(theta)},
                     key=lambda v: sign * (v - theta))
        vals, rises, zs = [theta], [0.0], [z]
        fits = solves = gates = second = repairs = 0
        better = None

        def probe(v, zw):
            """One profile point: fitted from ``zw``, recorded, kept if it is a lower minimum."""
            nonlocal fits, solves, gates, second, repairs, better
            d, zv, n, ng, n2, nr = fit_at(v, zw)
            fits, solves, gates, second, repairs = fits + 1, solves + n, gates + ng, second + n2, repairs + nr
            vals.append(v), rises.append(d), zs.append(zv)
            if np.isfinite(d) and d < -gain and (better is None or d < better[1] - cost):
                better = (v, cost + d, zv)
            return d, zv

        zw = z
        for v in seq:
            d, zv = probe(v, zw)
            if not np.isfinite(d) or d > PROFILE_STOP:
                break
            zw = zv
        # the outermost crossing of the threshold (the hull of the set below it)
        inside = [j for j, d in enumerate(rises) if np.isfinite(d) and d <= threshold]
        jo = inside[-1]
        dip = any(not (np.isfinite(d) and d <= threshold) for d in rises[:jo])
        if jo == len(rises) - 1:  # below the threshold up to the bound (the grid's last point)
            return Side(vals[1:], rises[1:], lo_b if sign < 0 else hi_b, False, dip, fits, solves, better, gates,
                        second, repairs)
        a, b = jo, jo + 1
        va, da, za = vals[a], rises[a], zs[a]
        vb, db = vals[b], rises[b]

        def fraction(last: bool) -> float:
            """Where in the bracket (0: its inner end, 1: its outer) the next point goes: the
            secant root of the signed root sqrt(d) against sqrt(threshold), kept 5 % inside
            the bracket while refining; the middle where an end failed, or where the root falls
            within 10 % of an inner end still more than 4 tolerances below the threshold: a
            cliff, such as a valve that opens, which the line does not see."""
            if not np.isfinite(db):
                return 0.5
            sa, sb = np.sqrt(max(da, 0.0)), np.sqrt(db)
            t = (np.sqrt(threshold) - sa) / (sb - sa) if sb > sa else 0.5
            if t < 0.1 and da < threshold - 4 * PROFILE_CROSS_TOL:
                return 0.5
            return float(np.clip(t, 0.0, 1.0) if last else np.clip(t, 0.05, 0.95))

        def at(t):
            xa, xb = _coord(va, positive), _coord(vb, positive)
            return _uncoord(xa + t * (xb - xa), positive)

        # a bracket end within the tolerance of the threshold needs no refining
        near = any(np.isfinite(d) and abs(d - threshold) <= PROFILE_CROSS_TOL for d in (da, db))
        for _ in range(0 if near else PROFILE_REFINE):
            vc = at(fraction(last=False))
            dc, zc = probe(vc, za)
            if np.isfinite(dc) and dc <= threshold:
                va, da, za = vc, dc, zc
            else:
                vb, db = vc, dc
            if np.isfinite(dc) and abs(dc - threshold) <= PROFILE_CROSS_TOL:
                break
        end = at(fraction(last=True))
        order = np.argsort([sign * (v - theta) for v in vals[1:]])
        return Side([vals[1:][j] for j in order], [rises[1:][j] for j in order], float(end), True, dip, fits,
                    solves, better, gates, second, repairs)

    t0 = time.perf_counter()
    lower, upper = _both(side, (-1, +1), batch)
    return Profile(name, lower, upper, time.perf_counter() - t0)


def check_unknown(pr, z, cost: float, i: int, half_width: float, name: str = "", batch: str = "parallel",
                  fit_point=None, gradient=None, inward: float | None = None, repair=None) -> Check:
    """The ``check`` rule's test of unknown ``i``'s linearised interval at the scaled estimate
    ``z`` of cost ``cost``: the others fitted with ``theta_i`` held at ``theta_i -+ half_width``
    (clipped to the bounds; ``half_width`` = 1.96 x the SD due to the data alone, so that a cost
    quadratic in the unknown rises by :data:`PROFILE_DELTA` there), each point as a profile's
    (:func:`point_rise`, ``repair`` as there), the two at once unless ``batch`` is ``sequential``.
    A point below the estimate's cost by :data:`PROFILE_GAIN` (relative) is a lower minimum
    (``better``)."""
    fit_point, gradient, inward = _hooks(fit_point, gradient, inward)
    lo_b, hi_b = float(pr.lower[i]), float(pr.upper[i])
    z = np.asarray(z, dtype=float)
    theta = lo_b + z[i] * (hi_b - lo_b)
    vals = (float(np.clip(theta - half_width, lo_b, hi_b)), float(np.clip(theta + half_width, lo_b, hi_b)))
    t0 = time.perf_counter()
    res = _both(lambda v: point_rise(pr, i, v, z, cost, fit_point, gradient, inward, repair), vals, batch)
    better = None
    for v, (d, zv, *_rest) in zip(vals, res):
        if np.isfinite(d) and d < -PROFILE_GAIN * cost and (better is None or cost + d < better[1]):
            better = (v, cost + d, zv)
    return Check(name, vals, tuple(float(r[0]) for r in res), 2 + sum(r[4] + r[5] for r in res),
                 sum(r[2] for r in res), better, time.perf_counter() - t0, sum(r[3] for r in res),
                 sum(r[4] for r in res), sum(r[5] for r in res))
