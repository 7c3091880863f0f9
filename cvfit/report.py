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


def print_sensitivity(res: dict) -> None:
    has_fd = res["method"] in ("fd", "both")
    has_ad = res["method"] in ("ad", "both")
    t = Table(title=f"Sensitivity of mean LV pressure / volume: {res['source']} ({res['mode']}, {res['method']})")
    t.add_column("parameter")
    t.add_column("unit")
    cols = []
    if has_ad:
        cols += [("SP_P_ad", "P % (AD)"), ("SP_V_ad", "V % (AD)")]
    if has_fd:
        cols += [("SP_P_fd", "P % (FD)"), ("SP_V_fd", "V % (FD)")]
    for _, h in cols:
        t.add_column(h, justify="right")
    t.add_column("subset", justify="center")
    for row in res["parameters"]:
        t.add_row(row["name"], row["unit"], *[f"{row[k]:.2f}" for k, _ in cols], "*" if row["in_subset"] else "")
    c = Console(stderr=True, width=max(100, Console(stderr=True).width))
    c.print(t)
    c.print(f"subset ({len(res['subset'])}): {', '.join(res['subset'])}  "
            f"[explains {res['subset_share_P_percent']:.2f} % of pressure, {res['subset_share_V_percent']:.2f} % of volume "
            f"variation; threshold {100 * res['threshold']:.0f} %]", highlight=False)
    for g in res["aliases"]:
        c.print(f"aliased (only their combination is identifiable): {', '.join(g)}", highlight=False)


def plot_sensitivity(res: dict, path: str) -> None:
    """Bar plot of SP_P and SP_V per parameter, AD beside FD where both were computed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = res["parameters"]
    names = [r["name"] for r in rows]
    x = np.arange(len(names))
    tags = [t for t in ("ad", "fd") if f"SP_P_{t}" in rows[0]]
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 0.35 * len(names)), 7), sharex=True)
    w = 0.8 / len(tags)
    for ax, q, label in ((axes[0], "P", "mean LV pressure"), (axes[1], "V", "mean LV volume")):
        for k, tag in enumerate(tags):
            ax.bar(x + (k - (len(tags) - 1) / 2) * w, [r[f"SP_{q}_{tag}"] for r in rows], w, label=tag.upper())
        ax.set_ylabel(f"SP_{q} [%]")
        ax.set_title(f"{label}: share of sensitivity ({res['source']}, {res['mode']})")
        ax.legend()
    axes[1].set_xticks(x, names, rotation=70, fontsize=8)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    import os

    os.replace(tmp, path)
