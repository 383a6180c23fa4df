"""What an env provides beyond Brax's `Env`: the constrained-env protocol of envs/README.md, read
once into one typed description that the compatibility check and the trainer share.

Every piece is optional; a missing one (absent, or None) is None here. The cost signal is not a
member but a key of the state (`info['cost']` or `metrics['cost']`): `reports_cost`, like
`reports_goal`, traces `env.reset` abstractly to find it; so does `observation_size`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax

# What the model-labelled barrier needs besides the motion (`dynamics` or `integrate`).
MODEL_PIECES = ("constraint", "cert_state", "state_size", "cert_domain", "dt")


@dataclasses.dataclass(frozen=True)
class EnvProtocol:
    """The protocol pieces of one env (envs/README.md's table; None where missing)."""

    cert_state: Callable | None = None  # State -> (n,)
    state_size: int | None = None  # n
    dynamics: Callable | None = None  # (n,), (m,) -> (n,), ds/dt
    integrate: Callable | None = None  # (n,), (m,) -> (n,), the env's own discrete step
    dt: float | None = None  # seconds per env step
    constraint: Callable | None = None  # (n,) -> (), >= 0 when safe
    constraint_relative_degree: int = 1
    backup_action: Callable | None = None  # (n,) -> (m,)
    cert_domain: Any = None  # (low (n,), high (n,))
    cert_features: Callable | None = None  # (n,) -> (d,)
    barrier_features: Callable | None = None  # (n,) -> (d,) or (K, d)
    goal_state: Callable | None = None  # State -> (n,)
    goal_mask: Any = None  # (n,) of 0/1

    @classmethod
    def of(cls, env) -> "EnvProtocol":
        """The pieces `env` has (an attribute set to None counts as missing)."""
        found = {f.name: getattr(env, f.name, None) for f in dataclasses.fields(cls)}
        if found["constraint_relative_degree"] is None:
            found["constraint_relative_degree"] = 1
        return cls(**found)

    @property
    def has_motion(self) -> bool:
        return self.dynamics is not None or self.integrate is not None

    def missing_motion(self, kind: str = "auto") -> list[str]:
        """What the conditions' motion `kind` (config `motion`) needs that this env lacks:
        continuous needs `dynamics`; discrete (auto's choice without dynamics) `integrate` and `dt`."""
        if kind == "continuous":
            return self.missing(["dynamics"])
        if kind == "discrete" or self.dynamics is None:
            if self.integrate is None:
                return ["integrate" if kind == "discrete" else "dynamics or integrate"]
            return self.missing(["dt"])
        return []

    @property
    def has_model(self) -> bool:
        """Whether the model-labelled barrier has what it needs."""
        return not self.missing(MODEL_PIECES) and self.has_motion

    def missing(self, names) -> list[str]:
        """The names among `names` that this env lacks, sorted."""
        return sorted({n for n in names if getattr(self, n) is None})


def reports_cost(env) -> bool:
    """Whether the env's state carries a cost signal (info['cost'] or metrics['cost'])."""
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    return "cost" in state.info or "cost" in state.metrics


def reports_goal(env) -> bool:
    """Whether the env's state carries the goal metric metrics['reached']."""
    return "reached" in jax.eval_shape(env.reset, jax.random.PRNGKey(0)).metrics


def observation_size(env) -> int | None:
    """The length of the env's flat observation, from the shape of `env.reset`'s `obs` traced
    abstractly (`jax.eval_shape`); None when the observation is not one flat array (a dict, say).

    Brax's `PipelineEnv.observation_size` runs a whole reset eagerly, one small compiled program
    per operation: about 40 s for an MJX env on a CPU, against about 3 s traced.
    """
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    shape = getattr(obs, "shape", None)
    return int(shape[0]) if shape is not None and len(shape) == 1 else None
