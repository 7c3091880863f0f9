"""Profile-likelihood intervals (cvfit.profile): known answers on small least-squares problems
whose profiles are exact, then the model (tests/test_slow.py has the end-to-end case)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvfit import profile as P

from .conftest import central_difference


class Box(eqx.Module):
    """What cvfit.profile needs of a problem: the bounds of the unknowns."""

    lower: jax.Array
    upper: jax.Array


def exact_fit(residual):
    """A ``fit_point`` for a residual function of theta: the others minimised exactly (scipy,
    tight), the held unknown at its collapsed bound."""
    from scipy.optimize import least_squares

    def fit_point(box, z0):
        lo, hi = np.asarray(box.lower), np.asarray(box.upper)
        free = hi > lo
        theta0 = lo + np.asarray(z0) * (hi - lo)

        def r(x):
            th = theta0.copy()
            th[free] = x
            return residual(th)

        sol = least_squares(r, theta0[free], xtol=1e-14, ftol=1e-14, gtol=1e-14)
        th = theta0.copy()
        th[free] = sol.x
        z = np.where(free, (th - lo) / np.where(free, hi - lo, 1.0), 0.5)
        return z, float(np.sum(r(sol.x) ** 2)), 1

    return fit_point


def _linear(seed=0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(40, 3)) * np.array([8.0, 3.0, 1.0])
    theta_true = np.array([1.0, 2.0, 3.0])
    b = A @ theta_true + rng.normal(size=40)  # unit noise: the cost is the chi-square
    return A, b


def _linear_problem():
    """The linear model's residual, least-squares estimate, covariance, box and its bounds."""
    A, b = _linear()
    box = Box(jnp.array([0.1, 0.1, 0.1]), jnp.array([10.0, 10.0, 10.0]))
    return (lambda th: A @ th - b, np.linalg.lstsq(A, b, rcond=None)[0], np.linalg.inv(A.T @ A), box,
            np.asarray(box.lower), np.asarray(box.upper))


@pytest.mark.parametrize("shrink", [1.0, 0.4, 3.0])
def test_profile_of_a_linear_model_is_the_exact_interval(shrink):
    """For a linear model the profile is exactly quadratic, d(v) = (v - theta_hat)^2 / var, so
    its 95 % interval is theta_hat -+ sqrt(3.8415 var) whatever the linearised interval the
    profile starts from (here exact, 0.4x and 3x as wide)."""
    res, theta_hat, cov, box, lo, hi = _linear_problem()
    z = (theta_hat - lo) / (hi - lo)
    cost = float(np.sum(res(theta_hat) ** 2))
    for i in range(3):
        h = np.sqrt(P.PROFILE_DELTA * cov[i, i])
        lin = (theta_hat[i] - shrink * h, theta_hat[i] + shrink * h)
        pf = P.profile_unknown(box, z, cost, i, lin, fit_point=exact_fit(res), batch="sequential")
        assert pf.lower.crossed and pf.upper.crossed and not (pf.lower.dip or pf.upper.dip)
        assert pf.better is None
        np.testing.assert_allclose(pf.interval, [theta_hat[i] - h, theta_hat[i] + h], rtol=0, atol=2e-3 * h)
        # every traced point on the exact parabola
        for side in (pf.lower, pf.upper):
            np.testing.assert_allclose(side.rises, (np.array(side.values) - theta_hat[i]) ** 2 / cov[i, i],
                                       rtol=1e-6, atol=1e-9)


def _double_well(w, tilt_at):
    """cost(a, b) = w^2 (a - 1)^2 (a - 3)^2 + (b - a)^2 + 0.09 (a - tilt_at)^2: wells at a ~ 1
    and a ~ 3, the one at ``tilt_at`` the lower, a barrier ~ w^2 at a = 2."""
    return lambda th: np.array([w * (th[0] - 1) * (th[0] - 3), th[1] - th[0], 0.3 * (th[0] - tilt_at)])


def _local_minimum(res, a0):
    from scipy.optimize import least_squares

    sol = least_squares(res, np.array([a0, a0]), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return sol.x, float(np.sum(res(sol.x) ** 2))


def test_a_profile_finds_the_lower_well():
    """Fitted into the well at a ~ 1 (cost 0.33), a's profile walks over a low barrier (~1.1 <
    3.84) into the well at a ~ 3 (cost ~ 0): a lower minimum, returned as ``better``."""
    res = _double_well(1.0, tilt_at=3.0)
    x, cost = _local_minimum(res, 1.0)
    assert 0.9 < x[0] < 1.1 and cost > 0.3
    box = Box(jnp.array([0.5, 0.0]), jnp.array([5.0, 6.0]))
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    pf = P.profile_unknown(box, (x - lo) / (hi - lo), cost, 0, (x[0] - 0.1, x[0] + 0.1), fit_point=exact_fit(res),
                           batch="sequential")
    v, c, zv = pf.better
    assert 2.5 < v < 3.5 and c < cost - 0.2  # a grid point in the other well, not its bottom
    assert pf.upper.better is not None and pf.lower.better is None


def test_a_second_well_behind_a_barrier_is_inside_the_interval():
    """Fitted into the global well at a ~ 1 with the other well at a ~ 3 only 0.36 higher but
    behind a barrier of ~9 (above 3.84, below the stop at 16): the set within 3.84 is two
    pieces; the interval is their hull and says so (``dip``)."""
    res = _double_well(3.0, tilt_at=1.0)
    x, cost = _local_minimum(res, 1.0)
    box = Box(jnp.array([0.5, 0.0]), jnp.array([5.0, 6.0]))
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    pf = P.profile_unknown(box, (x - lo) / (hi - lo), cost, 0, (x[0] - 0.2, x[0] + 0.2), fit_point=exact_fit(res),
                           batch="sequential")
    assert pf.better is None
    assert pf.upper.dip and not pf.lower.dip and pf.upper.crossed and pf.lower.crossed
    assert max(pf.upper.rises) > P.PROFILE_DELTA  # it went over the barrier
    # the hull's upper end: beyond the second well's bottom, where its side rises through 3.84
    a = np.linspace(3.0, 3.6, 60001)
    d = 9 * (a - 1) ** 2 * (a - 3) ** 2 + 0.09 * (a - 1) ** 2 - cost
    exact = a[np.argmax(d > P.PROFILE_DELTA)]
    assert abs(pf.upper.end - exact) < 5e-3
    assert 0.5 < pf.lower.end < x[0]


def test_a_flat_profile_reaches_both_bounds():
    """A model in which a does not appear beyond its tie to b: the profile is flat, the
    interval is the bounds and neither side crossed."""
    res = lambda th: np.array([th[1] - 2.0, 0.0 * th[0]])  # noqa: E731
    box = Box(jnp.array([0.5, 0.0]), jnp.array([5.0, 6.0]))
    pf = P.profile_unknown(box, np.array([0.4, 1 / 3]), 0.0, 0, (1.0, 3.0), fit_point=exact_fit(res),
                           batch="sequential")
    assert pf.interval == (0.5, 5.0)
    assert not pf.lower.crossed and not pf.upper.crossed
    assert pf.lower.fits + pf.upper.fits <= 2 + P.PROFILE_POINTS


def test_a_failed_fit_ends_the_side():
    """Beyond 1.5 half-widths above the estimate the fit fails (an infinite cost, as a failed
    model solve gives): the side stops at the first failed point and the crossing is put
    between the last point inside the threshold and it."""
    A, b = _linear()
    ok = exact_fit(lambda th: A @ th - b)
    theta_hat = np.linalg.lstsq(A, b, rcond=None)[0]
    h = np.sqrt(P.PROFILE_DELTA * np.linalg.inv(A.T @ A)[0, 0])
    fail_above = theta_hat[0] + 1.5 * h

    def fit_point(box, z0):
        if float(box.lower[0]) > fail_above:
            return np.asarray(z0), float("inf"), 1
        return ok(box, z0)

    box = Box(jnp.full(3, 0.1), jnp.full(3, 10.0))
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    cost = float(np.sum((A @ theta_hat - b) ** 2))
    pf = P.profile_unknown(box, (theta_hat - lo) / (hi - lo), cost, 0, (theta_hat[0] - 0.5 * h, theta_hat[0] + 0.5 * h),
                           fit_point=fit_point, batch="sequential")
    assert any(not np.isfinite(d) for d in pf.upper.rises)
    assert pf.upper.crossed and theta_hat[0] + 0.5 * h < pf.upper.end <= fail_above
    assert pf.lower.crossed and abs(pf.lower.end - (theta_hat[0] - h)) < 2e-3 * h


def test_a_cliff_is_bracketed_by_bisection():
    """A profile that rises gently to 1.44 and then, past a = 1.6, by (1000 (a - 1.6))^2 (a
    valve that opens): the signed root is no line across the bracket, so the refining fits
    bisect and the crossing (a = 1.6015) is found to a fraction of the grid's spacing, not put
    near the bracket's gentle end as the secant rule would."""
    res = lambda th: np.array([(th[0] - 1) / 0.5, 1000 * max(th[0] - 1.6, 0.0), th[1] - th[0]])  # noqa: E731
    box = Box(jnp.array([0.5, 0.0]), jnp.array([5.0, 6.0]))
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    x = np.array([1.0, 1.0])
    pf = P.profile_unknown(box, (x - lo) / (hi - lo), 0.0, 0, (0.5, 1.5), fit_point=exact_fit(res), batch="sequential")
    grid = np.geomspace(0.5, 5.0, P.PROFILE_POINTS)
    spacing = grid[grid > 1.6][0] - grid[grid < 1.6][-1]
    assert pf.upper.crossed and abs(pf.upper.end - 1.6015) < spacing / 6, (pf.upper.end, pf.upper.values, pf.upper.rises)


def sticky_fit(residual, stuck=1e-6):
    """A ``fit_point`` that minimises over the others exactly within their bounds (scipy, tight),
    except that an unknown whose start lies within ``stuck`` (scaled) of a bound stays where it
    starts: what a fit on ``u = logit(z)`` does there (dz/du = z (1 - z))."""
    from scipy.optimize import least_squares

    def fit_point(box, z0):
        z0 = np.asarray(z0, dtype=float)
        lo, hi = np.asarray(box.lower), np.asarray(box.upper)
        free = (hi > lo) & ~(np.minimum(z0, 1 - z0) < stuck)
        theta0 = lo + z0 * (hi - lo)

        def r(x):
            th = theta0.copy()
            th[free] = x
            return residual(th)

        sol = least_squares(r, theta0[free], bounds=(lo[free], hi[free]), xtol=1e-14, ftol=1e-14, gtol=1e-14)
        z = z0.copy()
        z[free] = (sol.x - lo[free]) / (hi[free] - lo[free])
        return z, float(np.sum(r(sol.x) ** 2)), 1

    return fit_point


def fd_gradient(residual, h=1e-7, solves=100):
    """A ``gradient`` for a residual function of theta: d cost / d z by central differences,
    counted as ``solves`` model solves (a fit counts 1: the counts tell which ran)."""

    def gradient(box, z):
        lo, hi = np.asarray(box.lower), np.asarray(box.upper)
        cost = lambda zz: float(np.sum(residual(lo + zz * (hi - lo)) ** 2))  # noqa: E731
        e = np.eye(len(z))
        return np.array([central_difference(lambda s: cost(np.asarray(z) + s * e[j]), h) for j in range(len(z))]), solves

    return gradient


def test_an_unknown_at_its_bound_is_taken_off_it_by_the_inward_start():
    """r = ((a - 1) / 0.1, (b - 5 (a - 1)) / 0.1), b in [0, 10]: at the estimate (a, b) = (1, 0)
    b sits at its lower bound. Above a = 1 the profile of a lets b follow, b = 5 (a - 1), so the
    profile is ((a - 1) / 0.1)^2 and the upper end 1 + 0.1 sqrt(3.8415) = 1.196. A fit that
    cannot move b off its bound (:func:`sticky_fit`) gives 26 times that rise and an end at
    1.038 (too narrow); the inward start (PROFILE_INWARD) finds the true profile. Below a = 1,
    b stays at its bound either way: the profile is 26 ((a - 1) / 0.1)^2 there, and since the
    cost's gradient in b points into the bound (:func:`cvfit.profile.off_bound`), no point
    below a = 1 is fitted twice."""
    res = lambda th: np.array([(th[0] - 1) / 0.1, (th[1] - 5 * (th[0] - 1)) / 0.1])  # noqa: E731
    box = Box(jnp.array([0.2, 0.0]), jnp.array([3.0, 10.0]))
    z = np.array([(1 - 0.2) / 2.8, 0.0])
    lin = (0.96, 1.04)
    h = 0.1 * np.sqrt(P.PROFILE_DELTA)
    kw = dict(fit_point=sticky_fit(res), gradient=fd_gradient(res), batch="sequential")
    off = P.profile_unknown(box, z, 0.0, 0, lin, inward=0.0, **kw)
    assert abs(off.upper.end - (1 + h / np.sqrt(26))) < 1e-3 * h, off.upper
    on = P.profile_unknown(box, z, 0.0, 0, lin, **kw)
    assert abs(on.upper.end - (1 + h)) < 1e-3 * h, on.upper
    for pf in (off, on):
        assert abs(pf.lower.end - (1 - h / np.sqrt(26))) < 1e-3 * h, pf.lower
    # one gradient and one second fit, at the first point: from there on b is off its bound
    assert on.upper.solves == on.upper.fits + 100 + 1
    assert on.lower.solves == 101 * on.lower.fits  # fit and gradient at each point, never a second fit
    assert off.lower.solves == off.lower.fits and off.upper.solves == off.upper.fits
    assert (on.lower.gates, on.lower.inward_fits, on.upper.gates, on.upper.inward_fits) == (on.lower.fits, 0, 1, 1)
    assert on.to_json()["gates"] == on.lower.fits + 1 and on.to_json()["inward_fits"] == 1


def test_off_bound_names_the_unknowns_the_gradient_takes_off_their_bounds():
    z = np.array([0.0, 0.01, 0.5, 0.995, 1.0, 0.001])
    g = np.array([-1.0, -1.0, -1.0, 1.0, -1.0, 2.0])
    assert list(P.off_bound(z, g, 0)) == [False, True, False, True, False, False]
    assert not P.off_bound(z, g, 1, inward=0.0).any()


def test_the_inward_start_moves_only_the_others_near_a_bound():
    z = np.array([0.0, 0.01, 0.5, 0.995, 1.0])
    assert np.allclose(P.inward_start(z, 0), [0.0, 0.02, 0.5, 0.98, 0.98])
    assert P.inward_start(np.array([0.0, 0.5]), 0) is None
    assert P.inward_start(z, 0, inward=0.0) is None


def test_a_failed_fit_is_fitted_again_from_the_inward_start():
    """The problem of the test above with a fit that fails (an infinite cost) wherever it starts
    with a free unknown within 1e-6 (scaled) of a bound -- b at its lower bound at the estimate
    and below a = 1. A failed fit has no end to take a gradient at: its point is fitted once
    more from its start moved inward (:func:`cvfit.profile.inward_start`), ungated, and that
    fit's end is kept. So the profile is the true one (upper end 1.196, lower 1 - 0.196 / sqrt(26)),
    every point below a = 1 costs two fits and no gradient, and above it only the first point
    (whose start has b at the bound) does."""
    res = lambda th: np.array([(th[0] - 1) / 0.1, (th[1] - 5 * (th[0] - 1)) / 0.1])  # noqa: E731
    sticky = sticky_fit(res)

    def fit_point(box, z0):
        lo, hi = np.asarray(box.lower), np.asarray(box.upper)
        z0 = np.asarray(z0, dtype=float)
        if ((hi > lo) & (np.minimum(z0, 1 - z0) < 1e-6)).any():
            return z0, float("inf"), 1
        return sticky(box, z0)

    def no_gradient(box, z):
        raise AssertionError("a failed fit's point took a gradient")

    box = Box(jnp.array([0.2, 0.0]), jnp.array([3.0, 10.0]))
    z = np.array([(1 - 0.2) / 2.8, 0.0])
    h = 0.1 * np.sqrt(P.PROFILE_DELTA)
    pf = P.profile_unknown(box, z, 0.0, 0, (0.96, 1.04), fit_point=fit_point, gradient=no_gradient,
                           batch="sequential")
    assert all(np.isfinite(pf.lower.rises)) and all(np.isfinite(pf.upper.rises))
    assert abs(pf.upper.end - (1 + h)) < 1e-3 * h, pf.upper
    assert abs(pf.lower.end - (1 - h / np.sqrt(26))) < 1e-3 * h, pf.lower
    assert (pf.lower.gates, pf.upper.gates) == (0, 0)
    assert pf.lower.inward_fits == pf.lower.fits and pf.lower.solves == 2 * pf.lower.fits
    assert pf.upper.inward_fits == 1 and pf.upper.solves == pf.upper.fits + 1
    # without the inward start every fit fails: each side ends between the estimate and its first
    # point (the linearised end), far inside the true interval
    off = P.profile_unknown(box, z, 0.0, 0, (0.96, 1.04), fit_point=fit_point, gradient=no_gradient,
                            batch="sequential", inward=0.0)
    assert not any(np.isfinite(off.lower.rises)) and not any(np.isfinite(off.upper.rises))
    assert 0.96 < off.lower.end < 1 < off.upper.end < 1.04


@pytest.mark.parametrize("scale, agrees, jump", [(1.0, True, False), (1.2, True, False), (0.6, False, False),
                                                 (1.5, False, False), (2.5, False, True)])
def test_the_check_keeps_a_linearised_interval_only_where_the_cost_rises_as_a_quadratic(scale, agrees, jump):
    """On a linear model the cost refitted at theta_hat -+ s * 1.96 sd rises by s^2 * 3.84: the
    check keeps the interval for s = 1 and 1.2 (rises 3.84, 5.53: inside 1.92-7.68), profiles
    for s = 0.6 or 1.5 (1.38, 8.64), and calls s = 2.5 (24.0 > PROFILE_STOP) a jump."""
    res, theta_hat, cov, box, lo, hi = _linear_problem()
    cost = float(np.sum(res(theta_hat) ** 2))
    for i in range(3):
        hw = scale * np.sqrt(P.PROFILE_DELTA * cov[i, i])
        ck = P.check_unknown(box, (theta_hat - lo) / (hi - lo), cost, i, hw, fit_point=exact_fit(res),
                             batch="sequential")
        np.testing.assert_allclose(ck.values, [theta_hat[i] - hw, theta_hat[i] + hw], rtol=1e-12)
        np.testing.assert_allclose(ck.rises, [scale ** 2 * P.PROFILE_DELTA] * 2, rtol=1e-6)
        assert ck.agrees is agrees and ck.jump is jump and ck.profile is (not agrees and not jump)
        assert ck.better is None and ck.fits == 2
        assert ck.to_json()["agrees"] is agrees and ck.to_json()["profiled"] is ck.profile


def test_a_check_point_in_a_lower_well_is_a_lower_minimum():
    """Fitted into the well at a ~ 1, a check point at a ~ 3 lands in the lower well: ``better``."""
    res = _double_well(1.0, tilt_at=3.0)
    x, cost = _local_minimum(res, 1.0)
    box = Box(jnp.array([0.5, 0.0]), jnp.array([5.0, 6.0]))
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    ck = P.check_unknown(box, (x - lo) / (hi - lo), cost, 0, 3.0 - x[0], fit_point=exact_fit(res), batch="sequential")
    v, c, _ = ck.better
    assert v == pytest.approx(3.0) and c < cost - 0.2 and not ck.agrees
    assert ck.values[0] == 0.5  # the lower point clipped to the bound


def _stuck_fit(res):
    """A ``fit_point`` that does not move: the cost of ``res`` at its start (a fit stuck where it
    began, as a point fit that shut a valve stays shut)."""
    def fit_point(box, z0):
        lo, hi = np.asarray(box.lower), np.asarray(box.upper)
        return np.asarray(z0, dtype=float), float(np.sum(res(lo + np.asarray(z0) * (hi - lo)) ** 2)), 1

    return fit_point


def test_a_point_fit_is_fitted_again_from_the_valve_repair_and_the_lower_cost_kept():
    """point_rise with a ``repair`` hook: where the hook gives a start the point is fitted again
    from it and the lower cost kept (counted in ``repair_fits``); where the start's fit is higher
    the first fit stands; a hook returning None, or none, adds no fit; the held unknown is passed."""
    res, theta_hat, cov, box, lo, hi = _linear_problem()
    z = (theta_hat - lo) / (hi - lo)
    cost = float(np.sum(res(theta_hat) ** 2))
    fit = _stuck_fit(res)
    v = theta_hat[0] + 0.1
    seen = []

    def to(target):
        def repair(ph, zv, i):
            seen.append((i, float(ph.lower[i]), float(ph.upper[i])))
            return None if target is None else (target - lo) / (hi - lo)
        return repair

    d0, z0, n0, _, _, r0 = P.point_rise(box, 0, v, z, cost, fit, None, 0.0)
    assert r0 == 0 and n0 == 1 and d0 > 0
    better = theta_hat.copy()
    better[0] = v
    better[1:] = theta_hat[1:] - cov[1:, 0] / cov[0, 0] * (theta_hat[0] - v)  # the others' conditional optimum
    d1, z1, n1, _, _, r1 = P.point_rise(box, 0, v, z, cost, fit, None, 0.0, to(better))
    assert r1 == 1 and n1 == 2 and d1 < d0 and seen[-1] == (0, v, v)
    np.testing.assert_allclose(z1, (better - lo) / (hi - lo))
    np.testing.assert_allclose(d1, 0.1 ** 2 / cov[0, 0], rtol=1e-8)  # the exact profile's rise
    worse = theta_hat + 1.0
    d2, z2, n2, _, _, r2 = P.point_rise(box, 0, v, z, cost, fit, None, 0.0, to(worse))
    assert r2 == 1 and n2 == 2 and d2 == d0 and np.array_equal(z2, z0)
    d3, _, n3, _, _, r3 = P.point_rise(box, 0, v, z, cost, fit, None, 0.0, to(None))
    assert r3 == 0 and n3 == 1 and d3 == d0
    # through a profile and a check: the repair fits are counted
    pf = P.profile_unknown(box, z, cost, 0, (v - 0.2, v), fit_point=fit, inward=0.0, repair=to(None), batch="sequential")
    assert pf.lower.repair_fits == pf.upper.repair_fits == 0 and pf.to_json()["repair_fits"] == 0
    ck = P.check_unknown(box, z, cost, 0, 0.1, fit_point=fit, inward=0.0, repair=to(better), batch="sequential")
    assert ck.repair_fits == 2 and ck.fits == 4 and ck.to_json()["repair_fits"] == 2


