"""Optimisers over the scaled unknowns: Adam (optax), L-BFGS and Levenberg-Marquardt
(optimistix), and the study's finite-difference Adam baseline.

Each driver steps a jitted, ahead-of-time compiled update from Python, so that it can record
the cost history, report progress and stop on a convergence criterion; compile and run time
are measured separately. Every step costs one solve of the model: a sensitivity solve for the
derivative-based methods, 2k + 1 plain solves (batched with ``jax.vmap``) for ``fd-adam``.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

from .estimate import Z_EPS, Problem, cost, residuals

METHODS = ("adam-lbfgs", "adam", "fd-adam", "lm")

ADAM_LR = 0.005  # the study's learning rate (sec. 2.3)
ADAM_WARMUP = 50  # Adam iterations before L-BFGS (sec. 3.2)
ADAM_ITERS = 1000  # the study's Adam-only and FD runs
#: Adam stops early when the cost has fallen by less than this fraction over ADAM_WINDOW steps.
ADAM_FTOL, ADAM_WINDOW = 1e-6, 50
QN_RTOL, QN_ATOL, QN_MAX = 1e-7, 1e-9, 500  # L-BFGS and LM termination (optimistix Cauchy test)
#: L-BFGS memory: optimistix's default of 10 pairs. 30 was tried (benchmarks/design_measurements.py):
#: on the healthy D2 fit from `mid` it took 257 iterations instead of 268 but stopped in a worse
#: local minimum (cost 0.110 vs 0.0796), so it bought nothing.
LBFGS_HISTORY = 10
FD_STEP = 1e-5  # fd-adam central-difference step in scaled units


class Phase(NamedTuple):
    """One optimiser's run over a batch of N starts: per-start iterations, model solves and
    stopping reason, and the phase's compile and run time."""

    name: str
    iterations: list
    evaluations: list
    stopped_by: list
    compile_s: float
    run_s: float


class FitResult(NamedTuple):
    z: np.ndarray  # (N, k) scaled unknowns at the end, one row per start
    history: np.ndarray  # (iterations, N) cost after each iteration, all phases in order
    phases: list  # Phase per optimiser used


Progress = Callable[[str, int, float], None]


_COMPILED: dict = {}


def _aot(tag: str, f, *args):
    """Ahead-of-time compile ``f`` for ``args``; reused for the same tag and argument shapes
    (so a second fit of the same problem shape -- another start, another patient -- compiles
    nothing). Returns (compiled, seconds spent compiling now)."""
    leaves, tree = jax.tree.flatten(eqx.filter(args, eqx.is_array))
    key = (tag, str(tree), tuple((x.shape, str(x.dtype)) for x in leaves))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t = time.perf_counter()
    compiled = eqx.filter_jit(f).lower(*args).compile()
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - t


def _logit(z):
    z = jnp.clip(z, Z_EPS, 1 - Z_EPS)
    return jnp.log(z) - jnp.log1p(-z)


def _freeze(done, new, old):
    """``new`` where not ``done`` (per start, leading axis), else ``old``; for array leaves."""
    def pick(a, b):
        if not eqx.is_array(a):
            return a
        return jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)

    return jax.tree.map(pick, new, old)


def _adam(pr: Problem, Z0, iters: int, grad_fn, name: str, progress: Progress | None, early_stop: bool):
    """Adam on N starts at once (``Z0`` (N, k)); a start whose cost turns non-finite is frozen."""
    opt = optax.adam(ADAM_LR)

    def step(z, state, pr):
        f, g = grad_fn(z, pr)
        upd, new_state = opt.update(g, state, z)
        z_new = optax.projections.projection_box(optax.apply_updates(z, upd), Z_EPS, 1 - Z_EPS)
        ok = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
        return jnp.where(ok, z_new, z), jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, state), f

    Z = jnp.asarray(Z0)
    state = jax.vmap(opt.init)(Z)
    compiled, c_s = _aot(f"adam:{name}", jax.vmap(step, in_axes=(0, 0, None)), Z, state, pr)
    n_starts = Z.shape[0]
    hist = []
    stopped = ["iteration limit"] * n_starts
    done_at = [None] * n_starts
    t = time.perf_counter()
    for i in range(iters):
        Z, state, f = compiled(Z, state, pr)
        f = np.asarray(f)
        hist.append(f)
        if progress:
            progress(name, i + 1, float(np.nanmin(f)))
        for j in range(n_starts):
            if done_at[j] is not None:
                continue
            if not np.isfinite(f[j]):
                stopped[j], done_at[j] = "model solve failed (non-finite cost)", i + 1
            elif early_stop and i >= ADAM_WINDOW and hist[-ADAM_WINDOW - 1][j] - f[j] <= ADAM_FTOL * hist[-ADAM_WINDOW - 1][j]:
                stopped[j] = f"converged (cost fell < {ADAM_FTOL:g} relative over {ADAM_WINDOW} iterations)"
                done_at[j] = i + 1
        if all(d is not None for d in done_at):
            break
    its = [d if d is not None else len(hist) for d in done_at]
    return np.asarray(Z), hist, Phase(name, its, its, stopped, c_s, time.perf_counter() - t)


def _fd_value_and_grad(z, pr: Problem):
    """Cost and its central-difference gradient: 2k + 1 solves batched with vmap."""
    k = z.shape[0]
    pts = jnp.concatenate([z[None], z + FD_STEP * jnp.eye(k), z - FD_STEP * jnp.eye(k)])
    c = jax.vmap(lambda zz: cost(zz, pr))(pts)
    return c[0], (c[1:k + 1] - c[k + 1:]) / (2 * FD_STEP)


def _optimistix(pr: Problem, Z0, solver, fn, f_struct, value_of, name: str, progress: Progress | None):
    """Step an optimistix solver on N starts at once (``eqx.filter_vmap``); a start that has
    terminated is frozen while the others go on."""
    U = _logit(jnp.asarray(Z0))
    opts, tags = {}, frozenset()
    state = eqx.filter_vmap(lambda u: solver.init(fn, u, pr, opts, f_struct, None, tags))(U)

    def step(u, s, done, pr):
        u_new, s_new, _ = eqx.filter_vmap(lambda u_, s_: solver.step(fn, u_, pr, opts, s_, tags))(u, s)
        return _freeze(done, u_new, u), _freeze(done, s_new, s)

    def terminate(u, s, pr):
        return eqx.filter_vmap(lambda u_, s_: solver.terminate(fn, u_, pr, opts, s_, tags))(u, s)

    done0 = jnp.zeros(U.shape[0], dtype=bool)
    step_c, c1 = _aot(f"step:{name}", step, U, state, done0, pr)
    term_c, c2 = _aot(f"terminate:{name}", terminate, U, state, pr)
    n_starts = U.shape[0]
    hist, n = [], 0
    done_at = [None] * n_starts
    stopped = ["iteration limit"] * n_starts
    t = time.perf_counter()
    done, result = term_c(U, state, pr)
    while n < QN_MAX:
        U, state = step_c(U, state, done, pr)
        n += 1
        f = np.asarray(value_of(state))
        if n > 1:  # the first step only evaluates the starting point
            hist.append(f)
            if progress:
                progress(name, n, float(np.nanmin(f)))
        done, result = term_c(U, state, pr)
        d = np.asarray(done)
        codes = np.asarray(result._value)
        for j in range(n_starts):
            if done_at[j] is None and (d[j] or not np.isfinite(f[j])):
                done_at[j] = n
                if not np.isfinite(f[j]):
                    stopped[j] = "model solve failed (non-finite cost)"
                elif codes[j] == 0:
                    stopped[j] = (f"converged (optimistix: changes of parameters and cost below rtol {QN_RTOL:g} / "
                                  f"atol {QN_ATOL:g})")
                else:
                    stopped[j] = "optimistix stopped: " + optx.RESULTS._index_to_message[int(codes[j])].splitlines()[0]
        done = jnp.asarray([x is not None for x in done_at])
        if all(x is not None for x in done_at):
            break
    its = [max((x or n) - 1, 0) for x in done_at]
    return (np.asarray(jax.nn.sigmoid(U)), hist,
            Phase(name, its, [x or n for x in done_at], stopped, c1 + c2, time.perf_counter() - t))


def _lbfgs(pr, z0, progress):
    fn = lambda u, pr: (cost(jax.nn.sigmoid(u), pr), None)  # noqa: E731
    return _optimistix(pr, z0, optx.LBFGS(rtol=QN_RTOL, atol=QN_ATOL, history_length=LBFGS_HISTORY), fn, jax.ShapeDtypeStruct((), jnp.float64),
                       lambda s: s.f_info.f, "L-BFGS", progress)


def _lm(pr, z0, progress):
    fn = lambda u, pr: (residuals(jax.nn.sigmoid(u), pr), None)  # noqa: E731
    n_res = pr.data.size
    return _optimistix(pr, z0, optx.LevenbergMarquardt(rtol=QN_RTOL, atol=QN_ATOL), fn,
                       jax.ShapeDtypeStruct((n_res,), jnp.float64),
                       lambda s: jnp.sum(s.f_info.residual ** 2, axis=-1), "Levenberg-Marquardt", progress)


def fit(pr: Problem, Z0, method: str, progress: Progress | None = None) -> FitResult:
    """Run ``method`` (one of :data:`METHODS`) from scaled starts ``Z0`` ((N, k) or (k,)),
    all N starts batched through every model solve."""
    ad = jax.value_and_grad(cost)
    Z = np.atleast_2d(np.asarray(Z0, dtype=float))
    phases, hist = [], []
    if method == "adam-lbfgs":
        Z, h, ph = _adam(pr, Z, ADAM_WARMUP, ad, "Adam", progress, early_stop=False)
        hist += h
        phases.append(ph)
        Z, h, ph = _lbfgs(pr, Z, progress)
    elif method == "adam":
        Z, h, ph = _adam(pr, Z, ADAM_ITERS, ad, "Adam", progress, early_stop=True)
    elif method == "fd-adam":
        Z, h, ph = _adam(pr, Z, ADAM_ITERS, _fd_value_and_grad, "FD-Adam", progress, early_stop=True)
    elif method == "lm":
        Z, h, ph = _lm(pr, Z, progress)
    else:
        raise ValueError(f"unknown method {method!r}")
    hist += h
    phases.append(ph)
    return FitResult(Z, np.array(hist).reshape(len(hist), Z.shape[0]), phases)


def fit_starts(pr: Problem, Z0, method: str, progress: Progress | None = None, batch: str = "sequential") -> FitResult:
    """Several starts: ``vmap`` fits them in one batched run (every model solve a batched
    diffrax solve); ``sequential`` fits them one after the other with the same compiled steps.
    On this 2-core CPU a vmapped sensitivity solve of 4 starts took 3.7x one solve and 16 took
    15.4x (benchmarks/design_measurements.py), and 4 LM starts 29 s batched against 12 s one
    after another (benchmarks/multistart.py): the batch steps in lockstep, each element's valve
    events forcing small steps on all. So ``sequential`` is the default here."""
    Z0 = np.atleast_2d(np.asarray(Z0, dtype=float))
    if batch == "vmap" or Z0.shape[0] == 1:
        return fit(pr, Z0, method, progress)
    if batch != "sequential":
        raise ValueError(f"batch must be 'vmap' or 'sequential', got {batch!r}")
    parts = [fit(pr, Z0[j:j + 1], method, progress) for j in range(Z0.shape[0])]
    T = max(len(r.history) for r in parts)
    hist = np.column_stack([np.concatenate([r.history[:, 0], np.full(T - len(r.history), r.history[-1, 0])])
                            for r in parts])
    phases = []
    for i, ph in enumerate(parts[0].phases):
        each = [r.phases[i] for r in parts]
        phases.append(Phase(ph.name, [p.iterations[0] for p in each], [p.evaluations[0] for p in each],
                            [p.stopped_by[0] for p in each], sum(p.compile_s for p in each), sum(p.run_s for p in each)))
    return FitResult(np.vstack([r.z for r in parts]), hist, phases)
