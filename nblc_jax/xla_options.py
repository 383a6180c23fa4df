"""XLA compiler options for this project's programs: `jit(f)` = `jax.jit(f, compiler_options=compiler_options())`.

On CPU, jaxlib 0.10 hands every reduction to a YNNPACK kernel of its own, a sum over two actions
included: about 100 us for (1280, 16, 2) floats, where XLA's own loop fuses it with its
neighbours for a sixth of that. The safety filter, the certificates and their gradients reduce
over actions, goal coordinates and hazards at every env step: with the option, `nblc` trains
13-29% faster on CPU and `ppo` 9% (docs/performance.md). `compiler_options()` keeps YNNPACK for
matrix products only. Elsewhere (GPU, or a jaxlib without the option) it is empty, so passing
it is always safe. The options change no result beyond float rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

_CPU_OPTIONS = (("xla_cpu_experimental_ynn_fusion_type", "LIBRARY_FUSION_TYPE_DOT"),)


@functools.cache
def _supported(backend: str) -> bool:
    if backend != "cpu":
        return False
    try:  # one tiny compile for the CPU: a jaxlib that lacks the option rejects it here
        cpu = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
        x = jax.ShapeDtypeStruct((2,), jnp.float32, sharding=cpu)
        jax.jit(jnp.sum, compiler_options=dict(_CPU_OPTIONS)).lower(x).compile()
    except Exception:  # noqa: BLE001 - any rejection means: compile without it
        return False
    return True


def compiler_options(backend: str | None = None) -> dict[str, str]:
    """The options for programs compiled for `backend` (default: JAX's default backend)."""
    backend = backend or jax.default_backend()
    return dict(_CPU_OPTIONS) if _supported(backend) else {}


def jit(fn, **kwargs):
    """`jax.jit(fn, **kwargs)` with `compiler_options()`: how the CLI compiles every program."""
    return jax.jit(fn, compiler_options=compiler_options(), **kwargs)
