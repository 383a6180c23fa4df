"""The project's XLA compiler options: empty off CPU, and on CPU they take the reductions away from
YNNPACK without changing results beyond rounding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nblc_jax.xla_options import compiler_options


def _small_sums(x):
    return jnp.sum(jnp.tanh(x) * x, axis=-1)


def test_no_options_off_cpu():
    assert compiler_options("gpu") == {}
    assert compiler_options("tpu") == {}


def test_cpu_options_move_reductions_out_of_ynnpack_and_keep_results():
    opts = compiler_options("cpu")
    if not opts:
        pytest.skip("this jaxlib has no YNNPACK fusion option")
    x = jax.random.normal(jax.random.PRNGKey(0), (1280, 16, 2))  # the size of a filter's batch
    plain = jax.jit(_small_sums).lower(x).compile()
    tuned = jax.jit(_small_sums, compiler_options=opts).lower(x).compile()
    if not _ynn_kernels(plain):
        pytest.skip("this jaxlib does not hand such a reduction to YNNPACK")
    assert not _ynn_kernels(tuned)
    np.testing.assert_allclose(np.asarray(tuned(x)), np.asarray(plain(x)), rtol=1e-6, atol=1e-6)


def _ynn_kernels(compiled) -> int:
    return sum("__ynn_fusion" in line for line in compiled.as_text().splitlines())
