"""JAX settings every cvfit entry point needs: float64 and a persistent compilation cache.

Equinox's runtime checks are host callbacks, which JAX's persistent cache never stores;
``EQX_ON_ERROR=nan`` turns them into NaNs (cvfit checks ``sol.result`` itself), so a second
``cvfit`` process loads its compiled solves from the cache. ``CVFIT_CACHE_DIR`` moves the cache;
an empty string turns it off. The cache is only reused on a CPU of the same type.
"""

from __future__ import annotations

import os


def cache_dir() -> str | None:
    d = os.environ.get("CVFIT_CACHE_DIR")
    if d is None:
        d = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "cvfit", "jax")
    return d or None


def configure() -> None:
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    import jax

    jax.config.update("jax_enable_x64", True)
    d = cache_dir()
    if d:
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
