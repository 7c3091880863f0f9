"""Confidence intervals and identifiability: analytic toy problems and a built-in alias."""

from __future__ import annotations

import numpy as np
import pytest

from cvfit import uncertainty as U


def test_linear_problem_matches_analytic_intervals():
    """r = (A z - b) with i.i.d. noise of known SD: Cov = sigma^2 (A^T A)^-1 exactly."""
    rng = np.random.default_rng(0)
    n, k, sigma = 200, 3, 0.05
    A = rng.normal(size=(n, k))
    z_true = np.array([0.3, 0.5, 0.7])
    b = A @ z_true + rng.normal(0, sigma, n)
    z = np.linalg.lstsq(A, b, rcond=None)[0]
    r = A @ z - b
    lower, upper = np.zeros(k), np.full(k, 10.0)  # theta = 10 z
    theta = lower + z * (upper - lower)
    ch = np.zeros(n, dtype=int)
    u = U.analyse(["a", "b", "c"], theta, lower, upper, z, A, r, ch, np.array([sigma]))
    sd_analytic = sigma * np.sqrt(np.diag(np.linalg.inv(A.T @ A))) * 10.0
    np.testing.assert_allclose(u.sd, sd_analytic, rtol=1e-10)
    np.testing.assert_allclose(u.ci_high - theta, U.Z95 * sd_analytic, rtol=1e-10)
    assert u.noise_model.startswith("stated")
    # estimated noise: SSE / (n - k)
    u2 = U.analyse(["a", "b", "c"], theta, lower, upper, z, A, r, ch, None)
    np.testing.assert_allclose(u2.sd, np.sqrt(r @ r / (n - k)) * np.sqrt(np.diag(np.linalg.inv(A.T @ A))) * 10.0)
    assert all(not f for f in u.flags)


def test_heteroscedastic_channels_use_the_sandwich():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(100, 2))
    s = np.r_[np.full(50, 0.01), np.full(50, 0.1)]
    ch = np.r_[np.zeros(50, int), np.ones(50, int)]
    z = np.array([0.4, 0.6])
    u = U.analyse(["a", "b"], z, np.zeros(2), np.ones(2), z, A, np.zeros(100), ch, np.array([0.01, 0.1]))
    P = np.linalg.inv(A.T @ A)
    cov = P @ A.T @ np.diag(s**2) @ A @ P
    np.testing.assert_allclose(u.sd, np.sqrt(np.diag(cov)), rtol=1e-10)


def test_collinear_and_null_directions_are_flagged():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(80, 1))
    J = np.hstack([a, 2 * a, rng.normal(size=(80, 1))])  # columns 0 and 1 see only a + 2b
    z = np.array([0.5, 0.5, 0.5])
    u = U.analyse(["x", "y", "w"], z, np.zeros(3), np.ones(3), z, J, rng.normal(0, 0.01, 80), np.zeros(80, int), None)
    assert u.flags[0] and u.flags[1] and not u.flags[2]
    assert "not identifiable" in u.flags[0][0] and np.isinf(u.sd[0])
    # nearly collinear (not exactly): finite but flagged by correlation
    J2 = np.hstack([a, 2 * a + 1e-3 * rng.normal(size=(80, 1)), rng.normal(size=(80, 1))])
    u2 = U.analyse(["x", "y", "w"], z, np.zeros(3), np.ones(3), z, J2, rng.normal(0, 0.01, 80), np.zeros(80, int), None)
    assert any("correlated with y" in f for f in u2.flags[0]) and np.isfinite(u2.sd[0])


def test_intervals_are_clipped_at_bounds():
    A = np.ones((10, 1))
    u = U.analyse(["a"], np.array([0.05]), np.zeros(1), np.ones(1), np.array([0.05]), A, np.zeros(10),
                  np.zeros(10, int), np.array([1.0]))
    assert u.ci_low[0] == 0.0 and u.bound_active[0]


@pytest.mark.slow  # a sensitivity solve of its own shape: 10 s of compiling
def test_series_resistances_are_not_identifiable():
    """R_SAT and R_SAR enter the model only as a sum (eq. 13): estimating both is flagged."""
    from cvfit.estimator import EstimateConfig
    from cvfit.estimator import build as B
    from cvfit.estimator import intervals as I
    from cvfit.estimator import methods as M
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    pat = synthesize(load_case("healthy"), "D2", 0)
    # with only E_lv_s, V_lv(0) would correlate with it; under noise weights E_lv_s with P_SAT(0)
    cfg = EstimateConfig(params=("E_lv_s", "R_SAT", "R_SAR"), initial_volumes="measured", weights="range")
    pr, ic = B.build_problem(pat, cfg)
    z = B.truth_point(pat, pr)
    u = I.linearised(pat, pr, ic, z, M.Jacobian(pr, M.ic_directions(ic.errors))(z))
    assert u.flags[1] and u.flags[2] and not u.flags[0], u.flags
    assert u.noise_model.startswith("stated")


def test_fixed_noisy_inputs_widen_the_intervals_as_analytic():
    """r = A z + B w - b with w held at a noisy measurement: Cov = P A^T S A P + G Sw G^T,
    G = -P A^T B (P = (A^T A)^-1)."""
    rng = np.random.default_rng(4)
    n, k, m = 120, 2, 3
    A, B = rng.normal(size=(n, k)), rng.normal(size=(n, m))
    sigma, sw = 0.02, np.array([0.1, 0.05, 0.2])
    z = np.array([0.3, 0.6])
    u0 = U.analyse(["a", "b"], z, np.zeros(k), np.ones(k), z, A, np.zeros(n), np.zeros(n, int), np.array([sigma]))
    u = U.analyse(["a", "b"], z, np.zeros(k), np.ones(k), z, A, np.zeros(n), np.zeros(n, int), np.array([sigma]),
                  J_nuisance=B, sd_nuisance=sw)
    P = np.linalg.inv(A.T @ A)
    G = -P @ A.T @ B
    cov = sigma**2 * P + G @ np.diag(sw**2) @ G.T
    np.testing.assert_allclose(u.sd, np.sqrt(np.diag(cov)), rtol=1e-10)
    assert np.all(u.sd > u0.sd) and "propagated" in u.noise_model
    # the inputs' part alone, which widens a profile interval (cvfit.profile holds them too)
    np.testing.assert_allclose(u.sd_inputs, np.sqrt(np.diag(G @ np.diag(sw**2) @ G.T)), rtol=1e-8)
    np.testing.assert_allclose(u0.sd_inputs, 0.0)


def test_goodness_of_fit_against_the_closed_form_survival_function():
    """chi^2 with 2 and 4 degrees of freedom: P(X >= x) = exp(-x/2) and exp(-x/2) (1 + x/2)."""
    for x in (0.5, 3.0, 12.0):
        g2 = U.goodness_of_fit(x, 22, 20)
        assert g2["dof"] == 2 and abs(g2["p_value"] - np.exp(-x / 2)) < 1e-12 * max(1, np.exp(-x / 2))
        g4 = U.goodness_of_fit(x, 24, 20)
        assert abs(g4["p_value"] - np.exp(-x / 2) * (1 + x / 2)) < 1e-12
    # the limit: exp(-x/2) = 1e-3 at x = 2 ln 1000
    edge = 2 * np.log(1 / U.GOF_P_LIMIT)
    assert U.goodness_of_fit(edge * 0.999, 22, 20)["passed"] and not U.goodness_of_fit(edge * 1.001, 22, 20)["passed"]
    # no degrees of freedom left, or no finite cost: no p-value, not passed
    for g in (U.goodness_of_fit(1.0, 20, 20), U.goodness_of_fit(float("inf"), 504, 20)):
        assert np.isnan(g["p_value"]) and not g["passed"]


def _ar1(rng, n, rho, v):
    """An AR(1) series of stationary variance v and lag-1 correlation rho."""
    e = rng.normal(0.0, np.sqrt(v * (1 - rho ** 2)), n)
    x = np.empty(n)
    x[0] = rng.normal(0.0, np.sqrt(v))
    for t in range(1, n):
        x[t] = rho * x[t - 1] + e[t]
    return x


def test_misfit_covariance_recovers_each_channels_ar1_process():
    """Two channels of AR(1) residuals (rho 0.8, variance 4; rho 0.3, variance 0.5 under a stated
    variance 1): each block is v rho^|i-j| with v and rho read off that channel's residuals, the
    stated noise a floor, and nothing between the channels."""
    rng = np.random.default_rng(3)
    n_c = 1500
    r = np.concatenate([_ar1(rng, n_c, 0.8, 4.0), _ar1(rng, n_c, 0.3, 0.5)])
    ch = np.repeat([0, 1], n_c)
    S = U.misfit_covariance(r, ch, 3, np.array([1.0, 1.0]))
    a, b = S[:n_c, :n_c], S[n_c:, n_c:]
    assert a[0, 0] == pytest.approx(4.0, rel=0.2) and a[0, 1] / a[0, 0] == pytest.approx(0.8, abs=0.04)
    np.testing.assert_allclose(a[0, 5], a[0, 0] * (a[0, 1] / a[0, 0]) ** 5, rtol=1e-12)
    assert b[0, 0] == 1.0  # 0.5 measured, under the stated floor
    assert b[0, 1] == pytest.approx(0.3, abs=0.06)
    assert not np.any(S[:n_c, n_c:])


def test_correlated_residuals_give_the_monte_carlo_spread_of_the_estimate():
    """With residual covariance Sigma (n, n) the sandwich (J^T J)^-1 J^T Sigma J (J^T J)^-1 is the
    covariance of the least-squares estimate: against 20,000 least-squares fits of correlated noise."""
    rng = np.random.default_rng(4)
    n, k = 120, 3
    t = np.linspace(0.0, 1.0, n)  # smooth sensitivities, as a beat's are
    J = np.column_stack([t, np.sin(2 * np.pi * t), np.cos(3 * np.pi * t)]) + 0.1 * rng.normal(size=(n, k))
    lag = np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    Sigma = 2.0 * 0.9 ** lag
    cov, _ = U.covariance(J, Sigma)
    E = rng.normal(size=(20_000, n)) @ np.linalg.cholesky(Sigma).T
    Z = np.linalg.lstsq(J, E.T, rcond=None)[0].T
    np.testing.assert_allclose(np.diag(cov), Z.var(axis=0), rtol=0.05)
    # the independent-noise formula misses it: the correlation is what widens the interval
    assert np.all(np.diag(U.covariance(J, np.full(n, 2.0))[0]) < 0.5 * Z.var(axis=0))


def test_misfit_intervals_of_white_residuals_are_the_stated_ones_times_their_scale():
    """Residuals that are white noise 2.5 times the stated SD: the misfit rule gives intervals 2.5
    times the stated noise's (within the sampling error of the variance and the lag-1 estimate)."""
    rng = np.random.default_rng(5)
    n, k, sigma = 600, 3, 0.05
    A = rng.normal(size=(n, k))
    r = rng.normal(0.0, 2.5 * sigma, n)
    ch = np.repeat([0, 1, 2], n // 3)
    lower, upper = np.zeros(k), np.ones(k)
    z = np.full(k, 0.5)
    stated = U.analyse(list("abc"), z, lower, upper, z, A, r, ch, np.full(3, sigma))
    mis = U.analyse(list("abc"), z, lower, upper, z, A, r, ch, np.full(3, sigma), misfit=True)
    np.testing.assert_allclose(mis.sd / stated.sd, 2.5, rtol=0.15)
    assert "autocorrelation" in mis.noise_model
