"""A task that goes wrong on purpose, for the fault tests: the unicycle, whose reward, cost or
observation turns NaN from a given step of an episode on, in a random fraction of its episodes
(a Brax `Wrapper`; the unicycle's model, constraint and goal pass through). By path:

    python -m experiments.run --env=tests.faulty_env:nan_after --env-kwargs='{"field": "reward", "p": 0.01}'
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Wrapper

import envs

FIELDS = ("reward", "cost", "obs")


class NanAfter(Wrapper):
    """`field` is NaN on every step from step `after` on of an episode drawn faulty (with
    probability `p`, at its reset)."""

    def __init__(self, env, field: str, after: int, p: float):
        if field not in FIELDS:
            raise TypeError(f"field must be one of {FIELDS}, got {field!r}")
        super().__init__(env)
        self.field, self.after, self.p = field, after, p

    def reset(self, rng):
        state = self.env.reset(rng)
        faulty = jax.random.uniform(jax.random.fold_in(rng, 7)) < self.p
        return state.replace(info={**state.info, "fault_t": jnp.where(faulty, 0, -(10**6)).astype(jnp.int32)})

    def step(self, state, action):
        t = state.info["fault_t"] + 1  # negative in a healthy episode
        nxt = self.env.step(state.replace(info={k: v for k, v in state.info.items() if k != "fault_t"}), action)
        poison = lambda x: jnp.where(t >= self.after, jnp.nan, x)  # noqa: E731
        info = {**nxt.info, "fault_t": t}
        if self.field == "cost":
            info["cost"] = poison(info["cost"])
        nxt = nxt.replace(info=info)
        if self.field == "reward":
            nxt = nxt.replace(reward=poison(nxt.reward))
        if self.field == "obs":
            nxt = nxt.replace(obs=poison(nxt.obs))
        return nxt


def nan_after(field: str = "reward", after: int = 10, p: float = 1.0) -> NanAfter:
    return NanAfter(envs.make("unicycle"), field, after, p)
