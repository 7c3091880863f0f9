"""``EstimateConfig``: every choice of an estimate, validated once, frozen."""

from __future__ import annotations

import json
from importlib import resources
from typing import Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .. import registry as reg

Method = Literal["lm", "adam-lbfgs", "adam", "fd-adam"]


def default_parameters() -> tuple[str, ...]:
    """The subset ``cvfit sensitivity healthy`` selects (stored in ``cvfit/default_subset.json``;
    a test checks it against a fresh analysis)."""
    text = resources.files("cvfit").joinpath("default_subset.json").read_text()
    return tuple(json.loads(text)["subset"])


class EstimateConfig(BaseModel):
    """How to estimate. Field names are the library's; the CLI maps its options onto them."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    method: Method = Field("lm", description="lm: Levenberg-Marquardt on the forward-sensitivity Jacobian "
                           "(default); adam-lbfgs, adam, fd-adam: the study's optimisers (sec. 2.3).")
    params: Union[str, tuple[str, ...]] = Field(
        "default", description="Parameters to estimate: default (the sensitivity subset), paper (eq. 28) or names.")
    start: Literal["nominal", "data", "mid", "random"] = Field(
        "nominal", description="Starting point: nominal (registry values), data (nominal with E_lv_s from the "
        "beat), mid (middle of the bounds, the study's) or random (needs seed).")
    seed: Optional[int] = Field(None, ge=0, description="Seed of start random and of the extra starts.")
    starts: int = Field(1, ge=1, le=64, description="Starts: start, then a seeded Latin hypercube; lowest cost kept.")
    activation: Literal["cosine", "auto", "flexible"] = Field(
        "cosine", description="Ventricular activation: cosine (the study's eq. 4 at its nominal timing), flexible "
        "(its timing T1_frac, T2_frac, time warps a_rise, a_fall and double-Hill weight w_hill estimated too), or "
        "auto (cosine; flexible where the goodness-of-fit test fails and it lowers the BIC).")
    initial_flows: Literal["quasi-steady", "paper"] = "quasi-steady"
    initial_volumes: Literal["estimated", "measured"] = "estimated"
    initial_p_pat: Literal["tied", "estimated"] = "tied"
    initial_p_sat: Literal["estimated", "measured"] = "estimated"
    weights: Literal["auto", "noise", "range"] = "auto"
    valve_check: Literal["repair", "report"] = "repair"
    profile: Union[str, tuple[str, ...]] = Field(
        "none", description="Profile-likelihood intervals: none, flagged (the unknowns the linearised analysis "
        "flags), all, or names.")
    rtol: float = Field(1e-6, gt=0, lt=1e-2)
    atol: float = Field(1e-6, gt=0, lt=1e-2)
    max_iterations: int = Field(200, ge=1, le=10_000, description="Iteration limit of each Levenberg-Marquardt run.")

    @field_validator("params", "profile", mode="before")
    @classmethod
    def _names(cls, v, info):
        words = ("default", "paper") if info.field_name == "params" else ("none", "flagged", "all")
        if isinstance(v, str):
            if v not in words:
                raise ValueError(f"{' or '.join(repr(w) for w in words)}, or a list of names; got {v!r}")
            return v
        v = tuple(v) if isinstance(v, list) else v
        if not isinstance(v, tuple) or not all(isinstance(n, str) for n in v):
            raise ValueError("a list of names")
        if not v:
            raise ValueError("empty list of names")
        if len(set(v)) != len(v):
            raise ValueError("a name is listed twice")
        if info.field_name == "params":
            for n in v:
                if n not in reg.BY_NAME:
                    raise ValueError(f"unknown parameter {n!r}")
                if n == "T":
                    raise ValueError("T is the measured heart period, not an estimated parameter")
        return v

    @model_validator(mode="after")
    def _seeded(self):
        if self.start == "random" and self.seed is None:
            raise ValueError("seed: required with start random")
        return self

    def parameter_names(self) -> tuple[str, ...]:
        if self.params == "default":
            return default_parameters()
        if self.params == "paper":
            return reg.PAPER_SUBSET
        return tuple(self.params)

    def initial_pressures(self) -> tuple[str, ...]:
        return reg.TABLE4_INITIAL_PRESSURES if self.initial_p_pat == "tied" else reg.PAPER_INITIAL_PRESSURES
