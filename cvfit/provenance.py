"""Where a result came from: cvfit's version, the numerical stack and the machine.

The same patient file and options give the same estimate to the last bit only on the same
software and the same kind of CPU: XLA compiles every solve for the host CPU, and the
instructions it may use change the rounding, which the adaptive ODE solver and the
optimisers carry on. Measured (docs/model.md 9b): ``cvfit synth healthy -d D2 -s 0`` on one
AVX2 machine with ``XLA_FLAGS=--xla_cpu_max_isa=AVX`` changes 541 of its 1,095 numbers
(median 1.3e-8 relative), and the bundled patient files, written on an earlier machine,
differ from that machine's output in 6 samples in the last digit. So every JSON result of
``cvfit estimate`` and ``cvfit sensitivity`` says what produced it (:func:`provenance`),
and two results can be compared knowing whether they should agree bit for bit.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path

PACKAGES = ("jax", "jaxlib", "equinox", "diffrax", "optimistix", "lineax", "optax", "numpy", "scipy")
ENVIRONMENT = ("XLA_FLAGS", "EQX_ON_ERROR")  # settings that change what runs


#: The x86 instruction-set flags that decide what XLA's CPU code may use (its ``--xla_cpu_max_isa`` tiers).
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile")


def _cpu() -> tuple[str, list[str] | None]:
    """The CPU's model name and which of :data:`ISA_FLAGS` it has (Linux ``/proc/cpuinfo``;
    elsewhere what :mod:`platform` says, and None)."""
    name, flags = None, None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and name is None:
                name = value.strip()
            elif key.strip() == "flags" and flags is None:
                have = set(value.split())
                flags = [f for f in ISA_FLAGS if f in have]
    except OSError:
        pass
    return name or platform.processor() or platform.machine(), flags


@lru_cache(maxsize=1)
def _git() -> dict | None:
    """The commit of the checkout cvfit runs from (an editable install), None where it is
    not one; ``dirty``: cvfit's own files differ from that commit."""
    here = Path(__file__).resolve().parent
    root = here.parent
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", str(here)],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head, "dirty": bool(dirty)}


@lru_cache(maxsize=1)
def _static() -> dict:
    from . import __version__

    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    cpu, flags = _cpu()
    return {"cvfit": __version__, "git": _git(), "python": platform.python_version(), "packages": versions,
            "platform": platform.platform(), "machine": platform.machine(), "cpu": cpu, "cpu_flags": flags,
            "cpu_count": os.cpu_count()}


def provenance() -> dict:
    """The ``provenance`` block of a JSON result: ``cvfit`` (version) and ``git`` (commit and
    whether cvfit's files are changed, for a checkout), ``python``, ``packages`` (installed
    versions), ``platform``, ``machine``, ``cpu`` (model name), ``cpu_flags`` (which of
    :data:`ISA_FLAGS` the CPU has; None off Linux), ``cpu_count``, ``backend`` and
    ``devices`` (JAX's), ``x64``, ``environment`` (the variables in :data:`ENVIRONMENT` that are
    set) and ``created`` (UTC, ISO 8601)."""
    from . import _jaxconfig  # noqa: F401
    import jax

    env = {k: os.environ[k] for k in ENVIRONMENT if k in os.environ}
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()
    return _static() | {"backend": jax.default_backend(), "devices": jax.device_count(),
                        "x64": bool(jax.config.jax_enable_x64), "environment": env, "created": now}
