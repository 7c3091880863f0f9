"""Solving the model: one beat, its forward sensitivities, and the periodic steady state.

All solves use diffrax's Tsit5 with a PID step-size controller, float64, and
``adjoint=diffrax.ForwardMode()`` (no reverse-mode checkpointing machinery in the loop).

**Forward sensitivities.** For tangent directions ``(dx0_j, dp_j)``, j = 1..k, the sensitivity
``S_j(t) = d x(t) / d(x0, p) . (dx0_j, dp_j)`` solves

    dS_j/dt = f_x(t, x, p) S_j + f_p(t, x, p) dp_j,      S_j(0) = dx0_j,

integrated *together with* ``x`` so that the step-size controller bounds the error of the
sensitivities as well as of the state (the RMS norm runs over the whole ``(x, S)`` pytree).
The right-hand side is one ``jax.linearize`` of :func:`cvfit.model.vector_field` applied to all
k directions with ``jax.vmap``. Differentiating ``diffeqsolve`` directly with ``jax.jacfwd``
leaves the tangents outside step-size control and is wrong by orders of magnitude on this
model (valve closure is stiff); do not do that.

**Periodic steady state.** The beat map ``x0 -> x(T)`` is iterated until
``max_i |x_i(T) - x_i(0)| / range_i < tol``, ``range_i`` the range of state i over the beat.
The circulation is closed, so the total blood volume (:func:`cvfit.model.stressed_volume`) is
conserved and selects which periodic orbit is reached; the sensitivity of the steady state is
taken at constant blood volume (:func:`steady_state_sensitivities`).
"""

from __future__ import annotations

from typing import NamedTuple

from . import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import model
from . import registry as reg


class SolverOptions(NamedTuple):
    """Integrator settings.

    The default is rtol = atol = 1e-6, not the study's rtol 1e-4 / atol 1e-6: at 1e-4 the
    sampled valve flows are off by up to 14 % of their range near valve closure (Q_ao), tens
    of times the 3 % measurement noise; at 1e-6 by < 0.4 % (docs/model.md, benchmarks/solver.py).
    """

    rtol: float = 1e-6
    atol: float = 1e-6
    pcoeff: float = 0.3
    icoeff: float = 0.3
    max_steps: int = 200_000
    #: The model's ventricular activation: True the flexible form, False eq. 4 (faster), None
    #: chosen from a concrete parameter vector (:func:`cvfit.model.uses_extensions`).
    flexible: bool | None = None


class Trajectory(NamedTuple):
    """One beat sampled at ``ts``: states ``xs`` (n_t, 14), outputs ``ys`` (n_t, n_out),
    end state ``x1``, and the solver's ``result`` code and number of accepted ``steps``."""

    ts: jax.Array
    xs: jax.Array
    ys: jax.Array
    x1: jax.Array
    result: jax.Array
    steps: jax.Array


class SensTrajectory(NamedTuple):
    """A :class:`Trajectory` plus sensitivities: ``dxs`` (n_t, k, 14), ``dys`` (n_t, k, n_out),
    ``dx1`` (k, 14) at the end of the beat."""

    ts: jax.Array
    xs: jax.Array
    ys: jax.Array
    x1: jax.Array
    dxs: jax.Array
    dys: jax.Array
    dx1: jax.Array
    result: jax.Array
    steps: jax.Array


#: diffrax's outcomes cvfit tells apart, in the order of the integer code a solve returns (0: success).
RESULT_NAMES = ("successful", "max_steps_reached", "dt_min_reached", "singular", "breakdown")
_RESULT_TEXT = {"max_steps_reached": "the step limit was reached (a stiff or unphysical parameter set)",
                "dt_min_reached": "the step size fell below its minimum", "singular": "a singular linear solve",
                "breakdown": "a non-finite state"}


def _code(result):
    """diffrax's result as an integer code of :data:`RESULT_NAMES` (len(RESULT_NAMES): another failure)."""
    hits = [result == getattr(diffrax.RESULTS, n) for n in RESULT_NAMES]
    return jnp.select(hits, jnp.arange(len(RESULT_NAMES)), len(RESULT_NAMES))


class SolverError(RuntimeError):
    """The ODE solver failed (step limit, non-finite state, non-converged steady state)."""


def sample_times(T: float, rate_hz: float = 100.0) -> np.ndarray:
    """Measurement times over one beat: 0, 1/rate, ... < T (100 samples for T = 1 s)."""
    n = int(np.floor(T * rate_hz + 1e-9))
    return np.arange(n, dtype=np.float64) / rate_hz


def directions(names) -> tuple[np.ndarray, np.ndarray]:
    """Tangent directions ``(dx0 (k, 14), dp (k, n_par))`` for parameter or state names.

    Parameters move in min-max scaled units (eq. 21): direction j moves parameter j by its
    registry bound width, so a sensitivity along it is d output / d theta*. A state name (an
    initial condition) moves that state by one of its units (mL, mmHg or mL/s)."""
    k = len(names)
    dx0 = np.zeros((k, len(reg.STATES)))
    dp = np.zeros((k, len(reg.NAMES)))
    for j, n in enumerate(names):
        if n in reg.STATE_INDEX:
            dx0[j, reg.STATE_INDEX[n]] = 1.0
        else:
            dp[j, reg.index(n)] = reg.BY_NAME[n].width
    return dx0, dp


def with_blood_volume(x, p, volume: float) -> np.ndarray:
    """``x`` with V_lv shifted so that the blood volume under ``p`` equals ``volume``: a starting
    guess that leads to the periodic orbit of that volume (the volume is conserved)."""
    x = np.array(x, dtype=np.float64, copy=True)
    x[reg.STATE_INDEX["V_lv"]] += volume - float(model.stressed_volume(x, p))
    return x


def activation_kinks(p):
    """Times in one beat where the activation functions' derivatives jump (eq. 4, 7):
    T1, T2 (ventricles), D and Ta + D (atria, modulo T)."""
    T = p[reg.index("T")]
    D = p[reg.index("D")]
    return jnp.stack([p[reg.index("T1_frac")] * T, p[reg.index("T2_frac")] * T, jnp.mod(D, T),
                      jnp.mod(p[reg.index("Ta_frac")] * T + D, T)])


def _controller(opts: SolverOptions, p):
    """PID step control, with steps clipped to land on the activation kinks: the right-hand
    side is only piecewise smooth in t there, and a step across a kink is both inaccurate and
    non-smooth in the parameters (it made finite differences at t = 0.84 s noisy)."""
    pid = diffrax.PIDController(rtol=opts.rtol, atol=opts.atol, pcoeff=opts.pcoeff, icoeff=opts.icoeff)
    return diffrax.ClipStepSizeController(pid, jump_ts=activation_kinks(p))


def _form(p, opts: SolverOptions) -> SolverOptions:
    """``opts`` with the activation's form decided: eq. 4 where concrete ``p`` does not use the
    extensions, the flexible form where it does or ``p`` is traced (correct in either case)."""
    if opts.flexible is not None:
        return opts
    try:
        return opts._replace(flexible=model.uses_extensions(p))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return opts._replace(flexible=True)


def _augmented_field(t, y, args, active, flexible):
    """d/dt of the flat augmented state ``[x, vec(S)]``, ``S`` (14, k) column j = direction j.

    One flat leaf instead of an ``(x, S)`` pytree: diffrax's per-step work is per leaf, and a
    single leaf measured 15-20 % faster (benchmarks/solver.py). Only the parameters ``active``
    carry tangents (the others' rows of ``dP`` are zero)."""
    p, dP = args  # dP: (n_par, k)
    x = y[:14]
    S = y[14:].reshape(14, dP.shape[1])
    fx, lin = jax.linearize(lambda x_, q_: model.vector_field(t, x_, p.at[active].set(q_), flexible), x,
                            p[active])
    dS = jax.vmap(lin, in_axes=(1, 1), out_axes=1)(S, dP[active])
    return jnp.concatenate([fx, dS.ravel()])


def _solve(field, y0, args, T, ts, opts):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Tsit5(),
        t0=0.0,
        t1=T,
        dt0=None,
        y0=y0,
        args=args,
        saveat=diffrax.SaveAt(ts=ts, t1=True),
        stepsize_controller=_controller(opts, args[0] if isinstance(args, tuple) else args),
        adjoint=diffrax.ForwardMode(),
        max_steps=opts.max_steps,
        throw=False,
    )


def beat(x0, p, ts, opts: SolverOptions = SolverOptions()) -> Trajectory:
    """Integrate one beat t in [0, T] from ``x0`` with parameters ``p``; sample at ``ts``."""
    return _beat(x0, p, ts, _form(p, opts))


@eqx.filter_jit
def _beat(x0, p, ts, opts: SolverOptions) -> Trajectory:
    T = p[reg.index("T")]
    sol = _solve(lambda t, x, p_: model.vector_field(t, x, p_, opts.flexible), x0, p, T, ts, opts)
    xs = sol.ys[:-1]
    ys = jax.vmap(lambda t, x: model.outputs(t, x, p, opts.flexible))(ts, xs)
    return Trajectory(ts, xs, ys, sol.ys[-1], _code(sol.result), sol.stats["num_accepted_steps"])


def beat_sensitivities(x0, p, dx0, dp, ts, opts: SolverOptions = SolverOptions(),
                       active: tuple[int, ...] | None = None) -> SensTrajectory:
    """One beat with forward sensitivities along k directions.

    ``dx0``: (k, 14) initial-state tangents, ``dp``: (k, n_par) parameter tangents, nonzero only in
    the columns ``active`` (default: all). Returns ``dxs[i, j] = d x(ts[i]) . (dx0_j, dp_j)`` and
    ``dys`` the same for :data:`model.OUTPUTS`.
    """
    return _beat_sensitivities(x0, p, dx0, dp, ts, _form(p, opts), active)


@eqx.filter_jit
def _beat_sensitivities(x0, p, dx0, dp, ts, opts: SolverOptions, active) -> SensTrajectory:
    T = p[reg.index("T")]
    # T sets the integration interval; it is an input and never a differentiation direction.
    k = dx0.shape[0]
    active = np.arange(p.shape[0]) if active is None else np.asarray(active, dtype=np.int32)
    y0 = jnp.concatenate([x0, dx0.T.ravel()])
    sol = _solve(lambda t, y, a: _augmented_field(t, y, a, active, opts.flexible), y0, (p, dp.T), T, ts, opts)
    xs_all = sol.ys[:, :14]
    S_all = sol.ys[:, 14:].reshape(-1, 14, k).transpose(0, 2, 1)  # (n_t + 1, k, 14)
    xs, S = xs_all[:-1], S_all[:-1]

    def out_sens(t, x, s):
        y, lin = jax.linearize(lambda x_, q_: model.outputs(t, x_, p.at[active].set(q_), opts.flexible), x,
                               p[active])
        return y, jax.vmap(lin)(s, dp[:, active])

    ys, dys = jax.vmap(out_sens)(ts, xs, S)
    return SensTrajectory(ts, xs, ys, xs_all[-1], S, dys, S_all[-1], _code(sol.result),
                          sol.stats["num_accepted_steps"])


def check(result, what: str = "ODE solve") -> None:
    """Raise :class:`SolverError` unless ``result`` (a code of :data:`RESULT_NAMES`) is success."""
    code = int(np.asarray(result))
    if code != 0:
        name = RESULT_NAMES[code] if code < len(RESULT_NAMES) else None
        raise SolverError(f"{what} failed: {_RESULT_TEXT.get(name, 'the ODE solver failed')}")


class SteadyState(NamedTuple):
    """Periodic steady state: initial state ``x0`` of the periodic beat, its ``trajectory``,
    ``beats`` simulated, final cycle-to-cycle change ``change`` (relative to state ranges)."""

    x0: np.ndarray
    trajectory: Trajectory
    beats: int
    change: float


def cycle_change(traj: Trajectory, x0) -> float:
    """max_i |x_i(T) - x_i(0)| / range_i over the beat (range floored at 1e-9)."""
    xs = np.asarray(traj.xs)
    rng = np.maximum(xs.max(axis=0) - xs.min(axis=0), 1e-9)
    return float(np.max(np.abs(np.asarray(traj.x1) - np.asarray(x0)) / rng))


#: Tight settings for generating data and steady states (the cycle-to-cycle change of an
#: adaptive solve cannot fall below its own error: ~1e-3 at rtol 1e-4, ~5e-7 at 1e-8).
TIGHT = SolverOptions(rtol=1e-9, atol=1e-9)


def steady_state(x0, p, ts, opts: SolverOptions = TIGHT, tol: float = 1e-5,
                 max_beats: int = 500) -> SteadyState:
    """Iterate beats from ``x0`` until the cycle-to-cycle change is below ``tol``.

    Raises :class:`SolverError` if a beat fails or ``max_beats`` pass without convergence.
    """
    x = jnp.asarray(x0, dtype=jnp.float64)
    p = jnp.asarray(p, dtype=jnp.float64)
    ts = jnp.asarray(ts, dtype=jnp.float64)
    change = np.inf
    for n in range(1, max_beats + 1):
        traj = beat(x, p, ts, opts)
        check(traj.result, f"beat {n} of the steady-state search")
        change = cycle_change(traj, x)
        if not np.isfinite(change):
            raise SolverError(f"beat {n} of the steady-state search produced non-finite states")
        if change < tol:
            return SteadyState(np.asarray(x), traj, n, change)
        x = traj.x1
    raise SolverError(
        f"no periodic steady state after {max_beats} beats (cycle-to-cycle change {change:.2e} > tol {tol:.0e})"
    )


class SteadySensitivities(NamedTuple):
    """Sensitivities of the periodic steady state at constant blood volume.

    ``dx0`` (k, 14): d x*(0) / d direction_j; ``dys`` (n_t, k, n_out): d y(ts) / d direction_j
    along the periodic orbit; ``ys`` (n_t, n_out) the orbit's outputs; ``steps``: accepted steps
    of the sensitivity beat."""

    ys: np.ndarray
    dx0: np.ndarray
    dys: np.ndarray
    steps: int


def steady_state_sensitivities(x_star, p, dp, ts, opts: SolverOptions = TIGHT) -> SteadySensitivities:
    """Derivative of the periodic orbit with respect to parameter directions ``dp`` (k, n_par).

    The orbit's initial state solves ``x* = Phi(x*, p)`` (``Phi`` the beat map) together with
    ``V(x*, p) = V_0`` (blood volume fixed). Differentiating,

        [ I - Phi_x ] dx*  =  [ Phi_p dp ]
        [   V_x^T   ]         [ -V_p dp  ]

    (15 x 14, consistent: ``V_x^T`` is a left null vector of ``I - Phi_x`` because the beat map
    conserves V). ``Phi_x`` and ``Phi_p dp`` come from one sensitivity beat with 14 + k
    directions, solved by least squares; then ``dy = dy/dx0 . dx* + dy/dp . dp``.
    """
    x_star = jnp.asarray(x_star, dtype=jnp.float64)
    p = jnp.asarray(p, dtype=jnp.float64)
    dp = jnp.asarray(dp, dtype=jnp.float64)
    k, n_par = dp.shape
    dx0 = jnp.concatenate([jnp.eye(14), jnp.zeros((k, 14))])
    dps = jnp.concatenate([jnp.zeros((14, n_par)), dp])
    r = beat_sensitivities(x_star, p, dx0, dps, jnp.asarray(ts), opts)
    check(r.result, "steady-state sensitivity beat")
    dx1 = np.asarray(r.dx1)  # (14 + k, 14)
    phi_x = dx1[:14].T  # (14, 14): column i = d x(T) / d x0_i
    phi_p = dx1[14:].T  # (14, k)
    v_x, v_p = jax.grad(model.stressed_volume, argnums=(0, 1))(x_star, p)
    v_x = np.asarray(v_x)
    v_pdp = np.asarray(dp) @ np.asarray(v_p)  # (k,)
    A = np.vstack([np.eye(14) - phi_x, v_x[None, :]])
    b = np.vstack([phi_p, -v_pdp[None, :]])
    dxs, *_ = np.linalg.lstsq(A, b, rcond=None)  # (14, k)
    dys_x = np.asarray(r.dys[:, :14, :])  # (n_t, 14, n_out)
    dys_p = np.asarray(r.dys[:, 14:, :])  # (n_t, k, n_out)
    dys = np.einsum("tio,ik->tko", dys_x, dxs) + dys_p
    return SteadySensitivities(np.asarray(r.ys), dxs.T, dys, int(r.steps))
