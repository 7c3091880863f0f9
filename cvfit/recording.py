"""Recordings of many beats to one patient file (``cvfit import``; docs/model.md section 4).

**Reading.** CSV: a time column (``t``, ``time``; seconds unless its header says otherwise) and
value columns headed ``NAME [unit]``; WFDB (``wfdb.rdrecord``: ``p_signal``, ``fs``,
``sig_name``, ``units``). A column is a cvfit channel (``P_SAT``, ``Q_ao``, ``V_lv``, ...) or
``ECG``, after :attr:`ImportConfig.rename`; pint converts every unit to the channel's.

**Beats** (:func:`beat_onsets`). A file with an ECG is cut at its R peaks; one without, at the
upstroke of P_SAT or else Q_ao (the foot by intersecting tangents) less the pre-ejection period
:data:`PRE_EJECTION`; a file with neither is one ECG-gated beat from t = 0 (cine MRI).
**Rejection.** A beat whose RR interval is more than :data:`RR_TOLERANCE` off the file's median
(an ectopic beat and its compensatory pause), or whose shape is more than :data:`SHAPE_FACTOR`
times the median beat-to-median distance away (3 beats or more).
**One beat** (:func:`average`). Beat i on its own phase ``phi = (t - R_i) / RR_i``; each channel
at ``n`` phases (its samples per beat, at most ``samples_per_beat``, by cubic interpolation),
averaged over the accepted beats, placed at ``t = phi T``, T the median accepted RR of the file
with the most accepted beats. The noise SD from the scatter about the mean: its median absolute
value (robust to the few samples at a valve's near-step opening, which resampling smears),
corrected for the interpolation's weights; the phases where the beats disagree beyond it
(:data:`DISAGREE_P`) are left out. Each averaged channel states the sample interval it was
resampled from (``resampled_s``), through which the fit smooths the model as the averaging
smoothed the data.
"""

from __future__ import annotations

import fnmatch
import re
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .schema import (CHANNEL_UNITS, MIN_NOISE_SHARE, PATIENT_FORMAT, SCALARS, InputError, Patient, RecordedFile, Recording,
                     validation_line)

#: Pre-ejection period [s]: onset of ventricular systole to the landmark's foot, in the healthy
#: bundled case (0.089-0.115 s for P_SAT and 0.081-0.096 s for Q_ao over the three cases).
PRE_EJECTION = {"P_SAT": 0.104, "Q_ao": 0.096}
#: The stated timing SD of a landmark's t = 0: the cases' spread of the pre-ejection period.
LANDMARK_TIMING_SD = 0.013
#: A beat is ectopic where its RR interval is off the file's median by more than this share.
RR_TOLERANCE = 0.2
#: A beat is an outlier where its distance to the median beat exceeds this many times the median distance.
SHAPE_FACTOR = 3.0
#: The shortest RR interval an R-peak search admits [s] (200 beats per minute).
MIN_RR = 0.3
ECG = "ECG"
#: A recorded sample beyond this magnitude, in any unit, is an entry error (the patient file's
#: limits then judge the averaged beat in the channel's unit).
MAX_MAGNITUDE = 1e6
_HEADER = re.compile(r"^\s*(?P<name>[^\[\]()]+?)\s*(?:[\[(](?P<unit>[^\[\]()]*)[\])])?\s*$")
_TIME_NAMES = ("t", "time")
#: Units written the WFDB or spreadsheet way that pint spells otherwise.
_ALIASES = {"ml": "mL", "ml/s": "mL/s", "l/min": "L/min", "cc": "mL", "mm hg": "mmHg", "mmhg": "mmHg"}


class ImportConfig(BaseModel):
    """What ``cvfit import`` needs beyond the files; every field has the CLI option's meaning."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    id: str | None = Field(default=None, min_length=1, description="patient id (default: the first file's name)")
    rename: dict[str, str] = Field(default_factory=dict, description="column -> channel (or '-' to drop it)")
    units: dict[str, str] = Field(default_factory=dict, description="column -> unit where the header has none")
    scalars: dict[str, tuple[float, float | None]] = Field(
        default_factory=dict, description="SCALARS name (or ESV_lv, EF_lv) -> (value, SD or None)")
    noise_sd: dict[str, str] = Field(
        default_factory=dict, description="channel pattern -> SD in the channel's unit or 'N%' of its mean |value|")
    cuff: tuple[float, float] | None = Field(default=None, description="cuff (systolic, diastolic) mmHg: P_SAT rescaled")
    samples_per_beat: int = Field(default=100, ge=10, le=1000)
    max_rate_difference: float = Field(default=0.15, gt=0, lt=1, description="largest share by which a file's "
                                       "median RR may differ from that of the file with the most beats")
    min_beats: int = Field(default=1, ge=1, description="accepted beats each multi-beat file must have")
    ecg_delay: float = Field(default=0.0, ge=0, le=0.2, description="R peak to onset of systole [s]")

    @field_validator("noise_sd")
    @classmethod
    def _noise(cls, v):
        for k, s in v.items():
            _noise_spec(s, f"noise_sd.{k}")
        return v

    @field_validator("scalars")
    @classmethod
    def _scalars(cls, v):
        for k in v:
            if k not in SCALARS and k not in ("ESV_lv", "EF_lv"):
                raise ValueError(f"unknown scalar {k!r}; known: {', '.join(SCALARS)}, ESV_lv, EF_lv")
        return v


class Signals(NamedTuple):
    """One recording file in cvfit units."""

    source: str
    t: np.ndarray  # (n,) seconds, strictly increasing
    channels: dict  # name -> (n,) values in CHANNEL_UNITS[name]
    ecg: np.ndarray | None


class Beats(NamedTuple):
    """Where one file's beats start: ``onsets`` (k + 1,) delimit k beats, found in channel ``mark``;
    ``how`` says by what; ``timing_sd`` is one beat's (ECG) or the whole file's (landmark, gating)."""

    onsets: np.ndarray
    mark: str
    how: str
    timing_sd: float
    gated: bool


# -- reading ------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def _units():
    import pint

    return pint.UnitRegistry()


def _noise_spec(s: str, where: str) -> tuple[float, bool]:
    """(value, relative) of an SD given as a number or 'N%'."""
    rel = s.strip().endswith("%")
    try:
        v = float(s.strip().rstrip("%"))
    except ValueError:
        raise ValueError(f"{where}: {s!r} is not a number or a percentage") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{where}: {s!r} must be > 0")
    return (v / 100 if rel else v), rel


def convert(values: np.ndarray, unit: str, to: str, where: str) -> np.ndarray:
    """``values`` in ``unit`` as ``to`` (pint); an unknown or incompatible unit is an InputError."""
    if unit == to:
        return values
    import pint

    u = _units()
    try:
        q = u.Quantity(values, _ALIASES.get(unit.strip().lower(), unit))
        return np.asarray(q.to(_ALIASES.get(to.lower(), to)).magnitude, dtype=float)
    except pint.errors.DimensionalityError:
        raise InputError(f"{where}: unit {unit!r} cannot be converted to {to!r}") from None
    except (pint.errors.UndefinedUnitError, pint.errors.DefinitionSyntaxError, AttributeError, TypeError,
            ValueError, AssertionError):
        raise InputError(f"{where}: unknown unit {unit!r}") from None


def _read_csv(path, name: str) -> tuple[np.ndarray, str, list[tuple[str, str | None, np.ndarray]]]:
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pacsv

    try:
        table = pacsv.read_csv(path, parse_options=pacsv.ParseOptions(newlines_in_values=False))
    except (pa.ArrowInvalid, UnicodeDecodeError) as e:
        raise InputError(f"{name}: not a CSV table ({str(e).splitlines()[0]})") from None
    cols = []
    for head, col in zip(table.column_names, table.columns):
        m = _HEADER.match(head)
        if m is None:
            raise InputError(f"{name}: column header {head!r} is not 'NAME' or 'NAME [unit]'")
        try:
            x = pc.fill_null(col.cast(pa.float64()), float("nan")).to_numpy()
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            raise InputError(f"{name}: column {m['name']}: not numbers") from None
        cols.append((m["name"], m["unit"], x))
    if not cols or cols[0][0].lower() not in _TIME_NAMES:
        raise InputError(f"{name}: the first column must be the time (t or time, in s unless its header says)")
    name, unit, t = cols[0]
    return convert(t, unit or "s", "s", f"{path}: column {name}"), name, cols[1:]


def _read_wfdb(path: Path) -> tuple[np.ndarray, str, list[tuple[str, str | None, np.ndarray]]]:
    import warnings

    with warnings.catch_warnings():  # wfdb's own deprecation warnings (pandas) are not the user's
        warnings.simplefilter("ignore")
        import wfdb

    rec = str(path.with_suffix("")) if path.suffix in (".hea", ".dat") else str(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = wfdb.rdrecord(rec, physical=True)
    except Exception as e:  # noqa: BLE001  (wfdb raises bare Exceptions and ValueErrors on bad headers)
        raise InputError(f"{path}: not a readable WFDB record ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if r.p_signal is None or not r.fs:
        raise InputError(f"{path}: the WFDB record holds no physical signals")
    t = np.arange(r.p_signal.shape[0]) / float(r.fs)
    return t, "t", [(n, u, r.p_signal[:, i].astype(float)) for i, (n, u) in enumerate(zip(r.sig_name, r.units))]


def read(path: str | Path, cfg: ImportConfig) -> Signals:
    """One recording file (``.csv``, ``-`` for CSV on standard input, or a WFDB record: ``.hea``,
    ``.dat`` or its name)."""
    if str(path) == "-":
        import io
        import sys

        t, tname, cols = _read_csv(io.BytesIO(sys.stdin.buffer.read()), "<stdin>")
        return _signals_of("<stdin>", t, tname, cols, cfg)
    path = Path(path)
    if path.suffix.lower() == ".csv":
        t, tname, cols = _read_csv(path, str(path))
    elif path.suffix in (".hea", ".dat") or path.with_suffix(".hea").exists():
        t, tname, cols = _read_wfdb(path)
    else:
        raise InputError(f"{path}: not a .csv file or a WFDB record (.hea)")
    return _signals_of(str(path), t, tname, cols, cfg)


def _signals_of(source: str, t, tname: str, cols, cfg: ImportConfig) -> Signals:
    """The columns read from ``source`` as cvfit channels in their units, and the ECG."""
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError(f"{source}: column {tname}: the times must be numbers, strictly increasing")
    channels, ecg = {}, None
    for raw, unit, x in cols:
        chan = cfg.rename.get(raw, raw)
        where = f"{source}: {chan}"
        if chan == "-":
            continue
        if chan != ECG and chan not in CHANNEL_UNITS:
            raise InputError(f"{source}: column {raw!r} is not a cvfit channel ({', '.join(CHANNEL_UNITS)}) or {ECG}; "
                             f"rename it (--map {raw}=NAME) or drop it (--map {raw}=-)")
        if chan in channels or (chan == ECG and ecg is not None):
            raise InputError(f"{where}: recorded twice in one file")
        bad = ~np.isfinite(x)
        if bad.any():
            i = np.flatnonzero(bad)
            raise InputError(f"{where}: {i.size} samples are not numbers (t = {t[i[0]]:.3f}-{t[i[-1]]:.3f} s); "
                             "cut the recording to a stretch without gaps")
        big = np.abs(x) > MAX_MAGNITUDE
        if big.any():
            raise InputError(f"{where}: a sample of {x[np.argmax(big)]:g} at t = {t[np.argmax(big)]:.3f} s is no "
                             "measurement")
        if np.ptp(x) == 0:
            raise InputError(f"{where}: a flat line (every sample {x[0]:g}): no signal")
        if chan == ECG:
            ecg = x
            continue
        unit = cfg.units.get(raw, unit)
        if not unit:
            raise InputError(f"{where}: no unit (give it in the header, '{raw} [unit]', or by --unit {raw}=UNIT)")
        channels[chan] = convert(x, unit, CHANNEL_UNITS[chan], where)
    if not channels:
        raise InputError(f"{source}: no cvfit channel in the file")
    return Signals(source, t, channels, ecg)


# -- beats --------------------------------------------------------------------------------------


def _refine(y: np.ndarray, t: np.ndarray, i: np.ndarray, half: int) -> np.ndarray:
    """Sub-sample times of the maxima at ``i``: the vertex of the least-squares parabola through
    the ``2 half + 1`` samples about each (the sample itself where the fit is not a maximum)."""
    i = i[(i >= half) & (i < y.size - half)]
    k = np.arange(-half, half + 1)
    out = []
    for j in i:
        c2, c1, _ = np.polyfit(k, y[j + k], 2)
        d = -c1 / (2 * c2) if c2 < 0 else 0.0
        d = float(np.clip(d, -half, half))
        out.append(np.interp(j + d, np.arange(t.size), t))
    return np.array(out)


def _baseline_free(ecg: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The ECG less a 0.6 s running median, flipped where its largest deflection is negative."""
    from scipy.ndimage import median_filter

    fs = 1.0 / float(np.median(np.diff(t)))
    x = ecg - median_filter(ecg, size=max(3, int(0.6 * fs) | 1), mode="nearest")
    return -x if -x.min() > x.max() else x


def r_peaks(ecg: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R-peak times [s]: maxima of the ECG (flipped where its largest deflection is negative, the
    baseline removed by a 0.6 s running median) with prominence >= half the largest and at least
    :data:`MIN_RR` apart (``scipy.signal.find_peaks``), refined between samples by a parabola."""
    from scipy.signal import find_peaks

    fs = 1.0 / float(np.median(np.diff(t)))
    x = _baseline_free(ecg, t)
    i, props = find_peaks(x, distance=max(1, int(MIN_RR * fs)), prominence=0)
    if i.size == 0:
        return i.astype(float)
    i = i[props["prominences"] >= 0.5 * props["prominences"].max()]
    return _align_to_template(x, t, _refine(x, t, i, max(1, int(round(0.005 * fs)))))


def r_peak_sd(ecg: np.ndarray, t: np.ndarray, r: np.ndarray) -> float:
    """SD of one beat's R time about the others': the QRS alignment's residual over its slope,
    ``sd(residual) / |d template / dt|`` (RMS over the beats)."""
    x = _baseline_free(ecg, t)
    dt = float(np.median(np.diff(t)))
    u = np.arange(-QRS_HALF, QRS_HALF + dt / 2, dt)
    r = r[(r + u[0] >= t[0]) & (r + u[-1] <= t[-1])]
    if r.size < 2:
        return 1.0 / (np.sqrt(12) / dt)
    win = np.array([_cubic(t, x, ri + u)[0] for ri in r])
    tmpl = win.mean(axis=0)
    g = np.gradient(tmpl, u)
    res = win - tmpl
    return float(np.sqrt(np.mean(np.sum(res ** 2, axis=1) / (u.size - 1)) / (g @ g)) * np.sqrt(r.size / (r.size - 1)))


#: Half-width of the QRS window that aligns the beats [s].
QRS_HALF = 0.05


def _align_to_template(x: np.ndarray, t: np.ndarray, r: np.ndarray, iterations: int = 3) -> np.ndarray:
    """R times refined by aligning each QRS complex (+-:data:`QRS_HALF`) to the mean complex by
    least squares (Gauss-Newton on the shift), the mean's own peak kept at 0: the whole complex
    times a beat, not three samples at its tip (0.3-0.4 ms of jitter at 200-250 Hz, 0.02 mV noise,
    against 0.1 ms)."""
    dt = float(np.median(np.diff(t)))
    u = np.arange(-QRS_HALF, QRS_HALF + dt / 2, dt / 2)
    inside = (r + u[0] >= t[0]) & (r + u[-1] <= t[-1])
    if inside.sum() < 2:
        return r
    r = r.copy()
    for _ in range(iterations):
        win = np.array([_cubic(t, x, ri + u)[0] for ri in r[inside]])
        tmpl = win.mean(axis=0)
        g = np.gradient(tmpl, u)
        r[inside] -= (win - tmpl) @ g / (g @ g)
    # the R peak: the vertex of the least-squares parabola through the template's top 5 ms
    win = np.array([_cubic(t, x, ri + u)[0] for ri in r[inside]])
    tmpl = win.mean(axis=0)
    top = np.abs(u - u[np.argmax(tmpl)]) <= max(0.0025, 2.01 * (u[1] - u[0]))
    c2, c1, _ = np.polyfit(u[top], tmpl[top], 2)
    off = float(np.clip(-c1 / (2 * c2), u[top][0], u[top][-1])) if c2 < 0 else float(u[np.argmax(tmpl)])
    return r + off


def upstroke_feet(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The foot of each systolic upstroke: where the tangent at the steepest rise meets the
    level of the minimum in the 0.25 s before it (intersecting tangents). An upstroke rises by at
    least half the largest rise in the 0.15 s after it (a dicrotic wave does not)."""
    from scipy.signal import find_peaks, savgol_filter

    dt = float(np.median(np.diff(t)))
    w = max(5, int(0.03 / dt) | 1)  # a 30 ms Savitzky-Golay window: slopes and levels through the noise
    if y.size <= w:
        return np.zeros(0)
    ys = savgol_filter(y, w, 2)
    dy = savgol_filter(y, w, 2, deriv=1, delta=dt)
    j, _ = find_peaks(dy, distance=max(1, int(MIN_RR / dt)))
    before, after = int(0.25 / dt), int(0.15 / dt)
    j = j[(j >= before) & (j + 1 < y.size)]
    if j.size == 0:
        return j.astype(float)
    base = np.array([ys[k - before:k].min() for k in j])
    rise = np.array([ys[k:k + after].max() for k in j]) - base
    keep = rise >= 0.5 * rise.max()
    return np.array([t[k] - (ys[k] - b) / dy[k] for k, b in zip(j[keep], base[keep])])


def beat_onsets(s: Signals, cfg: ImportConfig) -> Beats:
    """Onsets of ventricular systole in one file (module docstring)."""
    if s.ecg is not None:
        r = r_peaks(s.ecg, s.t)
        if r.size < 2:
            raise InputError(f"{s.source}: {ECG}: no beat found ({r.size} R peak{'s' * (r.size != 1)}; two delimit a beat)")
        return Beats(r + cfg.ecg_delay, ECG, f"ECG R peaks + {cfg.ecg_delay:g} s", r_peak_sd(s.ecg, s.t, r), False)
    for name in ("P_SAT", "Q_ao"):
        if name in s.channels:
            feet = upstroke_feet(s.channels[name], s.t) - PRE_EJECTION[name]
            feet = feet[feet >= s.t[0]]
            if feet.size < 2:
                raise InputError(f"{s.source}: {name}: no beat found (no ECG column; {feet.size} systolic upstroke"
                                 f"{'s' * (feet.size != 1)} inside the recording, two delimit a beat)")
            return Beats(feet, name, f"{name} upstroke foot - {PRE_EJECTION[name]:g} s", LANDMARK_TIMING_SD, False)
    dt = float(np.median(np.diff(s.t)))
    if s.t[0] > 0.5 * dt:
        raise InputError(f"{s.source}: no ECG and no P_SAT or Q_ao: read as one ECG-gated beat, which must start "
                         f"at its R wave (t = 0), not at t = {s.t[0]:g} s")
    return Beats(np.array([0.0, s.t[-1] + dt]), next(iter(s.channels)), "the gating (one ECG-gated beat)", 0.0, True)


def _cubic(t: np.ndarray, y: np.ndarray, tau: np.ndarray):
    """``y`` at times ``tau`` by cubic convolution (Catmull-Rom: exact for quadratics, so a flow's
    peak is not flattened as a straight line between samples flattens it), and each value's noise
    variance as a multiple of a sample's, ``sum w^2``."""
    j = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, t.size - 2)
    f = np.clip((tau - t[j]) / (t[j + 1] - t[j]), 0.0, 1.0)
    f2, f3 = f * f, f * f * f
    w = np.stack([(-f3 + 2 * f2 - f) / 2, (3 * f3 - 5 * f2 + 2) / 2, (-3 * f3 + 4 * f2 + f) / 2, (f3 - f2) / 2])
    idx = np.clip(j[None, :] + np.arange(-1, 3)[:, None], 0, t.size - 1)
    return np.sum(w * y[idx], axis=0), np.sum(w * w, axis=0)


def _phase_samples(s: Signals, name: str, a: float, b: float, phi: np.ndarray):
    """Channel ``name`` at phases ``phi`` of the beat [a, b) (:func:`_cubic`)."""
    return _cubic(s.t, s.channels[name], a + phi * (b - a))


class FileBeats(NamedTuple):
    signals: Signals
    beats: Beats
    accepted: np.ndarray  # (k,) bool
    rejected_rr: int
    rejected_shape: int
    rr: np.ndarray  # (k,) seconds


def select(s: Signals, b: Beats, cfg: ImportConfig) -> FileBeats:
    """The file's complete beats inside the recording, ectopic and outlier beats rejected."""
    on = b.onsets
    if not b.gated:
        on = on[(on >= s.t[0]) & (on <= s.t[-1])]
    rr = np.diff(on)
    k = rr.size
    ok = np.abs(rr / np.median(rr) - 1) <= RR_TOLERANCE if k >= 3 else np.ones(k, bool)
    n_rr = int(k - ok.sum())
    n_shape = 0
    if ok.sum() >= 3:
        phi = np.arange(50) / 50
        idx = np.flatnonzero(ok)
        shapes = []
        for i in idx:
            parts = []
            for name, y in s.channels.items():
                v, _ = _phase_samples(s, name, on[i], on[i + 1], phi)
                parts.append(v / np.ptp(y))
            shapes.append(np.concatenate(parts))
        shapes = np.array(shapes)
        d = np.sqrt(np.mean((shapes - np.median(shapes, axis=0)) ** 2, axis=1))
        out = d > SHAPE_FACTOR * np.median(d)
        ok[idx[out]] = False
        n_shape = int(out.sum())
    return FileBeats(s, b._replace(onsets=on), ok, n_rr, n_shape, rr)


class Averaged(NamedTuple):
    channels: dict  # name -> Channel fields
    noise_from: dict  # name -> how its noise SD was found
    sample_sd: dict  # name -> a recorded sample's noise SD (where measured)


#: A phase is left out of the averaged beat where its beat-to-beat scatter is this improbable
#: under the channel's noise (a chi-square test): a valve's near-step opening or closing, which
#: resampling each beat at other points smears, more than the noise shows elsewhere.
DISAGREE_P = 1e-3


def average(fb: FileBeats, T: float, cfg: ImportConfig) -> Averaged:
    """Each channel's mean accepted beat at its own phases, placed on [0, T), with its noise SD
    (module docstring). With one beat the noise SD is not measured (left unstated)."""
    from scipy.stats import chi2

    s, on = fb.signals, fb.beats.onsets
    idx = np.flatnonzero(fb.accepted)
    n_b = idx.size
    dt = float(np.median(np.diff(s.t)))
    channels, how, sample_sd = {}, {}, {}
    for name in s.channels:
        if fb.beats.gated:
            sel = s.t < on[1] - 0.5 * dt
            phi = (s.t[sel] - on[0]) / (on[1] - on[0])
            vals, w = s.channels[name][sel][None, :], np.ones((1, sel.sum()))
        else:
            n = int(min(cfg.samples_per_beat, np.floor(np.median(fb.rr[fb.accepted]) / dt)))
            phi = np.arange(n) / n
            vals, w = map(np.array, zip(*(_phase_samples(s, name, on[i], on[i + 1], phi) for i in idx)))
        mean = vals.mean(axis=0)
        sd = None
        if n_b >= 2:
            # each residual's variance in units of a sample's: w (1 - 2/n) + sum_j w_j / n^2
            v = w * (1 - 2 / n_b) + w.sum(axis=0) / n_b ** 2
            sigma2 = float((1.4826 * np.median(np.abs(vals - mean) / np.sqrt(v))) ** 2)
            ratio = np.sum((vals - mean) ** 2, axis=0) / (sigma2 * v.sum(axis=0)) if sigma2 > 0 else np.zeros(phi.size)
            keep = ratio <= chi2.ppf(1 - DISAGREE_P, n_b - 1) / (n_b - 1)
            phi, mean, w = phi[keep], mean[keep], w[:, keep]
            sd = float(np.sqrt(sigma2 * np.mean(w.sum(axis=0))) / n_b)
            sample_sd[name] = float(np.sqrt(sigma2))
            gone = int(np.sum(~keep))
            left = f"; {gone} phase{'s' * (gone != 1)} left out, where the beats disagree beyond it" if gone else ""
            how[name] = (f"measured: scatter of {n_b} beats (a sample's SD {np.sqrt(sigma2):.3g} {CHANNEL_UNITS[name]})"
                         + left)
            if sd < MIN_NOISE_SHARE * np.ptp(mean):
                sd = None
                how[name] = (f"not measured: {n_b} beats agree within {MIN_NOISE_SHARE:g} of the range (a sample's SD "
                             f"{np.sqrt(sigma2):.3g} {CHANNEL_UNITS[name]}; noise-free?)")
        else:
            how[name] = "not measured (one beat)"
        h = None if fb.beats.gated else float(dt * T / np.median(fb.rr[fb.accepted]))
        channels[name] = dict(unit=CHANNEL_UNITS[name], t=[float(x) for x in phi * T], values=[float(v) for v in mean],
                              noise_sd=sd, resampled_s=h)
    return Averaged(channels, how, sample_sd)


# -- the patient file ---------------------------------------------------------------------------


def _apply_noise_specs(channels: dict, how: dict, cfg: ImportConfig) -> None:
    for pattern, spec in cfg.noise_sd.items():
        hit = [n for n in channels if fnmatch.fnmatchcase(n, pattern)]
        if not hit:
            raise InputError(f"--noise-sd: {pattern!r} names no imported channel ({', '.join(channels)})")
        v, rel = _noise_spec(spec, f"--noise-sd {pattern}")
        for n in hit:
            c = channels[n]
            c["noise_sd"] = v * abs(float(np.mean(c["values"]))) if rel else v
            how[n] = f"stated: {spec}"


def _scalars(cfg: ImportConfig) -> tuple[dict, dict]:
    sc = {k: v for k, (v, _) in cfg.scalars.items()}
    sd = {k: s for k, (_, s) in cfg.scalars.items() if s is not None}
    for derived in ("ESV_lv", "EF_lv"):
        if derived not in sc:
            continue
        if "EDV_lv" not in sc:
            raise InputError(f"--scalar {derived}: needs EDV_lv too (SV_lv is derived from both)")
        if "SV_lv" in sc:
            raise InputError(f"--scalar {derived}: SV_lv is given already")
        edv, x = sc["EDV_lv"], sc.pop(derived)
        sx = sd.pop(derived, None)
        sc["SV_lv"] = edv - x if derived == "ESV_lv" else x * edv
        if sx is not None and "EDV_lv" in sd:
            e = sd["EDV_lv"]
            sd["SV_lv"] = float(np.hypot(e, sx) if derived == "ESV_lv" else np.hypot(x * e, edv * sx))
    return sc, sd


def import_recordings(paths: list[str | Path], cfg: ImportConfig | None = None) -> Patient:
    """Recording files (one per modality) -> one patient file (module docstring)."""
    cfg = cfg or ImportConfig()
    if not paths:
        raise InputError("files: give at least one recording")
    signals = [read(p, cfg) for p in paths]
    seen = {}
    for s in signals:
        for n in s.channels:
            if n in seen:
                raise InputError(f"{s.source}: {n}: recorded in {seen[n]} too; keep it in one file")
            seen[n] = s.source
    per_file = [select(s, beat_onsets(s, cfg), cfg) for s in signals]
    for fb in per_file:
        n_ok = int(fb.accepted.sum())
        if n_ok == 0:
            raise InputError(f"{fb.signals.source}: {fb.beats.mark}: no beat accepted "
                             f"({fb.rr.size} found, {fb.rejected_rr} ectopic, {fb.rejected_shape} outliers)")
        if not fb.beats.gated and n_ok < cfg.min_beats:
            raise InputError(f"{fb.signals.source}: {fb.beats.mark}: {n_ok} beat{'s' * (n_ok != 1)} accepted, "
                             f"--min-beats asks for {cfg.min_beats}")
    ref = max(per_file, key=lambda fb: (not fb.beats.gated, int(fb.accepted.sum())))
    T = float(np.median(ref.rr[ref.accepted]))
    for fb in per_file:
        hp = float(np.median(fb.rr[fb.accepted]))
        if abs(hp / T - 1) > cfg.max_rate_difference:
            raise InputError(f"{fb.signals.source}: {fb.beats.mark}: heart period {hp:.3g} s is "
                             f"{100 * abs(hp / T - 1):.0f} % off {Path(ref.signals.source).name}'s {T:.3g} s (more than "
                             f"--max-rate-difference {cfg.max_rate_difference:g})")
    channels, how, sample_sd, files = {}, {}, {}, []
    for fb in per_file:
        a = average(fb, T, cfg)
        channels.update(a.channels)
        how.update(a.noise_from)
        sample_sd.update(a.sample_sd)
        k = int(fb.accepted.sum())
        files.append(RecordedFile(
            file=Path(fb.signals.source).name, channels=list(a.channels),
            rate_hz=round(float(1.0 / np.median(np.diff(fb.signals.t))), 6), beats_found=int(fb.rr.size), beats_used=k,
            rejected_rr=fb.rejected_rr, rejected_shape=fb.rejected_shape,
            heart_period_s=float(np.median(fb.rr[fb.accepted])), alignment=fb.beats.how,
            timing_sd_s=float(fb.beats.timing_sd / (np.sqrt(k) if fb.beats.mark == ECG else 1.0))))
    if cfg.cuff is not None:
        if "P_SAT" not in channels:
            raise InputError("--cuff: no P_SAT channel to calibrate")
        sys_, dia = cfg.cuff
        c = channels["P_SAT"]
        v = np.array(c["values"])
        g = (sys_ - dia) / np.ptp(v)
        c["values"] = [float(x) for x in dia + g * (v - v.min())]
        if c["noise_sd"] is not None:
            c["noise_sd"] *= g
        if "P_SAT" in sample_sd:
            sample_sd["P_SAT"] *= g
        how["P_SAT"] += f"; calibrated to the cuff's {sys_:g}/{dia:g} mmHg"
    _apply_noise_specs(channels, how, cfg)
    sc, sd = _scalars(cfg)
    order = [n for n in CHANNEL_UNITS if n in channels]
    pid = cfg.id or ("stdin" if str(paths[0]) == "-" else Path(str(paths[0])).stem)
    try:
        return Patient(format=PATIENT_FORMAT, id=pid, heart_period=T,
                       channels={n: {k: v for k, v in channels[n].items() if v is not None} for n in order},
                       scalars=sc, scalar_noise_sd=sd,
                       recording=Recording(files=files, noise_sd={n: how[n] for n in order},
                                           sample_noise_sd={n: sample_sd[n] for n in order if n in sample_sd}))
    except ValidationError as e:  # what the averaged beat breaks of the patient file's rules
        raise InputError(f"the imported beat: {validation_line(e, 'patient')}") from None


# -- writing (cvfit synth --beats) --------------------------------------------------------------


def write_csv(path: Path, t: np.ndarray, cols: dict) -> None:
    """A recording as CSV: ``t [s]``, then ``NAME [unit]`` columns ({name: (unit, values)}); atomic."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    from . import _signals

    table = pa.table({"t [s]": t, **{f"{n} [{u}]": np.asarray(v, float) for n, (u, v) in cols.items()}})
    with _signals.atomic(path) as tmp:
        pacsv.write_csv(table, tmp)


def write_wfdb(path: Path, t: np.ndarray, cols: dict) -> None:
    """A recording as a WFDB record ``path`` (.hea and .dat, format 16, gains chosen by wfdb),
    both files written in a temporary directory beside them and then renamed."""
    import os
    import shutil
    import tempfile
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import wfdb

    from . import _signals

    fs = round(float(1.0 / np.median(np.diff(t))), 6)
    tmp = tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.")
    with _signals.temporary(tmp):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                wfdb.wrsamp(path.name, fs=fs, units=[u for u, _ in cols.values()], sig_name=list(cols),
                            p_signal=np.column_stack([np.asarray(v, float) for _, v in cols.values()]),
                            fmt=["16"] * len(cols), write_dir=tmp)
            for ext in (".dat", ".hea"):  # the header last: a record is read through it
                os.replace(Path(tmp) / f"{path.name}{ext}", path.with_suffix(ext))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def recording_files(sources: list[str]) -> list[str]:
    """Files and directories (every ``.csv`` and ``.hea`` in one, by name) as recording files."""
    out = []
    if sources.count("-") > 1:
        raise InputError("FILES: - (standard input) can be given once")
    for s in sources:
        p = Path(s)
        if s == "-":
            out.append(s)
        elif p.is_dir():
            found = sorted(str(f) for f in p.iterdir() if f.suffix in (".csv", ".hea") and not f.name.startswith("."))
            if not found:
                raise InputError(f"{s}: no .csv or .hea recording in the directory")
            out += found
        elif not p.exists() and not p.with_suffix(".hea").exists():
            raise InputError(f"{s}: no such file")
        else:
            out.append(s)
    return out
