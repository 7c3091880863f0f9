"""cvfit sensitivity: indices against finite differences, the subset rule, the command."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from typer.testing import CliRunner

import cvfit
from cvfit import indices as S
from cvfit.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def healthy_ad(steady):
    case, p, ts, ss = steady("healthy")
    return S.ad_indices(ss.x0, p, ts)


@pytest.mark.slow
def test_ad_indices_match_finite_differences(steady, healthy_ad):
    case, p, ts, ss = steady("healthy")
    ad, fd = healthy_ad, S.fd_indices(ss.x0, p, ts)
    for i, n in enumerate(ad.names):
        for a, f, q in ((ad.SP_P[i], fd.SP_P[i], "P"), (ad.SP_V[i], fd.SP_V[i], "V")):
            if a > 0.1:
                assert a == pytest.approx(f, rel=0.01), f"SP_{q} of {n}: AD {a:.4f} vs FD {f:.4f}"


def test_percentages_sum_to_100_and_series_resistances_alias(healthy_ad):
    ad = healthy_ad
    assert ad.SP_P.sum() == pytest.approx(100.0) and ad.SP_V.sum() == pytest.approx(100.0)
    assert len(ad.names) == 32
    groups = {frozenset(g) for g in ad.aliases}
    assert groups == {frozenset({"R_SAT", "R_SAR", "R_SCP"}), frozenset({"R_PAT", "R_PAR", "R_PCP"})}
    # E_lv_d dominates both, as in the study
    assert ad.names[int(np.argmax(ad.SP_P))] == "E_lv_d" and ad.names[int(np.argmax(ad.SP_V))] == "E_lv_d"


def test_subset_on_hand_made_vectors():
    names = ["a", "b", "c", "d", "e"]
    # pressure is explained by a, volume by b: both are needed, nothing else
    sp_p = np.array([95.0, 4.5, 0.3, 0.1, 0.1])
    sp_v = np.array([4.5, 95.0, 0.2, 0.2, 0.1])
    sub = S.select_subset(names, sp_p, sp_v, 0.99)
    assert set(sub.names) == {"a", "b"} and sub.share_P == pytest.approx(99.5)
    # at 99.9 % c must join (P 99.8 without it), and d too (V 99.7 + 0.2)
    assert set(S.select_subset(names, sp_p, sp_v, 0.999).names) == {"a", "b", "c", "d"}
    # threshold 1.0 keeps everything with a non-zero share
    assert set(S.select_subset(names, sp_p, sp_v, 1.0).names) == set(names)
    with pytest.raises(ValueError):
        S.select_subset(names, sp_p, sp_v, 0.0)


def test_subset_is_the_smallest_by_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = 9
        p = rng.dirichlet(np.full(n, 0.3)) * 100
        v = rng.dirichlet(np.full(n, 0.3)) * 100
        names = [str(i) for i in range(n)]
        sub = S.select_subset(names, p, v, 0.95)
        best = min(
            (c for m in range(1, n + 1) for c in itertools.combinations(range(n), m)
             if p[list(c)].sum() >= 95 - 1e-9 and v[list(c)].sum() >= 95 - 1e-9),
            key=len,
        )
        assert len(sub.names) == len(best)
        assert sub.share_P >= 95 - 1e-9 and sub.share_V >= 95 - 1e-9


def test_alias_groups_count_once():
    names = ["a", "r1", "r2", "c"]
    sp_p = np.array([60.0, 19.5, 19.5, 1.0])
    sp_v = np.array([60.0, 19.5, 19.5, 1.0])
    sub = S.select_subset(names, sp_p, sp_v, 0.98, aliases=(("r1", "r2"),))
    assert set(sub.names) == {"a", "r1"} and sub.share_P == pytest.approx(99.0)
    assert sub.merged == (("r1", "r2"),)
    # and the groups are found from collinear sensitivities
    d = np.random.default_rng(0).normal(size=(50, 4, 3))
    d[:, 2, :] = 2.5 * d[:, 1, :]
    assert S.alias_groups(names, d) == (("r1", "r2"),)


def test_command_json_plot_and_patient_input(tmp_path):
    pat = tmp_path / "p.json"
    r = runner.invoke(app, ["synth", "mitral_regurgitation", "--dataset", "D2", "--seed", "0", "-o", str(pat), "-q"])
    assert r.exit_code == 0
    png = tmp_path / "s.png"
    out = tmp_path / "s.json"
    r = runner.invoke(app, ["sensitivity", str(pat), "--mode", "beat", "--plot", str(png), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["source"] == "mitral_regurgitation-D2-seed0" and res["mode"] == "beat"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert abs(sum(row["SP_P_ad"] for row in res["parameters"]) - 100) < 1e-9
    assert res["subset_share_P_percent"] >= 99 and res["subset_share_V_percent"] >= 99
    assert res["estimate_initial_pressures"] == ["P_PVN", "P_SVN", "P_PS"]
    assert res["provenance"]["cvfit"] == cvfit.__version__ and res["provenance"]["x64"] is True
    # the AR_mi_min of the patient's truth is used: regurgitation shows in the analysis point
    assert all(row["name"] != "AR_mi_min" for row in res["parameters"])


@pytest.mark.parametrize("args,needle", [
    (["--method", "xx"], "--method: unknown method 'xx'"),
    (["--mode", "xx"], "--mode: unknown mode 'xx'"),
    (["--threshold", "1.5"], "--threshold: must be in (0, 1]"),
    (["--plot", "a.pdf"], "--plot: a.pdf must end in .png"),
])
def test_bad_options_exit_2(tmp_path, args, needle):
    out = tmp_path / "o.json"
    r = runner.invoke(app, ["sensitivity", "healthy", *args, "-o", str(out), "-q"])
    assert r.exit_code == 2 and needle in r.stderr
    assert not out.exists()
