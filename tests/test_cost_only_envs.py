"""Outside envs with nothing but a cost: a Brax env given one by `envs.with_cost`, its condition
linearised through its MJX pipeline step; the command line's `--cost-only`, its summary and
`experiments.evaluate` on the run. (Apart from tests/test_experience.py so that the two files'
compiles share the suite's two workers.)"""

import json

import jax
import jax.numpy as jnp
import numpy as np
from conftest import TINY_CLI, tiny_config
from test_experience import _random_barrier

import envs
from nblc_jax.experience import cert_source
from test_import_path import MODULE


def test_a_brax_env_given_a_cost_gets_the_step_condition_through_its_mjx_pipeline():
    """brax's inverted pendulum (mjx backend), given a cost by `envs.with_cost` (the cart beyond
    0.3 m): nblc accepts it, learning from experience, and the condition linearised through its
    own pipeline step matches a central difference of that step."""
    env = envs.with_cost(envs.make("brax:inverted_pendulum"),
                         lambda state: (jnp.abs(state.pipeline_state.q[0]) > 0.3).astype(jnp.float32))
    assert envs.has_cost(env)
    cfg = tiny_config(algo="nblc")
    assert cert_source(cfg, env) == "experience"
    envs.check_compatible(env, cfg.spec, "brax:inverted_pendulum")
    h = _random_barrier(env.observation_size, 2)
    a, u, eps = jnp.array([0.3]), jnp.array([1.0]), 1e-2

    @jax.jit  # one program of a jvp and two steps (linearize and vmap compile far slower)
    def check(x):
        _, lin = jax.jvp(lambda a: h(env.step(x, a)), (a,), (u,))
        up, down = env.step(x, a + eps * u), env.step(x, a - eps * u)
        return lin, (h(up) - h(down)) / (2 * eps), up.info["cost"], up.pipeline_state.q[0]

    lin, fd, cost, cart = check(jax.jit(env.reset)(jax.random.PRNGKey(0)))
    assert abs(float(fd)) > 0
    np.testing.assert_allclose(lin, fd, rtol=2e-2, atol=2e-4)
    assert float(cost) == float(abs(cart) > 0.3)


def test_the_cli_trains_an_env_cost_only_says_so_and_evaluates_it(tmp_path, capsys):
    from experiments.run import main

    out = tmp_path / "run"
    rc = main([f"--env={MODULE}:SafeSlider", "--cost-only", "--algo=nblc", "--seeds=1",
               f"--out={out}", *TINY_CLI])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "learned from experience" in printed and "also learns from the cost" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cert_source"] == "experience" and summary["cost_only"] is True
    assert summary["lagrangian"] is True and summary["label_horizon"] == 10  # the default's H
    assert "labels over 10 steps" in printed
    # a closed-form step (no physics backend): the probe guard follows the filter, and says so
    assert summary["guard"] == "probes" and "probes held for 40 steps" in printed
    assert summary["filter"]["guard_rate"] >= 0
    assert json.loads((out / "run.json").read_text())["cost_only"] is True
    from experiments.evaluate import main as evaluate  # restores the experience buffers too

    assert evaluate([str(out), "--episodes=4"]) == 0
    printed = capsys.readouterr().out
    assert '"episodes": 4' in printed and '"selected_env_steps"' in printed


def test_the_outside_example_env_needs_nothing_but_its_cost():
    """envs.outside:DriftCar, by import path: no protocol piece but the cost, so nblc learns its
    barrier from experience and the probe guard follows (a closed-form step); the cost marks the
    wall across the straight line and the corridor's edges, and its step is differentiable."""
    from nblc_jax.safety_layer import uses_backup_guard

    env = envs.make("envs.outside:DriftCar")
    cfg = tiny_config(algo="nblc")
    assert envs.has_cost(env) and cert_source(cfg, env) == "experience"
    assert uses_backup_guard(cfg, env)
    envs.check_compatible(env, cfg.spec, "envs.outside:DriftCar")
    from envs.outside import drift_car_cost

    points = jnp.array([[0.0, 0.0], [0.0, 0.99], [0.0, 1.01], [-1.0, 2.01], [0.3, 0.0], [1.0, -2.5]])
    np.testing.assert_array_equal(jax.vmap(drift_car_cost)(points), [1, 1, 0, 1, 0, 1])
    x = env.reset(jax.random.PRNGKey(0))
    grad = jax.jacfwd(lambda a: env.step(x, a).pipeline_state)(jnp.array([0.2, -0.3]))
    np.testing.assert_allclose(grad[2:], 0.05 * 3.0 * np.eye(2), rtol=1e-6)  # dv'/da = DT ACCEL
