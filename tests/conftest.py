"""Shared test setup: CPU, float32, and small configs that compile quickly."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite's programs are tiny and run once: XLA's CPU backend spends most of their time in LLVM's
# optimisation passes, which the first two flags turn down (about a third of the compile time),
# and in its MLIR fusion emitters, which the third replaces by the classic elemental emitters
# (30-50% less compile CPU again: the unicycle nblc iteration 14.7 -> 7.1 s, the cart-pole
# init 18 -> 11 s). Results change by float rounding only, and every comparison in the suite is
# made under the same flags (tests/test_sharding.py passes them on to its subprocess).
FAST_COMPILE = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
                "--xla_cpu_use_fusion_emitters=false")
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

from experiments.killtrials import TINY_FLAGS  # noqa: E402
from nblc_jax.config import Config  # noqa: E402


# ---- scheduling over the two xdist workers (pyproject: --dist loadgroup)
# Tests are dealt out one at a time, the slowest first (longest-processing-time first), so that
# the two workers finish together; the order is a scheduling hint only. Tests that share compiled
# programs through module-level jits, caches or module-scoped fixtures go to one worker as one
# unit (an xdist_group), so that those programs compile once. Measured on a 2-core CPU (sum of
# call and setup, seconds, under load): the order of RUN_FIRST.
SHARED_COMPILES = {
    "tests/test_filter.py": None, "tests/test_filter_adversarial.py": None,  # lru_cache'd jits
    "tests/test_cartpole.py": None, "tests/test_point_mass.py": None,  # module-level jits
    "tests/test_cli.py": "finished_run",  # only the tests of its module-scoped run
    "tests/test_sharding.py": "four_devices",  # its 4-device runs are the two-process test's reference
}
RUN_FIRST = [
    "tests/test_notebooks.py::",  # one xdist_group of its own (the file's mark), trains five times
    "tests/test_import_path.py::test_safe_algorithms_train_a_constrained_env_from_an_import_path[SafePlaygroundSlider]",
    "tests/test_sharding.py::",  # its group: the 4-device subprocess, then the two-process run
    "tests/test_tasks.py::test_short_nblc_run_from_the_cli[cartpole]",
    "tests/test_cli.py::test_a_run_writes_its_files",  # its group: the module-scoped run, resume
    "tests/test_trainer.py::test_vmapped_seeds_equal_separate_runs_with_the_filter",
    "tests/test_tasks.py::test_short_nblc_run_from_the_cli[point_mass]",
    "tests/test_filter.py::",
    "tests/test_cost_only_envs.py::test_a_brax_env_given_a_cost_gets_the_step_condition_through_its_mjx_pipeline",
    "tests/test_cost_only_envs.py::test_the_cli_trains_an_env_cost_only_says_so_and_evaluates_it",
    "tests/test_cartpole.py::",
    "tests/test_experience.py::test_nblc_learns_its_barrier_from_the_cost_of_an_env_with_nothing_else",
    "tests/test_tasks.py::test_short_nblc_run_from_the_cli[quadrotor]",
    "tests/test_point_mass.py::",
    "tests/test_trainer.py::test_vmapped_seeds_equal_separate_runs",
    "tests/test_import_path.py::test_ppo_trains_an_env_from_an_import_path[make_playground_slider]",
    "tests/test_import_path.py::test_safe_algorithms_train_a_constrained_env_from_an_import_path[SafeSlider]",
    "tests/test_certificates.py::test_a_dead_barrier_is_drawn_again_after_the_warm_start",
    "tests/test_trainer.py::test_ppo_learns_the_unicycle",
    "tests/test_certificates.py::test_barrier_loss_hinges_by_hand",
    "tests/test_trainer.py::test_seed_vmapped_chunk_keeps_the_warmup_branch",
    "tests/test_unicycle.py::test_trains_under_brax_ppo",
    "tests/test_certificates.py::test_pretrained_barrier_certifies_the_clear_states",
]


def _group(item):
    path = item.nodeid.split("::")[0]
    if path not in SHARED_COMPILES:
        return None
    fixture = SHARED_COMPILES[path]
    if fixture is not None and fixture not in getattr(item, "fixturenames", ()):
        return None
    return f"{path}:{fixture or 'module'}"


def pytest_collection_modifyitems(config, items):
    def rank(item):
        # the prefix must end at a test's name (a parametrisation or the end), not inside another
        hits = [i for i, p in enumerate(RUN_FIRST) if item.nodeid == p or item.nodeid.startswith(p)
                and (p.endswith("::") or item.nodeid[len(p)] == "[")]
        return min(hits, default=len(RUN_FIRST))

    groups = {}
    for item in items:
        name = _group(item)
        if name is not None:
            item.add_marker(pytest.mark.xdist_group(name))
            groups[name] = min(groups.get(name, len(RUN_FIRST)), rank(item))
    # A group keeps its tests together (stable sort, one rank for all of them): a module-scoped
    # fixture is then set up once.
    items.sort(key=lambda item: groups.get(_group(item), rank(item)) if _group(item) else rank(item))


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
TINY_CLI = TINY_FLAGS


@pytest.fixture
def tiny():
    return tiny_config
