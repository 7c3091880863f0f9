"""``EstimateResult``: what an estimate returns; its JSON dump is ``cvfit estimate``'s output."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict

from .config import EstimateConfig

RESULT_FORMAT = "cvfit.estimate/1"


class _Out(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ParameterRow(_Out):
    """One unknown at the estimate, with its 95 % interval."""

    name: str
    kind: Literal["parameter", "initial pressure", "initial volume"]
    unit: str
    estimate: float
    start: float
    lower: float
    upper: float
    at_bound: bool
    sd: Optional[float]  # None: not identifiable (infinite)
    ci95: tuple[float, float]
    interval: Literal["linearised", "profile"]
    identifiable: bool
    flags: list[str]
    truth: Optional[float] = None
    ape_percent: Optional[float] = None


class StageRecord(_Out):
    """A stage of the estimate: the fit's passes, each guard's refit, the intervals."""

    name: str
    iterations: int
    model_solves: int
    compile_s: float
    run_s: float
    cost_before: Optional[float]
    cost_after: Optional[float]
    adopted: bool
    stopped_by: str
    detail: str = ""


class GoodnessOfFit(_Out):
    """The chi-square test (noise weights): p = P(chi2_dof >= cost); passed if p >= p_limit."""

    chi_square: float
    dof: int
    p_value: float
    p_limit: float
    passed: bool


class ChannelMisfit(_Out):
    """Where the model misses a channel: its RMS residual (in noise SDs under noise weights), its
    share of the cost, and the tenth of the beat where its residuals are largest."""

    channel: str
    rms: float
    cost_share: float
    worst_window_s: tuple[float, float]
    worst_window_rms: float


class Misfit(_Out):
    """``described``: whether the model describes the data (the goodness-of-fit test passed)."""

    described: bool
    summary: str
    interval_scale: float  # the residuals' RMS in noise SDs, sqrt(chi2 / dof), when the test failed, else 1
    channels: list[ChannelMisfit]


class ValveCheck(_Out):
    """An atrioventricular valve at t = 0: model against the flow channel's first sample."""

    valve: str
    channel: str
    model_flow: float
    measured: float
    dp_mmHg: float
    noise_sd: Optional[float]
    misfit_sd: Optional[float]
    atrium: str


class Timing(_Out):
    compile_s: float
    run_s: float
    total_s: float
    by_stage: dict[str, float]


class ChannelCurve(_Out):
    t: list[float]  # the channel's own sample times [s]
    measured: list[float]
    fitted: list[float]


class FitCurves(_Out):
    t: list[float]
    channels: dict[str, ChannelCurve]
    P_lv: list[float]
    V_lv: list[float]


class Correlation(_Out):
    names: list[str]
    matrix: list[list[Optional[float]]]


class EstimateResult(_Out):
    """The estimate of one patient."""

    format: Literal["cvfit.estimate/1"] = RESULT_FORMAT
    patient: str
    config: EstimateConfig
    elastances: dict[str, float]
    parameters: list[ParameterRow]
    mape_percent: Optional[float]  # over the parameters and initial pressures, where the file has a truth
    cost: float
    mse: float
    n_residuals: int
    weights: Literal["noise", "range"]
    activation: str = "cosine: eq. 4 at its nominal timing"  # which ventricular activation was fitted, and why
    noise_model: str
    goodness_of_fit: Optional[GoodnessOfFit]
    misfit: Misfit
    cost_at_truth: Optional[float]
    iterations: int
    model_solves: int
    stopped_by: str
    stages: list[StageRecord]
    valve_check: list[ValveCheck]
    correlation: Correlation
    initial_state: dict[str, float]
    initial_state_source: dict[str, str]
    known_parameters: dict[str, float]
    held_parameters: dict[str, str] = {}  # default unknowns held at their nominal value, with why
    timing: Timing
    fit: FitCurves
    provenance: Optional[dict] = None

    def row(self, name: str) -> ParameterRow | None:
        return next((r for r in self.parameters if r.name == name), None)
