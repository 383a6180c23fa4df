"""XLA compiler options for this project's programs: `jit(f)` = `jax.jit(f, compiler_options=compiler_options())`;
JAX's persistent compilation cache (`use_compilation_cache`), which the CLI turns on; and the GPU
autotuner, which the CLI turns off for reproducible runs (`pin_gpu_autotuner`).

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
import os
import warnings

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



def default_cache_dir() -> str:
    """$JAX_COMPILATION_CACHE_DIR if set, else $XDG_CACHE_HOME/nblc_jax/jax (~/.cache/...)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "nblc_jax", "jax")


def use_compilation_cache(path: str | None) -> None:
    """Turns JAX's persistent compilation cache on in directory `path` (None: off).

    A program compiled once (same shapes, same code, same jax and device) is then loaded from disk
    by the next process instead of compiled again; tracing and lowering still run. The cache key
    is a hash of the lowered program, its compiler options, the jax and jaxlib versions and the
    device, so a code change that changes a program misses the cache rather than reusing a stale
    entry. Every program is cached, however short its compile. JAX does not bound the
    directory's size (that needs the `filelock` package); delete it to reclaim the space. An
    entry that cannot be written (a full disk) is skipped without JAX's warning per program:
    it costs a compile in the next process, nothing in this one.
    """
    jax.config.update("jax_compilation_cache_dir", path)
    if path is not None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        warnings.filterwarnings("ignore", message="Error writing persistent compilation cache entry")


AUTOTUNE_OPTION = "xla_gpu_autotune_level"


def pin_gpu_autotuner(environ=None, pin: bool = True) -> str:
    """Turns XLA's GPU autotuner off for the programs of this process (`pin`), by appending
    `--xla_gpu_autotune_level=0` to $XLA_FLAGS in `environ` (default os.environ), unless $XLA_FLAGS
    already sets that level; returns the level in force: "0", the user's value, or "xla default"
    (`pin=False`, nothing set).

    Why: at its default level XLA times candidate kernels (matrix products, fusion tilings) on
    the card at hand and keeps the fastest, so timing noise picks different kernels in two
    processes, on two machines, or in two runs of one command on one machine, and with them
    a different float rounding: the same seed's learning curve differs from run to run. At
    level 0 it compiles the same kernels everywhere: the default unicycle command gave the same
    curves, to the last digit, on two H100 and two H200 machines (docs/performance.md), where
    at the default level four compiles gave four sets of curves. The price is the heuristics'
    kernels: about 17% more training time at the default sizes. XLA reads $XLA_FLAGS when JAX
    starts its first backend, so this must run before that (the CLI calls it before anything
    touches a device); on a CPU the option does nothing.
    """
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    for flag in flags.split():
        if flag.lstrip("-").startswith(AUTOTUNE_OPTION + "="):
            return flag.split("=", 1)[1]
    if not pin:
        return "xla default"
    environ["XLA_FLAGS"] = f"{flags} --{AUTOTUNE_OPTION}=0".strip()
    return "0"
