"""Constrained control tasks on the Brax env API, and the registry that names them.

`make(name)` builds an env from a registered name (`unicycle`, ...) or from `brax:NAME`, any env
registered in `brax.envs` (mjx backend by default). `default_overrides(name)` gives the config
values a task needs (its episode length, say), applied before the user's own.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from brax.envs.base import Env

from envs.unicycle import Unicycle


class EnvError(ValueError):
    """A user-facing problem with the env: unknown name, bad arguments, missing protocol piece."""


class UnknownEnvError(EnvError):
    """Raised for an env name that is neither registered nor a valid `brax:NAME`."""


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    factory: Callable[..., Env]
    overrides: dict[str, Any]
    doc: str


REGISTRY: dict[str, EnvSpec] = {
    "unicycle": EnvSpec(
        Unicycle,
        {"episode_length": 300, "total_env_steps": 2_000_000},
        "planar unicycle, acceleration control, 7 circular hazards (analytic)",
    ),
}

BRAX_PREFIX = "brax:"


def names() -> list[str]:
    """Registered env names (plus the `brax:NAME` form)."""
    return sorted(REGISTRY)


def _brax_names() -> list[str]:
    from brax import envs as brax_envs

    return sorted(brax_envs._envs)  # noqa: SLF001 - brax exposes no public listing


def make(name: str, **kwargs: Any) -> Env:
    """Builds the env called `name`, passing `kwargs` to its constructor."""
    if name in REGISTRY:
        return REGISTRY[name].factory(**kwargs)
    if name.startswith(BRAX_PREFIX):
        from brax import envs as brax_envs

        brax_name = name[len(BRAX_PREFIX):]
        if brax_name not in _brax_names():
            raise UnknownEnvError(
                f"unknown brax env {brax_name!r}; brax.envs has: {', '.join(_brax_names())}"
            )
        kwargs.setdefault("backend", "mjx")
        return brax_envs.get_environment(brax_name, **kwargs)
    raise UnknownEnvError(
        f"unknown env {name!r}; choose one of: {', '.join(names())}, or brax:NAME"
    )


def default_overrides(name: str) -> dict[str, Any]:
    """Config values the named task needs, before the user's own overrides."""
    if name in REGISTRY:
        return dict(REGISTRY[name].overrides)
    return {"episode_length": 1000}


def make_from_spec(name: str, kwargs: dict[str, Any]) -> Env:
    """`make`, turning constructor errors from bad `kwargs` into EnvError."""
    try:
        return make(name, **kwargs)
    except TypeError as e:
        raise EnvError(f"bad --env-kwargs for {name}: {e}") from None


def check_compatible(env: Env, spec, name: str) -> None:
    """Raises EnvError when the algorithm needs a protocol piece the env lacks."""
    needs = []
    if spec.barrier == "oracle":
        needs += ["constraint", "dynamics"]
    if spec.learns_barrier:
        needs += ["constraint", "dynamics", "cert_state", "cert_domain"]
    if spec.learns_lyapunov:
        needs += ["dynamics", "cert_state", "goal_state"]
    missing = sorted({n for n in needs if not hasattr(env, n)})
    if missing:
        raise EnvError(
            f"env {name} lacks {', '.join(missing)}, which this algorithm needs "
            "(see envs/README.md for the constrained-env protocol); it trains under --algo=ppo"
        )
