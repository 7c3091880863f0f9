"""The estimator's parts against independent references: finite differences of tight solves,
known answers (a linear least-squares problem, the steady state's own t = 0), the schema's rules."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvfit import model
from cvfit import registry as reg
from cvfit import uncertainty as U
from cvfit.estimator import EstimateConfig, default_parameters
from cvfit.estimator import build as B
from cvfit.estimator import intervals as I
from cvfit.estimator import methods as M
from cvfit.estimator import problem as P
from cvfit.estimator import refine as R
from cvfit.estimator import start as S
from cvfit.schema import InputError, Patient, load_case
from cvfit.synth import synthesize

PAPER = EstimateConfig(params="paper")
TIGHT = dict(rtol=1e-10, atol=1e-10)


@pytest.fixture(scope="module")
def noisy_d2():
    return synthesize(load_case("healthy"), "D2", 0)


@pytest.fixture(scope="module")
def clean_d3():
    return synthesize(load_case("healthy"), "D3", None, noise=False)


def _jac(pr, ic):
    return M.Jacobian(pr, M.ic_directions(ic.errors))


@pytest.fixture(scope="module")
def hill_d2():
    """Data from the double-Hill activation (w_hill = 1 known to the file: the flexible form)."""
    case = load_case("healthy")
    case = case.model_copy(update={"parameters": {**case.parameters, "w_hill": 1.0}, "known_parameters": ["w_hill"]})
    return synthesize(case, "D2", 0)


@pytest.mark.parametrize("activation", ["cosine", pytest.param("flexible", marks=pytest.mark.slow)])
def test_jacobian_matches_central_differences_of_tight_solves(noisy_d2, hill_d2, activation):
    """J from the sensitivity solve (every unknown: parameters, the flexible activation's timing and
    warps, tied initial pressures, P_SAT(0), volumes through the quasi-steady flows) against
    central differences of solves at 1e-10."""
    patient = noisy_d2 if activation == "cosine" else hill_d2
    cfg = PAPER.model_copy(update={"activation": activation})
    pr, ic = B.build_problem(patient, cfg)
    tight, _ = B.build_problem(patient, cfg.model_copy(update=TIGHT))
    assert pr.opts.flexible == (activation == "flexible")
    if activation == "flexible":
        assert pr.names[12:16] == ("T1_frac", "T2_frac", "a_rise", "a_fall")  # w_hill is known to the file
    z = S.start_point(patient, pr, "random", 3)
    _, r, J, _ = _jac(pr, ic)(z)
    res = jax.jit(P.residuals)
    h = 1e-5
    pm = [(np.asarray(res(jnp.asarray(z + h * e), tight)), np.asarray(res(jnp.asarray(z - h * e), tight)))
          for e in np.eye(pr.k)]
    fd = np.stack([(a - b) / (2 * h) for a, b in pm], axis=1)
    assert np.all(np.isfinite(J))
    # a sample next to a valve's opening is not smooth at the step's scale: at most two samples
    # (cosine: 2 of 10,080 entries; the double-Hill file: 7 entries of one sample)
    bad = np.abs(J - fd) > 2e-3 * np.abs(fd).max()
    assert np.unique(np.argwhere(bad)[:, 0]).size <= 2, np.argwhere(bad)
    def c(x):  # P.cost's sum of squares through the program compiled above
        return float(np.sum(np.asarray(res(jnp.asarray(x), tight)) ** 2))

    # the gradient against a wider step: the cost is smoother than a sample
    gfd = np.array([(c(z + 1e-4 * e) - c(z - 1e-4 * e)) / 2e-4 for e in np.eye(pr.k)])
    np.testing.assert_allclose(2 * J.T @ r, gfd, rtol=0, atol=1e-3 * np.abs(gfd).max())


@pytest.mark.slow
def test_the_custom_jvp_rule_gives_jacfwd_and_grad_the_same_jacobian(noisy_d2):
    """jacfwd of the residuals is the sensitivity solve's J, and the gradient of the cost is 2 J^T r."""
    pr, ic = B.build_problem(noisy_d2, PAPER)
    z = S.start_point(noisy_d2, pr, "random", 3)
    _, r, J, _ = _jac(pr, ic)(z)
    Jf = np.asarray(jax.jit(jax.jacfwd(P.residuals))(jnp.asarray(z), pr))
    np.testing.assert_allclose(Jf, J, rtol=0, atol=5e-3 * np.abs(J).max())  # other tangents, other steps
    g = np.asarray(jax.jit(jax.grad(P.cost))(jnp.asarray(z), pr))
    np.testing.assert_allclose(g, 2 * J.T @ r, rtol=0, atol=1e-3 * np.abs(g).max())


def test_initial_state_from_channels_and_scalars(noisy_d2, clean_d3):
    ic = B.initial_state(clean_d3)
    for s in ("V_lv", "V_la", "V_rv", "V_ra", "P_SAT"):
        assert ic.x0[reg.STATE_INDEX[s]] == pytest.approx(clean_d3.truth.initial_state[s], rel=1e-9), s
    assert ic.source["V_lv"] == "channels.V_lv[0]"
    ic2 = B.initial_state(noisy_d2, flows="paper")  # D2 has no volume channel: the scalars
    assert ic2.source["V_lv"] == "scalars.EDV_lv" and ic2.source["Q_SAT"] == "scalars.SV_lv / T"
    d = noisy_d2.model_dump()
    d["scalars"].pop("EDV_lv")
    with pytest.raises(InputError, match="scalars: EDV_lv is required"):
        B.initial_state(Patient.model_validate(d))


def test_the_truth_of_noise_free_data_costs_the_solver_error_only(clean_d3):
    """At the steady state's own t = 0 the quasi-steady arterial flows are the true ones (0.2 % /
    1 %), so the truth's cost on noise-free data is at the solver's error; the study's SV / T is
    126 % off for Q_PAT and leaves a cost far above it. P_PAT(0) tied to P_PS(0) holds there too."""
    tr = clean_d3.truth
    x = jnp.asarray([tr.initial_state[s] for s in reg.STATES])
    p = jnp.asarray(reg.vector(tr.parameters))
    xq = model.quasi_steady_arterial_flows(x.at[reg.STATE_INDEX["Q_SAT"]].set(0.0).at[reg.STATE_INDEX["Q_PAT"]].set(0.0), p)
    for s, tol in (("Q_SAT", 2e-3), ("Q_PAT", 1e-2)):
        assert float(xq[reg.STATE_INDEX[s]]) == pytest.approx(tr.initial_state[s], rel=tol), s
    assert abs(tr.initial_state["P_PAT"] - tr.initial_state["P_PS"]) < 0.01
    costs = {}
    for flows in ("quasi-steady", "paper"):
        pr, _ = B.build_problem(clean_d3, PAPER.model_copy(update={"initial_flows": flows, "weights": "range"}))
        costs[flows] = float(jax.jit(P.accurate_cost)(jnp.asarray(B.truth_point(clean_d3, pr)), pr))
    assert costs["quasi-steady"] < 1e-4 < costs["paper"], costs


def test_unknowns_and_their_bounds(noisy_d2, clean_d3):
    """Unknowns in order: parameters, initial pressures (P_PAT tied: three), P_SAT(0), volumes
    (D2: from scalars with stated SDs, each adding one residual weighted sigma / sd); anchored
    unknowns bounded by their measurement x (1 -+ 0.25); ``measured`` holds them."""
    pr, ic = B.build_problem(noisy_d2, PAPER)
    assert pr.names == reg.PAPER_SUBSET + ("P_PVN", "P_SVN", "P_PS", "P_SAT") + B.CHAMBERS
    assert pr.volumes == B.CHAMBERS and pr.n_residuals == pr.data.size + 4 and B.n_anchored(pr) == 5
    sigma = np.sqrt(np.mean([(c.noise_sd / s) ** 2 for c, s in zip(noisy_d2.channels.values(), np.asarray(pr.scale))]))
    for j, (v, sc) in enumerate(zip(B.CHAMBERS, ("V_la_ed", "EDV_lv", "V_ra_ed", "EDV_rv"))):
        i = pr.names.index(v)
        assert int(pr.prior_index[j]) == i and float(pr.prior_mean[j]) == noisy_d2.scalars[sc]
        np.testing.assert_allclose(float(pr.prior_weight[j]) * noisy_d2.scalar_noise_sd[sc], sigma)
        np.testing.assert_allclose([float(pr.lower[i]), float(pr.upper[i])], noisy_d2.scalars[sc] * np.array([0.75, 1.25]))
    assert not any(d[reg.STATE_INDEX["P_SAT"]] for d, _ in ic.errors)  # an estimated input is no fixed input
    held, ic_h = B.build_problem(noisy_d2, PAPER.model_copy(update={"initial_volumes": "measured",
                                                                     "initial_p_sat": "measured"}))
    assert held.names == reg.PAPER_SUBSET + ("P_PVN", "P_SVN", "P_PS") and len(ic_h.errors) == len(ic.errors) + 5
    free, _ = B.build_problem(clean_d3, PAPER.model_copy(update={"initial_p_pat": "estimated"}))
    assert free.names[12:17] == ("P_PVN", "P_SVN", "P_PS", "P_PAT", "P_SAT") and free.prior_index.shape == (0,)
    z = np.full(pr.k, 0.3)
    x0 = np.asarray(P.point(jnp.asarray(z), pr)[1])
    assert x0[reg.STATE_INDEX["P_PAT"]] == x0[reg.STATE_INDEX["P_PS"]]
    assert x0[reg.STATE_INDEX["P_AS"]] == x0[reg.STATE_INDEX["P_SAT"]] == pytest.approx(
        noisy_d2.channels["P_SAT"].values[0] * (0.75 + 0.5 * 0.3))


def test_noise_weights_divide_each_channel_by_its_noise_sd(noisy_d2):
    """Noise weights (the default where every channel states noise_sd) give residuals equal to
    the range-weighted ones times range / noise_sd; ``auto`` falls back to range weights where a
    channel states none, and ``noise`` is then an input error naming the field."""
    prs = {w: B.build_problem(noisy_d2, PAPER.model_copy(update={"weights": w}))[0] for w in ("noise", "range")}
    assert B.build_problem(noisy_d2, PAPER)[0].weights == "noise"
    z = jnp.asarray(B.truth_point(noisy_d2, prs["noise"]))
    r = {w: np.asarray(jax.jit(P.residuals)(z, pr))[:pr.data.size] * np.asarray(pr.scale)[np.asarray(pr.channel)]
         for w, pr in prs.items()}  # in the channels' units
    np.testing.assert_allclose(r["noise"], r["range"], rtol=1e-9, atol=1e-9)
    r["noise"] /= np.asarray(prs["noise"].scale)[np.asarray(prs["noise"].channel)]
    assert np.sqrt(np.mean(r["noise"] ** 2)) == pytest.approx(1.0, abs=0.15)  # at the truth: the noise, in SDs
    rw = P.range_weighted(prs["noise"])
    np.testing.assert_array_equal(np.asarray(rw.scale), np.asarray(prs["range"].scale))
    bare = noisy_d2.model_copy(deep=True)
    bare.channels["Q_ao"] = bare.channels["Q_ao"].model_copy(update={"noise_sd": None})
    assert B.build_problem(bare, PAPER)[0].weights == "range"
    with pytest.raises(InputError, match=r"channels\.Q_ao\.noise_sd: required by noise weights"):
        B.build_problem(bare, PAPER.model_copy(update={"weights": "noise"}))


@pytest.mark.parametrize("case,valve,factor", [
    ("healthy", "ti", 0.97),  # tricuspid open by 0.013 mmHg at the truth: 3 % less V_ra(0) closes it
    ("mitral_regurgitation", "mi", 1.10),  # closed and leaking backwards at the truth
])
def test_valve_repair_gives_the_measured_flow_at_t0(case, valve, factor):
    """A wrong atrial V(0) takes a valve's t = 0 flow > 4 noise SDs off its first sample; the
    valve law inverted for the atrial volume brings it back to the sample, moving nothing else."""
    pat = synthesize(load_case(case), "D2", 0)
    pr, _ = B.build_problem(pat, PAPER)
    zt = B.truth_point(pat, pr)
    atrium = {"mi": "V_la", "ti": "V_ra"}[valve]
    check = lambda z: next(c for c in R.valve_checks(pat, pr, z) if c["valve"] == valve)  # noqa: E731
    assert abs(check(zt)["misfit_sd"]) < 2
    j = pr.names.index(atrium)
    z_bad = zt.copy()
    lo, hi = float(pr.lower[j]), float(pr.upper[j])
    z_bad[j] = ((lo + zt[j] * (hi - lo)) * factor - lo) / (hi - lo)
    assert abs(check(z_bad)["misfit_sd"]) > R.VALVE_T0_LIMIT
    bad, z_rep = R.valve_proposal(pat, pr, z_bad)
    assert bad == [valve] and np.all(np.delete(z_rep, j) == np.delete(z_bad, j))
    after = check(z_rep)
    assert abs(after["model_flow"] - after["measured"]) < 0.1 * after["noise_sd"], after


class _Linear:
    """A Jacobian stand-in for r(z) = A theta(z) - b, z -> theta by the problem's bounds."""

    def __init__(self, A, b, lo, hi):
        self.A, self.b, self.lo, self.hi, self.solves = A, b, lo, hi, 0
        self.pr = dataclasses.make_dataclass("Pr", ["weights", "n_residuals", "k"])("noise", A.shape[0], A.shape[1])

    def __call__(self, z):
        self.solves += 1
        th = self.lo + z * (self.hi - self.lo)
        return None, self.A @ th - self.b, self.A * (self.hi - self.lo), None

    def cost(self, z):
        self.solves += 1
        r = self.A @ (self.lo + z * (self.hi - self.lo)) - self.b
        return float(r @ r)


def test_levenberg_marquardt_reaches_the_least_squares_solution():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(60, 5))
    truth = rng.uniform(1, 2, 5)
    b = A @ truth + rng.normal(size=60)
    exact = np.linalg.lstsq(A, b, rcond=None)[0]
    jac = _Linear(A, b, np.zeros(5), np.full(5, 4.0))
    run, end = M.levenberg_marquardt(jac, np.full(5, 0.1), 100)
    np.testing.assert_allclose(jac.lo + run.z * 4.0, exact, rtol=1e-3)
    assert run.cost == pytest.approx(float(np.sum((A @ exact - b) ** 2)), abs=M.FTOL)
    assert run.stopped_by.startswith("converged") and run.solves <= 60


def test_config_is_validated_once_and_frozen():
    with pytest.raises(Exception, match="seed: required with start random"):
        EstimateConfig(start="random")
    with pytest.raises(Exception, match="unknown parameter 'E_zz'"):
        EstimateConfig(params=("E_lv_s", "E_zz"))
    with pytest.raises(Exception, match="method"):
        EstimateConfig(method="sgd")
    with pytest.raises(Exception):
        EstimateConfig(rtol=0.5)
    with pytest.raises(Exception):
        EstimateConfig(starts="2")  # strict: no coercion
    cfg = EstimateConfig()
    with pytest.raises(Exception):
        cfg.method = "adam"  # frozen
    assert cfg.parameter_names() == default_parameters() and EstimateConfig(params="paper").parameter_names() == \
        reg.PAPER_SUBSET


def test_data_start_reads_the_end_systolic_elastance_off_the_beat(clean_d3, noisy_d2):
    """The single-beat E_lv_s (P_es / (ESV - V_lv0)) on noise-free beats is within 2 % of the
    truth from volume channels (D3) and from the scalars and Q_ao (D2), healthy and stenotic."""
    for pat in (clean_d3, synthesize(load_case("aortic_stenosis"), "D2", None, noise=False)):
        e = S.data_parameters(pat)["E_lv_s"]
        assert e == pytest.approx(pat.truth.parameters["E_lv_s"], rel=0.02), e
    pr, _ = B.build_problem(noisy_d2, PAPER)
    z = S.start_point(noisy_d2, pr, "data", None)
    assert np.all(z[-B.n_anchored(pr):] == 0.5) and 0.01 <= z.min() and z.max() <= 0.99


def test_misfit_names_the_channel_and_the_part_of_the_beat(noisy_d2):
    pr, _ = B.build_problem(noisy_d2, PAPER)
    n_t = len(noisy_d2.channels["P_SAT"].t)
    r = np.random.default_rng(1).normal(size=pr.n_residuals)
    q = list(noisy_d2.channels).index("Q_mi")
    r[q * n_t + 55:q * n_t + 60] = 30.0  # Q_mi missed at t = 0.55-0.59 s
    chi2 = float(r @ r)
    gof = U.goodness_of_fit(chi2, pr.n_residuals, pr.k)
    assert not gof["passed"]
    m = I.misfit(noisy_d2, pr, r, gof, np.sqrt(chi2 / gof["dof"]))
    assert not m.described and m.channels[0].channel == "Q_mi" and m.channels[0].worst_window_s == (0.5, 0.6)
    assert "Q_mi" in m.summary and m.interval_scale > 1


def test_misfit_intervals_leave_the_measured_inputs_part_alone(noisy_d2):
    """Under misfit the data's part of each variance comes from the residuals (here the truth's
    residuals times 2.5: white, so ~2.5^2 times the stated part) and the measured inputs' part
    stays as it was."""
    pr, ic = B.build_problem(noisy_d2, PAPER)
    z = B.truth_point(noisy_d2, pr)
    ys, r, J, J_ic = _jac(pr, ic)(z)
    u1 = I.linearised(noisy_d2, pr, ic, z, (ys, r, J, J_ic))
    u2 = I.linearised(noisy_d2, pr, ic, z, (ys, 2.5 * r, J, J_ic), misfit=True)
    assert np.any(u1.sd_inputs > 0)
    np.testing.assert_allclose(u2.sd_inputs, u1.sd_inputs, rtol=1e-8)
    data1, data2 = u1.sd ** 2 - u1.sd_inputs ** 2, u2.sd ** 2 - u2.sd_inputs ** 2
    ok = data1 > 0
    assert 2.0 ** 2 < np.median(data2[ok] / data1[ok]) < 3.2 ** 2
    assert "autocorrelation" in u2.noise_model


def test_release_only_unknowns_the_bound_holds_against_the_data(noisy_d2):
    """At a bound: released where the cost's gradient points steeply off it or the data pin the
    unknown (a narrow interval); left where it is flat and unidentifiable; never more than two."""
    pr, _ = B.build_problem(noisy_d2, PAPER)
    k, n = pr.k, pr.n_residuals
    z = np.full(k, 0.5)
    z[0], z[1], z[2] = 1e-5, 1 - 1e-5, 1e-5  # three unknowns at a bound
    r = np.ones(n)
    J = np.zeros((n, k))
    J[:, 0] = -1.0  # d cost / d z_0 = -2n: steeply off the lower bound
    J[:, 1] = 1e-6  # flat
    at = (None, r, J, None)
    theta = np.asarray(pr.theta(z))
    wide = np.abs(theta) * 10 + 1.0
    assert [name for name, _ in R.release_proposals(pr, z, at, wide)] == [pr.names[0]]
    narrow = wide.copy()
    narrow[2] = 0.01 * abs(theta[2]) + 1e-12
    out = R.release_proposals(pr, z, at, narrow)
    assert [name for name, _ in out] == [pr.names[0], pr.names[2]] and out[0][1][0] == 0.5
    narrow[1] = 1e-12  # a third candidate: still at most two
    assert len(R.release_proposals(pr, z, at, narrow)) == R.RELEASE_MAX == 2


def test_c_as_is_held_by_default_only_without_an_aortic_flow(clean_d3):
    """NEEDS_CHANNEL: C_AS is a default unknown where Q_ao is measured, held at its nominal value
    (and reported) where not; an explicit parameter list or a known C_AS holds nothing back."""
    d = clean_d3.model_dump()
    d["channels"] = {k: v for k, v in d["channels"].items() if not k.startswith("Q_")}  # D1
    d1 = Patient.model_validate(d)
    cfg = EstimateConfig()
    assert B.held_parameters(clean_d3, cfg) == {}
    assert "C_AS" in B.build_problem(clean_d3, cfg)[0].names
    held = B.held_parameters(d1, cfg)
    assert list(held) == ["C_AS"] and "no Q_ao channel" in held["C_AS"] and "0.08" in held["C_AS"]
    names = B.build_problem(d1, cfg)[0].names
    assert "C_AS" not in names and set(names) >= set(default_parameters()) - {"C_AS"}
    assert B.held_parameters(d1, EstimateConfig(params=default_parameters())) == {}
    d["known_parameters"] = {"C_AS": 0.08}
    assert B.held_parameters(Patient.model_validate(d), cfg) == {}


def _own_times(p: Patient) -> Patient:
    """D3 as a clinic records it: the volumes at 25 frames a beat starting at 0.02 s (cine MRI),
    the flows at 50 Hz, the pressure at 100 Hz."""
    d = p.model_dump(mode="python")
    for n, ch in d["channels"].items():
        step, first = (4, 2) if n[0] == "V" else (2, 0) if n[0] == "Q" else (1, 0)
        ch["t"], ch["values"] = ch["t"][first::step], ch["values"][first::step]
    return Patient.model_validate(d)


def test_channels_at_their_own_times(clean_d3):
    """Each channel is compared at its own times: the residuals equal those from a separate solve
    at each channel's times alone; a volume without a sample at t = 0 starts from the value
    interpolated across the beat's wrap; the misfit and fitted curves keep each channel's times."""
    from cvfit import solve

    pat = _own_times(clean_d3)
    pr, ic = B.build_problem(pat, PAPER.model_copy(update={"weights": "range", **TIGHT}))
    assert pr.n_residuals == sum(len(c.t) for c in pat.channels.values()) + pr.prior_index.shape[0]
    z = jnp.asarray(B.truth_point(pat, pr) * 0.9 + 0.05)
    r = np.asarray(jax.jit(P.residuals)(z, pr))
    p, x0 = P.point(z, pr)
    ref = []
    for n, ch in pat.channels.items():
        ys = solve.beat(x0, p, jnp.asarray(ch.t), pr.opts).ys[:, model.OUTPUT_INDEX[n]]
        ref.append((np.asarray(ys) - ch.values) / np.ptp(ch.values))
    np.testing.assert_allclose(r[:pr.n_residuals - pr.prior_index.shape[0]], np.concatenate(ref), atol=1e-6)
    v = pat.channels["V_lv"]
    assert v.t[0] == pytest.approx(0.02) and "start channels.V_lv at t = 0 (interpolated)" in ic.source["V_lv"]
    want = v.values[-1] + (v.values[0] - v.values[-1]) * (1.0 - v.t[-1]) / (v.t[0] + 1.0 - v.t[-1])
    assert ic.x0[reg.STATE_INDEX["V_lv"]] == pytest.approx(want)
    assert abs(want - clean_d3.channels["V_lv"].values[0]) < 1.0  # the interpolation lands near the true V(0)
    m = I.misfit(pat, pr, r, None, 1.0)
    assert {c.channel: c.rms for c in m.channels}["V_lv"] == pytest.approx(np.sqrt(np.mean(ref[2] ** 2)), rel=1e-3)
    rw = P.range_weighted(pr)
    np.testing.assert_allclose(np.asarray(rw.scale), [np.ptp(c.values) for c in pat.channels.values()])


def test_a_resampled_channel_is_compared_with_the_model_smoothed_as_its_beats_were(clean_d3):
    """Beats sampled every h = 5 ms at random phases, each resampled by cubic convolution onto
    100 phases and averaged (what cvfit import does), smear Q_mi's near-step opening; the cost
    reads the model through the same kernel, so at the truth the residuals stay within 0.3 % of
    the channel's range (0.14 %) where the plain model misses the average by 1.9 %, some 16 of
    the averaged beat's noise SDs."""
    from cvfit import solve
    from cvfit.recording import _cubic

    T, h = clean_d3.heart_period, 0.005
    x0 = np.array([clean_d3.truth.initial_state[s] for s in reg.STATES])
    p = reg.vector({**clean_d3.truth.parameters})
    fine = np.arange(0, T, 1e-4)
    q = np.asarray(solve.beat(jnp.asarray(x0), jnp.asarray(p), jnp.asarray(fine),
                              solve.SolverOptions(rtol=1e-10, atol=1e-10)).ys)[:, model.OUTPUT_INDEX["Q_mi"]]
    phi = np.arange(100) / 100
    rng = np.random.default_rng(0)
    beats = []
    for off in rng.uniform(0, h, 400):
        ts = np.arange(-3 * h, T + 3 * h, h) + off
        beats.append(_cubic(ts, np.interp(ts % T, fine, q, period=T), phi * T)[0])
    avg = np.mean(beats, axis=0)
    rng_q = np.ptp(avg)
    for resampled, bound in ((h, 0.003), (None, None)):
        d = clean_d3.model_dump(mode="python")
        d["channels"]["Q_mi"].update(t=list(phi * T), values=list(avg), resampled_s=resampled)
        pat = Patient.model_validate(d)
        pr, _ = B.build_problem(pat, PAPER.model_copy(update={"weights": "range", **TIGHT}))
        r = np.asarray(jax.jit(P.residuals)(jnp.asarray(B.truth_point(pat, pr)), pr))
        rq = r[B.channel_slices(pat)["Q_mi"]] * float(pr.scale[list(pat.channels).index("Q_mi")]) / rng_q
        if bound is not None:
            assert np.abs(rq).max() < bound, np.abs(rq).max()
        else:
            assert np.abs(rq).max() > 0.015, np.abs(rq).max()
