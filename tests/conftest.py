"""Shared test setup: CPU, float32, and small configs that compile quickly."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import pytest  # noqa: E402

from nblc_jax.config import Config  # noqa: E402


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
