"""Property-based mutations of valid patient and case files against the CLI's contract: exit 0
with a complete result, or exit 2 with one line naming the field and no file, or exit 1 with one
line; never a traceback, never a partial file.

The fast tier runs a few dozen cases; ``pytest -m slow`` runs :data:`SLOW_EXAMPLES` more.
Fits that a mutation leaves valid run on a tiny budget (``--max-iterations 1``)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from cvfit.cli import app
from cvfit.estimator import EstimateResult
from cvfit.schema import bundled_cases

runner = CliRunner()
FAST_EXAMPLES = 9
SLOW_EXAMPLES = int(os.environ.get("CVFIT_FUZZ_EXAMPLES", 2000))

_PATIENT = json.loads((Path(__file__).parents[1] / "cases" / "patients" / "healthy_D2_seed0.json").read_text())
_CASE = json.loads(bundled_cases()["healthy"])

#: Text with rich markup, control characters, quotes and non-ASCII letters.
NASTY = st.lists(st.sampled_from(list("[]/\\bold red x:.'\"\x00\x07\x1b\n\té€") + ["[/]", "[bold]", "[/x]"]),
                 max_size=8).map("".join)
#: Values of the wrong type or out of any range; the RAW ones are written into the text itself.
#: A fresh copy each draw: a shared [] or {} mutated by one example changed what the next drew
#: (Hypothesis: FlakyStrategyDefinition in the long fuzz).
ODD = st.one_of(st.sampled_from(["1.0", "", True, False, None, [], {}, [1.0], {"a": 1}]).map(
    lambda v: json.loads(json.dumps(v))), NASTY)
NUMBERS = st.sampled_from([0, -1, 1e-300, -1e-300, 1e300, -1e308, 1e308, 10**30, 2.5, 0.5, 0.999, 5000.0, -0.0])
#: auto (noise weights: the guards run, ~5 s a valid file) or range (the fit alone, ~0.7 s).
WEIGHTS = st.sampled_from(["auto", "range"])
RAW = ["NaN", "Infinity", "-Infinity", "1e400", "1" + "0" * 400]


def _paths(d, path=()):
    """Every place in ``d`` a mutation can touch (lists: the first, the second, a middle, the last)."""
    yield path
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, path + (k,))
    elif isinstance(d, list) and d:
        for i in sorted({0, min(1, len(d) - 1), len(d) // 2, len(d) - 1}):
            yield from _paths(d[i], path + (i,))


def _parent(d, path):
    for k in path[:-1]:
        d = d[k]
    return d


class _Raw(str):
    """A token written verbatim into the JSON text."""


def _dumps(obj, dup=None) -> str:
    """JSON of ``obj``; ``_Raw`` values verbatim; ``dup`` = (dict path, key): that key written twice."""
    def enc(o, path):
        if isinstance(o, _Raw):
            return str(o)
        if isinstance(o, dict):
            items = [f"{json.dumps(k)}: {enc(v, path + (k,))}" for k, v in o.items()]
            if dup is not None and dup[0] == path and dup[1] in o:
                items.append(f"{json.dumps(dup[1])}: {enc(o[dup[1]], path)}")
            return "{" + ", ".join(items) + "}"
        if isinstance(o, list):
            return "[" + ", ".join(enc(v, path + (i,)) for i, v in enumerate(o)) + "]"
        return json.dumps(o)
    return enc(obj, ())


@st.composite
def mutated(draw, base: dict) -> str:
    d = json.loads(json.dumps(base))
    dup = None
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        path = draw(st.sampled_from(paths))
        parent, key = _parent(d, path), path[-1]
        value = parent[key]
        kind = draw(st.sampled_from(["drop", "type", "number", "raw", "duplicate", "reorder", "truncate",
                                     "oversize", "text", "rename", "add", "scale"]))
        if kind == "drop":
            del parent[key]
        elif kind == "type":
            parent[key] = draw(ODD)
        elif kind == "number":
            parent[key] = draw(NUMBERS)
        elif kind == "raw":
            parent[key] = _Raw(draw(st.sampled_from(RAW)))
        elif kind == "duplicate" and isinstance(parent, dict):
            dup = (path[:-1], key)
        elif kind == "reorder" and isinstance(value, list):
            parent[key] = value[::-1] if draw(st.booleans()) else draw(st.permutations(value))
        elif kind == "truncate" and isinstance(value, list):
            parent[key] = value[:draw(st.integers(0, len(value)))]
        elif kind == "oversize" and isinstance(value, (list, str)):
            parent[key] = value * draw(st.integers(2, 200))
        elif kind == "text":
            parent[key] = draw(NASTY)
        elif kind == "rename" and isinstance(parent, dict):
            parent[draw(NASTY)] = parent.pop(key)
        elif kind == "add" and isinstance(value, dict):
            value[draw(NASTY)] = draw(st.one_of(ODD, NUMBERS))
        elif kind == "scale" and isinstance(value, (int, float)) and not isinstance(value, bool):
            parent[key] = value * draw(st.sampled_from([0.5, 0.9, 1.1, 2.0, -1.0]))
    return _dumps(d, dup)


def check_contract(r, out, what: str):
    """The CLI's contract on one run (``out``: the output file)."""
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exception is None or isinstance(r.exception, SystemExit), (what, repr(r.exception))
    assert "Traceback" not in r.output, what
    if r.exit_code == 0:
        assert out.exists(), what
        text = out.read_text()
        if what == "estimate":
            res = EstimateResult.model_validate_json(text)
            assert math.isfinite(res.cost) and all(math.isfinite(v) for v in res.elastances.values())
        else:
            json.loads(text)
        return "ok"
    assert r.exit_code in (1, 2), (r.exit_code, r.stderr)
    assert len(err) == 1 and err[0].startswith("error: "), r.stderr
    assert "internal error" not in err[0], err[0]
    assert not out.exists(), what
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "a temporary file is left"
    if r.exit_code == 2:
        assert ": " in err[0].removeprefix("error: "), err[0]  # where, then what
    return r.exit_code


def _estimate(tmp_path_factory, text: str, weights: str):
    d = tmp_path_factory.mktemp("fuzz")
    f = d / "patient.json"
    f.write_text(text)
    out = d / "result.json"
    r = runner.invoke(app, ["estimate", str(f), "-o", str(out), "--max-iterations", "1", "--valve-check", "report",
                            "--weights", weights])
    event(f"estimate: exit {r.exit_code}")
    return check_contract(r, out, "estimate")


def _synth(tmp_path_factory, text: str):
    d = tmp_path_factory.mktemp("fuzz")
    f = d / "case.json"
    f.write_text(text)
    out = d / "patient.json"
    r = runner.invoke(app, ["synth", str(f), "-d", "D2", "-o", str(out)])
    event(f"synth: exit {r.exit_code}")
    return check_contract(r, out, "synth")


_SETTINGS = dict(deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                        HealthCheck.data_too_large])


@settings(max_examples=FAST_EXAMPLES, **_SETTINGS)
@given(text=mutated(_PATIENT), weights=st.just("range"))  # the guards' solves are the slow tier's
def test_fuzz_patient_files(tmp_path_factory, text, weights):
    _estimate(tmp_path_factory, text, weights)


@settings(max_examples=FAST_EXAMPLES // 3, **_SETTINGS)
@given(text=mutated(_CASE))
def test_fuzz_case_files(tmp_path_factory, text):
    _synth(tmp_path_factory, text)


@pytest.mark.slow
@settings(max_examples=SLOW_EXAMPLES, **{**_SETTINGS, "derandomize": False})
@given(text=mutated(_PATIENT), weights=WEIGHTS)
def test_fuzz_patient_files_long(tmp_path_factory, text, weights):
    _estimate(tmp_path_factory, text, weights)


@pytest.mark.slow
@settings(max_examples=SLOW_EXAMPLES // 10, **{**_SETTINGS, "derandomize": False})
@given(text=mutated(_CASE))
def test_fuzz_case_files_long(tmp_path_factory, text):
    _synth(tmp_path_factory, text)


def _recording_csv() -> str:
    """A small recording (pressure and ECG at 250 Hz, 4 beats) as CSV text."""
    import io

    import numpy as np

    from cvfit.synth import ecg_wave

    t = np.arange(0, 4.2, 0.004)
    r = 0.1 + np.arange(5) * 1.0
    p = 90 + 30 * np.clip(np.sin(2 * np.pi * ((t - 0.1) % 1.0) / 0.6), 0, None)
    e = ecg_wave(t, r, np.ones(5))
    buf = io.StringIO()
    buf.write('"t [s]","P_SAT [mmHg]","ECG [mV]"\n')
    for row in zip(t, p, e):
        buf.write(",".join(f"{x:.6g}" for x in row) + "\n")
    return buf.getvalue()


_CSV = _recording_csv()


@st.composite
def mutated_csv(draw) -> str:
    """The recording's text with a cell, a header or a line replaced, removed or cut."""
    lines = _CSV.splitlines()
    kind = draw(st.sampled_from(["cell", "header", "drop", "cut", "noise"]))
    if kind == "header":
        cols = lines[0].split(",")
        cols[draw(st.integers(0, 2))] = draw(st.sampled_from(['"t"', '"P_SAT [kPa]"', '"P_SAT [furlong]"', '"X [mmHg]"',
                                                              '"ECG"', '"P_SAT"', '""', '"t [ms]"', '"P_SAT [mL]"'])
                                           | NASTY.map(json.dumps))
        lines[0] = ",".join(cols)
    elif kind == "cell":
        i = draw(st.integers(1, len(lines) - 1))
        cells = lines[i].split(",")
        cells[draw(st.integers(0, 2))] = draw(st.sampled_from(["", "nan", "x", "1e400", "-1e308", "inf", "0", "'"]))
        lines[i] = ",".join(cells)
    elif kind == "drop":
        i = draw(st.integers(1, len(lines) - 1))
        del lines[i:i + draw(st.integers(1, 400))]
    elif kind == "cut":
        lines = lines[:draw(st.integers(0, len(lines)))]
    else:
        i = draw(st.integers(1, len(lines) - 1))
        lines[i] = draw(NASTY)
    return "\n".join(lines) + "\n"


def _import(tmp_path_factory, text: str):
    d = tmp_path_factory.mktemp("fuzz")
    f = d / "rec.csv"
    f.write_text(text)
    out = d / "patient.json"
    r = runner.invoke(app, ["import", str(f), "-o", str(out), "-q"])
    event(f"import: exit {r.exit_code}")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code in (0, 2), (r.exit_code, r.stderr, r.exception)
    assert "Traceback" not in r.output
    if r.exit_code == 0:
        from cvfit.schema import Patient

        Patient.model_validate_json(out.read_text())
    else:
        assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
        assert not out.exists()


@settings(max_examples=FAST_EXAMPLES, **_SETTINGS)
@given(text=mutated_csv())
def test_fuzz_recordings(tmp_path_factory, text):
    _import(tmp_path_factory, text)


@pytest.mark.slow
@settings(max_examples=SLOW_EXAMPLES // 10, **{**_SETTINGS, "derandomize": False})
@given(text=mutated_csv())
def test_fuzz_recordings_long(tmp_path_factory, text):
    _import(tmp_path_factory, text)
