"""Optimisers over the scaled unknowns of a :class:`Problem`.

``lm`` (the default) is Levenberg-Marquardt driven from Python over two compiled programs: a
trial step is judged by the cost of one plain solve at the tight tolerance (:func:`accurate_cost`,
~20 ms), and only an accepted step pays for the residuals' Jacobian, one forward-sensitivity solve
(~100-140 ms). It works on ``u = logit(z)``, so iterates stay inside
the bounds, with Marquardt's scaling ``(J^T J + lambda diag(J^T J)) du = -J^T r``. It stops at the
noise floor: when neither the last step nor the step the linear model offers would lower the cost
by :data:`FTOL` of one unit of chi-square (``max(1, cost / (n - k))`` under noise weights, ``cost /
(n - k)`` under range weights), or when :data:`STALL_ITERATIONS` steps together lowered it by less
than one unit.

``adam-lbfgs``, ``adam`` and ``fd-adam`` are the study's optimisers (sec. 2.3): optax's Adam at
the study's learning rate on the scaled unknowns, optimistix's L-BFGS on ``u``, and Adam on
central differences of plain solves.
"""

from __future__ import annotations

import threading
import time
from typing import NamedTuple

from .. import _jaxconfig  # noqa: F401  (float64, the cache, XLA's threads: before any jax)
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .. import registry as reg
from .problem import Z_EPS, Problem, accurate_cost, cost, jacobians

#: Fraction of one unit of chi-square below which a Levenberg-Marquardt step buys nothing.
FTOL = 1e-2
LAMBDA0, LAMBDA_UP, LAMBDA_DOWN = 1e-3, 4.0, 3.0
#: Rejected trial steps in a row after which Levenberg-Marquardt gives up.
MAX_REJECTED = 12
#: A run whose cost fell by less than one unit of chi-square over this many iterations has stalled
#: (a crawl along a valley the data do not resolve, as under misfit).
STALL_ITERATIONS = 10
ADAM_LR = 0.005  # the study's learning rate (sec. 2.3)
ADAM_WARMUP = 50  # Adam iterations before L-BFGS (sec. 3.2)
ADAM_ITERS = 1000  # the study's Adam-only and finite-difference runs
ADAM_FTOL, ADAM_WINDOW = 1e-6, 50  # Adam stops when the cost falls < ADAM_FTOL relative in ADAM_WINDOW steps
LBFGS_MAX = 200  # the study's L-BFGS took about 200 iterations (sec. 3.2)
LBFGS_RTOL, LBFGS_ATOL = 1e-7, 1e-9
FD_STEP = 1e-4  # fd-adam's central-difference step, scaled units, of plain solves at the tight tolerance


class Run(NamedTuple):
    """One optimiser run from one start."""

    name: str
    z: np.ndarray
    cost: float
    history: list  # cost after each iteration
    iterations: int
    solves: int
    stopped_by: str
    compile_s: float
    run_s: float


_COMPILED: dict = {}
_LOCK = threading.Lock()


def _source_hash() -> str:
    """A hash of cvfit's source: an exported program is reused only by the code that traced it."""
    import hashlib
    from pathlib import Path

    h = hashlib.sha256(f"{jax.__version__}".encode())
    root = Path(__file__).resolve().parents[1]
    for p in sorted(root.rglob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _exported(tag: str, f, leaves, treedef):
    """``f`` traced once and stored as a serialized ``jax.export`` module beside the compilation
    cache: a later process loads it instead of tracing diffrax again (about 2.5 s of a warm run).
    None where there is no cache directory or the export fails."""
    import hashlib
    import os
    from pathlib import Path

    from jax import export

    from .._jaxconfig import cache_dir

    d = cache_dir()
    if not d:
        return None
    spec = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
    key = hashlib.sha256(f"{tag}|{treedef}|{spec}|{_source_hash()}".encode()).hexdigest()[:32]
    path = Path(d) / "exports" / f"{tag}-{key}.bin"
    try:
        if path.exists():
            return export.deserialize(bytearray(path.read_bytes()))
        exp = export.export(jax.jit(lambda *xs: f(*jax.tree.unflatten(treedef, xs))))(*spec)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(exp.serialize())
        os.replace(tmp, path)
        return exp
    except Exception:  # an unreadable file or a program export cannot take: trace it here instead
        return None


def compiled(tag: str, f, *args, export: bool = False):
    """``f`` compiled ahead of time for ``args``' shapes, once per process; with ``export`` the
    traced program is also kept across processes (:func:`_exported`). Returns (a callable taking
    ``args``, seconds spent tracing and compiling now)."""
    leaves, treedef = jax.tree.flatten(eqx.filter(args, eqx.is_array))
    key = (tag, str(treedef), tuple((x.shape, str(x.dtype)) for x in leaves))
    with _LOCK:
        if key in _COMPILED:
            return _COMPILED[key], 0.0
        t = time.perf_counter()
        exp = _exported(tag, f, leaves, treedef) if export else None
        if exp is not None:
            exe = jax.jit(exp.call).lower(*leaves).compile()
            run = lambda *a: exe(*jax.tree.leaves(eqx.filter(a, eqx.is_array)))  # noqa: E731
        else:
            run = eqx.filter_jit(f).lower(*args).compile()
        _COMPILED[key] = run
        return run, time.perf_counter() - t


def ic_directions(errors) -> jnp.ndarray:
    """(m, 14) state directions of the measured inputs held in the fit."""
    return jnp.asarray(np.array([d for d, _ in errors]).reshape(-1, len(reg.STATES)))


class Jacobian:
    """``z -> (outputs, r, J, J_ic)`` from one sensitivity solve (None where the solve failed);
    the one compiled program of a Levenberg-Marquardt fit, and of the intervals at its end."""

    def __init__(self, pr: Problem, ic_dirs):
        self.pr, self.ic_dirs = pr, ic_dirs
        z = jnp.asarray(0.5 * np.ones(pr.k))
        self.exe, c1 = compiled("jacobians", jacobians, z, pr, ic_dirs, export=True)
        self.cost_exe, c2 = compiled("accurate-cost", accurate_cost, z, pr, export=True)
        self.compile_s = c1 + c2
        self._count = [0]  # shared with with_problem's copies: every solve of an estimate counts

    @property
    def solves(self) -> int:
        return self._count[0]

    def with_problem(self, pr: Problem) -> "Jacobian":
        """The same program on another problem of the same shapes (other weights, bounds)."""
        j = Jacobian.__new__(Jacobian)
        j.pr, j.ic_dirs, j.exe, j.cost_exe, j.compile_s, j._count = (pr, self.ic_dirs, self.exe, self.cost_exe, 0.0,
                                                                     self._count)
        return j

    def cost(self, z) -> float:
        """The cost at ``z`` from one plain solve at the tight tolerance (inf where it failed)."""
        self._count[0] += 1
        c = float(self.cost_exe(jnp.asarray(z), self.pr))
        return c if np.isfinite(c) else float("inf")

    def __call__(self, z):
        self._count[0] += 1
        ys, r, J, J_ic, res = self.exe(jnp.asarray(z), self.pr, self.ic_dirs)
        r = np.asarray(r)
        if int(res) != 0 or not np.all(np.isfinite(r)):
            return None
        return np.asarray(ys), r, np.asarray(J), np.asarray(J_ic)


def chi2_unit(pr: Problem, c: float) -> float:
    """One unit of chi-square in cost units: the residuals' own variance under range weights, and
    under noise weights never less than the stated noise's."""
    dof = max(pr.n_residuals - pr.k, 1)
    return max(1.0, c / dof) if pr.weights == "noise" else c / dof


def _sigmoid(u):
    return np.clip(1.0 / (1.0 + np.exp(-np.clip(u, -40.0, 40.0))), Z_EPS, 1 - Z_EPS)


def levenberg_marquardt(jac: Jacobian, z0, max_iterations: int, ftol: float = FTOL, at=None) -> tuple[Run, tuple]:
    """Levenberg-Marquardt from ``z0`` (module docstring). ``at``: ``jac(z0)`` where known.
    Returns (the run, ``jac``'s value at its end -- None if the start's solve failed)."""
    t0, s0 = time.perf_counter(), jac.solves
    z = np.clip(np.asarray(z0, dtype=float), Z_EPS, 1 - Z_EPS)
    u = np.log(z) - np.log1p(-z)
    here = jac(z) if at is None else at
    if here is None:
        return Run("Levenberg-Marquardt", z, float("inf"), [], 0, jac.solves - s0, "model solve failed at the start", 0.0,
                   time.perf_counter() - t0), None
    c = jac.cost(z)  # the accept test compares plain-solve costs only
    hist, lam, its, stop = [], LAMBDA0, 0, f"iteration limit ({max_iterations})"
    while its < max_iterations:
        its += 1
        Ju = here[2] * (z * (1 - z))[None, :]
        A, g = Ju.T @ Ju, Ju.T @ here[1]
        D = np.maximum(np.diag(A), 1e-12 * max(np.max(np.diag(A)), 1e-300))
        for _ in range(MAX_REJECTED):
            try:
                du = -np.linalg.solve(A + lam * np.diag(D), g)
            except np.linalg.LinAlgError:
                lam *= LAMBDA_UP
                continue
            predicted = -(2 * g @ du + du @ A @ du)
            zn = _sigmoid(u + du)
            cn = jac.cost(zn)
            if cn < c:
                trial = jac(zn)
                if trial is not None:
                    break
            lam *= LAMBDA_UP
        else:
            stop = f"converged (no step lowers the cost: {MAX_REJECTED} trial steps rejected)"
            break
        gain = c - cn
        u, z, here, c = u + du, zn, trial, cn
        hist.append(c)
        lam = max(lam / LAMBDA_DOWN, 1e-12)
        unit = chi2_unit(jac.pr, c)
        if gain < ftol * unit and predicted < ftol * unit:
            stop = f"converged (a step lowers the cost by < {ftol:g} of one unit of chi-square)"
            break
        if len(hist) > STALL_ITERATIONS and hist[-STALL_ITERATIONS - 1] - c < unit:
            stop = f"stalled (the cost fell by < one unit of chi-square in {STALL_ITERATIONS} iterations)"
            break
    return Run("Levenberg-Marquardt", z, c, hist, its, jac.solves - s0, stop, 0.0, time.perf_counter() - t0), here


# ----------------------------------------------------------------------------------------------
# The study's optimisers


def _adam(pr: Problem, z0, iters: int, grad_fn, tag: str, early_stop: bool, name: str = "Adam") -> Run:
    import optax  # the study's methods only: 0.1 s of every other estimate's start

    opt = optax.adam(ADAM_LR)

    def step(z, state, pr):
        f, g = grad_fn(z, pr)
        upd, new_state = opt.update(g, state, z)
        z_new = optax.projections.projection_box(optax.apply_updates(z, upd), Z_EPS, 1 - Z_EPS)
        ok = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
        return jnp.where(ok, z_new, z), jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, state), f

    z = jnp.asarray(z0, dtype=jnp.float64)
    state = opt.init(z)
    exe, c_s = compiled(tag, step, z, state, pr)
    hist, stop, t = [], "iteration limit", time.perf_counter()
    for i in range(iters):
        z_new, state, f = exe(z, state, pr)
        f = float(f)
        if not np.isfinite(f):
            stop = "model solve failed (non-finite cost)"
            break
        z = z_new
        hist.append(f)
        if early_stop and i >= ADAM_WINDOW and hist[-ADAM_WINDOW - 1] - f <= ADAM_FTOL * hist[-ADAM_WINDOW - 1]:
            stop = f"converged (cost fell < {ADAM_FTOL:g} relative over {ADAM_WINDOW} iterations)"
            break
    n = len(hist)
    return Run(name, np.asarray(z), hist[-1] if hist else float("inf"), hist, n, n, stop, c_s, time.perf_counter() - t)


def _fd_value_and_grad(z, pr: Problem):
    """Cost and its central-difference gradient: 2k + 1 plain solves at the tight tolerance
    (:func:`accurate_cost`), batched (cost-only work batches well)."""
    k = z.shape[0]
    pts = jnp.concatenate([z[None], z + FD_STEP * jnp.eye(k), z - FD_STEP * jnp.eye(k)])
    c = jax.vmap(lambda zz: accurate_cost(zz, pr))(pts)
    return c[0], (c[1:k + 1] - c[k + 1:]) / (2 * FD_STEP)


def _u_cost(u, pr):
    return cost(jax.nn.sigmoid(u), pr)


def _lbfgs(pr: Problem, z0) -> Run:
    solver = optx.LBFGS(rtol=LBFGS_RTOL, atol=LBFGS_ATOL)
    fn = lambda u, pr: (_u_cost(u, pr), None)  # noqa: E731
    u0 = jnp.asarray(np.log(z0) - np.log1p(-z0))
    f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    state = solver.init(fn, u0, pr, {}, f_struct, None, frozenset())
    step = lambda u, s, pr: solver.step(fn, u, pr, {}, s, frozenset())[:2]  # noqa: E731
    term = lambda u, s, pr: solver.terminate(fn, u, pr, {}, s, frozenset())  # noqa: E731
    step_c, c1 = compiled("lbfgs-step", step, u0, state, pr)
    term_c, c2 = compiled("lbfgs-terminate", term, u0, state, pr)
    u, hist, stop, t = u0, [], f"iteration limit ({LBFGS_MAX})", time.perf_counter()
    for i in range(LBFGS_MAX + 1):
        u, state = step_c(u, state, pr)
        f = float(state.f_info.f)
        if i > 0:  # the first step only evaluates the start
            hist.append(f)
        if not np.isfinite(f):
            stop = "model solve failed (non-finite cost)"
            break
        done, result = term_c(u, state, pr)
        if bool(done):
            stop = "converged (optimistix: changes of the unknowns and the cost below its tolerances)" \
                if result == optx.RESULTS.successful else "optimistix stopped"
            break
    z = np.clip(np.asarray(jax.nn.sigmoid(u)), Z_EPS, 1 - Z_EPS)
    return Run("L-BFGS", z, hist[-1] if hist else float("inf"), hist, len(hist), len(hist) + 1, stop, c1 + c2,
               time.perf_counter() - t)


def study_method(method: str, pr: Problem, z0, refine: bool) -> list[Run]:
    """The study's optimiser ``method`` from ``z0``; ``refine``: only its last stage (the refit
    of a second pass or a guard). adam-lbfgs's last stage is Levenberg-Marquardt, run by the caller."""
    ad = jax.value_and_grad(cost)
    if method == "adam":
        return [_adam(pr, z0, ADAM_ITERS, ad, "adam", early_stop=True)]
    if method == "fd-adam":
        return [_adam(pr, z0, ADAM_ITERS, _fd_value_and_grad, "fd-adam", early_stop=True, name="FD-Adam")]
    if method == "adam-lbfgs":
        if refine:
            return []
        warm = _adam(pr, z0, ADAM_WARMUP, ad, "adam", early_stop=False)
        return [warm, _lbfgs(pr, warm.z)]
    raise ValueError(f"unknown method {method!r}")

