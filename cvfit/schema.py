"""File formats at the edge of cvfit: case files and patient files (pydantic v2).

A **case file** describes a synthetic patient to generate: parameter overrides of the
registry's nominal values, the heart period, and an initial guess of the 14 states for the
periodic-steady-state search.

A **patient file** is what ``cvfit synth`` writes and ``cvfit estimate`` reads: measured
channels (unit, sample times, values) over one heart period, scalar measurements, parameters
known for this patient (e.g. a valve opening fraction from echo), and -- for synthetic data
only -- a ``truth`` block with the generating parameters.

Every validation error names the field; :func:`load` turns pydantic's errors into one line.
Parsing is strict: no coercion (``"1.0"`` or ``true`` is not a number), no duplicate keys, no
NaN or Infinity, files of at most :data:`MAX_BYTES`; every registry name and bound is checked
where the file is read.
"""

from __future__ import annotations

import json
import math
import re
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from . import registry as reg

#: Channels a patient file may carry: name -> unit. Arterial pressure is the systemic
#: artery pressure P_SAT of the model (sec. 2.2.2 and table 3).
CHANNEL_UNITS: dict[str, str] = {
    "P_SAT": "mmHg",
    "V_lv": "mL", "V_la": "mL", "V_rv": "mL", "V_ra": "mL",
    "Q_ao": "mL/s", "Q_mi": "mL/s", "Q_po": "mL/s", "Q_ti": "mL/s",
    "P_lv": "mmHg",
}

#: The study's datasets (table 3).
DATASETS: dict[str, tuple[str, ...]] = {
    "D1": ("P_SAT", "V_la", "V_lv", "V_ra", "V_rv"),
    "D2": ("P_SAT", "Q_ao", "Q_mi", "Q_po", "Q_ti"),
    "D3": ("P_SAT", "V_la", "V_lv", "V_ra", "V_rv", "Q_ao", "Q_mi", "Q_po", "Q_ti"),
}

#: Scalar measurements a patient file may carry (name -> unit, meaning). They stand in for
#: channels that a dataset lacks when the initial state is built (sec. 2.2.2).
SCALARS: dict[str, tuple[str, str]] = {
    "EDV_lv": ("mL", "LV end-diastolic volume = V_lv at t = 0 (onset of ventricular systole)"),
    "EDV_rv": ("mL", "RV end-diastolic volume = V_rv at t = 0"),
    "V_la_ed": ("mL", "LA volume at ventricular end-diastole (t = 0)"),
    "V_ra_ed": ("mL", "RA volume at ventricular end-diastole (t = 0)"),
    "SV_lv": ("mL", "LV forward stroke volume (Doppler: integral of aortic flow over a beat)"),
    "SV_rv": ("mL", "RV forward stroke volume (integral of pulmonary flow over a beat)"),
}

#: Admissible measured values per unit: a sample outside is a unit or entry error, not physiology.
VALUE_LIMITS: dict[str, tuple[float, float]] = {"mmHg": (-50.0, 400.0), "mL": (0.0, 1000.0),
                                                "mL/s": (-5000.0, 5000.0)}
#: A stated noise SD below this share of its channel's range is finer than the solver resolves.
MIN_NOISE_SHARE = 1e-4
#: The largest gap between samples, the wrap from the last to the first included, as a share of
#: the heart period: the channel must cover the beat.
MAX_GAP_SHARE = 0.25
#: The largest file read (patient or case): a beat at 1 kHz on ten channels is about 1 MB.
MAX_BYTES = 32 << 20

PATIENT_FORMAT = "cvfit.patient/1"
CASE_FORMAT = "cvfit.case/1"


class InputError(ValueError):
    """Bad user input: the message is one line that names the field and the problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def _finite(name: str, values) -> None:
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ValueError(f"{name}[{i}] is not finite ({v})")


class Channel(_Strict):
    """One measured waveform over one heart period."""

    unit: str = Field(description="unit of `values`; must be the channel's unit (see CHANNEL_UNITS)")
    t: list[float] = Field(min_length=2, description="sample times [s], strictly increasing, in [0, heart_period)")
    values: list[float] = Field(min_length=2, description="measured values, one per sample time")
    noise_sd: float | None = Field(default=None, gt=0, description="measurement noise SD, in `unit` (optional)")
    resampled_s: float | None = Field(
        default=None, gt=0, description="the sample interval [s, on this file's time axis] of the recorded beats "
                                        "that cvfit import resampled by cubic convolution and averaged into these "
                                        "values: the fit compares the model smoothed the same way")

    @model_validator(mode="after")
    def _check(self):
        _finite("t", self.t)
        _finite("values", self.values)
        if len(self.t) != len(self.values):
            raise ValueError(f"t has {len(self.t)} samples but values has {len(self.values)}")
        if any(b <= a for a, b in zip(self.t, self.t[1:])):
            raise ValueError("t must be strictly increasing")
        if self.t[0] < 0:
            raise ValueError(f"t[0] = {self.t[0]} is negative")
        if self.unit in VALUE_LIMITS:
            lo, hi = VALUE_LIMITS[self.unit]
            for i, v in enumerate(self.values):
                if not lo <= v <= hi:
                    raise ValueError(f"values[{i}]: {v:g} {self.unit} is outside [{lo:g}, {hi:g}] {self.unit}")
            if self.noise_sd is not None:
                floor = MIN_NOISE_SHARE * (max(self.values) - min(self.values))
                if self.noise_sd < floor:
                    raise ValueError(f"noise_sd: {self.noise_sd:g} {self.unit} is below {MIN_NOISE_SHARE:g} of "
                                     f"the channel's range ({floor:g} {self.unit})")
                if self.noise_sd > hi - lo:
                    raise ValueError(f"noise_sd: {self.noise_sd:g} {self.unit} is wider than any admissible "
                                     f"signal ({hi - lo:g} {self.unit})")
        return self


class Truth(_Strict):
    """What generated a synthetic patient file (absent for real measurements)."""

    case: str
    dataset: str
    seed: int | None = None
    noise: bool
    parameters: dict[str, float] = Field(description="the full parameter vector, registry names")
    initial_state: dict[str, float] = Field(description="the periodic steady state at t = 0")
    beats_to_steady_state: int = Field(ge=0)
    physiology: dict[str, float] = Field(description="noise-free summary: SV, EF, pressures, CO")

    @field_validator("parameters")
    @classmethod
    def _params(cls, v):
        missing = [n for n in reg.NAMES if n not in v and n not in reg.EXTENSIONS]
        if missing:
            raise ValueError(f"missing parameter(s) {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}: "
                             "the truth is the full parameter vector")
        _check_parameters({n: x for n, x in v.items() if n != "T"})
        return {**v, **{n: reg.BY_NAME[n].nominal for n in reg.EXTENSIONS if n not in v}}

    @field_validator("initial_state")
    @classmethod
    def _state(cls, v):
        return _check_state(v)


class RecordedFile(_Strict):
    """One recording a patient file was imported from (``cvfit import``)."""

    file: str
    channels: list[str]
    rate_hz: float = Field(gt=0)
    beats_found: int = Field(ge=0)
    beats_used: int = Field(ge=0)
    rejected_rr: int = Field(ge=0, description="beats rejected as ectopic (RR interval)")
    rejected_shape: int = Field(ge=0, description="beats rejected as outliers (shape)")
    heart_period_s: float = Field(gt=0, description="median RR interval of the beats used")
    alignment: str = Field(description="how t = 0 (the onset of ventricular systole) was found")
    timing_sd_s: float = Field(ge=0, description="SD of the averaged beat's t = 0: ECG beats, one R time's SD about "
                                                 "the others over sqrt(beats); a landmark, the spread of the "
                                                 "pre-ejection period")


class Recording(_Strict):
    """Where an imported patient file's beat came from."""

    files: list[RecordedFile]
    noise_sd: dict[str, str] = Field(description="channel -> how its noise_sd was found (or that it was not)")
    sample_noise_sd: dict[str, float] = Field(
        default_factory=dict, description="channel -> a recorded sample's noise SD, from the beats' scatter")


class Patient(_Strict):
    """A patient file: measurements of one heartbeat (``format`` = cvfit.patient/1)."""

    format: Literal["cvfit.patient/1"]
    id: str = Field(default="patient", min_length=1)
    heart_period: float = Field(gt=0.2, le=3.0, description="heart period T [s] (60 / heart rate)")
    channels: dict[str, Channel] = Field(min_length=1)
    scalars: dict[str, float] = Field(default_factory=dict, description="scalar measurements, see SCALARS")
    scalar_noise_sd: dict[str, float] = Field(
        default_factory=dict, description="measurement SD of scalars (same units), optional; used for intervals and, "
                                        "with every channel's noise_sd, to weigh a volume scalar as data when the "
                                        "initial volumes are estimated")
    known_parameters: dict[str, float] = Field(
        default_factory=dict, description="parameters known for this patient (registry names), fixed in fits")
    truth: Truth | None = None
    recording: Recording | None = Field(default=None, description="the recordings it was imported from")

    @field_validator("channels")
    @classmethod
    def _channels(cls, v: dict[str, Channel]):
        for name, ch in v.items():
            if name not in CHANNEL_UNITS:
                raise ValueError(f"unknown channel {name!r}; known: {', '.join(CHANNEL_UNITS)}")
            if ch.unit != CHANNEL_UNITS[name]:
                raise ValueError(f"{name}.unit is {ch.unit!r}, expected {CHANNEL_UNITS[name]!r}")
            if name[0] == "V" and min(ch.values) <= 0:
                raise ValueError(f"{name}.values must be > 0 (a volume)")
        return v

    @field_validator("scalars", "scalar_noise_sd")
    @classmethod
    def _scalars(cls, v: dict[str, float], info):
        """Known scalar names; values positive and admissible for their unit; an SD between
        MIN_NOISE_SHARE of the unit's admissible span and the whole span (as for channels)."""
        for name, val in v.items():
            if name not in SCALARS:
                raise ValueError(f"unknown scalar {name!r}; known: {', '.join(SCALARS)}")
            if not math.isfinite(val) or val <= 0:
                raise ValueError(f"{name} must be a finite positive number, got {val}")
            unit = SCALARS[name][0]
            lo, hi = VALUE_LIMITS[unit]
            if info.field_name == "scalars" and val > hi:
                raise ValueError(f"{name}: {val:g} {unit} is outside [{lo:g}, {hi:g}] {unit}")
            if info.field_name == "scalar_noise_sd" and not MIN_NOISE_SHARE * (hi - lo) <= val <= hi - lo:
                raise ValueError(f"{name}: {val:g} {unit} is outside [{MIN_NOISE_SHARE * (hi - lo):g}, {hi - lo:g}] "
                                 f"{unit} ({MIN_NOISE_SHARE:g} of the admissible span to all of it)")
        return v

    @field_validator("known_parameters")
    @classmethod
    def _known(cls, v: dict[str, float]):
        return _check_parameters(v)

    @model_validator(mode="after")
    def _times(self):
        T = self.heart_period
        for name, ch in self.channels.items():
            if ch.t[-1] >= T:
                raise ValueError(
                    f"channels.{name}.t: last sample {ch.t[-1]} s is not inside one heart period "
                    f"(heart_period = {T} s)")
            if ch.resampled_s is not None and ch.resampled_s > T / 8:
                raise ValueError(f"channels.{name}.resampled_s: {ch.resampled_s:g} s is more than an eighth of the "
                                 f"{T:g} s beat")
            gaps = [b - a for a, b in zip(ch.t, ch.t[1:])] + [T - ch.t[-1] + ch.t[0]]
            if max(gaps) > MAX_GAP_SHARE * T:
                raise ValueError(
                    f"channels.{name}.t: the samples leave {max(gaps):.3g} s of the {T:g} s beat unmeasured; "
                    f"at most {MAX_GAP_SHARE:.0%} of it may lie between two samples (the last and first included)")
        return self


_ORDERED = (("T1_frac", "T2_frac"),)  # end of systole before the end of relaxation (eq. 4)


def _check_parameters(v: dict[str, float], allow_t: bool = False) -> dict[str, float]:
    """Registry names inside their admissible range (:func:`cvfit.registry.admissible`), and the
    activation's timing in order (the nominal value for the one not given)."""
    for name, val in v.items():
        if name not in reg.BY_NAME:
            raise ValueError(f"unknown parameter {name!r}")
        if name == "T" and not allow_t:
            raise ValueError("T is set by heart_period, not as a parameter")
        lo, hi = reg.admissible(name)
        if not lo <= val <= hi:
            raise ValueError(f"{name}: {val:g} is outside its range [{lo:g}, {hi:g}] (cvfit parameters)")
    for a, b in _ORDERED:
        if a in v or b in v:
            va, vb = v.get(a, reg.BY_NAME[a].nominal), v.get(b, reg.BY_NAME[b].nominal)
            if not va < vb:
                raise ValueError(f"{a} ({va:g}) must be below {b} ({vb:g})")
    return v


def _check_state(v: dict[str, float]) -> dict[str, float]:
    missing = [s for s in reg.STATES if s not in v]
    extra = [s for s in v if s not in reg.STATES]
    if extra:
        raise ValueError(f"unknown state {extra[0]!r}; states: {', '.join(reg.STATES)}")
    if missing:
        raise ValueError(f"missing state(s) {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
    for s, val in v.items():
        if s.startswith("V") and val <= 0:
            raise ValueError(f"{s}: {val:g} must be > 0 (a volume)")
        lo, hi = VALUE_LIMITS[reg.STATE_UNITS[s]]
        if not lo <= val <= hi:
            raise ValueError(f"{s}: {val:g} {reg.STATE_UNITS[s]} is outside [{lo:g}, {hi:g}]")
    return v


class Case(_Strict):
    """A case file: a synthetic patient to generate (``format`` = cvfit.case/1)."""

    format: Literal["cvfit.case/1"]
    name: str = Field(min_length=1)
    description: str = ""
    heart_period: float = Field(default=1.0, gt=0.2, le=3.0, description="heart period T [s]")
    parameters: dict[str, float] = Field(
        default_factory=dict, description="overrides of the registry's nominal values")
    known_parameters: list[str] = Field(
        default_factory=list,
        description="parameters a clinician would measure for this patient (written to the patient file)")
    initial_state: dict[str, float] = Field(description="initial guess of the 14 states for the steady-state search")

    @field_validator("parameters")
    @classmethod
    def _params(cls, v):
        return _check_parameters(v)

    @field_validator("known_parameters")
    @classmethod
    def _known(cls, v):
        for n in v:
            if n not in reg.BY_NAME:
                raise ValueError(f"unknown parameter {n!r}")
        return v

    @field_validator("initial_state")
    @classmethod
    def _state(cls, v):
        return _check_state(v)

    def parameter_vector(self) -> np.ndarray:
        return reg.vector({**self.parameters, "T": self.heart_period})

    def state_vector(self) -> np.ndarray:
        return np.array([self.initial_state[s] for s in reg.STATES], dtype=np.float64)


def validation_line(err: ValidationError, what: str) -> str:
    """A model's first validation error as one line: ``field.path: message`` (``what``: the file's kind)."""
    e = err.errors()[0]
    loc = printable(".".join(str(x) for x in e["loc"]), 120)  # a key may hold any character
    msg = e["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        msg = msg.removeprefix(prefix)
    msg = printable(msg)
    head = _SUBFIELD.match(msg)
    if head and loc:  # a validator naming a field inside its own: "values[3]: ..." -> loc.values[3]
        loc, msg = f"{loc}.{head.group(1)}", msg[head.end():]
    more = f" (and {err.error_count() - 1} more problem(s))" if err.error_count() > 1 else ""
    return f"{what}: {loc}: {msg}{more}" if loc else f"{what}: {msg}{more}"


_SUBFIELD = re.compile(r"([A-Za-z_]\w*(?:\[\d+\])?): ")


def printable(text: str, limit: int = 300) -> str:
    """``text`` on one line: control characters escaped, at most ``limit`` characters."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[:limit] + " ..."


class _Refused(ValueError):
    """JSON that parses but that cvfit does not read (raised inside json.loads's hooks)."""


def _pairs(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _Refused(f"duplicate key {printable(repr(k), 60)}")
        out[k] = v
    return out


def _constant(name):
    raise _Refused(f"{name} is not a number (JSON has no NaN or Infinity)")


def _float(s):
    v = float(s)
    if not math.isfinite(v):
        raise _Refused(f"{printable(s, 40)} is too large to be a number")
    return v


def _int(s):
    if len(s.lstrip("-")) > 300:
        raise _Refused(f"an integer of {len(s.lstrip('-'))} digits")
    return int(s)


def parse(model: type[BaseModel], text: str, what: str):
    """Parse JSON ``text`` as ``model``; raise :class:`InputError` with a one-line message."""
    try:
        data = json.loads(text, object_pairs_hook=_pairs, parse_constant=_constant, parse_float=_float,
                          parse_int=_int)
    except json.JSONDecodeError as e:
        raise InputError(f"{what}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except _Refused as e:
        raise InputError(f"{what}: {e}") from None
    except RecursionError:
        raise InputError(f"{what}: nested too deeply to be a {model.__name__.lower()} file") from None
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise InputError(validation_line(e, what)) from None
    except RecursionError:
        raise InputError(f"{what}: nested too deeply to be a {model.__name__.lower()} file") from None


def read_text(source: str, stdin=None) -> tuple[str, str]:
    """Text of ``source`` (a path, or ``-`` for standard input) and a name for messages."""
    import sys

    if source == "-":
        stream = stdin or sys.stdin
        name = "<stdin>"
        data = getattr(stream, "buffer", stream).read(MAX_BYTES + 1)
    else:
        name = source
        try:
            with open(source, "rb") as f:
                data = f.read(MAX_BYTES + 1)
        except FileNotFoundError:
            raise InputError(f"{source}: no such file") from None
        except IsADirectoryError:
            raise InputError(f"{source}: is a directory, not a file") from None
        except OSError as e:
            raise InputError(f"{source}: cannot read ({e.strerror or e.__class__.__name__})") from None
    if len(data) > MAX_BYTES:
        raise InputError(f"{name}: larger than {MAX_BYTES >> 20} MiB, not a patient or case file")
    if isinstance(data, str):
        return data, name
    try:
        return data.decode("utf-8"), name
    except UnicodeDecodeError as e:
        raise InputError(f"{name}: not UTF-8 text (byte {e.start})") from None


def load(model: type[BaseModel], source: str):
    text, name = read_text(source)
    return parse(model, text, name)


def load_patient(source: str) -> "Patient":
    """A patient file by path (``-``: standard input)."""
    return load(Patient, source)


def bundled_cases() -> dict[str, str]:
    """Bundled case name -> JSON text."""
    out = {}
    for f in resources.files("cvfit.cases").iterdir():
        if f.name.endswith(".json"):
            out[f.name[:-5]] = f.read_text()
    return out


def load_case(case: str) -> Case:
    """A bundled case by name, or a case file by path."""
    cases = bundled_cases()
    if case in cases:
        return parse(Case, cases[case], f"case {case}")
    if Path(case).exists() or case.endswith(".json") or "/" in case:
        return load(Case, case)
    raise InputError(f"case: unknown case {case!r}; bundled cases: {', '.join(sorted(cases))}, or give a case file path")


def json_schema(which: str) -> dict[str, Any]:
    models = {"patient": Patient, "case": Case}
    if which == "result":
        from .estimator import EstimateResult

        models["result"] = EstimateResult
    if which not in models:
        raise InputError(f"schema: unknown format {which!r}; choose one of: patient, case, result")
    return models[which].model_json_schema()
