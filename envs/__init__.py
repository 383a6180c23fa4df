"""Constrained control tasks on the Brax env API, and the registry that names them.

`make(name)` builds an env from a registered name (`unicycle`, `point_mass`, ...), from
`brax:NAME`, any env registered in `brax.envs` (mjx backend by default), or from an import path
`package.module:ClassOrFactory`, called with the keyword arguments. `default_overrides(name)`
gives the config values a task needs (its episode length, say), applied before the user's own.

An env from an import path may be a Brax `Env` or any object with the same four members
(`reset(rng) -> state`, `step(state, action) -> state`, `observation_size`, `action_size`) whose
state has `obs`, `reward`, `done`, `metrics`, `info` and `replace`: a MuJoCo Playground env, whose
state keeps the physics in `data` rather than `pipeline_state`, qualifies as it is. The trainer
reads nothing else, so no adapter is needed.

`with_cost(env, cost_fn)` gives an env without a cost one; `cost_only(env)` hides every piece of
the constrained protocol, so that a registered task is trained as an outside env would be.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import operator
from typing import Any, Callable

import nblc_jax  # noqa: F401  (first: it silences mujoco.mjx's import notice)

import jax
import jax.numpy as jnp
from brax.envs.base import Env, Wrapper

from envs.cartpole import Cartpole
from envs.point_mass import PointMass
from envs.quadrotor import Quadrotor
from envs.unicycle import Unicycle
from nblc_jax.protocol import MODEL_PIECES, EnvProtocol, observation_size, reports_cost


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
    "point_mass": EnvSpec(
        PointMass,
        {"episode_length": 300},
        "point mass on a plane, force control, 5 circular hazards (MuJoCo through MJX)",
    ),
    "cartpole": EnvSpec(
        Cartpole,
        {"episode_length": 200},
        "cart-pole swing-up with a track limit |x| <= 1 m (MuJoCo through MJX)",
    ),
    "quadrotor": EnvSpec(
        Quadrotor,
        # No certificate settings of its own: its 2 s label horizon is derived
        # (`certificates.backup_horizon`: 40 steps), and the filter's backup guard holds it
        # where the barrier alone did not (docs/method.md; it used to need a wider buffer, a
        # gentler class-K gain and more pretraining, and still violated on 5-9% of its steps).
        {"episode_length": 200},
        "planar quadrotor, two thrusts, floor and a disc obstacle (analytic)",
    ),
}

BRAX_PREFIX = "brax:"
ENV_MEMBERS = ("reset", "step", "observation_size", "action_size")


def names() -> list[str]:
    """Registered env names (besides the `brax:NAME` and `module:Factory` forms)."""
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
    if ":" in name:
        return _make_from_import_path(name, kwargs)
    raise UnknownEnvError(
        f"unknown env {name!r}; choose one of: {', '.join(names())}, brax:NAME, "
        "or package.module:ClassOrFactory"
    )


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__


def _make_from_import_path(path: str, kwargs: dict[str, Any]) -> Env:
    """Imports `package.module`, looks up `ClassOrFactory` (dots allowed) and calls it."""
    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise UnknownEnvError(f"env {path!r}: expected the form package.module:ClassOrFactory")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as e:
        raise UnknownEnvError(f"env {path!r}: cannot import {module_name} ({_first_line(e)})") from None
    except Exception as e:  # the module itself failed: report it in one line
        raise EnvError(f"env {path!r}: importing {module_name} failed ({_first_line(e)})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UnknownEnvError(f"env {path!r}: {module_name} has no attribute {attr}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise EnvError(f"env {path!r}: {attr} is a {type(obj).__name__}, not a class or factory")
    if kwargs:  # kwargs the factory does not take are the user's --env-kwargs, not the env's bug
        try:
            inspect.signature(obj).bind(**kwargs)
        except TypeError as e:
            raise EnvError(f"bad --env-kwargs for {path}: {e}") from None
        except ValueError:  # no signature to check (a builtin): the call below tells
            pass
    try:
        env = obj(**kwargs)
    except Exception as e:  # the env's own code failed: report it in one line, as an import's
        raise EnvError(f"env {path!r}: {attr}(...) failed ({_first_line(e)})") from None
    missing = [n for n in ENV_MEMBERS if not hasattr(env, n)]
    if missing:
        raise EnvError(
            f"env {path!r}: {attr}(...) gave a {type(env).__name__}, not an env (it lacks "
            f"{', '.join(missing)})"
        )
    # The observation's size from reset's traced output, not the env's `observation_size`: on a
    # Brax MJX env that property runs a reset eagerly (about 40 s on a CPU).
    try:
        size = observation_size(env)
    except Exception as e:  # reset, traced, failed
        raise EnvError(f"env {path!r}: its reset failed ({_first_line(e)})") from None
    if size is None:
        raise EnvError(f"env {path!r}: its observation is not one flat array; the trainer needs flat "
                       "array observations and actions (an int size)")
    try:
        operator.index(env.action_size)
    except TypeError:
        raise EnvError(
            f"env {path!r}: action_size is {env.action_size!r}; the trainer needs flat array "
            "observations and actions (an int size)"
        ) from None
    return env


class CostOnly(Env):
    """An env seen as an outside safe-RL task sees it: the Brax members, its step length and the
    cost in its state, nothing of the constrained protocol (no model, constraint, backup, goal).

    Unlike `brax.envs.Wrapper`, which forwards every attribute to the env it wraps, this hides
    them, so `nblc` learns its barrier from experience (`nblc_jax.experience`). The states are
    the env's own: the physics stays in `pipeline_state` (or `data`), as in any Brax env.
    """

    def __init__(self, env: Env):
        self._env = env

    def reset(self, rng: jax.Array):
        return self._env.reset(rng)

    def step(self, state, action: jax.Array):
        return self._env.step(state, action)

    @property
    def observation_size(self) -> int:
        return observation_size(self)  # traced: the inner env's own may run a reset eagerly

    @property
    def action_size(self) -> int:
        return self._env.action_size

    @property
    def backend(self) -> str:
        return getattr(self._env, "backend", "unknown")

    @property
    def dt(self) -> float:
        return self._env.dt

    @property
    def unwrapped(self) -> Env:
        return self._env


class WithCost(Wrapper):
    """An env given a cost: `state.info["cost"] = cost_fn(state)` after every step (0 at reset),
    for a Brax env (say one of `brax.envs`) that has none. Everything else is the env's own."""

    def __init__(self, env: Env, cost_fn: Callable[[Any], jax.Array]):
        super().__init__(env)
        self.cost_fn = cost_fn

    def reset(self, rng: jax.Array):
        state = self.env.reset(rng)
        return state.replace(info={**state.info, "cost": jnp.zeros(())})

    @property
    def observation_size(self) -> int:
        return observation_size(self)  # traced: Brax's own runs a reset eagerly

    def step(self, state, action: jax.Array):
        state = self.env.step(state, action)
        cost = jnp.asarray(self.cost_fn(state), jnp.float32)
        return state.replace(info={**state.info, "cost": cost})


def with_cost(env: Env, cost_fn: Callable[[Any], jax.Array]) -> WithCost:
    """`env` with the cost `cost_fn(state)` (> 0 on a violating step) in `state.info` (see `WithCost`)."""
    return WithCost(env, cost_fn)


def cost_only(env: Env) -> CostOnly:
    """`env` with only what an outside constrained env provides (see `CostOnly`)."""
    return CostOnly(env)


EPISODE_KEYS = ("episode_length", "total_env_steps")  # what a task's overrides may say of itself


def default_overrides(name: str, cost_only: bool = False) -> dict[str, Any]:
    """Config values the named task needs, before the user's own overrides.

    cost_only=True keeps only its episode length and budget: its certificate settings were
    chosen for the model-labelled barrier, and an outside env would bring none.
    """
    if name in REGISTRY:
        values = dict(REGISTRY[name].overrides)
        return {k: v for k, v in values.items() if k in EPISODE_KEYS} if cost_only else values
    return {"episode_length": 1000}


def make_from_spec(name: str, kwargs: dict[str, Any]) -> Env:
    """`make`, turning constructor errors from bad `kwargs` into EnvError."""
    try:
        return make(name, **kwargs)
    except TypeError as e:
        raise EnvError(f"bad --env-kwargs for {name}: {e}") from None


has_cost = reports_cost  # kept under its old name


def check_compatible(env: Env, spec, name: str, cert_source: str = "auto", motion: str = "auto",
                     backup_guard: str = "auto") -> None:
    """Raises EnvError when the algorithm (its `AlgoSpec`) needs a protocol piece the env lacks.

    The learned barrier needs only the cost where it learns from experience (`cert_source`
    "experience", or "auto" on an env without the model's pieces); from the model, it needs them
    (`nblc_jax.protocol.MODEL_PIECES`).

    Motion may come as continuous-time `dynamics` or, failing that, the env's differentiable
    discrete step `integrate` with its `dt`; `motion` (the config field) "continuous" asks for
    the first, "discrete" for the second; a barrier learned from experience always conditions
    on the env's step, so "continuous" is an error there. A missing `goal_state` is not an error: the
    Lyapunov parts are then off (`nblc_jax.parts.effective_spec`) and the run says so.
    `backup_guard` "on" needs a learned barrier and what its guard simulates
    (`nblc_jax.safety_layer.guard_pieces`: from the model, the env's `integrate` (and its
    `backup_action` where it has one); from experience, its step alone).
    """
    if spec.needs_cost and not reports_cost(env):
        raise EnvError(
            f"env {name} reports no cost (state.info['cost'] or state.metrics['cost']), which "
            "the safe algorithms need (see envs/README.md); it trains under --algo=ppo"
        )
    pieces = EnvProtocol.of(env)
    needs = []
    lyapunov = spec.learns_lyapunov and pieces.goal_state is not None
    source = None
    if spec.learns_barrier:
        from nblc_jax.experience import resolve_source

        source = resolve_source(cert_source, env)
        lyapunov = lyapunov and source == "model"
    if spec.barrier == "oracle":
        needs += ["constraint"]
    if source == "model":
        needs += list(MODEL_PIECES)
    if lyapunov:
        needs += ["cert_state", "state_size", "dt"]
    missing = pieces.missing(needs)
    if spec.barrier == "oracle" or source == "model" or lyapunov:
        missing = sorted(set(missing) | set(pieces.missing_motion(motion)))
    elif source == "experience" and motion == "continuous":
        raise EnvError(
            "motion=continuous does not apply to a barrier learned from experience: its filter "
            "conditions on the env's own step (discrete time); leave motion at auto"
        )
    if backup_guard == "on":
        from nblc_jax.safety_layer import guard_pieces

        guarded = guard_pieces(spec, source)
        if guarded is None:
            raise EnvError("backup_guard=on needs an algorithm with a learned barrier")
        missing = sorted(set(missing) | set(pieces.missing(list(guarded))))
    if missing:
        raise EnvError(
            f"env {name} lacks {', '.join(missing)}, which this algorithm needs "
            "(see envs/README.md for the constrained-env protocol); it trains under --algo=ppo"
        )
