"""The host devices cvfit asks XLA for, and fd-adam's differences spread over them.

Each check runs in a fresh process: XLA reads its device count once, when JAX starts its
backend, so the test process's own setting cannot be changed from inside it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    import cvfit
    from cvfit import estimate as E, fit as F, registry as reg
    from cvfit.schema import load_case
    from cvfit.synth import synthesize

    assert len(jax.devices()) == 3, jax.devices()

    def f(x):  # a row-dependent number of loop trips, as an adaptive solve's steps are
        body = lambda c: (c[0] + 1, 0.5 * c[1] + jnp.sin(c[1]) + x[1])
        n, y = jax.lax.while_loop(lambda c: c[0] < 3 + 10 * x[0], body, (0.0, x[1]))
        return jnp.stack([n, y])

    xs = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (7, 2)))  # 7 rows on 3 devices: padded
    want = np.asarray(jax.vmap(f)(xs))
    assert len(set(want[:, 0])) > 3  # the rows do take different numbers of trips
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda a: F.over_devices(f, a))(xs)), want)
    one = jax.jit(lambda a: F.over_devices(f, a, jax.devices()[:1]))(xs)
    np.testing.assert_array_equal(np.asarray(one), want)

    # fd-adam's gradient on 3 devices against the same 2k + 1 solves vmapped on one device, in
    # the same shares: each device's share (padded with copies of the first row) is one vmap of
    # that many rows, bit for bit on any CPU
    pat = synthesize(load_case("healthy"), "D2", seed=0)
    params = list(reg.PAPER_SUBSET)
    pr, _ = E.build_problem(pat, params)
    z = jnp.asarray(E.start_point(pr, params, "random", 3))
    c, g = jax.jit(F._fd_value_and_grad)(z, pr)
    k, h = z.shape[0], F.FD_STEP
    pts = jnp.concatenate([z[None], z + h * jnp.eye(k), z - h * jnp.eye(k)])
    n, d = pts.shape[0], 3
    pad = jnp.concatenate([pts, jnp.repeat(pts[:1], -n % d, axis=0)])
    m = pad.shape[0] // d
    v = jax.jit(jax.vmap(lambda zz: F.FD_COST(zz, pr)))
    cs = np.concatenate([np.asarray(v(pad[i * m:(i + 1) * m])) for i in range(d)])[:n]
    assert np.all(np.isfinite(cs))
    assert float(c) == cs[0]
    np.testing.assert_array_equal(np.asarray(g), (cs[1:k + 1] - cs[k + 1:]) / (2 * h))
    # one vmap of all 2k + 1 rows: where the batch size changes the vector code (an AVX-512 CPU:
    # 1.4e-6 relative at most here, docs/model.md 9b; 0 on an AVX2 one) the adaptive solves carry
    # the rounding, so only to the solver's accuracy
    np.testing.assert_allclose(np.asarray(v(pts)), cs, rtol=1e-5)
    print("ok")
""")


def _run(env_extra: dict, code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "CVFIT_CPU_DEVICES")}
    return subprocess.run([sys.executable, "-c", code], env=env | env_extra, capture_output=True, text=True, timeout=600)


def test_fd_differences_over_three_devices_equal_one_batch():
    r = _run({"CVFIT_CPU_DEVICES": "3"}, SCRIPT)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


@pytest.mark.parametrize("env, want", [
    ({"CVFIT_CPU_DEVICES": "2"}, 2),
    # an XLA_FLAGS device count of the user's own stands when CVFIT_CPU_DEVICES is unset ...
    ({"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}, 3),
    ({"XLA_FLAGS": "--xla_force_host_platform_device_count=3", "CVFIT_CPU_DEVICES": ""}, 3),
    # ... and CVFIT_CPU_DEVICES replaces it when set
    ({"XLA_FLAGS": "--xla_force_host_platform_device_count=3", "CVFIT_CPU_DEVICES": "1"}, 1),
    ({}, 1),
])
def test_device_count(env, want):
    r = _run(env, "import cvfit, jax; print(len(jax.devices()))")
    assert r.returncode == 0 and r.stdout.split()[-1] == str(want), r.stderr[-2000:]


BAD = "CVFIT_CPU_DEVICES: expected a whole number >= 1, got 'two'"


def test_bad_device_count_is_reported_not_raised_at_import():
    # import works on one device with XLA_FLAGS untouched; fd-adam's device split names the variable
    code = textwrap.dedent("""
        import os, jax, jax.numpy as jnp
        import cvfit
        from cvfit import fit as F
        assert len(jax.devices()) == 1 and "XLA_FLAGS" not in os.environ
        try:
            F.over_devices(lambda x: x, jnp.zeros((3, 2)))
        except ValueError as e:
            print(e)
        print(F.over_devices(lambda x: x, jnp.ones((3, 2)), jax.devices()).sum())
    """)
    r = _run({"CVFIT_CPU_DEVICES": "two"}, code)
    assert r.returncode == 0 and r.stdout.splitlines() == [BAD, "6.0"], r.stdout + r.stderr[-2000:]


def test_bad_device_count_cli_exits_2_with_one_line(tmp_path):
    out = tmp_path / "p.json"
    r = _run({"CVFIT_CPU_DEVICES": "two"}, f"import sys; sys.argv = ['cvfit', 'synth', 'healthy', '--out', {str(out)!r}]; "
             "import runpy; runpy.run_module('cvfit', run_name='__main__')")
    assert r.returncode == 2 and r.stderr.strip() == f"error: {BAD}" and not out.exists(), r.stderr[-2000:]
    ok = _run({"CVFIT_CPU_DEVICES": "1"}, f"import sys; sys.argv = ['cvfit', 'synth', 'healthy', '-q', '--out', {str(out)!r}]; "
              "import runpy; runpy.run_module('cvfit', run_name='__main__')")
    assert ok.returncode == 0 and out.exists(), ok.stderr[-2000:]
