"""Shared fixtures: x64 (via ``import cvfit``), one steady state per case, FD helpers."""

from __future__ import annotations

import numpy as np
import pytest

import cvfit  # noqa: F401  (enables float64 and the compilation cache)
from cvfit import solve
from cvfit.schema import load_case

#: Tight settings for finite-difference oracles.
FD_OPTS = solve.SolverOptions(rtol=1e-11, atol=1e-11)


def central_difference(f, h: float):
    """Central difference of ``f(s)`` at s = 0 with step ``h``: (f(h) - f(-h)) / 2h."""
    return (np.asarray(f(h)) - np.asarray(f(-h))) / (2.0 * h)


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
