"""The CPU lowerings that keep jaxlib 0.10's batched LAPACK kernels (which can deadlock XLA's
thread pool) out of the trainer's programs: the unrolled kernels against JAX's own, and the
programs lowered after `use_xla_linalg` free of LAPACK calls."""

import itertools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nblc_jax import cpu_linalg


def _spd(key, batch, n):
    a = jax.random.normal(key, (batch, n, n))
    return a @ jnp.swapaxes(a, -1, -2) + n * jnp.eye(n)


@pytest.mark.parametrize("n", [1, 5])
def test_the_unrolled_cholesky_matches_jax_jitted_and_not(n):
    a = _spd(jax.random.PRNGKey(n), 7, n)
    want = np.linalg.cholesky(np.asarray(a, np.float64))
    for fn in (cpu_linalg.cholesky, jax.jit(cpu_linalg.cholesky)):
        np.testing.assert_allclose(fn(a), want, rtol=1e-5, atol=1e-5)
    assert np.isnan(cpu_linalg.cholesky(-jnp.eye(3))).any()  # not positive definite: NaN, as JAX's


def test_the_unrolled_triangular_solve_matches_jax_for_every_form():
    key_a, key_b = jax.random.split(jax.random.PRNGKey(0))
    tri = jnp.tril(jax.random.normal(key_a, (3, 4, 4))) + 4 * jnp.eye(4)
    solve = jax.jit(cpu_linalg.triangular_solve, static_argnames=("left_side", "lower", "transpose_a", "unit_diagonal"))
    for left, lower, transpose, unit in itertools.product([True, False], repeat=4):
        a = tri if lower else jnp.swapaxes(tri, -1, -2)
        b = jax.random.normal(key_b, (3, 4, 2) if left else (3, 2, 4))
        flags = dict(left_side=left, lower=lower, transpose_a=transpose, unit_diagonal=unit)
        want = jax.lax.linalg.triangular_solve(a, b, **flags)
        np.testing.assert_allclose(solve(a, b, **flags), want, rtol=1e-5, atol=1e-5, err_msg=str(flags))


def test_only_the_jaxlib_versions_that_fan_out_are_rewired():
    assert [cpu_linalg.lapack_fans_out(v) for v in ("0.9.2", "0.10.0", "0.10.2", "0.11.0", "0.11.2", "0.12")] == \
        [False, True, True, True, False, False]


@pytest.mark.skipif(not cpu_linalg.use_xla_linalg(), reason="this jaxlib's LAPACK kernels do not fan out")
@pytest.mark.parametrize("n", [6, cpu_linalg.UNROLLED_MAX + 4])  # unrolled, and XLA's expander
def test_after_use_xla_linalg_a_vmapped_solve_has_no_lapack_call_and_the_same_values(n):
    a, b = _spd(jax.random.PRNGKey(1), 16, n), jax.random.normal(jax.random.PRNGKey(2), (16, n, 2))
    solve = jax.vmap(lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b))
    text = jax.jit(solve).lower(a, b).as_text()
    assert not re.findall(r"custom_call @lapack_\w+", text)
    want = np.linalg.solve(np.asarray(a, np.float64), np.asarray(b, np.float64))
    np.testing.assert_allclose(jax.jit(solve)(a, b), want, rtol=1e-4, atol=1e-5)
    grad = jax.grad(lambda a: solve(a, b).sum())(a)  # AD is untouched: it acts on the primitives
    assert np.all(np.isfinite(grad))



def test_make_trainer_switches_the_lowering_before_it_builds_anything(monkeypatch):
    import envs
    import nblc_jax.trainer as trainer
    from conftest import tiny_config

    calls, build = [], trainer.build_parts
    monkeypatch.setattr(trainer, "use_xla_linalg", lambda: calls.append("switched") or ())
    monkeypatch.setattr(trainer, "build_parts", lambda *args: calls.append("built") or build(*args))
    trainer.make_trainer(tiny_config(algo="ppo"), envs.make("unicycle"))
    assert calls == ["switched", "built"]


def test_lapack_only_names_the_decompositions_without_a_fallback_in_every_sub_program():
    x = jax.ShapeDtypeStruct((4, 3, 3), jnp.float32)
    in_scan = lambda a: jax.lax.scan(lambda c, _: (c + jnp.linalg.eigvalsh(a).sum(), None), 0.0, None, length=2)[0]  # noqa: E731
    in_cond = lambda a: jax.lax.cond(a[0, 0] > 0, lambda: jnp.linalg.svd(a, compute_uv=False).sum(), lambda: 0.0)  # noqa: E731
    in_jit = jax.jit(lambda a: jnp.linalg.qr(a)[1].sum())
    in_custom_jvp = jax.custom_jvp(lambda a: jnp.linalg.eigvals(a).real.sum())
    in_custom_jvp.defjvp(lambda primals, tangents: (in_custom_jvp(*primals), 0.0))
    both = lambda a: in_scan(a) + in_jit(a)  # noqa: E731
    found = [cpu_linalg.lapack_only(jax.vmap(f), x) for f in (in_scan, in_cond, in_jit, in_custom_jvp, both)]
    assert found == [("eigh",), ("svd",), ("qr",), ("eig",), ("eigh", "qr")]
    cho = lambda a: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a @ a.T + jnp.eye(3)), a[0])  # noqa: E731
    assert cpu_linalg.lapack_only(jax.vmap(cho), x) == ()  # Cholesky has a fallback
    assert cpu_linalg.lapack_only(jax.vmap(in_scan), jnp.ones((4, 3, 3))) == ("eigh",)  # arrays too


def test_the_runner_warns_of_an_env_step_that_still_calls_lapack():
    from brax.envs.base import Wrapper

    import envs
    from experiments.runner import lapack_warning

    class EigenStep(Wrapper):  # the unicycle, an eigen-decomposition in its step
        def step(self, state, action):
            nxt = self.env.step(state, action)
            return nxt.replace(obs=nxt.obs + 0.0 * jnp.linalg.eigvalsh(jnp.outer(nxt.obs, nxt.obs)))

    warning = lapack_warning(EigenStep(envs.make("unicycle")), "pkg.mod:eigen")
    if cpu_linalg.use_xla_linalg() and jax.default_backend() == "cpu":
        assert warning.startswith("env pkg.mod:eigen's step calls eigh, which jaxlib") and "deadlock" in warning
    else:
        assert warning is None
    assert lapack_warning(envs.make("unicycle"), "unicycle") is None


def test_no_registered_task_steps_through_a_decomposition_without_a_fallback():
    import envs  # so the runner traces only outside envs' steps for its warning

    for name in envs.names():
        env = envs.make(name)
        states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 2))
        actions = jax.ShapeDtypeStruct((2, env.action_size), jnp.float32)
        assert cpu_linalg.lapack_only(jax.vmap(env.step), states, actions) == (), name
