"""The least-squares problem of one patient (paper sec. 2.2.2-2.3): arrays only, pure JAX.

**Unknowns.** ``z`` in [0, 1]^k: the estimated parameters, initial pressures, P_SAT(0) and
initial volumes, min-max scaled by their bounds (eq. 21), ``theta = lb + z (ub - lb)``.

**Residuals** (eq. 19-22). For channel c and each of its own sample times t_i,
``(M_c y_c(t_i; theta) - yhat_c(t_i)) / s_c``: ``M_c`` is the model at t_i, or for a channel
averaged from resampled beats (``resampled_s`` h) the model smoothed as that resampling smooths
it, ``int K(u) y_c(t_i + u h) du`` with K the cubic-convolution kernel (the model is saved on
the union of the times these need),
``s_c`` the channel's stated noise SD (noise weights: the cost is the chi-square and its
minimum the maximum-likelihood estimate) or its measured range (range weights: the study's
eq. 20). A volume measured by a scalar with a stated SD adds ``w (V(0) - scalar)``. Cost = sum
of squares.

**Derivatives.** :func:`residuals` is a ``jax.custom_jvp`` whose rule is one forward-sensitivity
solve along all k unknowns (:func:`cvfit.solve.beat_sensitivities`), so every optimiser gets
error-controlled sensitivities, never derivatives through the adaptive solver's steps.
"""

from __future__ import annotations

import dataclasses

from .. import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import equinox as eqx
import jax
import jax.numpy as jnp

from .. import model, solve
from .. import registry as reg

_I_PS, _I_PAT = reg.STATE_INDEX["P_PS"], reg.STATE_INDEX["P_PAT"]
_I_SAT, _I_AS = reg.STATE_INDEX["P_SAT"], reg.STATE_INDEX["P_AS"]
#: Scaled unknowns stay in [Z_EPS, 1 - Z_EPS], so that logit(z) is finite.
Z_EPS = 1e-6


class Problem(eqx.Module):
    """What the residuals need: arrays (their shapes fix the compiled programs) and static rules."""

    p_base: jax.Array  # (n_par,) nominal + known parameters + T
    x_base: jax.Array  # (14,) initial state from the data
    p_index: jax.Array  # (k_p,) positions of the estimated parameters in p
    x_index: jax.Array  # (k_x,) positions of the estimated initial states in x
    lower: jax.Array  # (k,) bounds of the unknowns (parameters, then states)
    upper: jax.Array
    ts: jax.Array  # (n_t,) sample times: the union of the channels' own
    out_index: jax.Array  # (d,) model output of each channel
    data: jax.Array  # (n,) every channel's samples, channel by channel
    channel: jax.Array  # (n,) each sample's channel
    taps: jax.Array  # (n, K) each sample's model points in the flattened (d, n_t) outputs, channel-major
    tap_weights: jax.Array  # (n, K) their weights (one 1 for a sample compared with the model at its time)
    scale: jax.Array  # (d,) divisor of each channel's residuals (noise SD or range)
    prior_index: jax.Array  # (m,) unknowns measured by a scalar
    prior_mean: jax.Array  # (m,)
    prior_weight: jax.Array  # (m,)
    noise_weighted: jax.Array  # () bool; an array so both weightings share compiled programs
    opts: solve.SolverOptions = eqx.field(static=True, default=solve.SolverOptions())
    flows: str = eqx.field(static=True, default="quasi-steady")
    p_pat: str = eqx.field(static=True, default="tied")
    names: tuple = eqx.field(static=True, default=())  # the unknowns, in z order
    volumes: tuple = eqx.field(static=True, default=())  # estimated V(0)s: the last entries of z

    @property
    def k(self) -> int:
        return int(self.lower.shape[0])

    @property
    def active(self) -> tuple[int, ...]:
        """Positions in p of the estimated parameters: the only ones a sensitivity solve differentiates."""
        return tuple(reg.index(n) for n in self.names if n in reg.BY_NAME)

    @property
    def n_residuals(self) -> int:
        return int(self.data.shape[0] + self.prior_index.shape[0])

    @property
    def weights(self) -> str:
        return "noise" if bool(self.noise_weighted) else "range"

    def theta(self, z):
        """Unknowns in physical units."""
        return self.lower + z * (self.upper - self.lower)


def range_weighted(pr: Problem) -> Problem:
    """``pr`` with each channel divided by its measured range (the study's eq. 20); a scalar
    residual keeps its weight relative to the channels' noise."""
    if pr.weights == "range":
        return pr
    d = pr.out_index.shape[0]
    rng = (jax.ops.segment_max(pr.data, pr.channel, num_segments=d)
           - jax.ops.segment_min(pr.data, pr.channel, num_segments=d))
    sigma = jnp.sqrt(jnp.mean((pr.scale / rng) ** 2))  # the channels' noise SDs in range units, RMS
    return dataclasses.replace(pr, scale=rng, noise_weighted=jnp.asarray(False),
                               prior_weight=pr.prior_weight * sigma)


def point(z, pr: Problem, x_base=None):
    """``(p, x0)`` at scaled unknowns ``z``: P_AS(0) = P_SAT(0) (sec. 2.2.2), P_PAT(0) = P_PS(0)
    under the ``tied`` rule, and the arterial flows at t = 0 quasi-steady under that rule."""
    theta = pr.theta(z)
    kp = pr.p_index.shape[0]
    p = pr.p_base.at[pr.p_index].set(theta[:kp])
    x0 = (pr.x_base if x_base is None else x_base).at[pr.x_index].set(theta[kp:])
    if pr.p_pat == "tied":
        x0 = x0.at[_I_PAT].set(x0[_I_PS])
    x0 = x0.at[_I_AS].set(x0[_I_SAT])
    if pr.flows == "quasi-steady":
        x0 = model.quasi_steady_arterial_flows(x0, p)
    return p, x0


def measured(flat, pr: Problem):
    """The model as each sample measures it: ``flat`` (d n_t, ...) channel-major -> (n, ...)."""
    w = pr.tap_weights.reshape(pr.tap_weights.shape + (1,) * (flat.ndim - 1))
    return jnp.sum(w * flat[pr.taps], axis=1)


def _scaled(ys, pr: Problem, z):
    sim = measured(ys[:, pr.out_index].T.ravel(), pr)
    prior = pr.prior_weight * (pr.theta(z)[pr.prior_index] - pr.prior_mean)
    return jnp.concatenate([(sim - pr.data) / pr.scale[pr.channel], prior])


def _ok(result, r):
    """Residuals, or inf where the solve failed (a line search then rejects the point)."""
    return jnp.where(result == 0, r, jnp.inf)


def jacobians(z, pr: Problem, ic_dirs):
    """One sensitivity solve along the k unknowns and m fixed initial-state directions
    ``ic_dirs`` (m, 14). Returns (outputs (n_t, n_out), residuals (n,), J = dr/dz (n, k),
    J_ic (n, m), the solver's result code)."""
    p, x0 = point(z, pr)
    dp, dx0 = jax.jacfwd(point)(z, pr)  # the initial state moves with p through the flows
    dx0, dp = dx0.T, dp.T
    # a fixed input's error moves x0 directly and through the quasi-steady flows
    ic_dirs = jax.vmap(lambda d: jax.jvp(lambda xb: point(z, pr, xb)[1], (pr.x_base,), (d,))[1])(ic_dirs)
    k, m = dx0.shape[0], ic_dirs.shape[0]
    DX0 = jnp.concatenate([dx0, ic_dirs])
    DP = jnp.concatenate([dp, jnp.zeros((m, pr.p_base.shape[0]))])
    sr = solve.beat_sensitivities(x0, p, DX0, DP, pr.ts, pr.opts, active=pr.active)
    r = _ok(sr.result, _scaled(sr.ys, pr, z))
    J = measured(sr.dys[:, :, pr.out_index].transpose(2, 0, 1).reshape(-1, k + m), pr) / pr.scale[pr.channel][:, None]
    n_pr = pr.prior_index.shape[0]
    Jp = jnp.zeros((n_pr, k)).at[jnp.arange(n_pr), pr.prior_index].set(1.0)
    Jp = Jp * (pr.prior_weight * (pr.upper - pr.lower)[pr.prior_index])[:, None]
    ok = sr.result == 0
    return (sr.ys, r, jnp.where(ok, jnp.concatenate([J[:, :k], Jp]), 0.0),
            jnp.where(ok, jnp.concatenate([J[:, k:], jnp.zeros((n_pr, m))]), 0.0), sr.result)


@jax.custom_jvp
def residuals(z, pr: Problem):
    """Scaled residual vector (n,) at ``z``: one plain solve."""
    p, x0 = point(z, pr)
    tr = solve.beat(x0, p, pr.ts, pr.opts)
    return _ok(tr.result, _scaled(tr.ys, pr, z))


@residuals.defjvp
def _residuals_jvp(primals, tangents):
    z, pr = primals
    dz, _ = tangents  # the problem's data are never differentiated
    _, r, J, _, _ = jacobians(z, pr, jnp.zeros((0, len(reg.STATES))))
    return r, J @ dz


def cost(z, pr: Problem):
    r = residuals(z, pr)
    return jnp.sum(r * r)


#: Tolerance of a plain solve whose cost is compared with a fit's, relative to the fit's: a plain
#: solve at the fit's tolerance takes fewer steps than the sensitivity solve and its cost is off
#: by up to 1 % (docs/model.md, "accurate cost").
PLAIN_TOL_FACTOR = 1e-2


def accurate_cost(z, pr: Problem):
    """:func:`cost` from a plain solve at :data:`PLAIN_TOL_FACTOR` times the problem's tolerances."""
    o = pr.opts
    return cost(z, dataclasses.replace(pr, opts=o._replace(rtol=o.rtol * PLAIN_TOL_FACTOR,
                                                             atol=o.atol * PLAIN_TOL_FACTOR)))
