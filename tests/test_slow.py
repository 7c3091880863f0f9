"""End-to-end estimates (the slow tier: ``pytest -m slow``, run by .ci/run)."""

from __future__ import annotations

import numpy as np
import pytest

import cvfit
from cvfit.estimator import EstimateConfig
from cvfit.schema import load_case
from cvfit.synth import synthesize

pytestmark = pytest.mark.slow


def _ape(res, n):
    return res.row(n).ape_percent


@pytest.mark.parametrize("case,dataset,seed", [("healthy", "D3", 0), ("aortic_stenosis", "D2", 1),
                                               ("mitral_regurgitation", "D2", 0)])
def test_default_estimate_recovers_the_elastances(case, dataset, seed):
    """The default pipeline on noisy files: E_lv_s and E_lv_d within 1 %, at or below the
    truth's cost, the chi-square test passed, the truth inside both 95 % intervals."""
    pat = synthesize(load_case(case), dataset, seed)
    res = cvfit.estimate(pat)
    assert res.cost <= res.cost_at_truth and res.goodness_of_fit.passed, (res.cost, res.cost_at_truth)
    for n in ("E_lv_s", "E_lv_d"):
        row = res.row(n)
        assert row.ape_percent < 1 and row.ci95[0] <= row.truth <= row.ci95[1], row


def test_valve_repair_takes_the_fit_out_of_the_shut_tricuspid_minimum():
    """Mitral regurgitation D2 seed 0: the fit's noise pass ends with the tricuspid shut at t = 0
    (cost ~739 against the truth's ~439); the repair's refit goes below the truth's cost. With the
    repair off, the failed test's rescue has to find it from other starts instead."""
    pat = synthesize(load_case("mitral_regurgitation"), "D2", 0)
    res = cvfit.estimate(pat)
    fit = next(s for s in res.stages if s.name.endswith("(noise weights)"))
    assert fit.cost_after > 1.5 * res.cost_at_truth
    stage = next(s for s in res.stages if s.name == "t = 0 valve repair")
    assert stage.adopted and res.cost < res.cost_at_truth and res.goodness_of_fit.passed
    assert abs(next(v for v in res.valve_check if v.valve == "ti").misfit_sd) < 4
    assert not any(s.name.startswith("rescue") for s in res.stages)
    rep = cvfit.estimate(pat, EstimateConfig(valve_check="report"))
    assert not any(s.name == "t = 0 valve repair" for s in rep.stages)
    assert any(s.name.startswith("rescue") and s.adopted for s in rep.stages)


def test_noise_free_data_recover_the_truth():
    pat = synthesize(load_case("healthy"), "D2", None, noise=False)
    res = cvfit.estimate(pat)
    for n in ("E_lv_s", "E_lv_d"):
        assert _ape(res, n) < 0.05, (n, _ape(res, n))


def test_the_studys_method_from_mid():
    """adam-lbfgs from the middle of the bounds (the study's protocol) reaches the elastances."""
    pat = synthesize(load_case("healthy"), "D2", 0)
    res = cvfit.estimate(pat, EstimateConfig(method="adam-lbfgs", start="mid", params="paper"))
    assert [s.name.split(": ")[1] for s in res.stages[:3]] == [
        "Adam (range weights)", "L-BFGS (range weights)", "Levenberg-Marquardt (range weights)"]
    assert _ape(res, "E_lv_s") < 1 and _ape(res, "E_lv_d") < 1


def test_a_model_that_does_not_describe_the_data_is_reported_and_its_intervals_from_the_residuals():
    """A beat made with the ventricles' activation ending later than the fitted model holds it
    (T1_frac 0.33 against the fixed 0.3): the test fails, the report names a channel and a window,
    the intervals come from the residuals' own variance and correlation (wider than the stated
    noise's), and the search after the failed test is bounded."""
    case = load_case("healthy")
    case = case.model_copy(update={"parameters": {**case.parameters, "T1_frac": 0.33}})
    pat = synthesize(case, "D2", 0)
    res = cvfit.estimate(pat, EstimateConfig(params="paper"))
    assert not res.goodness_of_fit.passed and not res.misfit.described
    s = res.misfit.interval_scale
    assert s == pytest.approx(np.sqrt(res.goodness_of_fit.chi_square / res.goodness_of_fit.dof))
    assert "autocorrelation" in res.noise_model and res.misfit.channels[0].channel in res.misfit.summary
    searches = [st for st in res.stages if st.name in ("release from a bound", "coordinate scan")]
    assert 1 <= len(searches) <= 3 and all(st.iterations <= 15 for st in searches)


def test_profile_on_request():
    pat = synthesize(load_case("healthy"), "D2", 0)
    res = cvfit.estimate(pat, EstimateConfig(profile=("E_lv_s",)))
    row = res.row("E_lv_s")
    assert row.interval == "profile" and row.ci95[0] < row.estimate < row.ci95[1]
    assert row.ci95[0] <= row.truth <= row.ci95[1]
