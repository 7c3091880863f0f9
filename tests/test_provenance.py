"""The ``provenance`` block every JSON result carries: what produced it."""

from __future__ import annotations

import datetime
import json
import platform
import subprocess
import sys
from pathlib import Path

import diffrax
import equinox
import jax
import optimistix

import cvfit
from cvfit.provenance import ISA_FLAGS, provenance

ROOT = Path(cvfit.__file__).resolve().parent.parent


def test_provenance_names_the_versions_the_machine_and_the_settings(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX2")  # read when the block is made, not at import
    p = provenance()
    assert p["cvfit"] == cvfit.__version__
    pk = p["packages"]
    assert (pk["jax"], pk["equinox"], pk["diffrax"], pk["optimistix"]) == (
        jax.__version__, equinox.__version__, diffrax.__version__, optimistix.__version__)
    assert p["environment"]["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX2"
    assert p["x64"] is True and p["backend"] == jax.default_backend() and p["devices"] == jax.device_count()
    assert p["cpu"] and p["machine"] and p["cpu_count"] >= 1
    if sys.platform == "linux" and platform.machine() == "x86_64":  # jaxlib's x86 wheels need AVX
        assert "avx" in p["cpu_flags"] and set(p["cpu_flags"]) <= set(ISA_FLAGS), p["cpu_flags"]
    assert datetime.datetime.fromisoformat(p["created"]).utcoffset() == datetime.timedelta(0)
    if (ROOT / ".git").exists():  # an editable install in a checkout (CI's): the checkout's commit
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        assert p["git"]["commit"] == head and isinstance(p["git"]["dirty"], bool)
    else:
        assert p["git"] is None
    json.dumps(p, allow_nan=False)
