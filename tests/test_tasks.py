"""What every registered task shares: registration, compatibility with every algorithm, jit and
vmap over 1024 envs, cost in metrics and info, and a short nblc run from the CLI (the
unicycle's in test_cli.py)."""

import json

import jax
import numpy as np
import pytest
from conftest import TINY_CLI

import envs
from experiments.run import main
from nblc_jax.algos import ALGOS

TASKS = envs.names()


def test_the_suite_has_the_four_tasks():
    assert TASKS == ["cartpole", "point_mass", "quadrotor", "unicycle"]


@pytest.mark.parametrize("name", TASKS)
def test_registered_and_compatible_with_every_algorithm(name):
    env = envs.make(name)
    assert envs.default_overrides(name)["episode_length"] >= 200
    for spec in ALGOS.values():
        envs.check_compatible(env, spec, name)


@pytest.mark.parametrize("name", TASKS)
def test_jit_and_vmap_over_1024_envs(name):
    env = envs.make(name)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 1024))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (1024, env.action_size), minval=-1, maxval=1)
    nxt = jax.jit(jax.vmap(env.step))(state, actions)
    assert nxt.obs.shape == (1024, env.observation_size)
    assert nxt.reward.shape == nxt.done.shape == (1024,)
    assert nxt.metrics["cost"].shape == nxt.info["cost"].shape == (1024,)
    np.testing.assert_array_equal(nxt.metrics["cost"], nxt.info["cost"])
    assert set(np.unique(np.asarray(nxt.info["cost"]))) <= {0.0, 1.0}
    assert np.all(np.isfinite(np.asarray(nxt.obs)))


# The unicycle's run is test_cli.py's (two seeds, the same flags), which checks more of it.
@pytest.mark.parametrize("name", [t for t in TASKS if t != "unicycle"])
def test_short_nblc_run_from_the_cli(name, tmp_path, capsys):
    out = tmp_path / name
    # No Lyapunov warm-up: the filter then holds one copy of its projection, not two behind a
    # switch (tests/test_certificates.py tests the switch), which saves about a tenth here.
    rc = main([f"--env={name}", "--algo=nblc", "--seeds=1", f"--out={out}", "--quiet", *TINY_CLI,
               "--set", "lyap_warmup=0"])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["env"] == name and s["algo"] == "nblc" and s["total_env_steps"] >= 6144
    assert np.isfinite(s["eval"]["episode_return_mean"]) and 0 <= s["train"]["violation_rate"] <= 1
    assert s["filter"]["intervention_rate"] > 0  # the filter acted
