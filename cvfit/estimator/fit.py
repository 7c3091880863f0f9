"""A fit and its refits: the method's passes from a start, and "refit from a point, keep the lower
cost" (:meth:`Fitter.refit_keep_lower`), the one rule every guard and the profiles call.

**Two passes under noise weights**: the whole method on the range-weighted cost (the study's eq.
20), then its last stage on the noise-weighted cost from there (the maximum-likelihood
refinement). The noise-weighted cost alone, from the start, ends with the tricuspid shut at t = 0
more often (docs/model.md "two passes").
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .methods import Jacobian, Run, levenberg_marquardt, study_method
from .problem import Problem, range_weighted


#: Levenberg-Marquardt iterations of the range-weighted first pass: it only has to reach the basin
#: the noise-weighted pass refines (docs/model.md "two passes").
FIRST_PASS_ITERATIONS = 30


class Stage(NamedTuple):
    """One stage of an estimate: what ran, what it cost, what it changed."""

    name: str
    iterations: int
    solves: int
    compile_s: float
    run_s: float
    cost_before: float | None
    cost_after: float | None
    adopted: bool
    stopped_by: str
    detail: str = ""


def _finite(v):
    return float(v) if v is not None and np.isfinite(v) else None


class Fitter:
    """The estimate's state (``z``, ``cost``, ``at`` = (outputs, r, J, J_ic) at ``z``) and its fits."""

    def __init__(self, pr: Problem, ic_dirs, method: str, max_iterations: int):
        self.pr, self.method, self.max_iterations = pr, method, max_iterations
        self.jac = Jacobian(pr, ic_dirs)
        self.compile_s = self.jac.compile_s
        self.z = None
        self.cost = float("inf")
        self.at = None
        self.history: list[float] = []
        self.stages: list[Stage] = []

    # ---- the method's stages -------------------------------------------------------------------

    def _last_stage(self, pr: Problem, z0, at=None, max_iterations=None) -> tuple[list[Run], tuple | None]:
        """The method's last stage on ``pr`` from ``z0``: Levenberg-Marquardt for lm and adam-lbfgs
        (its polish), Adam for adam / fd-adam. Returns (runs, the Jacobian's value at the end)."""
        jac = self.jac if pr is self.pr else self.jac.with_problem(pr)
        if self.method in ("lm", "adam-lbfgs"):
            run, end = levenberg_marquardt(jac, z0, min(max_iterations or self.max_iterations, self.max_iterations),
                                           at=at)
            return [run], end
        runs = study_method(self.method, pr, z0, refine=True)
        return runs, jac(runs[-1].z)

    def _whole(self, pr: Problem, z0, max_iterations=None) -> tuple[list[Run], tuple | None]:
        """The whole method on ``pr`` from ``z0``."""
        runs = [] if self.method == "lm" else study_method(self.method, pr, z0, refine=False)
        if self.method in ("adam", "fd-adam"):
            jac = self.jac if pr is self.pr else self.jac.with_problem(pr)
            return runs, jac(runs[-1].z)
        more, end = self._last_stage(pr, runs[-1].z if runs else z0, max_iterations=max_iterations)
        return runs + more, end

    def fit_from(self, z0, label: str = "fit") -> tuple[np.ndarray, float, tuple | None, list[Stage], list[float]]:
        """The method's passes from ``z0``. Returns (z, cost, at, stages, history)."""
        stages, hist = [], []
        runs = []
        if self.pr.weights == "noise":
            first, _ = self._whole(range_weighted(self.pr), z0, FIRST_PASS_ITERATIONS)
            runs += [(r, " (range weights)") for r in first]
            last, end = self._last_stage(self.pr, first[-1].z)
            runs += [(r, " (noise weights)") for r in last]
        else:
            last, end = self._whole(self.pr, z0)
            runs += [(r, "") for r in last]
        for r, tag in runs:
            stages.append(Stage(f"{label}: {r.name}{tag}", r.iterations, r.solves, r.compile_s, r.run_s,
                                None, _finite(r.cost), True, r.stopped_by))
            hist += r.history
        z = runs[-1][0].z
        c = float(end[1] @ end[1]) if end is not None else float("inf")
        return z, c, end, stages, hist

    def first_fit(self, Z0) -> None:
        """Fit from each start of ``Z0`` (N, k); the lowest cost is the estimate."""
        best = None
        for j, z0 in enumerate(np.atleast_2d(Z0)):
            z, c, at, stages, hist = self.fit_from(z0, "fit" if len(Z0) == 1 else f"fit from start {j}")
            self.stages += stages
            if best is None or c < best[1]:
                best = (z, c, at, hist)
        self.z, self.cost, self.at, self.history = best[0], best[1], best[2], best[3]

    def refit_keep_lower(self, name: str, z_start, detail: str = "", extra_solves: int = 0,
                         max_iterations: int | None = None, whole: bool = False, started: float | None = None) -> bool:
        """The method's last stage from ``z_start`` (``whole``: all its passes, as from a start);
        adopted where it ends below the estimate's cost. ``started``: when the stage began (a
        proposal's own solves, ``extra_solves``, count in its time)."""
        t = time.perf_counter() if started is None else started
        if whole:
            z, c, end, stages, hist = self.fit_from(z_start, name)
            its, solves, comp = (sum(getattr(s, a) for s in stages) for a in ("iterations", "solves", "compile_s"))
            stop = stages[-1].stopped_by
        else:
            runs, end = self._last_stage(self.pr, z_start, max_iterations=max_iterations)
            z, hist = runs[-1].z, [h for r in runs for h in r.history]
            c = float(end[1] @ end[1]) if end is not None else float("inf")
            its, solves, comp = (sum(getattr(r, a) for r in runs) for a in ("iterations", "solves", "compile_s"))
            stop = runs[-1].stopped_by
        adopted = bool(c < self.cost)
        self.stages.append(Stage(name, its, solves + extra_solves, comp, time.perf_counter() - t - comp,
                                 _finite(self.cost), _finite(c), adopted, stop, detail))
        if adopted:
            self.z, self.cost, self.at = z, c, end
            self.history += hist
        return adopted

    @property
    def iterations(self) -> int:
        return sum(s.iterations for s in self.stages)

    @property
    def solves(self) -> int:
        return sum(s.solves for s in self.stages)
