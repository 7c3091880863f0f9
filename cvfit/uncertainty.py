"""Confidence intervals and identifiability at an estimate (Gauss-Newton / Fisher information).

At the optimum ``z`` of the scaled least-squares problem, with residual Jacobian ``J``
(n x k, from the forward-sensitivity solve) and channel noise variances ``sigma_c^2`` (in the
scaled residual units), the covariance of ``z`` is the sandwich

    Cov_z = (J^T J)^+ J^T S J (J^T J)^+,      S = diag(sigma_c(i)^2)

which is ``sigma^2 (J^T J)^-1`` when every channel has the same noise, plus the part due to the
initial state, which is taken from single noisy samples and held fixed in the fit:
``G diag(sd_ic^2) G^T`` with ``G = -(J^T J)^+ J^T J_ic`` (how the estimate moves with it). Under
range weights the cost is an unweighted sum of squares over channels of different noise,
hence the sandwich rather than the inverse Fisher matrix; under noise weights every
``sigma_c`` is 1 and the sandwich is the inverse Fisher matrix. ``sigma_c`` is the channel's
stated ``noise_sd`` divided by its scale when every channel states one, else estimated from the residuals,
``sigma_c^2 = SSE_c / (n_c - k n_c / n)``. The pseudo-inverse is taken by SVD with relative
cut-off ``RCOND``: directions the data do not constrain get an infinite variance.

Physical units: ``sd_theta = sd_z (ub - lb)``; the 95 % interval ``theta +- 1.96 sd`` is clipped
to the bounds, and a bound inside the interval (or an estimate on a bound) is reported.

**Identifiability.** A parameter is flagged when its interval's half-width exceeds
``REL_WIDTH`` of its value, or when its correlation with another estimate exceeds
``CORR`` in absolute value, or when it lies in the null space of J.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

Z95 = 1.959963984540054
RCOND = 1e-10
REL_WIDTH = 0.5
CORR = 0.95
#: p-value below which a noise-weighted fit fails :func:`goodness_of_fit`: a fit at the global
#: minimum of a correct model fails with this probability.
GOF_P_LIMIT = 1e-3


class Uncertainty(NamedTuple):
    sd: np.ndarray  # (k,) physical units (inf where not identifiable)
    ci_low: np.ndarray
    ci_high: np.ndarray
    bound_active: np.ndarray  # (k,) bool
    correlation: np.ndarray  # (k, k), nan where undefined
    flags: list  # per unknown: list of strings, empty when identifiable
    noise_model: str
    #: (k,) physical units: the part of ``sd`` due to the measured initial-state inputs held in
    #: the fit (``sqrt(diag(G diag(sd^2) G^T)) (ub - lb)``; zeros when there are none). A profile
    #: interval (:mod:`cvfit.profile`) holds them too, and is widened by it.
    sd_inputs: np.ndarray | None = None


def covariance(J: np.ndarray, sigma2: np.ndarray, J_nuisance: np.ndarray | None = None,
               sd_nuisance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sandwich covariance of the unknowns and a mask of directions outside J's range.

    ``J`` (n, k), ``sigma2`` (n,) noise variance of each residual, or (n, n) their covariance
    (:func:`misfit_covariance`). ``J_nuisance`` (n, m): the
    residuals' sensitivity to m inputs held fixed in the fit but measured with error of SD
    ``sd_nuisance`` (the initial state taken from single samples); the estimate moves with them
    by ``G = -(J^T J)^+ J^T J_nuisance`` (implicit function theorem), adding ``G diag(sd^2) G^T``."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > RCOND * s[0] if s.size and s[0] > 0 else np.zeros_like(s, dtype=bool)
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    # (J^T J)^+ J^T = V diag(1/s) U^T
    A = (Vt.T * inv) @ U.T  # (k, n)
    cov = (A * sigma2) @ A.T if sigma2.ndim == 1 else A @ sigma2 @ A.T
    if J_nuisance is not None and J_nuisance.size:
        G = -A @ J_nuisance
        cov = cov + (G * sd_nuisance**2) @ G.T
    null = Vt[~keep]  # unconstrained directions
    unresolved = np.any(np.abs(null) > 1e-6, axis=0) if null.size else np.zeros(J.shape[1], dtype=bool)
    return cov, unresolved


def goodness_of_fit(chi_square: float, n_residuals: int, k: int, p_limit: float = GOF_P_LIMIT) -> dict:
    """The chi-square test of a noise-weighted fit. With every residual divided by its noise
    SD, the cost at the global minimum of a correct model is ~ chi^2 with ``n - k`` degrees of
    freedom (``n`` residuals, ``k`` unknowns; linearised, bounds inactive), so

        p = P(chi^2_{n-k} >= cost)            (scipy.special.chdtrc)

    ``passed`` is ``p >= p_limit``. A fit that fails is in a local minimum, or the stated
    noise SDs are too small, or the model does not describe the data: its intervals, which
    assume none of these, are not to be trusted."""
    from scipy.special import chdtrc  # scipy.stats costs ~1 s to import

    dof = int(n_residuals - k)
    p = float(chdtrc(dof, chi_square)) if dof > 0 and np.isfinite(chi_square) else float("nan")
    return {"chi_square": float(chi_square), "dof": dof, "p_value": p, "p_limit": float(p_limit),
            "passed": bool(p >= p_limit)}


def noise_variances(r: np.ndarray, channel_of: np.ndarray, k: int, stated: np.ndarray | None):
    """Per-residual noise variance (scaled units) and the model used."""
    n = r.size
    d = int(channel_of.max()) + 1
    if stated is not None:
        return stated[channel_of] ** 2, "stated noise_sd of every channel"
    var = np.empty(d)
    for c in range(d):
        rc = r[channel_of == c]
        dof = max(rc.size - k * rc.size / n, 1.0)
        var[c] = float(rc @ rc) / dof
    return var[channel_of], "estimated per channel from the residuals"


def misfit_covariance(r: np.ndarray, channel_of: np.ndarray, k: int, stated: np.ndarray | None) -> np.ndarray:
    """The residuals' covariance (n, n) where the model misses the data: the misfit is systematic,
    so a channel's residuals are neither at its stated noise nor independent. Per channel ``c``
    (residuals in time order), an AR(1) process fitted to its own residuals,

        Sigma_c[i, j] = v_c rho_c^|i - j|,   v_c = max(sigma_c^2, SSE_c / (n_c - k n_c / n)),
        rho_c = clip(sum_t r_t r_(t+1) / sum_t r_t^2, 0, 0.99),

    ``sigma_c`` the stated noise SD (0 where none); channels independent of one another."""
    n = r.size
    cov = np.zeros((n, n))
    for c in np.unique(channel_of):
        idx = np.flatnonzero(channel_of == c)
        rc = r[idx]
        sse = float(rc @ rc)
        v = max(sse / max(idx.size - k * idx.size / n, 1.0), 0.0 if stated is None else float(stated[c]) ** 2)
        rho = min(max(float(rc[:-1] @ rc[1:]) / sse, 0.0), 0.99) if idx.size > 2 and sse > 0 else 0.0
        lag = np.abs(np.subtract.outer(np.arange(idx.size), np.arange(idx.size)))
        cov[np.ix_(idx, idx)] = v * rho ** lag
    return cov


def analyse(names, theta: np.ndarray, lower: np.ndarray, upper: np.ndarray, z: np.ndarray, J: np.ndarray,
            r: np.ndarray, channel_of: np.ndarray, stated_sd_scaled: np.ndarray | None,
            rel_width: float = REL_WIDTH, corr_limit: float = CORR, J_nuisance=None, sd_nuisance=None,
            misfit: bool = False) -> Uncertainty:
    """Intervals and identifiability flags for estimates ``theta`` (physical units); with
    ``misfit`` the data's part from :func:`misfit_covariance` in place of the noise variances."""
    k = theta.size
    if misfit:
        sigma2 = misfit_covariance(r, channel_of, k, stated_sd_scaled)
        how = ("each channel's own residual variance and lag-1 autocorrelation (AR(1)), not less than its stated "
               "noise: the goodness-of-fit test failed")
    else:
        sigma2, how = noise_variances(r, channel_of, k, stated_sd_scaled)
    cov_z, unresolved = covariance(J, sigma2, J_nuisance, sd_nuisance)
    if J_nuisance is not None and J_nuisance.size:
        how += f"; error of {J_nuisance.shape[1]} measured initial-state inputs propagated"
    width = upper - lower
    sd = np.sqrt(np.maximum(np.diag(cov_z), 0.0)) * width
    sd_inputs = np.zeros(k)
    if J_nuisance is not None and J_nuisance.size:
        cov_data, _ = covariance(J, sigma2)
        sd_inputs = np.sqrt(np.maximum(np.diag(cov_z) - np.diag(cov_data), 0.0)) * width
    sd = np.where(unresolved, np.inf, sd)
    lo = np.maximum(theta - Z95 * sd, lower)
    hi = np.minimum(theta + Z95 * sd, upper)
    at_bound = (z < 1e-4) | (z > 1 - 1e-4)
    bound_active = at_bound | (theta - Z95 * sd < lower) | (theta + Z95 * sd > upper)
    dz = np.sqrt(np.maximum(np.diag(cov_z), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_z / np.outer(dz, dz)
    corr[np.ix_(unresolved, unresolved)] = np.nan
    flags = []
    for i in range(k):
        f = []
        if unresolved[i]:
            f.append("not identifiable from these channels (in the null space of the Jacobian)")
        elif theta[i] != 0 and Z95 * sd[i] > rel_width * abs(theta[i]):
            f.append(f"95 % interval half-width {100 * Z95 * sd[i] / abs(theta[i]):.0f} % of the estimate")
        partners = [j for j in range(k) if j != i and np.isfinite(corr[i, j]) and abs(corr[i, j]) > corr_limit]
        if partners:
            f.append("correlated with " + ", ".join(f"{names[j]} ({corr[i, j]:+.3f})" for j in partners))
        flags.append(f)
    return Uncertainty(sd, lo, hi, bound_active, corr, flags, how, sd_inputs)
