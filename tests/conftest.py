"""Shared test setup: CPU, float32, and small configs that compile quickly."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite's programs are tiny and run once: XLA's CPU backend spends most of their time in LLVM's
# optimisation passes, which these flags turn down (about a third of the compile time; results
# change by float rounding only, and every comparison in the suite is made under the same flags).
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()
# The CLI's compilation cache goes to a directory of this test session, not the user's cache.
# The suite's own timings therefore include no entries from an earlier session. The process that
# makes it (under xdist, the controller, whose workers inherit the variable) removes it at the end.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile

    _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="nblc-test-jax-cache-")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import pytest  # noqa: E402

from nblc_jax.config import Config  # noqa: E402


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        import shutil

        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def tiny_config(**overrides) -> Config:
    """A run that compiles and trains in seconds: 32 envs x 16 steps, 2 evaluations."""
    values = dict(
        total_env_steps=32 * 16 * 4, num_envs=32, unroll_length=16, num_minibatches=4,
        num_epochs=2, num_evals=2, num_eval_envs=8, final_eval_episodes=8, episode_length=64,
        cert_pretrain_steps=20, cert_batch=64, replay_size=512,
    )
    values.update(overrides)
    return Config(**values)


def mujoco_data(model, s, a):
    """MuJoCo's own (C, float64) data of `model` at state s = (qpos, qvel) with ctrl a, forward
    dynamics computed: the reference the MJX tasks are tested against."""
    import mujoco
    import numpy as np

    data = mujoco.MjData(model)
    s = np.asarray(s, np.float64)
    data.qpos[:], data.qvel[:], data.ctrl[:] = s[: model.nq], s[model.nq :], np.asarray(a, np.float64)
    mujoco.mj_forward(model, data)
    return model, data


def mujoco_step(model, s, a, n_substeps):
    """The state (qpos, qvel) after n_substeps of MuJoCo's own mj_step from s with ctrl a."""
    import mujoco
    import numpy as np

    model, data = mujoco_data(model, s, a)
    for _ in range(n_substeps):
        mujoco.mj_step(model, data)
    return np.concatenate([data.qpos, data.qvel])


def euler_step_error(env, s, a, n_substeps):
    """(|q - f|, |q - (f + dt c df/dt)|) over a batch, q = (integrate(s, a) - s) / dt.

    For n semi-implicit Euler substeps, q = f + dt c * df/dt + O(dt^2), df/dt = J_f f along the
    flow (a jvp through MJX), c = (n + 1) / 2n on positions and (n - 1) / 2n on velocities: the
    first-order term should account for the step's whole deviation from f but a small remainder.
    """
    import jax
    import jax.numpy as jnp

    quotient = (jax.vmap(env.integrate)(s, a) - s) / env.dt
    f = jax.vmap(env.dynamics)(s, a)
    along_flow = lambda s, a, f: jax.jvp(lambda s: env.dynamics(s, a), (s,), (f,))[1]  # noqa: E731
    f_dot = jax.jit(jax.vmap(along_flow))(s, a, f)
    n, nv = n_substeps, s.shape[-1] // 2
    c = jnp.repeat(jnp.array([(n + 1) / (2 * n), (n - 1) / (2 * n)]), nv)
    return float(jnp.linalg.norm(quotient - f)), float(jnp.linalg.norm(quotient - (f + env.dt * c * f_dot)))


def lapack_calls(env, s, a):
    """How many of the lowered batched step, dynamics and dynamics-Jacobian programs mention
    LAPACK (lowered only, never compiled)."""
    import re

    import jax

    state = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), s.shape[0]))
    programs = [
        jax.jit(jax.vmap(env.step)).lower(state, a),
        jax.jit(jax.vmap(env.dynamics)).lower(s, a),
        jax.jit(jax.vmap(jax.jacrev(env.dynamics, argnums=(0, 1)))).lower(s, a),
    ]
    return sum(bool(re.search("lapack", p.as_text(), re.IGNORECASE)) for p in programs)


# The same tiny run through the command line's flags.
TINY_CLI = [
    "--num-envs=32", "--total-steps=6144", "--set", "unroll_length=16", "--set", "num_minibatches=4",
    "--set", "num_epochs=2", "--set", "num_evals=4", "--set", "num_eval_envs=8",
    "--set", "final_eval_episodes=16", "--set", "episode_length=64", "--set", "cert_pretrain_steps=20",
    "--set", "replay_size=512", "--set", "cert_batch=64",
]


@pytest.fixture
def tiny():
    return tiny_config
