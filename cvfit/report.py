"""Human-readable output (rich), always on stderr so that stdout can carry JSON."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from . import registry as reg


def _console() -> Console:
    return Console(stderr=True)


def print_physiology(patient) -> None:
    """Noise-free physiology of a synthetic patient (its ``truth.physiology``)."""
    if patient.truth is None:
        return
    t = Table(title=f"{patient.id}: steady state after {patient.truth.beats_to_steady_state} beats (noise-free)")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in patient.truth.physiology.items():
        t.add_row(k, f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}")
    _console().print(t)


def print_registry() -> None:
    t = Table(title="cvfit parameter registry")
    for col in ("name", "unit", "nominal", "lower", "upper", "source", "description"):
        t.add_column(col, justify="right" if col in ("nominal", "lower", "upper") else "left")
    for p in reg.PARAMETERS:
        t.add_row(p.name, p.unit, f"{p.nominal:g}", f"{p.lower:g}", f"{p.upper:g}", p.source, p.description)
    Console().print(t)
