"""Shared fixtures: x64 (via ``import cvfit``), one steady state per case, FD helpers."""

from __future__ import annotations

import numpy as np
import pytest

import cvfit  # noqa: F401  (enables float64 and the compilation cache)
from cvfit import registry as reg
from cvfit import solve
from cvfit.cli import load_case

#: Tight settings for finite-difference oracles.
FD_OPTS = solve.SolverOptions(rtol=1e-11, atol=1e-11)


def central_difference(f, h: float):
    """Central difference of ``f(s)`` at s = 0 with step ``h``: (f(h) - f(-h)) / 2h."""
    return (np.asarray(f(h)) - np.asarray(f(-h))) / (2.0 * h)


def scaled_directions(names, n_states=14):
    """Tangent directions for parameter and initial-state names, in min-max scaled units.

    A parameter direction moves the parameter by its registry bound width (eq. 21); an
    initial-state direction moves that state by 1 (mmHg or mL)."""
    k = len(names)
    dp = np.zeros((k, len(reg.NAMES)))
    dx0 = np.zeros((k, n_states))
    for j, n in enumerate(names):
        if n in reg.STATE_INDEX:
            dx0[j, reg.STATE_INDEX[n]] = 1.0
        else:
            dp[j, reg.index(n)] = reg.BY_NAME[n].width
    return dx0, dp


@pytest.fixture(scope="session")
def steady():
    """case name -> (Case, parameter vector, sample times, SteadyState)."""
    cache = {}

    def get(name):
        if name not in cache:
            case = load_case(name)
            p = case.parameter_vector()
            ts = solve.sample_times(case.heart_period)
            cache[name] = (case, p, ts, solve.steady_state(case.state_vector(), p, ts))
        return cache[name]

    return get
