"""JAX settings every cvfit entry point needs: float64 and a persistent compilation cache.

Equinox's runtime checks are host callbacks, which JAX's persistent cache never stores;
``EQX_ON_ERROR=nan`` turns them into NaNs (cvfit checks ``sol.result`` itself), so a second
``cvfit`` process loads its compiled solves from the cache. ``CVFIT_CACHE_DIR`` moves the cache;
an empty string turns it off. The cache is only reused on a CPU of the same type.

XLA sizes its CPU thread pool from the process's CPU affinity when its backend starts. cvfit's
programs are long chains of small operations that the pool's threads split and synchronise for
more than they gain: the README's first fit took 5.2-6.9 s (8.4-10.8 s of CPU) with a pool of 2
threads on 2 cores and 3.8-4.3 s with 1. So the backend starts with ``CVFIT_XLA_THREADS``
(default 1) of the allowed CPUs, and every thread of the process gets all of them back (the
coordinate scan batches its solves instead; cohorts run one process per core).
"""

from __future__ import annotations

import os


def cache_dir() -> str | None:
    d = os.environ.get("CVFIT_CACHE_DIR")
    if d is None:
        d = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "cvfit", "jax")
    return d or None


def _start_backend(threads: int) -> None:
    """Start JAX's CPU backend with a pool of ``threads`` (see the module docstring)."""
    import jax

    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if not allowed or threads >= len(allowed):
        return
    try:
        os.sched_setaffinity(0, set(sorted(allowed)[:threads]))
        jax.devices()
    finally:
        # every thread started meanwhile (XLA's pool among them) inherited the narrow mask: pinned,
        # the pools of two cohort workers shared one core and each fit took twice as long
        tasks = os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ["0"]
        for tid in tasks:
            try:
                os.sched_setaffinity(int(tid), allowed)
            except OSError:  # a thread that has ended
                pass


def configure() -> None:
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    import jax

    jax.config.update("jax_enable_x64", True)
    try:
        threads = max(1, int(os.environ.get("CVFIT_XLA_THREADS", "1")))
    except ValueError:
        threads = 1
    _start_backend(threads)
    d = cache_dir()
    if d:
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


configure()  # on import: every cvfit module that uses jax imports this one first
