"""cvfit estimate: derivatives, recovery of known parameters, validation, the command."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

import cvfit
from cvfit import estimate as E
from cvfit import fit as F
from cvfit import model
from cvfit import registry as reg
from cvfit import solve
from cvfit import uncertainty as U
from cvfit.cli import app
from cvfit.schema import Patient

runner = CliRunner()
PARAMS = list(reg.PAPER_SUBSET)
ROOT = Path(__file__).resolve().parents[1]


def _synth(*args) -> Patient:
    r = runner.invoke(app, ["synth", *args, "-q"])
    assert r.exit_code == 0, r.output
    return Patient.model_validate_json(r.stdout)


@pytest.fixture(scope="module")
def noisy_d2():
    return _synth("healthy", "--dataset", "D2", "--seed", "0")


@pytest.fixture(scope="module")
def clean_d3():
    return _synth("healthy", "--dataset", "D3", "--noise-free")


def _truth_z(pat, pr, params):
    return E.truth_point(pat, pr, params)


@pytest.fixture(scope="module")
def lm_mid_no_repair(noisy_d2):
    """One LM fit of healthy D2 seed 0 from `mid` without the t = 0 valve repair: it ends with
    the tricuspid valve closed at t = 0 (docs/model.md 22d). Range weights (the study's cost),
    under which that was measured."""
    return E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", seed=1, starts=1, valve_check="report", scan=0,
                          weights="range")


def _with_volume(pr, z, name, factor):
    """``z`` with estimated initial volume ``name`` scaled by ``factor``."""
    j = pr.lower.shape[0] - len(pr.volumes) + pr.volumes.index(name)
    lo, hi = float(pr.lower[j]), float(pr.upper[j])
    z = np.array(z, dtype=float)
    z[j] = ((lo + z[j] * (hi - lo)) * factor - lo) / (hi - lo)
    return z, j


def _check(pat, pr, z, valve):
    return next(c for c in E.valve_checks(pat, pr, z) if c["valve"] == valve)


@pytest.mark.parametrize("case,valve,factor", [
    ("healthy", "ti", 0.97),  # tricuspid open by 0.013 mmHg at the truth: 3 % less V_ra(0) closes it
    ("healthy", "mi", 1.24),  # mitral closed by 2.4 mmHg (competent) at the truth: 24 % more V_la(0) opens it
    ("mitral_regurgitation", "mi", 1.10),  # closed and leaking 32 mL/s backwards at the truth
])
def test_valve_repair_gives_the_measured_flow_at_t0(case, valve, factor):
    """At the truth of a noisy D2 file each atrioventricular valve's t = 0 flow is within noise
    of the channel's first sample; a wrong atrial V(0) takes it > 4 noise SDs off, and
    :func:`valve_repaired` (the valve law inverted for the atrial volume) brings it back: to the
    sample itself where the sample fixes it (open valve, leaking valve), to the closed side where
    it does not (a competent closed valve passes nothing)."""
    pat = _synth(case, "--dataset", "D2", "--seed", "0")
    pr, _ = E.build_problem(pat, PARAMS)
    zt = _truth_z(pat, pr, PARAMS)
    atrium = {"mi": "V_la", "ti": "V_ra"}[valve]
    assert abs(_check(pat, pr, zt, valve)["misfit_sd"]) < 2
    z_bad, j = _with_volume(pr, zt, atrium, factor)
    bad = _check(pat, pr, z_bad, valve)
    assert bad["repairable"] and abs(bad["misfit_sd"]) > E.VALVE_T0_LIMIT, bad
    z_rep = E.valve_repaired(pr, z_bad, bad)
    assert np.all(np.delete(z_rep, j) == np.delete(z_bad, j))  # only the atrium's V(0) moves
    after = _check(pat, pr, z_rep, valve)
    if case == "healthy" and valve == "mi":
        assert after["model_flow"] == 0.0  # closed again
    else:
        assert abs(after["model_flow"] - after["measured"]) < 0.1 * after["noise_sd"], after


def test_valve_repair_takes_a_fit_out_of_the_closed_tricuspid_minimum(noisy_d2, lm_mid_no_repair, capsys):
    """Healthy D2 seed 0, LM from `mid`: without the repair the fit ends with the tricuspid
    closed at t = 0 (model flow 0 against 44 mL/s measured, ~18 noise SDs) at a cost above the
    truth's -- a local minimum; with it (the default) the refit ends below the truth's cost with
    the t = 0 flow within noise. Measured at 360948b: 0.1059 -> 0.0663, truth 0.0676."""
    r0 = lm_mid_no_repair
    ti0 = next(c for c in r0["valve_check"]["at_t0"] if c["valve"] == "ti")
    assert ti0["model_flow"] == 0.0 and ti0["misfit_sd"] < -E.VALVE_T0_LIMIT, ti0
    assert r0["cost"] > r0["cost_at_truth"] and r0["valve_check"]["repair"] is None
    r = E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", seed=1, starts=1, scan=0, weights="range")
    rep = r["valve_check"]["repair"]
    assert rep["valves"] == ["ti"] and rep["adopted"] and rep["cost_before"] == r0["cost"]
    assert r["cost"] == rep["cost_after"] < r["cost_at_truth"] < r0["cost"]
    ti = next(c for c in r["valve_check"]["at_t0"] if c["valve"] == "ti")
    assert abs(ti["misfit_sd"]) < E.VALVE_T0_LIMIT, ti
    assert r["phases"][-1]["name"].endswith("(t = 0 valve repair)")
    assert r["iterations"] == sum(ph["iterations"] for ph in r["phases"]) > r0["iterations"]
    from cvfit.report import print_estimate

    print_estimate(r0)  # the table warns about the shut valve ...
    assert "! t = 0: model Q_ti 0 mL/s against 44 measured" in " ".join(capsys.readouterr().err.split())
    print_estimate(r)  # ... and reports the repair
    err = " ".join(capsys.readouterr().err.split())
    assert "t = 0 valve repair (ti)" in err and "adopted" in err and "! t = 0" not in err


def test_a_profile_point_refit_that_keeps_the_tricuspid_shut_is_repaired(noisy_d2, lm_mid_no_repair):
    """The fit of `lm_mid_no_repair` ends with the tricuspid shut at t = 0 (cost 0.1059, a local
    minimum). A profile point fitted from there (E_rv_d held at its estimate) stays in it: rise
    ~0. With the point repair (:func:`valve_repair_point`, what ``--valve-check repair`` gives the
    profiles and checks) it is fitted again from V_ra(0) set by the valve law and falls below the
    estimate's cost (the estimate's own repair reaches 0.0663), its t = 0 tricuspid flow within
    noise. Held at V_ra itself, the repair goes through V_rv(0) instead, and gives the same flow;
    where the valves are right there is nothing to repair."""
    from cvfit import profile as P

    r0 = lm_mid_no_repair
    pr, _ = E.build_problem(noisy_d2, PARAMS, weights="range")
    names = list(r0["estimated"])
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    z = (np.array([x["estimate"] for x in r0["parameters"]]) - lo) / (hi - lo)
    i = names.index("E_rv_d")
    v = float(lo[i] + z[i] * (hi[i] - lo[i]))
    repair = functools.partial(E.valve_repair_point, noisy_d2)
    d0, _, _, _, _, n0 = P.point_rise(pr, i, v, z, r0["cost"], F.profile_point_fit, F.profile_point_gradient, 0.0)
    assert n0 == 0 and abs(d0) < 1e-3 * r0["cost"], d0
    d1, z1, _, _, _, n1 = P.point_rise(pr, i, v, z, r0["cost"], F.profile_point_fit, F.profile_point_gradient, 0.0,
                                       repair)
    assert n1 == 1 and r0["cost"] + d1 < r0["cost_at_truth"] < r0["cost"], (d1, r0["cost_at_truth"])
    ph = P.held(pr, i, v)
    ti = _check(noisy_d2, ph, np.asarray(z1), "ti")
    assert abs(ti["misfit_sd"]) < E.VALVE_T0_LIMIT, ti
    assert E.valve_repair_point(noisy_d2, ph, np.asarray(z1), i) is None  # nothing left to repair
    j, jv = names.index("V_ra"), names.index("V_rv")
    z_a = E.valve_repair_point(noisy_d2, ph, z, i)  # through the atrium: V_ra(0) alone moves
    assert np.flatnonzero(z_a != z).tolist() == [j]
    pj = P.held(pr, j, float(lo[j] + z[j] * (hi[j] - lo[j])))
    z_v = E.valve_repair_point(noisy_d2, pj, z, j)  # V_ra held: through the ventricle, V_rv(0) alone moves
    assert np.flatnonzero(z_v != z).tolist() == [jv]
    for zz, pp in ((z_a, ph), (z_v, pj)):
        ti = _check(noisy_d2, pp, zz, "ti")
        assert abs(ti["model_flow"] - ti["measured"]) < 0.1 * ti["noise_sd"], ti


def test_gradient_and_jacobian_match_finite_differences(noisy_d2):
    pr, _ = E.build_problem(noisy_d2, PARAMS)
    tight, _ = E.build_problem(noisy_d2, PARAMS, solve.SolverOptions(rtol=1e-11, atol=1e-11))
    z = jnp.asarray(E.start_point(pr, PARAMS, "random", 3))
    g = np.asarray(jax.jit(jax.grad(E.cost))(z, pr))
    c = jax.jit(E.cost)
    k = z.shape[0]
    fd = np.array([(c(z + 1e-4 * np.eye(k)[j], tight) - c(z - 1e-4 * np.eye(k)[j], tight)) / 2e-4 for j in range(k)])
    assert np.max(np.abs(g - fd)) <= 1e-3 * np.max(np.abs(fd)), (g, fd)
    r, J = jax.jit(E.residuals_and_jacobian)(z, pr)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.jacfwd(E.residuals))(z, pr)), np.asarray(J))
    assert np.all(np.isfinite(np.asarray(J)))
    # fd-adam's central differences (step F.FD_STEP of F.FD_COST's tighter solves) near the
    # minimum, at the truth: median relative error 0.096 and max error 0.64 x the largest
    # component against the sensitivity gradient, where the step 1e-2 of plain solves used
    # until the twenty-fourth round is off by 0.65 and 13x (benchmarks/fd_adam_stop.py measures
    # what that does to Adam)
    zt = jnp.asarray(E.truth_point(noisy_d2, pr, PARAMS))
    gt = np.asarray(jax.jit(jax.grad(E.cost))(zt, pr))
    _, gfd = jax.jit(F._fd_value_and_grad)(zt, pr)
    err = np.abs(np.asarray(gfd) - gt)
    assert np.median(err / np.abs(gt)) <= 0.2 and np.max(err) <= np.max(np.abs(gt)), (gfd, gt)


def test_initial_state_from_channels_and_scalars(noisy_d2, clean_d3):
    ic = E.initial_state(clean_d3)
    tr = clean_d3.truth.initial_state
    for s in ("V_lv", "V_la", "V_rv", "V_ra", "P_SAT"):
        assert ic.x0[reg.STATE_INDEX[s]] == pytest.approx(tr[s], rel=1e-9), s
    assert ic.source["V_lv"] == "channels.V_lv[0]"
    ic2 = E.initial_state(noisy_d2, flows="paper")  # D2: no volume channels -> scalars
    assert ic2.source["V_lv"] == "scalars.EDV_lv" and ic2.source["Q_SAT"] == "scalars.SV_lv / T"
    assert E.initial_state(noisy_d2).source["Q_SAT"].startswith("quasi-steady")
    assert ic2.x0[reg.STATE_INDEX["V_lv"]] == noisy_d2.scalars["EDV_lv"]
    d = noisy_d2.model_dump()
    d["scalars"].pop("EDV_lv")
    with pytest.raises(E.InputError, match="scalars: EDV_lv is required"):
        E.initial_state(Patient.model_validate(d))


def test_quasi_steady_arterial_flows_match_the_steady_state(clean_d3):
    """At the healthy steady state's t = 0 the momentum equation's dQ/dt = 0 value of Q_SAT and
    Q_PAT is the true flow (within 0.2 % / 1 %), while the study's SV / T is far off (Q_PAT > 100 %)."""
    tr = clean_d3.truth
    x = jnp.asarray([tr.initial_state[s] for s in reg.STATES])
    p = jnp.asarray(reg.vector(tr.parameters))
    xq = model.quasi_steady_arterial_flows(x.at[reg.STATE_INDEX["Q_SAT"]].set(0.0).at[reg.STATE_INDEX["Q_PAT"]].set(0.0), p)
    for s, tol in (("Q_SAT", 2e-3), ("Q_PAT", 1e-2)):
        assert float(xq[reg.STATE_INDEX[s]]) == pytest.approx(tr.initial_state[s], rel=tol), s
    paper = E.initial_state(clean_d3, flows="paper").x0
    assert abs(paper[reg.STATE_INDEX["Q_PAT"]] / tr.initial_state["Q_PAT"] - 1) > 1.0
    # with exact data, the truth's residuals are at the solver's error only under the quasi-steady rule
    zs = {}
    for flows in E.INITIAL_FLOWS:
        pr, _ = E.build_problem(clean_d3, PARAMS, flows=flows, volumes="measured")
        zs[flows] = float(E.cost(jnp.asarray(E.truth_point(clean_d3, pr, PARAMS)), pr))
    assert zs["quasi-steady"] < 1e-4 < zs["paper"]


def test_p_pat_tied_to_the_pulmonary_sinus(clean_d3):
    """The default tie P_PAT(0) = P_PS(0) holds at the model's own steady state (0.002 mmHg
    apart), leaves P_PAT out of the unknowns (table 4's 15 rows with ``paper``), and flows
    through the sensitivities: the tied P_PS column is the sum of the untied P_PS and P_PAT
    columns (the two share their bounds), at a point where the two pressures are equal."""
    tr = clean_d3.truth.initial_state
    assert abs(tr["P_PAT"] - tr["P_PS"]) < 0.01
    tied, ic = E.build_problem(clean_d3, PARAMS, volumes="measured", p_sat="measured")
    free, _ = E.build_problem(clean_d3, PARAMS, volumes="measured", p_pat="estimated", p_sat="measured")
    assert E.unknown_names(PARAMS, tied) == tuple(PARAMS) + ("P_PVN", "P_SVN", "P_PS")
    assert E.unknown_names(PARAMS, free) == tuple(PARAMS) + ("P_PVN", "P_SVN", "P_PS", "P_PAT")
    assert ic.source["P_PAT"].startswith("tied")
    zt = jnp.asarray(E.truth_point(clean_d3, tied, PARAMS))
    x0 = E.point(zt, tied)[1]
    assert float(x0[reg.STATE_INDEX["P_PAT"]]) == float(x0[reg.STATE_INDEX["P_PS"]]) == pytest.approx(tr["P_PS"])
    # with exact data the truth's cost under the tie is at the solver's error, as with P_PAT free
    assert float(E.cost(zt, tied)) < 1e-4
    zf = jnp.concatenate([zt, zt[-1:]])  # P_PAT(0) = P_PS(0)
    _, Jt = jax.jit(E.residuals_and_jacobian)(zt, tied)
    _, Jf = jax.jit(E.residuals_and_jacobian)(zf, free)
    # the two solves carry different tangents, so their steps differ: agreement to the solver's
    # error (~1e-3 of a column), far below the P_PAT column that an untied P_PS would miss
    k = len(PARAMS) + 2
    col = float(np.abs(Jf[:, k + 1]).max())
    assert col > 0.1 * float(np.abs(Jf[:, k]).max())
    np.testing.assert_allclose(np.asarray(Jt[:, k]), np.asarray(Jf[:, k] + Jf[:, k + 1]), rtol=0, atol=5e-3 * col)
    np.testing.assert_allclose(np.asarray(Jt[:, :k]), np.asarray(Jf[:, :k]), rtol=0, atol=5e-3 * float(np.abs(Jf).max()))


def test_which_initial_volumes_are_estimated(noisy_d2, clean_d3):
    """Channel-derived volumes are unknowns with no extra term; scalar-derived ones are unknowns
    with the scalar as a residual weighted sigma / sd when every SD is stated, else fixed;
    ``measured`` fixes them all. An estimated volume's error leaves the propagated inputs."""
    pr, ic = E.build_problem(clean_d3, PARAMS)
    assert pr.volumes == E.CHAMBERS and pr.prior_index.shape == (0,)
    assert E.unknown_names(PARAMS, pr)[-4:] == E.CHAMBERS
    pr, ic = E.build_problem(noisy_d2, PARAMS)
    assert pr.volumes == E.CHAMBERS and E.n_residuals(pr) == pr.data.size + 4
    sigma = np.sqrt(np.mean([(c.noise_sd / s) ** 2 for c, s in zip(noisy_d2.channels.values(), np.asarray(pr.scale))]))
    scal = {"V_la": "V_la_ed", "V_lv": "EDV_lv", "V_ra": "V_ra_ed", "V_rv": "EDV_rv"}
    for j, v in enumerate(E.CHAMBERS):  # after 3 initial pressures and P_SAT(0)
        assert int(pr.prior_index[j]) == len(PARAMS) + 4 + j
        assert float(pr.prior_mean[j]) == noisy_d2.scalars[scal[v]]
        np.testing.assert_allclose(float(pr.prior_weight[j]) * noisy_d2.scalar_noise_sd[scal[v]], sigma)
        np.testing.assert_allclose([float(pr.lower[len(PARAMS) + 4 + j]), float(pr.upper[len(PARAMS) + 4 + j])],
                                   noisy_d2.scalars[scal[v]] * np.array([0.75, 1.25]))
    fixed_dirs = np.array([d for d, _ in ic.errors])
    assert not fixed_dirs[:, [reg.STATE_INDEX[v] for v in E.CHAMBERS]].any()
    _, ic_m = E.build_problem(noisy_d2, PARAMS, volumes="measured")
    assert len(ic_m.errors) == len(ic.errors) + 4
    no_sd = noisy_d2.model_copy(update={"scalar_noise_sd": {}})
    pr, _ = E.build_problem(no_sd, PARAMS)
    assert pr.volumes == () and pr.prior_index.shape == (0,)
    assert E.build_problem(clean_d3, PARAMS, volumes="measured")[0].volumes == ()


def test_estimated_initial_volume_undoes_a_wrong_first_sample(clean_d3):
    """Noise-free D3 with the first V_rv sample 10 % high: held at the data, V_rv(0) is 10 % off
    and the truth's cost is far above the solver's error; estimated, a fit from there puts
    V_rv(0) back within 1 % (the other 99 samples outweigh the wrong one) and the LV elastances
    within 0.5 %."""
    bad = clean_d3.model_copy(deep=True)
    v = list(bad.channels["V_rv"].values)
    v[0] *= 1.1
    bad.channels["V_rv"] = bad.channels["V_rv"].model_copy(update={"values": v})
    tr = clean_d3.truth
    prm, _ = E.build_problem(bad, PARAMS, volumes="measured")
    assert float(E.cost(jnp.asarray(E.truth_point(bad, prm, PARAMS)), prm)) > 0.01
    pr, _ = E.build_problem(bad, PARAMS)
    z0 = E.truth_point(bad, pr, PARAMS)
    z0[-4:] = 0.5  # the volumes at the data's values
    res = F.fit(pr, z0, "lm")
    theta = np.asarray(pr.lower) + res.z[0] * np.asarray(pr.upper - pr.lower)
    names = E.unknown_names(PARAMS, pr)
    est = dict(zip(names, theta))
    assert abs(est["V_rv"] / tr.initial_state["V_rv"] - 1) < 0.01, est["V_rv"]
    for n in ("E_lv_s", "E_lv_d"):
        assert abs(est[n] / tr.parameters[n] - 1) < 0.005, (n, est[n])


def test_p_sat_estimated_is_an_unknown_tied_to_the_aortic_sinus(noisy_d2):
    """``--initial-p-sat estimated`` (default): P_SAT(0) is one more unknown after the initial
    pressures, bounded by the first P_SAT sample x (1 -+ 0.25), started there by every start,
    with P_AS(0) = P_SAT(0) set by :func:`point`; its measurement error leaves the propagated
    inputs; ``measured`` holds both at the first sample. Its Jacobian column (P_SAT and P_AS
    moved together) matches central differences of a tight solve."""
    held, ic_h = E.build_problem(noisy_d2, PARAMS, p_sat="measured")
    pr, ic = E.build_problem(noisy_d2, PARAMS)
    names = E.unknown_names(PARAMS, pr)
    assert names == E.unknown_names(PARAMS, held)[:15] + ("P_SAT",) + E.CHAMBERS and E.anchored(pr) == ("P_SAT",) + E.CHAMBERS
    j = names.index("P_SAT")
    first = noisy_d2.channels["P_SAT"].values[0]
    np.testing.assert_allclose([float(pr.lower[j]), float(pr.upper[j])], first * np.array([0.75, 1.25]))
    assert len(ic_h.errors) == len(ic.errors) + 1 and not any(d[reg.STATE_INDEX["P_SAT"]] for d, _ in ic.errors)
    Z = E.starting_points(pr, PARAMS, "mid", 0, 4)
    assert np.all(Z[:, j:] == 0.5) and np.ptp(Z[:, :j], axis=0).min() > 0  # anchored at the data, the rest spread
    z = E.start_point(pr, PARAMS, "random", 3)
    z[j] = 0.3
    x0 = np.asarray(E.point(jnp.asarray(z), pr)[1])
    assert x0[reg.STATE_INDEX["P_AS"]] == x0[reg.STATE_INDEX["P_SAT"]] == pytest.approx(first * (0.75 + 0.5 * 0.3))
    assert np.asarray(E.point(jnp.asarray(z[:j].tolist() + z[j + 1:].tolist()), held)[1])[reg.STATE_INDEX["P_AS"]] == first
    tight, _ = E.build_problem(noisy_d2, PARAMS, solve.SolverOptions(rtol=1e-11, atol=1e-11))
    _, J = jax.jit(E.residuals_and_jacobian)(jnp.asarray(z), pr)
    h = 1e-4
    fd = (np.asarray(E.residuals(jnp.asarray(z + h * np.eye(z.size)[j]), tight))
          - np.asarray(E.residuals(jnp.asarray(z - h * np.eye(z.size)[j]), tight))) / (2 * h)
    col = np.asarray(J)[:, j]
    assert np.abs(fd).max() > 1e-2
    np.testing.assert_allclose(col, fd, rtol=0, atol=1e-2 * np.abs(fd).max())


def test_estimated_p_sat_undoes_a_noisy_first_sample(clean_d3):
    """Healthy D2 seed 3 draws a first P_SAT sample 2.11 mmHg high (2.0 noise SDs): held at it, the truth's
    P_AS(0) opens the aortic valve off the data, Q_ao's sample 10 misses by > 20 noise SDs and
    the truth's cost is > 0.2; with P_SAT(0) estimated the truth misses by < 5 SDs and costs
    < 0.1. Noise-free D3 with the first P_SAT sample 3 mmHg high: a fit from the truth with
    P_SAT(0) at the data's value puts it back within 0.3 mmHg and the LV elastances within
    0.5 %."""
    pat = _synth("healthy", "--dataset", "D2", "--seed", "3")
    off = pat.channels["P_SAT"].values[0] - pat.truth.initial_state["P_SAT"]
    assert off == pytest.approx(2.11, abs=0.005) and off / pat.channels["P_SAT"].noise_sd == pytest.approx(2.04, abs=0.01)
    q = list(pat.channels).index("Q_ao")
    for rule, worst, cost in (("measured", (20, None), (0.2, None)), ("estimated", (None, 5), (None, 0.1))):
        pr, _ = E.build_problem(pat, PARAMS, p_sat=rule, weights="range")  # the costs are the study's
        z = E.truth_point(pat, pr, PARAMS)
        m, c = _misfits(pat, pr, z)[q, 10], E.truth_cost(pat, pr, PARAMS)
        assert (worst[0] is None or m > worst[0]) and (worst[1] is None or m < worst[1]), (rule, m)
        assert (cost[0] is None or c > cost[0]) and (cost[1] is None or c < cost[1]), (rule, c)
    bad = clean_d3.model_copy(deep=True)
    v = list(bad.channels["P_SAT"].values)
    v[0] += 3.0
    bad.channels["P_SAT"] = bad.channels["P_SAT"].model_copy(update={"values": v})
    tr = clean_d3.truth
    pr, _ = E.build_problem(bad, PARAMS)
    z0 = E.truth_point(bad, pr, PARAMS)
    names = E.unknown_names(PARAMS, pr)
    j = names.index("P_SAT")
    z0[j] = 0.5  # at the data's (wrong) value
    res = F.fit(pr, z0, "lm")
    est = dict(zip(names, np.asarray(pr.lower) + res.z[0] * np.asarray(pr.upper - pr.lower)))
    # (the first sample is one residual of P_SAT(0) itself; the few samples before the pressure
    # forgets its start outweigh it, not by much: 0.23 mmHg left of the 3)
    assert abs(est["P_SAT"] - tr.initial_state["P_SAT"]) < 0.3, (est["P_SAT"], tr.initial_state["P_SAT"])
    for n in ("E_lv_s", "E_lv_d"):
        assert abs(est[n] / tr.parameters[n] - 1) < 0.005, (n, est[n])


def test_noise_weights_divide_each_channel_by_its_noise_sd(noisy_d2):
    """``--weights noise`` (the default for a file that states every ``noise_sd``): each
    channel's residual is (model - data) / noise_sd, so at the truth with the true initial
    state the residuals are the file's own noise in SDs, and exactly the range-weighted ones
    times range / noise_sd; a volume scalar's residual is (V(0) - scalar) / sd. ``auto``
    falls back to ``range`` when a channel states none; ``noise`` then is an input error."""
    clean = _synth("healthy", "--dataset", "D2", "--noise-free")
    x_true = jnp.asarray([clean.truth.initial_state[s] for s in reg.STATES])
    prs = {w: E.build_problem(noisy_d2, PARAMS, weights=w)[0] for w in ("noise", "range")}
    assert E.build_problem(noisy_d2, PARAMS)[0].weights == "noise" and prs["range"].weights == "range"
    names = list(noisy_d2.channels)
    sd = np.array([noisy_d2.channels[n].noise_sd for n in names])
    data = np.array([noisy_d2.channels[n].values for n in names])
    rng = data.max(axis=1) - data.min(axis=1)
    np.testing.assert_array_equal(np.asarray(prs["noise"].scale), sd)
    np.testing.assert_array_equal(np.asarray(prs["range"].scale), rng)
    z = E.truth_point(noisy_d2, prs["noise"], PARAMS)
    d, n_t = data.shape
    r = {w: np.asarray(E.residuals(jnp.asarray(z), eqx.tree_at(lambda q: q.x_base, pr, x_true))) for w, pr in prs.items()}
    np.testing.assert_allclose(r["noise"][:d * n_t].reshape(d, n_t) * sd[:, None],
                               r["range"][:d * n_t].reshape(d, n_t) * rng[:, None], rtol=1e-12, atol=1e-12)
    noise = (np.array([clean.channels[n].values for n in names]) - data) / sd[:, None]
    assert np.sqrt(np.mean(noise ** 2)) == pytest.approx(1.0, abs=0.1)  # the noise is in SDs
    assert np.sqrt(np.mean((r["noise"][:d * n_t].reshape(d, n_t) - noise) ** 2)) < 0.1  # the model's own error
    pn = prs["noise"]
    for j, i in enumerate(np.asarray(pn.prior_index)):
        v = E.unknown_names(PARAMS, pn)[i]
        scalar = {"V_lv": "EDV_lv", "V_la": "V_la_ed", "V_rv": "EDV_rv", "V_ra": "V_ra_ed"}[v]
        assert float(pn.prior_weight[j]) == pytest.approx(1 / noisy_d2.scalar_noise_sd[scalar])
    bare = noisy_d2.model_copy(deep=True)
    bare.channels["Q_ao"] = bare.channels["Q_ao"].model_copy(update={"noise_sd": None})
    assert E.build_problem(bare, PARAMS)[0].weights == "range"
    with pytest.raises(E.InputError, match=r"channels\.Q_ao\.noise_sd: required by --weights noise"):
        E.build_problem(bare, PARAMS, weights="noise")


def test_noise_weights_give_the_least_variance(noisy_d2):
    """Gauss-Markov at the truth: the channel-noise covariance of the noise-weighted fit (the
    inverse Fisher matrix) is at most the range-weighted fit's sandwich, as a matrix inequality
    -- every unknown's SD and every linear combination's. On this file the range weights
    leave E_lv_s's SD above 1.5x and C_AS's above 2x the noise-weighted one's."""
    out = {}
    for w in ("noise", "range"):
        pr, ic = E.build_problem(noisy_d2, PARAMS, weights=w)
        z = E.truth_point(noisy_d2, pr, PARAMS)
        stated, ch = E.residual_channels(noisy_d2, pr)
        _, J = jax.jit(E.residuals_and_jacobian)(jnp.asarray(z), pr)
        out[w] = U.covariance(np.asarray(J), stated[ch] ** 2)[0]
        names = E.unknown_names(PARAMS, pr)
        if w == "noise":
            np.testing.assert_allclose(stated, 1.0, rtol=1e-12)  # residuals in noise SDs, the scalars' too
    gap = np.linalg.eigvalsh(out["range"] - out["noise"])
    assert gap.min() > -1e-9 * np.abs(gap).max(), gap.min()
    ratio = np.sqrt(np.diag(out["range"]) / np.diag(out["noise"]))
    assert ratio[names.index("E_lv_s")] > 1.5 and ratio[names.index("C_AS")] > 2, dict(zip(names, ratio.round(2)))


@pytest.fixture(scope="module")
def cliff_d2():
    """Healthy D2 seed 6 at the truth with R_PAT doubled (0.02; truth 0.01): the model's
    tricuspid then opens after t = 0.38 s, so sample 38 of Q_ti misses by tens of noise SDs --
    the plateau where lm and adam-lbfgs from `mid` stopped on this file (cost 0.1058; with R_PAT
    lower, 0.0685: benchmarks/results/paper_tables.cells.jsonl, docs/model.md 22e)."""
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    pat = synthesize(load_case("healthy"), "D2", 6)
    params = list(reg.PAPER_SUBSET)
    pr, _ = E.build_problem(pat, params, weights="range")  # the study's cost, as measured
    z = E.truth_point(pat, pr, params)
    names = E.unknown_names(params, pr)
    i = names.index("R_PAT")
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    z[i] = (0.02 - lo[i]) / (hi[i] - lo[i])
    return pat, pr, z, names, lo, hi


def _misfits(pat, pr, z):
    """Each channel sample's misfit at ``z`` in noise SDs, (channels, samples)."""
    r = np.asarray(E.residuals(jnp.asarray(z), pr))[:pr.data.size].reshape(pr.data.shape)
    return np.abs(r) / E.stated_noise(pat, pr.scale)[:, None]


def _q_ti_38(pat, pr, z):
    return float(_misfits(pat, pr, z)[list(pat.channels).index("Q_ti"), 38])


def test_coordinate_scan_finds_the_cliff_of_a_valve_opening(cliff_d2):
    """The scan (every unknown at 16 values over its bounds, the others held) finds the lower
    side of the tricuspid-opening cliff by lowering R_PAT, where Q_ti's sample 38 is back within
    noise; its cost at z and at its best point agree with direct evaluations."""
    pat, pr, z, names, lo, hi = cliff_d2
    m = _misfits(pat, pr, z)
    assert np.unravel_index(int(np.argmax(m)), m.shape) == (list(pat.channels).index("Q_ti"), 38) and m.max() > 30
    c0, cb, i, v, n = E.coordinate_scan(pr, z, 16)
    jc = jax.jit(E.accurate_cost)  # jitted as the scan's (un-jitted, the adaptive solve takes other steps)
    assert n == 16 * z.size + 1 and c0 == pytest.approx(float(jc(jnp.asarray(z), pr)), rel=1e-9)
    assert names[i] == "R_PAT" and lo[i] + v * (hi[i] - lo[i]) < 0.012, (names[i], v)
    zb = z.copy()
    zb[i] = v
    assert cb == pytest.approx(float(jc(jnp.asarray(zb), pr)), rel=1e-9) and cb < 0.8 * c0, (cb, c0)
    assert _q_ti_38(pat, pr, zb) < 5


def test_accurate_cost_agrees_with_the_sensitivity_solve(noisy_d2):
    """Under noise weights a plain solve at the fit's tolerance (rtol = atol = 1e-6) misses the
    converged cost (rtol 1e-10) by > 5e-4 relative at the truth of healthy D2 seed 0 (measured:
    438.37 against 438.98); the sensitivity solve the fit's cost comes from and
    :func:`accurate_cost` (the truth's cost, the coordinate scan) are within 1e-4 of it, so the
    two can be compared."""
    import dataclasses

    pr, _ = E.build_problem(noisy_d2, PARAMS, weights="noise")
    zt = jnp.asarray(E.truth_point(noisy_d2, pr, PARAMS))
    tight = dataclasses.replace(pr, opts=solve.SolverOptions(rtol=1e-10, atol=1e-10))
    c_ref = float(jax.jit(E.cost)(zt, tight))
    r, _ = jax.jit(E.residuals_and_jacobian)(zt, pr)
    assert float(jnp.sum(r * r)) == pytest.approx(c_ref, rel=1e-4)
    assert float(jax.jit(E.accurate_cost)(zt, pr)) == pytest.approx(c_ref, rel=1e-4)
    assert E.truth_cost(noisy_d2, pr, PARAMS) == pytest.approx(c_ref, rel=1e-4)
    assert abs(float(jax.jit(E.cost)(zt, pr)) / c_ref - 1) > 5e-4


def test_valve_check_runs_again_after_a_scan_that_moved_the_estimate(capsys):
    """Healthy D2 seed 7, two-pass lm from `mid` (noise weights): the noise pass ends with R_PAT
    at its upper bound and the tricuspid shut at t = 0, and the repair's refit does not lower
    the cost (4173.5); the scan takes R_PAT back, the tricuspid still shut (809.6, the truth's
    cost 447.6). The check after the scan repairs it: 424.57, the t = 0 flow within noise.
    Before the check ran again (4c160dc) the fit ended at 809.6."""
    pat = _synth("healthy", "--dataset", "D2", "--seed", "7")
    r = E.run_estimate(pat, PARAMS, "lm", start="mid", seed=0, profile="none")  # profiles come after what is tested
    vc = r["valve_check"]
    assert vc["repair"]["valves"] == ["ti"] and vc["repair"]["cycle"] == 0
    rep = vc["repairs_after_scan"][0]
    assert rep["valves"] == ["ti"] and rep["cycle"] == 1 and rep["adopted"], rep
    assert rep["cost_before"] > 1.5 * r["cost_at_truth"] > r["cost_at_truth"] > rep["cost_after"] >= r["cost"]
    assert abs(next(c for c in vc["at_t0"] if c["valve"] == "ti")["misfit_sd"]) < E.VALVE_T0_LIMIT
    rounds = r["scan"]["rounds"]
    assert any(x["refit"] and x["refit"]["adopted"] for x in rounds if x["cycle"] == 0)
    assert rounds[-1]["cycle"] == 1  # a scan from the repaired estimate
    assert any(ph["name"].endswith("(t = 0 valve repair after the scan)") for ph in r["phases"])
    from cvfit.report import print_estimate

    print_estimate(r)
    err = " ".join(capsys.readouterr().err.split())
    assert "t = 0 valve repair after the coordinate scan (ti)" in err and "! t = 0" not in err


def test_an_unknown_left_at_a_bound_is_released(capsys):
    """Aortic stenosis D3 seed 7, two-pass lm from `mid` (noise weights): the fit drifts to C_AS
    at 0.7997 of (0.008, 0.8) with C_SAT at 0.92 (truths 0.08, 1.6), cost 917.3 against the
    truth's 804.4 (measured at 1e73632, before the release); C_AS alone moved back costs
    more, so the coordinate scan stays. Released (refitted from the middle of its bounds), it
    reaches 786.1 with C_AS and C_SAT within 10 % of the truth."""
    pat = _synth("aortic_stenosis", "--dataset", "D3", "--seed", "7")
    r = E.run_estimate(pat, PARAMS, "lm", start="mid", seed=0)
    rel = [x for x in r["scan"]["releases"] if x["unknown"] == "C_AS"]
    assert len(rel) == 1 and rel[0]["adopted"] and rel[0]["scaled_from"] > 1 - E.RELEASE_Z, r["scan"]["releases"]
    assert rel[0]["cost_before"] > 1.1 * r["cost_at_truth"] > r["cost_at_truth"] > rel[0]["cost_after"] >= r["cost"]
    rows = {x["name"]: x for x in r["parameters"]}
    assert rows["C_AS"]["ape_percent"] < 10 and rows["C_SAT"]["ape_percent"] < 10
    assert any(ph["name"].endswith("(release from a bound)") for ph in r["phases"])
    from cvfit.report import print_estimate

    print_estimate(r)
    err = " ".join(capsys.readouterr().err.split())
    assert "release from a bound: C_AS left" in err and "from its upper bound" in err


def test_scan_refit_leaves_the_plateau(cliff_d2):
    """From the plateau point, the method's last stage alone (lm) stays on it; run_estimate's
    scan takes the fit over the cliff and keeps the lower cost."""
    pat, pr, z, names, lo, hi = cliff_d2
    stay = F.fit_starts(pr, z[None], "lm")
    assert _q_ti_38(pat, pr, stay.z[0]) > 30  # still on the plateau
    theta = lo + stay.z[0] * (hi - lo)
    c_stay = float(stay.history[-1, 0])
    c0, cb, i, v, n = E.coordinate_scan(pr, stay.z[0], E.SCAN_POINTS)
    assert cb < c0 * (1 - E.SCAN_GAIN) and names[i] == "R_PAT", (cb, c0, names[i])
    zs = stay.z[0].copy()
    zs[i] = v
    out = F.fit_starts(pr, zs[None], "lm")
    assert float(out.history[-1, 0]) < 0.8 * c_stay, (float(out.history[-1, 0]), c_stay, theta[i])
    assert _q_ti_38(pat, pr, out.z[0]) < 5


@pytest.fixture(scope="module")
def two_elastance_fits(noisy_d2):
    """adam-lbfgs fits of E_lv_s and E_lv_d to healthy D2 seed 0 from `nominal`: one pass
    under range weights, and the two-pass fit under noise weights (its first pass is the same
    fit again: compared with this one below). Shared by the two tests that follow."""
    params = ["E_lv_s", "E_lv_d"]
    pr_r, _ = E.build_problem(noisy_d2, params, weights="range")
    pr, _ = E.build_problem(noisy_d2, params)
    Z0 = E.starting_points(pr, params, "nominal", None, 1)
    return params, pr_r, E.fit_problem(pr_r, Z0, "adam-lbfgs"), pr, E.fit_problem(pr, Z0, "adam-lbfgs")


def test_adam_lbfgs_holds_the_volumes_for_adam_and_frees_them_for_lbfgs(two_elastance_fits):
    """With estimated initial volumes, adam-lbfgs is 50 Adam steps on the problem with the
    volumes held, then one L-BFGS run with them free, which lowers the cost, then the
    Levenberg-Marquardt polish, which ends at or below L-BFGS's end and at a first-order point."""
    _, pr, res, _, _ = two_elastance_fits  # one pass (range weights; noise weights: the next test)
    assert [ph.name for ph in res.phases] == ["Adam", "L-BFGS (initial volumes free)",
                                             "Levenberg-Marquardt (polish) (initial volumes free)"], res.phases
    assert res.phases[0].iterations == [F.ADAM_WARMUP] and res.z.shape == (1, 10)
    adam_end = res.history[F.ADAM_WARMUP - 1, 0]
    lbfgs_end = res.history[F.ADAM_WARMUP + res.phases[1].iterations[0] - 1, 0]
    assert lbfgs_end < adam_end
    # the polish only takes steps that lower the cost; the two optimisers evaluate it through
    # different solves (plain and sensitivity), which differ by the solver's noise (~1e-5 relative)
    assert res.history[-1, 0] <= lbfgs_end * (1 + 1e-5), (res.history[-1, 0], lbfgs_end, res.phases[2])
    moved = np.abs(res.z[0, 6:] - 0.5)  # after 2 parameters, 3 initial pressures and P_SAT(0)
    assert np.all(moved > 1e-4), moved  # every volume left its measured value in the L-BFGS run
    f, g = jax.value_and_grad(lambda u: E.cost(jax.nn.sigmoid(u), pr))(F._logit(jnp.asarray(res.z[0])))
    assert float(jnp.max(jnp.abs(g))) <= F.GN_FIRST_ORDER * float(f), (float(jnp.max(jnp.abs(g))), float(f))


def test_noise_weighted_fit_refines_the_range_weighted_one(two_elastance_fits):
    """Under noise weights a fit is two passes: the whole method on the range-weighted cost
    (``range_weighted``: the problem ``build_problem(weights="range")`` returns), then the
    method's last stage on the noise-weighted cost from its end, which only lowers that cost."""
    params, pr_r, one, pr, res = two_elastance_fits
    rw = E.range_weighted(pr)
    assert pr.weights == "noise" and rw.weights == "range" and E.range_weighted(pr_r) is pr_r
    for f in ("scale", "prior_weight", "lower", "upper", "data"):
        np.testing.assert_allclose(np.asarray(getattr(rw, f)), np.asarray(getattr(pr_r, f)), rtol=1e-14, err_msg=f)
    assert [ph.name for ph in res.phases] == [ph.name + " (range weights)" for ph in one.phases] + [
        "L-BFGS (noise weights)", "Levenberg-Marquardt (polish) (noise weights)"], res.phases
    np.testing.assert_array_equal(res.first_pass.z, one.z)
    c_first = float(jax.jit(E.cost)(jnp.asarray(one.z[0]), pr))
    assert res.history[-1, 0] <= c_first * (1 + 1e-5) and len(res.history) == sum(ph.iterations[0] for ph in res.phases[3:])


def test_lm_does_not_stop_on_a_false_convergence():
    """The bundled healthy D2 file from `mid`: Levenberg-Marquardt's Cauchy test fires at cost
    0.354, far from a minimum (E_lv_d 45 % off); the first-order test hands over to Gauss-Newton,
    which reaches the noise floor. (Initial volumes and P_SAT(0) held at the data, where the
    false convergence was found: with P_SAT(0) estimated LM stops by its own convergence test
    on this file. The stages of a fit that frees the volumes are tested on their own.)"""
    pat = Patient.model_validate_json((ROOT / "cases" / "patients" / "healthy_D2_seed0.json").read_text())
    r = E.run_estimate(pat, PARAMS, "lm", start="mid", volumes="measured", scan=0, p_sat="measured", weights="range")
    names = [ph["name"] for ph in r["phases"]]
    assert names == ["Levenberg-Marquardt", "Gauss-Newton (after a stall)"], r["phases"]
    assert r["phases"][0]["stopped_by"].startswith("stalled")
    assert r["cost"] < 0.12, r["cost"]
    ape = {row["name"]: row["ape_percent"] for row in r["parameters"]}
    assert ape["E_lv_s"] < 2 and ape["E_lv_d"] < 2, ape


@pytest.mark.parametrize("method,dataset", [("lm", "D3"), ("adam-lbfgs", "D2")])
def test_noise_free_data_recovers_the_elastances(clean_d3, method, dataset):
    """Noise-free data from 0.05 (scaled) around the truth: the method's fit ends at < 1e-3 of
    its starting cost with E_lv_s and E_lv_d within 0.5 % of the truth. adam-lbfgs on D2, not
    D3, for the suite's time: the test took 131 s on D3 (`pytest --durations` on a clean clone of
    945f7d1, empty compilation cache); this fit's L-BFGS takes 1,048 steps on D3 (135 s) and 527
    on D2 (77 s), E_lv_s / E_lv_d 0.0026 / 0.00027 % off (`benchmarks/noise_free_fit.py`,
    `benchmarks/results/noise_free_fit.md`)."""
    data = clean_d3 if dataset == "D3" else _synth("healthy", "--dataset", "D2", "--noise-free")
    pr, _ = E.build_problem(data, PARAMS)
    zt = _truth_z(data, pr, PARAMS)
    z0 = np.clip(zt + np.random.default_rng(0).uniform(-0.05, 0.05, zt.size), 0.01, 0.99)
    res = F.fit(pr, z0, method)
    assert res.z.shape == (1, z0.size) and res.history.shape[1] == 1
    theta = np.asarray(pr.lower) + res.z[0] * np.asarray(pr.upper - pr.lower)
    # adam-lbfgs on D3: stopped at the old 500-step L-BFGS limit it ended at cost 4e-5 (from 22)
    # with E_lv_s 0.53 % off (at 1ea1f8f); run to its own test (1,132 L-BFGS steps at 8758ff7) at
    # cost 8e-7 with E_lv_s 0.047 % and E_lv_d 0.010 % off (both from an uncommitted run of this fit)
    tol = 0.005
    for i, n in enumerate(("E_lv_s", "E_lv_d")):
        true = data.truth.parameters[n]
        assert abs(theta[i] - true) / true < tol, (method, n, theta[i], true)
    assert res.history[-1, 0] < 1e-3 * res.history[0, 0]


def test_estimate_default_subset_is_what_sensitivity_selects():
    r = runner.invoke(app, ["sensitivity", "healthy", "-q"])
    assert r.exit_code == 0
    assert tuple(json.loads(r.stdout)["subset"]) == E.default_parameters()


def test_pipe_synth_into_estimate(tmp_path):
    synth = subprocess.run([sys.executable, "-m", "cvfit", "synth", "healthy", "--dataset", "D2", "--seed", "0", "-q"],
                           capture_output=True, text=True, check=True)
    out = tmp_path / "fit.json"
    png = tmp_path / "fit.png"
    r = subprocess.run([sys.executable, "-m", "cvfit", "estimate", "-", "--method", "lm", "--params", "paper",
                        "--start", "nominal", "-o", str(out), "--plot", str(png)],
                       input=synth.stdout, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["patient"] == "healthy-D2-seed0" and res["method"] == "lm"
    assert res["provenance"]["cvfit"] == cvfit.__version__ and res["provenance"]["packages"]["jax"] == jax.__version__
    assert set(res["elastances"]) == {"E_lv_s", "E_lv_d"}
    kinds = [row["kind"] for row in res["parameters"]]
    assert kinds == ["parameter"] * 12 + ["initial pressure"] * 4 + ["initial volume"] * 4, kinds
    assert res["estimated"][15] == "P_SAT" and res["initial_p_sat"] == "estimated"
    assert res["estimated_initial_volumes"] == ["V_la", "V_lv", "V_ra", "V_rv"] and res["mape_percent"] is not None
    assert res["phases"][-1]["name"].endswith(("(initial volumes free)", "(t = 0 valve repair)", "(scan refit)",
                                               E.PROFILE_LABEL)), res["phases"]
    assert res["scan"]["points"] == E.SCAN_POINTS and res["scan"]["rounds"], res["scan"]
    assert res["valve_check"]["rule"] == "repair" and [c["valve"] for c in res["valve_check"]["at_t0"]] == ["mi", "ti"]
    assert res["stopped_by"] and res["function_evaluations"] >= res["iterations"] >= 1
    tm = res["timing_s"]
    assert tm["compile"] > 0 and tm["run"] > 0
    st = tm["by_stage"]  # the phases' time split by stage, the scan's solves, the solve at the estimate
    refits = set(E.REFIT_STAGES.values())
    assert abs(st["screen"] + st["fit"] + sum(st[s] for s in refits) - tm["compile"] - tm["run"]) < 1e-6, tm
    vc, sc = res["valve_check"], res["scan"]  # each refit stage has time iff the JSON records that it ran
    assert (st["valve repair"] > 0) == (vc["repair"] is not None or bool(vc["repairs_after_scan"])), (st, vc)
    assert (st["scan refit"] > 0) == any(x["refit"] is not None for x in sc["rounds"]), (st, sc)
    assert (st["release from a bound"] > 0) == bool(sc["releases"]), (st, sc)
    pf = res["profile"]  # noise weights: the wide unknowns' profiles, and a refit from a lower minimum they find
    assert (st["profile refit"] > 0) == any(x["lower_minimum"] for x in pf["rounds"]), (st, pf)
    assert (st["profiles"] > 0) == (pf["fits"] > 0) and pf["seconds"] == st["profiles"], (st, pf)
    assert pf["profiled"] == [row["name"] for row in res["parameters"] if row["interval"] == "profile"]
    assert st["fit"] > 0 and st["scan solves"] > 0 and st["at the estimate"] > 0
    assert st["cost at the truth"] > 0  # synth writes the truth
    assert sum(st.values()) <= tm["total"], tm
    gof = res["goodness_of_fit"]  # noise weights (synth states every channel's noise_sd): the chi-square test
    assert gof["chi_square"] == res["cost"] and gof["dof"] == res["n_residuals"] - len(res["estimated"]) == 484
    assert gof["passed"] and gof["p_value"] >= U.GOF_P_LIMIT and res["rescue"] is None
    assert "goodness of fit: chi-square" in " ".join(r.stderr.split())
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert "E_lv_s =" in r.stderr  # the table went to stderr


def _mutate(pat: Patient, f):
    d = pat.model_dump(mode="json", exclude_none=True)
    f(d)
    return json.dumps(d)


def _set_val(d, ch, i, v):
    d["channels"][ch]["values"][i] = v


BAD_PATIENTS = [
    (lambda d: d["channels"].update(P_XYZ=d["channels"]["P_SAT"]), "channels: unknown channel 'P_XYZ'"),
    (lambda d: d["channels"]["P_SAT"].update(unit="kPa"), "P_SAT.unit is 'kPa', expected 'mmHg'"),
    (lambda d: d["channels"]["Q_ao"]["values"].pop(), "t has 100 samples but values has 99"),
    (lambda d: d["channels"]["Q_ao"]["t"].reverse(), "t must be strictly increasing"),
    (lambda d: d["channels"]["Q_ao"]["t"].__setitem__(-1, 1.5), "not inside one heart period"),
    (lambda d: d["channels"].pop("P_SAT"), "channels: P_SAT (arterial pressure) is required"),
    (lambda d: d["scalars"].pop("EDV_lv"), "scalars: EDV_lv is required"),
    (lambda d: _set_val(d, "P_SAT", 0, -5.0), "channels.P_SAT.values: the first sample (-5 mmHg) must be > 0"),
    (lambda d: d["scalars"].update(EF=0.6), "scalars: unknown scalar 'EF'"),
    (lambda d: d["scalars"].update(SV_lv=-3.0), "SV_lv must be a finite positive number"),
    (lambda d: d["known_parameters"].update(C_XX=1.0), "known_parameters: unknown parameter 'C_XX'"),
    (lambda d: d.update(heart_period=5.0), "heart_period: Input should be less than or equal to 3"),
    (lambda d: d.update(extra=1), "extra: Extra inputs are not permitted"),
    (lambda d: d["channels"]["Q_ao"].update(t=[x + 0.001 for x in d["channels"]["Q_ao"]["t"]]),
     "channels.Q_ao.t: all channels must share one set of sample times"),
    # under the default noise weights too: their first pass divides by the range
    (lambda d: d["channels"]["Q_mi"].update(values=[40.0] * len(d["channels"]["Q_mi"]["values"])),
     "channels.Q_mi.values: constant channel (max = min) cannot be min-max scaled"),
]


@pytest.mark.parametrize("mutate,needle", BAD_PATIENTS)
def test_bad_patient_file_exit_2_one_line_no_output(tmp_path, noisy_d2, mutate, needle):
    f = tmp_path / "bad.json"
    f.write_text(_mutate(noisy_d2, mutate))
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["estimate", str(f), "--out", str(out), "-q"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()


def test_non_finite_and_negative_volume(tmp_path):
    pat = _synth("healthy", "--dataset", "D1", "--seed", "0")
    for f, needle in ((lambda d: _set_val(d, "V_lv", 3, -1.0), "V_lv.values must be > 0"),):
        p = tmp_path / "bad.json"
        p.write_text(_mutate(pat, f))
        r = runner.invoke(app, ["estimate", str(p), "-q"])
        assert r.exit_code == 2 and needle in r.stderr
    text = _mutate(pat, lambda d: None).replace('"values": [', '"values": [NaN, ', 1)
    p = tmp_path / "nan.json"
    p.write_text(text)
    r = runner.invoke(app, ["estimate", str(p), "-q"])
    assert r.exit_code == 2 and "is not finite" in r.stderr


@pytest.mark.parametrize("args,needle", [
    (["--method", "sgd"], "--method: unknown method 'sgd'"),
    (["--params", "E_lv_s,E_zz"], "--params: unknown parameter 'E_zz'"),
    (["--params", "E_lv_s,E_lv_s"], "--params: a parameter is listed twice"),
    (["--start", "random"], "--seed: required with --start random"),
    (["--start", "far"], "--start: unknown start 'far'"),
    (["--rtol", "0.5"], "--rtol: must be in (0, 0.01)"),
    (["--initial-flows", "mean"], "--initial-flows: unknown rule 'mean'"),
    (["--initial-volumes", "free"], "--initial-volumes: unknown rule 'free'"),
    (["--initial-p-pat", "free"], "--initial-p-pat: unknown rule 'free'"),
    (["--valve-check", "fix"], "--valve-check: unknown rule 'fix'"),
    (["--scan", "1"], "--scan: must be 0 (no scan) or in 2..64, got 1"),
    (["--rescue-starts", "1"], "--rescue-starts: must be 0 (no rescue) or in 2..256, got 1"),
    (["--initial-p-sat", "free"], "--initial-p-sat: unknown rule 'free'"),
    (["--weights", "flat"], "--weights: unknown rule 'flat'"),
    (["--profile", "E_lv_s,E_zz"], "--profile: E_zz not among the estimated unknowns"),
    (["--profile", "E_lv_s", "--weights", "range"], "--profile: profile intervals need noise weights"),
    (["--starts", "4", "--keep", "1"], "--keep: must be >= 2 with --starts > 1"),
    (["--plot", "x.jpg"], "--plot: x.jpg must end in .png"),
    (["--plot", "/nonexistent/dir/x.png"], "--plot: directory /nonexistent/dir does not exist"),
])
def test_bad_options_exit_2(tmp_path, noisy_d2, args, needle):
    f = tmp_path / "p.json"
    f.write_text(noisy_d2.model_dump_json(exclude_none=True))
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["estimate", str(f), *args, "--out", str(out), "-q"])
    assert r.exit_code == 2, r.output
    assert needle in r.stderr and not out.exists()


def test_bad_out_path_fails_before_any_work(tmp_path, noisy_d2):
    f = tmp_path / "p.json"
    f.write_text(noisy_d2.model_dump_json(exclude_none=True))
    png = tmp_path / "fit.png"
    r = runner.invoke(app, ["estimate", str(f), "--out", str(tmp_path / "missing" / "o.json"), "--plot", str(png), "-q"])
    assert r.exit_code == 2 and "--out: directory" in r.stderr
    assert not png.exists()


def test_known_parameter_cannot_be_estimated(tmp_path):
    pat = _synth("aortic_stenosis", "--dataset", "D2", "--seed", "0")
    f = tmp_path / "as.json"
    f.write_text(pat.model_dump_json(exclude_none=True))
    r = runner.invoke(app, ["estimate", str(f), "--params", "E_lv_s,AR_ao_max", "-q"])
    assert r.exit_code == 2 and "AR_ao_max is in the patient's known_parameters" in r.stderr


def test_multistart_vmap_finds_the_best_minimum(noisy_d2, lm_mid_no_repair):
    """Two LM starts in one vmapped run, both fitted to the end: the reported start has the
    lowest final cost, and start 0 reproduces the same start fitted alone. (Without the t = 0
    valve repair, which would refit the best start after the selection tested here.)"""
    r2 = E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", seed=1, starts=2, batch="vmap", valve_check="report", weights="range",
                        scan=0)
    ms = r2["multistart"]
    costs = np.array(ms["final_costs"])
    assert ms["starts"] == 2 and ms["kept"] == [0, 1] and ms["screen_iterations"] is None
    assert ms["best"] == int(np.argmin(costs)) and r2["cost"] == pytest.approx(costs.min())
    assert 1 <= ms["reached_best_minimum"] <= 2
    r1 = lm_mid_no_repair
    assert r1["multistart"]["final_costs"][0] == pytest.approx(costs[0], rel=1e-3)
    pr, _ = E.build_problem(noisy_d2, PARAMS)
    Z = E.starting_points(pr, PARAMS, "mid", 1, 4)
    assert Z.shape == (4, 20) and np.all(Z[0] == 0.5) and np.all((Z[1:] >= 0.05) & (Z[1:] <= 0.95))
    assert np.all(Z[:, 15:] == 0.5)  # P_SAT(0) and the initial volumes start at the data's values


def test_parallel_starts_match_sequential_ones(noisy_d2):
    """Starts fitted on parallel threads give bit-for-bit the results of the same starts fitted
    one after the other (same compiled programs, no shared state)."""
    pr, _ = E.build_problem(noisy_d2, PARAMS)
    pr1 = E.volumes_fixed(pr)
    Z0 = E.starting_points(pr, PARAMS, "mid", 0, 3)[:, :pr1.lower.shape[0]]
    a = F.fit_starts(pr1, Z0, "screen", batch="sequential")
    b = F.fit_starts(pr1, Z0, "screen", batch="parallel")
    assert np.array_equal(a.z, b.z) and np.array_equal(a.history, b.history)
    assert [ph.iterations for ph in a.phases] == [ph.iterations for ph in b.phases]


def test_multistart_screen_keeps_the_start_and_the_best_other(noisy_d2, lm_mid_no_repair):
    """Four starts, screened, two kept (the default): the --start point and the other with the
    lowest screen cost; only they have a final cost, the best is the lower of the two, and the
    --start point's fit is exactly the one-start fit, so more starts never end above it.
    (Without the t = 0 valve repair, which would refit the best start after the selection.)"""
    r = E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", seed=1, starts=4, valve_check="report", scan=0,
                       weights="range")  # the fixture's weights
    r1 = lm_mid_no_repair
    ms = r["multistart"]
    screen = np.array(ms["screen_costs"], dtype=float)
    assert ms["screen_iterations"] == F.SCREEN_ITERATIONS and len(ms["kept"]) == E.DEFAULT_KEEP == 2
    assert ms["kept"] == [0, 1 + int(np.argmin(screen[1:]))]
    final = ms["final_costs"]
    assert [j for j in range(4) if final[j] is not None] == ms["kept"]
    assert ms["best"] in ms["kept"] and r["cost"] == pytest.approx(min(final[j] for j in ms["kept"]))
    assert final[0] == r1["cost"] and r["cost"] <= r1["cost"]
    assert len(r["cost_history"]) >= r["iterations"]  # a start that stopped first is padded with its last cost
    assert ms["model_solves_all_starts"] >= 4 * (F.SCREEN_ITERATIONS + 1) + r["function_evaluations"]


def test_a_local_minimum_fails_the_goodness_of_fit_test_and_is_rescued():
    """Mitral regurgitation D2 seed 22, two-pass lm from `mid` (noise weights): the --start fit
    ends in a local minimum -- cost 841.3 against the truth's 542.6, C_AS 0.33 and R_SAT 0.0087
    (truths 0.08, 0.05) -- and neither the scan nor the release leaves it; chi-square p = 1e-21
    on 484 degrees of freedom. The rescue's best screened start reaches 530.9 (p = 0.069), C_AS
    0.04 % off (benchmarks/results/rescue_mitral_regurgitation_D2_lm.md, 67481ec). One of 6 such
    files of 50 (benchmarks/results/coverage_mitral_regurgitation_D2_lm_mid_p-sat-estimated_
    weights-noise_rescue-0.md)."""
    pat = _synth("mitral_regurgitation", "--dataset", "D2", "--seed", "22")
    r = E.run_estimate(pat, PARAMS, "lm", start="mid", seed=0, profile="none")  # profiles come after what is tested
    rs = r["rescue"]
    assert rs["trigger"]["p_value"] < 1e-10 and rs["trigger"]["cost"] > 1.4 * r["cost_at_truth"], rs["trigger"]
    assert rs["adopted"] and rs["attempts"][-1]["passed"] and len(rs["attempts"]) <= E.RESCUE_FITS
    assert r["goodness_of_fit"]["passed"] and r["cost"] <= r["cost_at_truth"] and r["cost"] == rs["cost_after"]
    rows = {x["name"]: x for x in r["parameters"]}
    assert rows["C_AS"]["ape_percent"] < 10 and rows["E_lv_s"]["ape_percent"] < 2, rows["C_AS"]
    # the --start fit's phases are counted, after the reported fit's own
    assert r["phases"][0]["name"].startswith(f"rescue start {rs['attempts'][-1]['start']}: ")
    assert any(not ph["name"].startswith("rescue start") for ph in r["phases"])
    tm = r["timing_s"]
    st = tm["by_stage"]  # the screen counts each of its starts' seconds (17 starts on the cores at once)
    assert st["screen"] > 0 and rs["screen_wall_s"] > 0 and sum(v for k, v in st.items() if k != "screen") <= tm["total"]
    assert abs(sum(st[k] for k in ("screen", "fit", *E.REFIT_STAGES.values())) - tm["compile"] - tm["run"]) < 1e-6


def _fake_rescue(monkeypatch, patient, costs: dict, screen, n: int):
    """run_estimate's rescue with its screen and fits faked: start ``j``'s whole estimate ends
    at ``costs[j]`` (504 residuals, 20 unknowns, as healthy D2 with --params paper) and the
    screen gives ``screen``. Returns the scaled starts, in the rescue's order."""
    from collections import namedtuple
    from types import SimpleNamespace

    pr, _ = E.build_problem(patient, PARAMS, weights="noise")
    Z0 = E.starting_points(pr, PARAMS, "mid", None, n + 1)
    Phase = namedtuple("Phase", "compile_s run_s evaluations")

    def screen_starts(pr_, Z, keep, progress=None, batch="parallel"):
        assert np.array_equal(Z, Z0)  # --start and the n Latin-hypercube points
        return None, SimpleNamespace(history=np.asarray(screen, float)[None], phases=[Phase(1.0, 2.0, np.full(n + 1, 13))])

    def once(patient_, params, method, starts=1, keep=None, z_start=None, **kw):
        j = 0 if z_start is None else next(i for i in range(n + 1) if np.array_equal(Z0[i], z_start))
        g = U.goodness_of_fit(costs[j], 504, 20) if kw["weights"] == "noise" else None
        return {"cost": costs[j], "goodness_of_fit": g, "start_index": j,
                "phases": [{"name": "LM", "iterations": 10, "evaluations": 11, "stopped_by": "x", "compile_s": 1.0,
                            "run_s": 4.0}],
                "multistart": {"model_solves_all_starts": 11},
                "timing_s": {"compile": 1.0, "run": 4.0, "total": 6.0, "by_stage": {"screen": 0.0, "fit": 5.0}}}

    monkeypatch.setattr(E, "screen_starts", screen_starts)
    monkeypatch.setattr(E, "_estimate_once", once)
    return Z0


def test_rescue_fits_the_screened_starts_in_order_until_one_passes(monkeypatch, noisy_d2):
    """The --start fit fails the goodness-of-fit test (cost 800 on 484 degrees of freedom): the
    other starts are fitted in the screen's order (a failed screen last) until one passes --
    #3 (790) fails, #4 (470) passes, #6 is never fitted -- and the lowest cost is reported, its
    phases first, every fit's phases, iterations and times counted."""
    screen = [0.5, 0.3, np.nan, 0.1, 0.2, 0.4, 0.25]  # order of the others: 3, 4, 6, 1, 5, 2
    _fake_rescue(monkeypatch, noisy_d2, {0: 800.0, 3: 790.0, 4: 470.0, 6: 460.0}, screen, 6)
    r = E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", weights="noise", rescue_starts=6)
    rs = r["rescue"]
    assert [(a["start"], a["passed"]) for a in rs["attempts"]] == [(3, False), (4, True)]
    assert rs["trigger"]["cost"] == 800.0 and rs["adopted"] and r["start_index"] == 4 and r["cost"] == 470.0
    assert rs["cost_before"] == 800.0 and rs["cost_after"] == 470.0 and rs["screen_costs"][2] is None
    assert [ph["name"] for ph in r["phases"]] == ["rescue start 4: LM", "LM", "rescue start 3: LM"]
    assert r["iterations"] == 30 and r["function_evaluations"] == 33
    assert r["multistart"]["model_solves_all_starts"] == 3 * 11 + 7 * 13
    tm = r["timing_s"]
    assert tm["compile"] == 3 * 1.0 + 1.0 and tm["run"] == 3 * 4.0 + 2.0
    assert tm["by_stage"] == {"screen": 3.0, "fit": 15.0}


def test_report_says_what_the_rescue_tried(monkeypatch, noisy_d2, lm_mid_no_repair, capsys):
    """The rescue's record (from the faked rescue above) and a failed test, printed with a real
    estimate's table."""
    screen = [0.5, 0.3, np.nan, 0.1, 0.2, 0.4, 0.25]
    _fake_rescue(monkeypatch, noisy_d2, {0: 800.0, 3: 790.0, 4: 470.0}, screen, 6)
    fake = E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", weights="noise", rescue_starts=6)
    from cvfit.report import print_estimate

    print_estimate(dict(lm_mid_no_repair, goodness_of_fit=fake["goodness_of_fit"], rescue=fake["rescue"]))
    err = " ".join(capsys.readouterr().err.split())
    assert "goodness of fit: chi-square 470 on 484 degrees of freedom" in err and "(passed" in err
    p = {c: f"{U.goodness_of_fit(c, 504, 20)['p_value']:.2g}" for c in (800.0, 790.0, 470.0)}
    assert (f"rescue: the --start fit (cost 800, p = {p[800.0]}) failed the test; 6 Latin-hypercube starts screened, "
            f"fitted from #3 (screen 0.1) -> 790, p = {p[790.0]}; #4 (screen 0.2) -> 470, p = {p[470.0]}; reported: the "
            "fit from rescue start 4") in err, err
    assert "! goodness of fit" not in err
    print_estimate(dict(lm_mid_no_repair, goodness_of_fit=U.goodness_of_fit(800.0, 504, 20), rescue=None))
    err = " ".join(capsys.readouterr().err.split())
    assert "(failed: limit 0.001)" in err and "! goodness of fit: the cost is above what the stated noise allows" in err


def test_a_failed_goodness_of_fit_names_the_descending_methods_after_adam_only():
    """The failed test's warning; after adam / fd-adam (fixed learning rate) it names the methods
    that descend further, after the others it does not advise the method that was used."""
    from cvfit.report import goodness_lines

    failed, passed = U.goodness_of_fit(1217.9, 895, 15), U.goodness_of_fit(880.0, 895, 15)
    for m in ("adam", "fd-adam"):
        (line,) = goodness_lines(failed, m)
        assert "the cost is above what the stated noise allows" in line and "--method adam-lbfgs or lm" in line
    for m in ("adam-lbfgs", "lm"):
        (line,) = goodness_lines(failed, m)
        assert "--rescue-starts 64" in line and "--method" not in line
    assert goodness_lines(passed, "adam") == [] and goodness_lines(None, "adam") == []


@pytest.mark.parametrize("costs,weights,rescue_starts,attempts,reported", [
    # every fit fails: at most RESCUE_FITS, the lowest cost reported
    ({0: 800.0, 1: 700.0, 2: 900.0, 3: 650.0, 4: 750.0, 5: 600.0, 6: 620.0}, "noise", 6, [3, 4, 6, 1], 6),
    ({0: 800.0, 1: 900.0, 2: 900.0, 3: 900.0, 4: 900.0, 5: 900.0, 6: 900.0}, "noise", 6, [3, 4, 6, 1], 0),
    ({0: 470.0}, "noise", 6, None, 0),  # passed: no rescue
    ({0: 800.0}, "noise", 0, None, 0),  # --rescue-starts 0
    ({0: 800.0}, "range", 6, None, 0),  # no test without noise weights
])
def test_rescue_when_and_what(monkeypatch, noisy_d2, costs, weights, rescue_starts, attempts, reported):
    _fake_rescue(monkeypatch, noisy_d2, costs, [0.5, 0.3, np.nan, 0.1, 0.2, 0.4, 0.25], 6)
    r = E.run_estimate(noisy_d2, PARAMS, "lm", start="mid", weights=weights, rescue_starts=rescue_starts)
    assert r["start_index"] == reported
    if attempts is None:
        assert r["rescue"] is None
    else:
        assert [a["start"] for a in r["rescue"]["attempts"]] == attempts and len(attempts) == E.RESCUE_FITS
        assert r["cost"] == min(costs[j] for j in [0, *attempts]) and r["rescue"]["adopted"] == (reported != 0)


def test_several_patients_write_one_result_each_and_a_summary(tmp_path):
    """Two patient files, one after the other (``--batch sequential``), so the second reuses
    every program the first compiled. (In parallel, the two race through the two passes of the
    noise weights and either may compile a program first.) Without the scan and the profiles,
    tested on their own: with them the test took 114 s (`pytest --durations`, clean clone of
    945f7d1), ~53 s of it the two fits' profiles (their `timing_s` in one uncommitted run of the
    same command)."""
    files = []
    for case in ("healthy", "aortic_stenosis"):
        f = tmp_path / f"{case}.json"
        f.write_text(_synth(case, "--dataset", "D2", "--seed", "2").model_dump_json(exclude_none=True))
        files.append(str(f))
    outdir = tmp_path / "results"
    outdir.mkdir()
    r = runner.invoke(app, ["estimate", *files, "--method", "lm", "--params", "paper", "--start", "nominal",
                            "--batch", "sequential", "--scan", "0", "--profile", "none", "--out", str(outdir)])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in outdir.iterdir()) == ["aortic_stenosis.json", "healthy.json", "summary.json"]
    summary = json.loads((outdir / "summary.json").read_text())["summary"]
    assert [s["patient"] for s in summary] == ["healthy-D2-seed2", "aortic_stenosis-D2-seed2"]
    prov = json.loads((outdir / "summary.json").read_text())["provenance"]
    assert prov["cvfit"] == cvfit.__version__ and json.loads((outdir / "healthy.json").read_text())["provenance"] == prov
    assert all(s["E_lv_s_ci95"][0] <= s["E_lv_s"] <= s["E_lv_s_ci95"][1] for s in summary)
    second = json.loads((outdir / "aortic_stenosis.json").read_text())
    assert second["timing_s"]["compile"] < 0.5  # same shapes: the first patient's programs are reused
    assert "2 patients" in r.stderr


def test_several_patients_bad_file_fails_before_any_fit(tmp_path, noisy_d2):
    good = tmp_path / "good.json"
    good.write_text(noisy_d2.model_dump_json(exclude_none=True))
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    outdir = tmp_path / "o"
    outdir.mkdir()
    r = runner.invoke(app, ["estimate", str(good), str(bad), "--out", str(outdir), "-q"])
    assert r.exit_code == 2 and "bad.json" in r.stderr and list(outdir.iterdir()) == []
    r = runner.invoke(app, ["estimate", str(good), str(good), "--out", str(good), "-q"])
    assert r.exit_code == 2 and "must be an existing directory" in r.stderr


def test_rescue_option_says_what_the_code_does():
    """``--rescue-starts``'s default and help name the constants the rescue runs with."""
    from typer.main import get_command

    est = get_command(app).commands["estimate"]
    opt = next(p for p in est.params if p.name == "rescue_starts")
    assert opt.default == E.RESCUE_STARTS
    limit = opt.help.split("degrees of freedom >= cost) >= ")[1].split(")")[0]
    assert f"at most {E.RESCUE_FITS}" in opt.help and float(limit) == U.GOF_P_LIMIT, opt.help


def test_a_profile_takes_the_fit_out_of_a_local_minimum(capsys):
    """Aortic stenosis D3 seed 34, lm from `mid` (noise weights): the fit, scan and release end
    with C_AS at 0.0129 (truth 0.08), cost 842.36 -- below the truth's 844.33, so no test on
    the truth's cost or the chi-square catches it -- and a linearised C_AS interval (0.008, 0.020)
    that misses the truth. C_AS's profile (its interval is wide) falls to 829.2 at 0.093: the
    estimate refits from there (829.08, C_AS 0.0916). The profiled interval of R_AS is checked
    against the cost itself: held at the interval's crossed end, the refit of the others (from
    the estimate, and from it with unknowns near a bound moved inward: the lower of the two,
    whether or not the profile's gradient gate asked for the second) rises 3.84 above the
    minimum."""
    from cvfit import profile as P
    from cvfit.report import print_estimate

    pat = _synth("aortic_stenosis", "--dataset", "D3", "--seed", "34")
    r = E.run_estimate(pat, PARAMS, "lm", start="mid", seed=0)
    first = r["profile"]["rounds"][0]
    lm = first["lower_minimum"]
    assert lm["unknown"] == "C_AS" and lm["adopted"], r["profile"]
    assert first["cost"] > r["cost_at_truth"] - 3 and lm["refit_cost"] <= lm["profile_cost"] < first["cost"] - 10
    assert r["cost"] == lm["refit_cost"] < r["cost_at_truth"] and r["profile"]["final"]
    rows = {x["name"]: x for x in r["parameters"]}
    assert rows["C_AS"]["ape_percent"] < 20 and rows["C_AS"]["interval"] == "linearised"
    assert rows["C_AS"]["ci95"][0] <= 0.08 <= rows["C_AS"]["ci95"][1]
    prof = [x for x in r["parameters"] if x["interval"] == "profile"]
    assert prof and set(r["profile"]["profiled"]) == {x["name"] for x in prof}
    pr, _ = E.build_problem(pat, PARAMS, weights="noise")
    names = list(r["estimated"])
    lo, hi = np.asarray(pr.lower), np.asarray(pr.upper)
    z = (np.array([x["estimate"] for x in r["parameters"]]) - lo) / (hi - lo)
    checked = 0
    for row in prof:
        i = names.index(row["name"])
        for side, j in (("lower", 0), ("upper", 1)):
            if row["profile"][f"{side}_crossed"]:
                v = row["profile"]["ci95"][j]
                starts = [z] + [zi for zi in [P.inward_start(z, i)] if zi is not None]  # both, ungated
                c = min(F.profile_point_fit(P.held(pr, i, v), z0)[1] for z0 in starts)
                assert abs(c - r["cost"] - P.PROFILE_DELTA) < 0.3, (row["name"], side, v, c - r["cost"])
                checked += 1
        # the reported interval holds the profile's, widened for the measured inputs held in the fit
        assert row["ci95"][0] <= row["profile"]["ci95"][0] and row["ci95"][1] >= row["profile"]["ci95"][1]
        assert row["ci95_linearised"] != row["ci95"]
    assert checked >= 1
    print_estimate(r)
    err = " ".join(capsys.readouterr().err.split())
    assert "profile of C_AS: at 0.09327 the cost is 829.2" in err and "adopted" in err
    assert "profile-likelihood intervals" in err and " p " in err


def test_a_profiled_row_carries_the_profile_interval_and_its_width_flag():
    """_profiled_row on a made-up profile: the linearised width flag (its interval ±58 %) gives
    way to the profile's (±13 %: none), correlation flags stay, the inputs' SD widens each
    crossed side in quadrature, and a side left at its bound is flagged and bound-active."""
    from cvfit import profile as P

    side = lambda end, crossed: P.Side([end], [4.0 if crossed else 0.1], end, crossed, False, 1, 10, None)  # noqa: E731
    row = {"estimate": 12.9, "ci95": [5.46, 20.36], "flags": ["95 % interval half-width 58 % of the estimate",
                                                             "correlated with V_la0 (+1.000)"]}
    pf = P.Profile("P_PVN", side(11.6, True), side(13.8, True), 1.0)
    E._profiled_row(row, pf, 0.0, 40.0, sd_inputs=0.5)
    w = (U.Z95 * 0.5) ** 2
    np.testing.assert_allclose(row["ci95"], [12.9 - np.sqrt(1.3**2 + w), 12.9 + np.sqrt(0.9**2 + w)])
    assert row["flags"] == ["correlated with V_la0 (+1.000)"] and not row["identifiable"]
    assert row["interval"] == "profile" and row["ci95_linearised"] == [5.46, 20.36] and not row["bound_active"]
    row = {"estimate": 2.0, "ci95": [1.0, 9.86], "flags": ["95 % interval half-width 394 % of the estimate"]}
    E._profiled_row(row, P.Profile("V_lv0", side(1.0, False), side(9.9, True), 1.0), 1.0, 20.0, sd_inputs=0.0)
    assert row["ci95"] == [1.0, 9.9] and row["bound_active"]
    assert row["flags"][0] == "95 % profile interval reaches 395 % from the estimate"
    assert "profile: the data do not bound it from below" in row["flags"][1] and len(row["flags"]) == 2
