"""Optimisers over the scaled unknowns: Adam (optax), L-BFGS and Levenberg-Marquardt
(optimistix), and the study's finite-difference Adam baseline. ``adam-lbfgs`` is the study's
Adam warm-up and L-BFGS, then a Levenberg-Marquardt polish from where L-BFGS stopped.

Each driver steps a jitted, ahead-of-time compiled update from Python, so that it can record
the cost history, report progress and stop on a convergence criterion; compile and run time
are measured separately. Every step costs one solve of the model: a sensitivity solve for the
derivative-based methods, 2k + 1 plain solves at a tighter tolerance (batched with ``jax.vmap``)
for ``fd-adam``, spread over the host devices by :func:`over_devices` (``CVFIT_CPU_DEVICES``).
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optax
import optimistix as optx

from .estimate import Z_EPS, Problem, accurate_cost, cost, n_residuals, residuals, residuals_and_jacobian

METHODS = ("adam-lbfgs", "adam", "fd-adam", "lm")
#: A fit with estimated initial volumes in two stages: (what runs with them held, what goes on
#: with them free). adam-lbfgs: its 50 Adam steps, then L-BFGS -- the study's method, one
#: L-BFGS run. Running L-BFGS to its end held and then again free took 837 iterations per fit
#: against 547, with a higher MAPE in 8 of 9 cells (benchmarks/results/paper_tables_p-pat-estimated.md
#: at 5b8bb40 against the store of 961821f; docs/model.md choice 22b). ``adam-warmup`` and
#: ``lbfgs`` are internal names.
STAGES = {"adam-lbfgs": ("adam-warmup", "lbfgs"), "adam": ("adam", "adam"), "fd-adam": ("fd-adam", "fd-adam"),
          "lm": ("lm", "lm")}

ADAM_LR = 0.005  # the study's learning rate (sec. 2.3)
ADAM_WARMUP = 50  # Adam iterations before L-BFGS (sec. 3.2)
ADAM_ITERS = 1000  # the study's Adam-only and FD runs
#: Adam stops early when the cost has fallen by less than this fraction over ADAM_WINDOW steps.
ADAM_FTOL, ADAM_WINDOW = 1e-6, 50
QN_RTOL, QN_ATOL, QN_MAX = 1e-7, 1e-9, 500  # L-BFGS and LM termination (optimistix Cauchy test)
#: L-BFGS step limit. At 500 (QN_MAX) 41 of the 60 adam-lbfgs D2/D3 fits of the paper tables
#: (10 seeds per cell) stopped at the limit, every healthy D2 fit among them; at 2000 all 60 stop
#: by the test above (3 then fail the first-order check, GTOL), after 531-1,041 iterations on
#: average per cell (Adam's 50 included; at most 1,714); on D1, 29 of 30. D2
#: MAPE fell in every case (healthy 15.3 to 12.2 %, aortic stenosis 23.5 to 22.5, mitral
#: regurgitation 20.3 to 17.7); D3 moved < 0.2 (benchmarks/results/paper_tables.md, "L-BFGS
#: to its own test"). The intervals assume a minimum.
LBFGS_MAX = 2000
#: L-BFGS memory: optimistix's default of 10 pairs. 30 was tried (benchmarks/design_measurements.py):
#: on the healthy D2 fit from `mid` it took 257 iterations instead of 268 but stopped in a worse
#: local minimum (cost 0.110 vs 0.0796), so it bought nothing.
LBFGS_HISTORY = 10
#: fd-adam's central differences: step in scaled units and the cost they difference -- plain
#: solves at :data:`cvfit.estimate.PLAIN_TOL_FACTOR` times the fit's tolerances. Until the
#: twenty-fourth round the step was 1e-2 of solves at the fit's tolerance, chosen at the `mid`
#: start alone (benchmarks/fd_step.py: 0.19x the largest gradient component off there, 43x at
#: 1e-5): where the adam run ends (aortic stenosis D2 seed 0, the fit's first stage), 1e-2 is off
#: by 7.6x with 4 of 16 signs wrong -- truncation: differences of the tighter solves at that
#: step are as far off (7.8x) --
#: and Adam on it ended at 2.66x the truth's cost after 1000 steps (1.35x where its early stop
#: fired, step 221); differences of step 1e-4 of the accurate solves are off by 0.0055x at the
#: start and 0.087x at adam's end, and Adam on them reached 0.38x in 1000 steps against the
#: sensitivity gradient's 0.49x (benchmarks/fd_adam_stop.py, docs/model.md 26b).
FD_STEP = 1e-4
FD_COST = accurate_cost
#: First-order test at a "converged" L-BFGS / LM point: max |d cost / d u| <= GTOL * cost, with
#: u = logit(z). optimistix's Cauchy test fires on any accepted step that moves y and the cost
#: little -- also after a run of rejected steps has shrunk the trust region, far from a minimum
#: (the adaptive solve makes the cost non-smooth at about 1e-5 relative, below which a
#: trust-region ratio test sees noise). On the healthy D2 seed-0 fit from `mid`, LM stopped at
#: cost 0.354 with max |d cost/d u| 0.30 (0.85 x cost); restarting LM there went nowhere (an
#: uncommitted trial), while Gauss-Newton steps with a backtracking line search took it to 0.110
#: in 15 steps (benchmarks/results/paper_tables_volumes-measured_p-pat-estimated.json; tests/test_estimate.py). A stop that fails the test is
#: reported as "stalled"; ``lm`` then continues with :class:`ArmijoGaussNewton`.
GTOL = 1e-1
#: LM steps before Gauss-Newton takes over from a start that has neither converged nor stalled:
#: a run of tiny trust-region steps is the same failure, only slower (in an uncommitted trial,
#: healthy D2 seed 2 crawled for the whole 500-step limit; with the hand-over it takes 163 steps
#: in all, benchmarks/results/paper_tables_volumes-measured_p-pat-estimated.json).
LM_MAX = 100
#: Gauss-Newton stops once max |d cost/d u| <= GN_FIRST_ORDER x cost, or once its cost has not
#: fallen by more than STATIONARY relative in STATIONARY_STEPS steps. Its Cauchy test alone did
#: not fire at the minimum: the adaptive solve makes the cost non-smooth at about 1e-5 relative,
#: and line-search trials there are rejected one after another (an uncommitted trial on healthy
#: D2 seed 2 spent over 100 steps at an unchanged cost). L-BFGS keeps the study's run to its own test: its last ~200 iterations still
#: lower the cost by ~1e-3 relative (benchmarks/results/paper_tables_volumes-measured_p-pat-estimated_history_healthy.png),
#: about half a unit of chi-square at this noise, which moves the poorly determined parameters.
GN_FIRST_ORDER, STATIONARY, STATIONARY_STEPS = 1e-2, 1e-6, 10
#: Multi-start screen (``cvfit estimate --starts N --keep K``): every start first takes this many
#: Levenberg-Marquardt iterations (initial volumes held, the same compiled step as ``lm``'s first
#: stage); the ``--start`` point and the K - 1 others with the lowest cost are then fitted with
#: the whole method from their starting points. On six D2 files, five with a `mid` fit in a
#: local minimum, 16 starts with 2 kept reached the best cost of 16 full fits on 5 and took
#: 1.8-2.4x one fit on 2 cores (16 full fits: 8.3-13.0x; benchmarks/results/multistart.md).
#: Replaying 16 full fits' histories (an uncommitted trial), 6 or 8 iterations ranked the good
#: starts of aortic stenosis seed 7 too low (docs/model.md 32a).
SCREEN_ITERATIONS = 12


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
    #: under noise weights, the range-weighted pass the fit started from (:func:`cvfit.estimate.fit_problem`)
    first_pass: "FitResult | None" = None


Progress = Callable[[str, int, float], None]


_COMPILED: dict = {}
_COMPILE_LOCK = threading.Lock()  # starts fitted on parallel threads compile each program once


def _aot(tag: str, f, *args):
    """Ahead-of-time compile ``f`` for ``args``; reused for the same tag and argument shapes
    (so a second fit of the same problem shape -- another start, another patient -- compiles
    nothing). Returns (compiled, seconds spent compiling now)."""
    leaves, tree = jax.tree.flatten(eqx.filter(args, eqx.is_array))
    key = (tag, str(tree), tuple((x.shape, str(x.dtype)) for x in leaves))
    with _COMPILE_LOCK:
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
                stopped[j] = (f"{'converged' if f[j] < hist[0][j] else 'no progress'} (cost fell < {ADAM_FTOL:g} "
                              f"relative over {ADAM_WINDOW} iterations)")
                done_at[j] = i + 1
        if all(d is not None for d in done_at):
            break
    its = [d if d is not None else len(hist) for d in done_at]
    return np.asarray(Z), hist, Phase(name, its, its, stopped, c_s, time.perf_counter() - t)


def over_devices(f: Callable, xs, devices=None):
    """``jax.vmap(f)(xs)``, its rows split over ``devices`` (default ``jax.devices()``, at most
    one device per row): each device runs ``vmap(f)`` on its share in its own loop
    (``jax.shard_map``), so on a CPU with one host device per core (``CVFIT_CPU_DEVICES``)
    a batch of adaptive solves runs on all cores, and one row's small steps near a valve event
    do not hold back the rows on other devices. Rows are padded with copies of the first to a
    multiple of the device count. The result is, bit for bit, that of ``vmap(f)`` over each
    device's share in turn (``tests/test_devices.py``); against one ``vmap(f)`` over all rows
    it is the same to the last bit where the batch size does not change the vector code (an
    AVX2 CPU, ``benchmarks/fd_devices.py``) and not where it does (an AVX-512 CPU: fd-adam's
    2k + 1 costs up to 3.3e-7 relative apart on 2 devices, docs/model.md 9b). With one device it is
    ``vmap(f)``. With the default devices, a bad ``CVFIT_CPU_DEVICES`` (left out of XLA's
    flags at import) raises ValueError naming it."""
    if devices is None:
        from ._jaxconfig import cpu_devices

        cpu_devices()
        devices = jax.devices()
    devices = list(devices)[:xs.shape[0]]
    if len(devices) == 1:
        return jax.vmap(f)(xs)
    n, d = xs.shape[0], len(devices)
    pad = jnp.concatenate([xs, jnp.repeat(xs[:1], -n % d, axis=0)])
    mesh = jax.sharding.Mesh(np.array(devices), ("rows",))
    rows = jax.sharding.PartitionSpec("rows")
    # check_vma=False: equinox's error checks (a lax.cond) inside diffrax do not type-check
    # under shard_map's varying-manual-axes rules; every row is independent, so there is
    # nothing for the check to find
    return jax.shard_map(jax.vmap(f), mesh=mesh, in_specs=rows, out_specs=rows, check_vma=False)(pad)[:n]


def _fd_value_and_grad(z, pr: Problem, cost_fn: Callable = FD_COST, step: float = FD_STEP):
    """Cost and its central-difference gradient, ``(c(z + h e_i) - c(z - h e_i)) / 2h`` with
    ``h = step``: 2k + 1 solves of ``cost_fn`` (default :data:`FD_COST`) batched with vmap and
    spread over the devices (:func:`over_devices`)."""
    k = z.shape[0]
    pts = jnp.concatenate([z[None], z + step * jnp.eye(k), z - step * jnp.eye(k)])
    c = over_devices(lambda zz: cost_fn(zz, pr), pts)
    return c[0], (c[1:k + 1] - c[k + 1:]) / (2 * step)


def _u_cost(u, pr):
    return cost(jax.nn.sigmoid(u), pr)


class ArmijoGaussNewton(optx.AbstractGaussNewton):
    """Gauss-Newton steps (minimum-norm least-squares solve of J du = -r by SVD, singular values
    below 1e-6 of the largest dropped: lineax's default QR is not rank-revealing and, in an
    uncommitted trial, gave huge steps along the unidentifiable directions) with a backtracking
    Armijo line search:
    optimistix's building blocks, assembled as its docs show."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.NewtonDescent = optx.NewtonDescent(linear_solver=lx.SVD(rcond=1e-6))
    search: optx.BacktrackingArmijo = optx.BacktrackingArmijo()
    verbose: Callable = lambda **_: None  # noqa: E731


def _optimistix(pr: Problem, Z0, solver, fn, f_struct, value_of, name: str, progress: Progress | None,
                max_steps: int = QN_MAX, first_order_stop: float | None = None,
                stationary_steps: int | None = None):
    """Step an optimistix solver on N starts at once (``eqx.filter_vmap``); a start that has
    terminated is frozen while the others go on. A start whose solver reports convergence is
    checked with the first-order test (:data:`GTOL`); the phase's ``stalled`` lists those that
    failed it. ``first_order_stop`` (least squares only): also stop a start once
    max |d cost/d u| <= first_order_stop x cost (no extra solve: J and r are in the state).
    With ``stationary_steps``, a start whose cost has not fallen by :data:`STATIONARY` relative
    in that many steps stops too (the solver's noise floor, see :data:`STATIONARY_STEPS`)."""
    U = _logit(jnp.asarray(Z0))
    opts, tags = {}, frozenset()

    state = eqx.filter_vmap(lambda u_: solver.init(fn, u_, pr, opts, f_struct, None, tags))(U)

    def step(u, s, done, pr):
        u_new, s_new, _ = eqx.filter_vmap(lambda u_, s_: solver.step(fn, u_, pr, opts, s_, tags))(u, s)
        return _freeze(done, u_new, u), _freeze(done, s_new, s)

    def terminate(u, s, pr):
        return eqx.filter_vmap(lambda u_, s_: solver.terminate(fn, u_, pr, opts, s_, tags))(u, s)

    done0 = jnp.zeros(U.shape[0], dtype=bool)
    step_c, c1 = _aot(f"step:{name}", step, U, state, done0, pr)
    term_c, c2 = _aot(f"terminate:{name}", terminate, U, state, pr)
    grad_c, c3 = _aot("grad_u", jax.vmap(jax.value_and_grad(_u_cost), in_axes=(0, None)), U, pr)
    if first_order_stop is not None:
        fo_c, c5 = _aot(f"first-order:{name}", eqx.filter_vmap(
            lambda s: jnp.max(jnp.abs(2.0 * s.f_info.compute_grad())) / jnp.sum(s.f_info.residual ** 2)), state)
        c3 += c5
    n_starts = U.shape[0]
    hist, n = [], 0
    done_at = [None] * n_starts
    stopped = ["iteration limit"] * n_starts
    stalled = [False] * n_starts
    best_f, best_n = [np.inf] * n_starts, [0] * n_starts
    t = time.perf_counter()
    done, result = term_c(U, state, pr)
    while n < max_steps:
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
        live = [j for j in range(n_starts) if done_at[j] is None and np.isfinite(f[j])]
        for j in live:
            if f[j] < best_f[j] * (1 - STATIONARY):
                best_f[j], best_n[j] = f[j], n
        if first_order_stop is not None:
            ratio = np.asarray(fo_c(state))
            for j in live:
                if ratio[j] <= first_order_stop:
                    done_at[j] = n
                    stopped[j] = (f"converged (first order: max |d cost/d logit z| = {ratio[j]:.1e} x cost "
                                  f"<= {first_order_stop:g})")
        flat = [] if stationary_steps is None else [j for j in live if done_at[j] is None and n - best_n[j] >= stationary_steps]
        if flat:
            fc, g = (np.asarray(a) for a in grad_c(U, pr))
            for j in flat:
                gr = float(np.max(np.abs(g[j]))) / fc[j]
                stalled[j] = bool(gr > GTOL)
                done_at[j] = n
                stopped[j] = (f"{'stalled' if stalled[j] else 'converged'} (cost fell < {STATIONARY:g} relative in "
                              f"{stationary_steps} steps: the solver's noise floor; max |d cost/d logit z| = "
                              f"{gr:.1e} x cost, test {GTOL:g})")
        if any(d[j] and done_at[j] is None and codes[j] == 0 and np.isfinite(f[j]) for j in range(n_starts)):
            fc, g = (np.asarray(a) for a in grad_c(U, pr))
        for j in range(n_starts):
            if done_at[j] is None and (d[j] or not np.isfinite(f[j])):
                if not np.isfinite(f[j]):
                    stopped[j] = "model solve failed (non-finite cost)"
                elif codes[j] == 0:
                    gmax = float(np.max(np.abs(g[j])))
                    stalled[j] = bool(gmax > GTOL * fc[j])
                    stopped[j] = (f"{'stalled' if stalled[j] else 'converged'} (optimistix: changes of parameters "
                                  f"and cost below rtol {QN_RTOL:g} / atol {QN_ATOL:g}; max |d cost/d logit z| "
                                  f"{gmax:.1e} = {gmax / fc[j]:.1e} x cost, test {GTOL:g})")
                else:
                    stopped[j] = "optimistix stopped: " + optx.RESULTS._index_to_message[int(codes[j])].splitlines()[0]
                done_at[j] = n
        done = jnp.asarray([x is not None for x in done_at])
        if all(x is not None for x in done_at):
            break
    if any(x is None for x in done_at):  # the iteration limit: stalled unless first-order optimal
        fc, g = (np.asarray(a) for a in grad_c(U, pr))
        for j in range(n_starts):
            if done_at[j] is None:
                gmax = float(np.max(np.abs(g[j])))
                stalled[j] = bool(gmax > GTOL * fc[j])
                stopped[j] = f"iteration limit ({max_steps}; max |d cost/d logit z| {gmax / fc[j]:.1e} x cost, test {GTOL:g})"
    its = [max((x or n) - 1, 0) for x in done_at]
    return (np.asarray(jax.nn.sigmoid(U)), hist,
            Phase(name, its, [x or n for x in done_at], stopped, c1 + c2 + c3, time.perf_counter() - t), stalled)


def _lbfgs(pr, z0, progress):
    fn = lambda u, pr: (_u_cost(u, pr), None)  # noqa: E731
    return _optimistix(pr, z0, optx.LBFGS(rtol=QN_RTOL, atol=QN_ATOL, history_length=LBFGS_HISTORY), fn, jax.ShapeDtypeStruct((), jnp.float64),
                       lambda s: s.f_info.f, "L-BFGS", progress, LBFGS_MAX)


def _least_squares(pr, z0, solver, name, progress, max_steps=QN_MAX, first_order_stop=None, stationary_steps=None):
    fn = lambda u, pr: (residuals(jax.nn.sigmoid(u), pr), None)  # noqa: E731
    return _optimistix(pr, z0, solver, fn, jax.ShapeDtypeStruct((n_residuals(pr),), jnp.float64),
                       lambda s: jnp.sum(s.f_info.residual ** 2, axis=-1), name, progress, max_steps,
                       first_order_stop, stationary_steps)


def _polish(pr, z0, progress):
    """Levenberg-Marquardt from where L-BFGS stopped (docs/model.md choice 26c): up to
    :data:`LM_MAX` steps, its Cauchy test. A trust-region method takes only steps that lower
    the cost, so the polish never ends above its start. Compiled as ``lm``'s and the
    multi-start screen's LM step (one program). Returns (z, history, phase)."""
    Z, hist, ph, _ = _least_squares(pr, z0, optx.LevenbergMarquardt(rtol=QN_RTOL, atol=QN_ATOL),
                                    "Levenberg-Marquardt", progress, LM_MAX)
    return Z, hist, ph._replace(name="Levenberg-Marquardt (polish)")


def _lm(pr, z0, progress):
    """Levenberg-Marquardt; where it stalls (first-order test), Gauss-Newton with a backtracking
    line search goes on from there. Returns (z, history, phases)."""
    Z, hist, ph, stalled = _least_squares(pr, z0, optx.LevenbergMarquardt(rtol=QN_RTOL, atol=QN_ATOL),
                                          "Levenberg-Marquardt", progress, LM_MAX)
    phases = [ph]
    if any(stalled):
        Z, h, ph2, _ = _least_squares(pr, Z, ArmijoGaussNewton(rtol=QN_RTOL, atol=QN_ATOL),
                                      "Gauss-Newton (after a stall)", progress, first_order_stop=GN_FIRST_ORDER,
                                      stationary_steps=STATIONARY_STEPS)
        hist += h
        phases.append(ph2)
    return Z, hist, phases


#: A profile point's fit (:mod:`cvfit.profile`) stops once its cost has not fallen by
#: STATIONARY relative in this many Levenberg-Marquardt steps. On aortic stenosis D3 seed 34
#: (four points, each from the estimate), LM's own test took 33-39 steps, the cost within 0.01
#: of its end after 2-11 of them; this stop took 8-17 model solves, within 0.05 of LM's end
#: (benchmarks/results/profile_point_steps.md; the profile needs ~0.1 against its 3.84).
PROFILE_STATIONARY_STEPS = 5


def profile_point_fit(pr: Problem, z0):
    """Levenberg-Marquardt from one point ``z0`` to :data:`PROFILE_STATIONARY_STEPS` (the ``lm``
    method's compiled step). Returns (z, final cost -- inf if none --, model solves)."""
    Z, hist, ph, _ = _least_squares(pr, np.atleast_2d(np.asarray(z0, dtype=float)),
                                    optx.LevenbergMarquardt(rtol=QN_RTOL, atol=QN_ATOL), "Levenberg-Marquardt",
                                    None, LM_MAX, stationary_steps=PROFILE_STATIONARY_STEPS)
    c = float(np.asarray(hist[-1])[0]) if hist else float("inf")
    return Z[0], c, int(ph.evaluations[0])


def release_fit(pr: Problem, z0):
    """Levenberg-Marquardt of every unknown from one point ``z0`` to its own test (the ``lm``
    method's compiled step, up to :data:`LM_MAX` steps; a trust-region method, it never ends
    above its start): the fit from a profile's lower minimum where the method's own refit
    climbed out of it (:func:`cvfit.estimate.profiles`): adam-lbfgs's polish (:func:`_polish`)
    from that point. Returns (z (1, k), history, Phase)."""
    Z, hist, ph = _polish(pr, np.atleast_2d(np.asarray(z0, dtype=float)), None)
    return Z, hist, ph._replace(name="Levenberg-Marquardt")


@jax.jit
def _cost_gradient(z, pr: Problem):
    r, J = residuals_and_jacobian(z, pr)
    return 2 * J.T @ r


def profile_point_gradient(pr: Problem, z):
    """``d cost / d z = 2 J^T r`` at ``z`` (one sensitivity solve; zero where it failed): the
    gate of a profile point's inward start (:func:`cvfit.profile.off_bound`). Returns
    (gradient, model solves)."""
    return np.asarray(_cost_gradient(jnp.asarray(z, dtype=float), pr)), 1


def fit(pr: Problem, Z0, method: str, progress: Progress | None = None) -> FitResult:
    """Run ``method`` (one of :data:`METHODS`, or ``screen``: :data:`SCREEN_ITERATIONS`
    Levenberg-Marquardt iterations) from scaled starts ``Z0`` ((N, k) or (k,)), all N starts
    batched through every model solve."""
    ad = jax.value_and_grad(cost)
    Z = np.atleast_2d(np.asarray(Z0, dtype=float))
    phases, hist = [], []

    def ran(Z, h, ph):
        hist.extend(h)
        phases.append(ph)
        return Z

    if method in ("adam-lbfgs", "adam-warmup"):  # adam-lbfgs = adam-warmup, then lbfgs
        Z = ran(*_adam(pr, Z, ADAM_WARMUP, ad, "Adam", progress, early_stop=False))
    if method in ("adam-lbfgs", "lbfgs"):  # L-BFGS, then the polish
        Z = ran(*_lbfgs(pr, Z, progress)[:3])
        Z = ran(*_polish(pr, Z, progress))
    elif method == "adam":
        Z = ran(*_adam(pr, Z, ADAM_ITERS, ad, "Adam", progress, early_stop=True))
    elif method == "fd-adam":
        Z = ran(*_adam(pr, Z, ADAM_ITERS, _fd_value_and_grad, "FD-Adam", progress, early_stop=True))
    elif method == "screen":
        Z, h, ph, _ = _least_squares(pr, Z, optx.LevenbergMarquardt(rtol=QN_RTOL, atol=QN_ATOL),
                                     "Levenberg-Marquardt", progress, SCREEN_ITERATIONS + 1)
        Z = ran(Z, h, ph._replace(name=f"screen ({SCREEN_ITERATIONS} Levenberg-Marquardt iterations)"))
    elif method == "lm":
        Z, h, lm_phases = _lm(pr, Z, progress)
        hist.extend(h)
        phases.extend(lm_phases)
    elif method != "adam-warmup":
        raise ValueError(f"unknown method {method!r}")
    return FitResult(Z, np.array(hist).reshape(len(hist), Z.shape[0]), phases)


#: How ``fit_starts`` runs several starts (``cvfit estimate --batch``).
BATCHES = ("parallel", "sequential", "vmap")


def fit_starts(pr: Problem, Z0, method: str, progress: Progress | None = None, batch: str = "parallel") -> FitResult:
    """Several starts. ``parallel``: each start is its own fit, as many at once as the CPU has
    cores (threads; a compiled step releases the GIL); ``sequential``: one after the other;
    ``vmap``: one batched run, every model solve a batched diffrax solve. All three use the
    same compiled steps per start shape, so a start's result does not depend on the mode except
    under ``vmap``. On this 2-core CPU a vmapped sensitivity solve of 4 starts took 3.7x one
    solve and 16 took 15.4x (benchmarks/design_measurements.py), and 4 LM starts 29 s batched
    against 12 s one after another (benchmarks/results/multistart.md as committed in 9104a6e):
    the batch steps in lockstep, each element's valve events forcing small steps on all."""
    Z0 = np.atleast_2d(np.asarray(Z0, dtype=float))
    if batch not in BATCHES:
        raise ValueError(f"batch must be one of {BATCHES}, got {batch!r}")
    if batch == "vmap" or Z0.shape[0] == 1:
        return fit(pr, Z0, method, progress)
    if batch == "sequential":
        parts = [fit(pr, Z0[j:j + 1], method, progress) for j in range(Z0.shape[0])]
    else:
        with ThreadPoolExecutor(min(os.cpu_count() or 1, Z0.shape[0])) as ex:
            parts = list(ex.map(lambda j: fit(pr, Z0[j:j + 1], method, progress), range(Z0.shape[0])))
    T = max(len(r.history) for r in parts)
    hist = np.column_stack([np.concatenate([r.history[:, 0], np.full(T - len(r.history), r.history[-1, 0])])
                            for r in parts])
    phases = []
    names = list(dict.fromkeys(ph.name for r in parts for ph in r.phases))  # a phase may run for some starts only
    for name in names:
        each = [next((ph for ph in r.phases if ph.name == name), None) for r in parts]
        phases.append(Phase(name, [p.iterations[0] if p else 0 for p in each], [p.evaluations[0] if p else 0 for p in each],
                            [p.stopped_by[0] if p else "not needed" for p in each],
                            sum(p.compile_s for p in each if p), sum(p.run_s for p in each if p)))
    return FitResult(np.vstack([r.z for r in parts]), hist, phases)
