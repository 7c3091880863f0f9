"""Forward sensitivities against central finite differences of tight-tolerance solves."""

from __future__ import annotations

import numpy as np
import pytest

from cvfit import model, solve
from cvfit import registry as reg

from .conftest import FD_OPTS, central_difference

DIRECTIONS = list(reg.PAPER_SUBSET) + list(reg.PAPER_INITIAL_PRESSURES)
#: Channels checked: every measurable channel and the inferred LV pressure.
CHANNELS = ["P_SAT", "V_lv", "V_la", "V_rv", "V_ra", "Q_ao", "Q_mi", "Q_po", "Q_ti", "P_lv"]
#: Relative tolerance on max_t |S - FD|, and the absolute floor as a fraction of the channel's
#: range over the beat (sensitivities are per unit *scaled* parameter, i.e. per bound width):
#: an error of 2e-3 of the range per full bound width sits below the noise (the 3 % SD on a
#: flow is ~2.5e-3 of its range) even for a parameter moved across its whole range.
REL, FLOOR = 0.01, 2e-3
#: FD step in scaled units. At the healthy steady state the tricuspid valve is within 0.05 mmHg of
#: closing at t = 0 (test below), so outputs are strongly curved in E_rv_d: FD with H = 1e-3 failed by far more than
#: the range, H = 1e-5 converged (measured in docs/model.md, "Sensitivities").
H = 1e-5


def _perturbed(p):
    """A point away from nominal: every subset parameter moved by +-15 % of its bound width."""
    q = np.array(p, copy=True)
    for j, n in enumerate(reg.PAPER_SUBSET):
        b = reg.BY_NAME[n]
        q[reg.index(n)] = np.clip(b.nominal + (0.15 if j % 2 == 0 else -0.1) * b.width, b.lower + 1e-3 * b.width, b.upper)
    return q


def _check(x0, p, ts, directions=DIRECTIONS):
    dx0, dp = solve.directions(directions)
    r = solve.beat_sensitivities(x0, p, dx0, dp, ts)
    solve.check(r.result)
    dys = np.asarray(r.dys)
    assert np.all(np.isfinite(dys)) and np.all(np.isfinite(np.asarray(r.ys)))
    y_ref = np.asarray(solve.beat(x0, p, ts, FD_OPTS).ys)
    failures = []
    for j, name in enumerate(directions):
        f = lambda h: np.asarray(solve.beat(x0 + h * dx0[j], p + h * dp[j], ts, FD_OPTS).ys)  # noqa: E731
        fd = central_difference(f, H)
        # Where a valve opens or closes between s = -H and s = +H at a sample, the output has
        # a kink there and AD returns one of the one-sided derivatives: accept the nearest.
        one_sided = ((f(H) - y_ref) / H, (y_ref - f(-H)) / H)
        for c in CHANNELS:
            o = model.OUTPUT_INDEX[c]
            dev = np.min([np.abs(dys[:, j, o] - d[:, o]) for d in (fd, *one_sided)], axis=0)
            err = np.max(dev)
            allowed = REL * np.max(np.abs(fd[:, o])) + FLOOR * np.ptp(y_ref[:, o])
            if err > allowed:
                failures.append(f"d{c}/d{name}: err {err:.3g} > {allowed:.3g}")
    assert not failures, "; ".join(failures)


@pytest.mark.parametrize("case_name,point", [("healthy", "nominal"),
                                             pytest.param("healthy", "perturbed", marks=pytest.mark.slow),
                                             ("mitral_regurgitation", "nominal")])
def test_beat_sensitivities_match_finite_differences(steady, case_name, point):
    case, p, ts, ss = steady(case_name)
    if point == "perturbed":
        p = _perturbed(p)
    _check(ss.x0, p, ts)


def test_activation_sensitivities_match_finite_differences(steady):
    """The flexible activation's shape, timing and double-Hill weight, away from eq. 4."""
    case, p, ts, ss = steady("healthy")
    q = reg.vector({**reg.as_dict(p), "a_rise": 0.7, "a_fall": -0.6, "w_hill": 0.3})
    _check(ss.x0, q, ts, ["a_rise", "a_fall", "w_hill", "T1_frac", "T2_frac", "E_lv_s"])


@pytest.mark.slow
def test_steady_state_sensitivities_match_reconverged_steady_states(steady):
    """d(periodic orbit)/d(theta) at constant blood volume vs FD of re-converged orbits."""
    case, p, ts, ss = steady("healthy")
    names = ["E_lv_d", "C_AS", "C_SVN"]
    _, dp = solve.directions(names)
    r = solve.steady_state_sensitivities(ss.x0, p, dp, ts)
    v0 = float(model.stressed_volume(ss.x0, p))
    for j, n in enumerate(names):
        def orbit(h):
            q = p + h * dp[j]
            x = solve.with_blood_volume(ss.x0, q, v0)  # same blood volume
            return solve.steady_state(x, q, ts, tol=1e-7).trajectory.ys

        fd = central_difference(orbit, 1e-3)
        for c in ("P_lv", "V_lv", "P_SAT"):
            o = model.OUTPUT_INDEX[c]
            ad_mean, fd_mean = r.dys[:, j, o].mean(), fd[:, o].mean()
            assert ad_mean == pytest.approx(fd_mean, rel=1e-3, abs=1e-3), (n, c)


def test_tricuspid_valve_is_at_closure_at_t0(steady):
    """Why the FD oracle needs a small step: at the healthy steady state the tricuspid valve is
    within hundredths of a mmHg of closing at t = 0 (the onset of ventricular systole)."""
    case, p, ts, ss = steady("healthy")
    y0 = np.asarray(ss.trajectory.ys)[0]
    dp = y0[model.OUTPUT_INDEX["P_ra"]] - y0[model.OUTPUT_INDEX["P_rv"]]
    assert 0.0 < dp < 0.05, dp
