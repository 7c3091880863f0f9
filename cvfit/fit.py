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
#: L-BFGS memory. With optimistix's default of 10 pairs the healthy D2 fit from `mid` took 411
#: iterations; with 30 (more than the 16-21 unknowns, so effectively full memory) 211, same cost.
LBFGS_HISTORY = 30
FD_STEP = 1e-5  # fd-adam central-difference step in scaled units


class Phase(NamedTuple):
    name: str
    iterations: int
    evaluations: int
    stopped_by: str
    compile_s: float
    run_s: float


class FitResult(NamedTuple):
    z: np.ndarray  # scaled unknowns at the end
    history: list  # cost after each iteration, all phases in order
    phases: list  # Phase per optimiser used


Progress = Callable[[str, int, float], None]


def _aot(f, *args):
    t = time.perf_counter()
    compiled = eqx.filter_jit(f).lower(*args).compile()
    return compiled, time.perf_counter() - t


def _logit(z):
    z = jnp.clip(z, Z_EPS, 1 - Z_EPS)
    return jnp.log(z) - jnp.log1p(-z)


def _adam(pr: Problem, z0, iters: int, grad_fn, name: str, progress: Progress | None, early_stop: bool):
    opt = optax.adam(ADAM_LR)

    def step(z, state, pr):
        f, g = grad_fn(z, pr)
        upd, state = opt.update(g, state, z)
        z = optax.projections.projection_box(optax.apply_updates(z, upd), Z_EPS, 1 - Z_EPS)
        return z, state, f

    z = jnp.asarray(z0)
    state = opt.init(z)
    compiled, c_s = _aot(step, z, state, pr)
    hist, stopped = [], "iteration limit"
    t = time.perf_counter()
    for i in range(iters):
        z_new, state, f = compiled(z, state, pr)
        f = float(f)
        if not np.isfinite(f):
            stopped = "model solve failed (non-finite cost)"
            break
        z = z_new
        hist.append(f)
        if progress:
            progress(name, i + 1, f)
        if early_stop and i >= ADAM_WINDOW and hist[-ADAM_WINDOW - 1] - f <= ADAM_FTOL * hist[-ADAM_WINDOW - 1]:
            stopped = f"converged (cost fell < {ADAM_FTOL:g} relative over {ADAM_WINDOW} iterations)"
            break
    return np.asarray(z), hist, Phase(name, len(hist), len(hist), stopped, c_s, time.perf_counter() - t)


def _fd_value_and_grad(z, pr: Problem):
    """Cost and its central-difference gradient: 2k + 1 solves batched with vmap."""
    k = z.shape[0]
    pts = jnp.concatenate([z[None], z + FD_STEP * jnp.eye(k), z - FD_STEP * jnp.eye(k)])
    c = jax.vmap(lambda zz: cost(zz, pr))(pts)
    return c[0], (c[1:k + 1] - c[k + 1:]) / (2 * FD_STEP)


def _optimistix(pr: Problem, z0, solver, fn, f_struct, value_of, name: str, progress: Progress | None):
    u = _logit(jnp.asarray(z0))
    opts, tags = {}, frozenset()
    state = solver.init(fn, u, pr, opts, f_struct, None, tags)
    step_c, c1 = _aot(lambda u, s, pr: solver.step(fn, u, pr, opts, s, tags), u, state, pr)
    term_c, c2 = _aot(lambda u, s, pr: solver.terminate(fn, u, pr, opts, s, tags), u, state, pr)
    hist, stopped, n = [], "iteration limit", 0
    t = time.perf_counter()
    done, result = term_c(u, state, pr)
    while n < QN_MAX and not bool(done):
        u, state, _ = step_c(u, state, pr)
        n += 1
        f = float(value_of(state))
        if not np.isfinite(f):
            stopped = "model solve failed (non-finite cost)"
            break
        if n > 1:  # the first step only evaluates the starting point
            hist.append(f)
            if progress:
                progress(name, n, f)
        done, result = term_c(u, state, pr)
    if bool(done):
        if bool(result == optx.RESULTS.successful):
            stopped = (f"converged (optimistix: changes of parameters and cost below rtol {QN_RTOL:g} / "
                       f"atol {QN_ATOL:g})")
        else:
            msg = optx.RESULTS._index_to_message[int(result._value)].splitlines()[0]
            stopped = f"optimistix stopped: {msg}"
    z = np.asarray(jax.nn.sigmoid(u))
    return z, hist, Phase(name, len(hist), n, stopped, c1 + c2, time.perf_counter() - t)


def _lbfgs(pr, z0, progress):
    fn = lambda u, pr: (cost(jax.nn.sigmoid(u), pr), None)  # noqa: E731
    return _optimistix(pr, z0, optx.LBFGS(rtol=QN_RTOL, atol=QN_ATOL, history_length=LBFGS_HISTORY), fn, jax.ShapeDtypeStruct((), jnp.float64),
                       lambda s: s.f_info.f, "L-BFGS", progress)


def _lm(pr, z0, progress):
    fn = lambda u, pr: (residuals(jax.nn.sigmoid(u), pr), None)  # noqa: E731
    n_res = pr.data.size
    return _optimistix(pr, z0, optx.LevenbergMarquardt(rtol=QN_RTOL, atol=QN_ATOL), fn,
                       jax.ShapeDtypeStruct((n_res,), jnp.float64),
                       lambda s: jnp.sum(s.f_info.residual ** 2), "Levenberg-Marquardt", progress)


def fit(pr: Problem, z0, method: str, progress: Progress | None = None) -> FitResult:
    """Run ``method`` (one of :data:`METHODS`) from scaled start ``z0``."""
    ad = jax.value_and_grad(cost)
    phases, hist = [], []
    z = np.asarray(z0, dtype=float)
    if method == "adam-lbfgs":
        z, h, ph = _adam(pr, z, ADAM_WARMUP, ad, "Adam", progress, early_stop=False)
        hist += h
        phases.append(ph)
        z, h, ph = _lbfgs(pr, z, progress)
    elif method == "adam":
        z, h, ph = _adam(pr, z, ADAM_ITERS, ad, "Adam", progress, early_stop=True)
    elif method == "fd-adam":
        z, h, ph = _adam(pr, z, ADAM_ITERS, _fd_value_and_grad, "FD-Adam", progress, early_stop=True)
    elif method == "lm":
        z, h, ph = _lm(pr, z, progress)
    else:
        raise ValueError(f"unknown method {method!r}")
    hist += h
    phases.append(ph)
    return FitResult(z, hist, phases)
