"""The model and its solves against an independent SciPy implementation and known facts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvfit import model, solve
from cvfit import registry as reg

from . import reference_model as ref


def test_registry_is_complete_and_consistent():
    assert len(reg.STATES) == 14
    assert len(reg.TABLE_PARAMETERS) == 32  # 12 heart (table 1) + 20 vascular (table 2)
    assert len(set(reg.NAMES)) == len(reg.NAMES)
    for p in reg.PARAMETERS:
        assert p.lower < p.upper, p.name
        assert p.unit and p.description
    # Paper values spot-checked
    assert reg.BY_NAME["E_lv_s"].nominal == 2.5 and reg.BY_NAME["C_AS"].nominal == 0.08
    assert reg.BY_NAME["CQ_mi"].nominal == 400 and reg.BY_NAME["CQ_ao"].nominal == 350
    for n in reg.PAPER_SUBSET:
        assert n in reg.TABLE_PARAMETERS


def test_activation_functions_periodic_and_continuous():
    T = 0.8
    t = jnp.linspace(0.0, T, 4001)
    f = model.ventricular_activation(t, T, 0.3, 0.45)
    fa = model.atrial_activation(t, T, 0.8, 0.04)
    np.testing.assert_allclose(model.ventricular_activation(t + 3 * T, T, 0.3, 0.45), f, atol=1e-12)
    np.testing.assert_allclose(model.atrial_activation(t + 2 * T, T, 0.8, 0.04), fa, atol=1e-12)
    # continuous: no jumps larger than the slope allows on this grid
    assert np.max(np.abs(np.diff(np.asarray(f)))) < 0.02
    assert np.max(np.abs(np.diff(np.asarray(fa)))) < 0.02
    assert float(f.max()) == pytest.approx(2.0, abs=1e-4) and float(fa.max()) == pytest.approx(2.0, abs=1e-4)
    # atrial contraction wraps around the beat end: active at t = 0.01 (tau = T - 0.03)
    assert float(model.atrial_activation(0.01, T, 0.8, 0.04)) > 0


@pytest.mark.parametrize("a_rise,a_fall,w_hill", [(0.0, 0.0, 0.0), (0.8, -0.6, 0.0), (-0.5, 0.9, 0.35), (0.0, 0.0, 1.0)])
def test_flexible_activation_matches_the_reference(a_rise, a_fall, w_hill):
    T = 0.9
    t = np.linspace(0.0, 2 * T, 3001)
    f = np.asarray(model.ventricular_activation(jnp.asarray(t), T, 0.32, 0.5, a_rise, a_fall, w_hill))
    want = np.array([ref.f_vent(s, T, 0.32, 0.5, a_rise, a_fall, w_hill) for s in t])
    np.testing.assert_allclose(f, want, atol=1e-9)
    assert f.min() >= 0.0 and f.max() <= 2.0 + 1e-12
    if w_hill in (0.0, 1.0):  # a pure form peaks at 2, as eq. 4
        assert f.max() == pytest.approx(2.0, abs=2e-3)
    if (a_rise, a_fall, w_hill) == (0.0, 0.0, 0.0):  # the study's eq. 4, bit for bit
        np.testing.assert_array_equal(f, np.asarray(model.cosine_activation(jnp.asarray(t), T, 0.32, 0.5)))


def test_the_solver_uses_the_flexible_form_where_the_parameters_need_it(steady):
    case, p, ts, ss = steady("healthy")
    q = reg.vector({**reg.as_dict(p), "a_rise": 0.5})
    assert not model.uses_extensions(p) and model.uses_extensions(q)
    a, b = (np.asarray(solve.beat(ss.x0, q, ts, solve.SolverOptions(flexible=f)).ys) for f in (None, True))
    np.testing.assert_array_equal(a, b)
    c = np.asarray(solve.beat(ss.x0, q, ts, solve.SolverOptions(flexible=False)).ys)  # eq. 4: a_rise ignored
    assert np.max(np.abs(a - c)) > 1.0
    # a traced vector cannot be read: the flexible form, which holds eq. 4 too
    assert solve._form(jnp.asarray(p), solve.SolverOptions()).flexible is False
    assert jax.jit(lambda v: jnp.asarray(solve._form(v, solve.SolverOptions()).flexible))(jnp.asarray(p))


def test_double_hill_beat_matches_reference(steady):
    case, p, ts, ss = steady("healthy")
    q = reg.vector({**reg.as_dict(p), "w_hill": 1.0, "a_rise": 0.5})
    xs_ref, _ = ref.beat(ss.x0, reg.as_dict(q), ts, rtol=1e-10, atol=1e-10)
    tr = solve.beat(ss.x0, q, ts)
    solve.check(tr.result)
    err = np.max(np.abs(np.asarray(tr.xs) - xs_ref), axis=0) / np.ptp(xs_ref, axis=0)
    assert err.max() < 1e-3, f"{reg.STATES[int(np.argmax(err))]}: {err.max():.2e}"


def test_valve_root_has_finite_derivatives_everywhere():
    g = jax.vmap(jax.grad(model.signed_sqrt))(jnp.array([-1.0, -1e-12, 0.0, 1e-12, 1.0]))
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(g[2]) == pytest.approx(model.VALVE_DELTA ** -0.5)
    # matches sign(dp) sqrt|dp| away from zero
    for dp in (-4.0, 0.5, 9.0):
        assert float(model.signed_sqrt(dp)) == pytest.approx(np.sign(dp) * np.sqrt(abs(dp)), rel=1e-6)


def test_blood_volume_is_conserved(steady):
    case, p, ts, ss = steady("healthy")
    v0 = float(model.stressed_volume(ss.x0, p))
    x1 = np.asarray(ss.trajectory.x1)
    assert float(model.stressed_volume(x1, p)) == pytest.approx(v0, rel=1e-7)


@pytest.mark.parametrize("case_name", ["healthy", "mitral_regurgitation"])
def test_steady_state_matches_scipy_reference(steady, case_name):
    case, p, ts, ss = steady(case_name)
    P = reg.as_dict(p)
    x_ref, xs_ref, beats = ref.steady_state(case.state_vector(), P, ts, tol=1e-6)
    xs = np.asarray(ss.trajectory.xs)
    rng = np.ptp(xs_ref, axis=0)
    err = np.max(np.abs(xs - xs_ref), axis=0) / rng
    worst = int(np.argmax(err))
    assert err[worst] < 5e-3, f"{reg.STATES[worst]}: {err[worst]:.2e} of its range"
    # and far tighter than the 0.5 %: record the margin
    assert err.max() < 1e-3


def test_default_tolerance_beat_matches_reference(steady):
    """One beat at cvfit's default tolerances against SciPy at rtol 1e-10 from the same x0."""
    case, p, ts, ss = steady("healthy")
    xs_ref, _ = ref.beat(ss.x0, reg.as_dict(p), ts, rtol=1e-10, atol=1e-10)
    tr = solve.beat(ss.x0, p, ts)
    solve.check(tr.result)
    err = np.max(np.abs(np.asarray(tr.xs) - xs_ref), axis=0) / np.ptp(xs_ref, axis=0)
    assert err.max() < 1e-3, f"{reg.STATES[int(np.argmax(err))]}: {err.max():.2e}"


def test_paper_exact_valve_law_is_within_regularisation_error(steady):
    """delta = 1e-3 mmHg changes the healthy beat by < 0.1 % of each state's range."""
    case, p, ts, ss = steady("healthy")
    P = reg.as_dict(p)
    a, _ = ref.beat(ss.x0, P, ts, rtol=1e-10, atol=1e-10)
    from scipy.integrate import solve_ivp

    sol = solve_ivp(ref.rhs, (0, P["T"]), ss.x0, method="LSODA", t_eval=ts, args=(P, 0.0), rtol=1e-10, atol=1e-10)
    assert sol.success
    err = np.max(np.abs(sol.y.T - a), axis=0) / np.ptp(a, axis=0)
    assert err.max() < 1e-3


def test_physiology_is_plausible(steady):
    from cvfit.synth import physiology

    case, p, ts, ss = steady("healthy")
    ph = physiology(ss.trajectory, case.heart_period)
    assert 70 < ph["LV_stroke_volume_mL"] < 90
    assert 0.55 < ph["LV_ejection_fraction"] < 0.65
    assert 110 < ph["systolic_pressure_mmHg"] < 130
    assert 75 < ph["diastolic_pressure_mmHg"] < 90
    assert 4.0 < ph["cardiac_output_L_min"] < 5.5


def test_disease_cases_show_their_lesion(steady):
    from cvfit.synth import physiology

    O = model.OUTPUT_INDEX
    _, _, _, h = steady("healthy")
    _, _, _, a = steady("aortic_stenosis")
    _, _, _, m = steady("mitral_regurgitation")
    ya, ym, yh = (np.asarray(s.trajectory.ys) for s in (a, h, m)) if False else (
        np.asarray(a.trajectory.ys), np.asarray(m.trajectory.ys), np.asarray(h.trajectory.ys))
    grad_as = np.max(ya[:, O["P_lv"]] - ya[:, O["P_AS"]])
    grad_h = np.max(yh[:, O["P_lv"]] - yh[:, O["P_AS"]])
    # peak transvalvular gradient (mmHg): ~8 healthy (Q = 350 sqrt(dp) at ~1 L/s), ~50 stenotic
    assert grad_as > 4 * grad_h and grad_as > 30.0
    assert ym[:, O["Q_mi"]].min() < -50.0  # regurgitant jet during systole (mL/s)
    assert yh[:, O["Q_mi"]].min() > -1.0
    phm = physiology(m.trajectory, 1.0)
    assert phm["LV_forward_stroke_volume_mL"] < 0.9 * phm["LV_stroke_volume_mL"]
