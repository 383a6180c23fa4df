"""Acting in the env: the one step that training and evaluation share (`env_step`), the training
rollout (`collect`) and the deterministic evaluation (`evaluate`).

A step of a batch of E envs: the policy proposes a_raw ~ pi(.|o) (the mean without a key);
a_nom = clip(a_raw, -1, 1); the safety filter (if any) maps a_nom to a_exec, which the env
executes. Arrays have leading shape (E,) per step, (T, E) stacked over a rollout.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import State

from nblc_jax.experience import state_cost
from nblc_jax.filter import ROLLOUT_KEYS, unfiltered_info
from nblc_jax.networks import gaussian_log_prob
from nblc_jax.param_keys import BARRIER, POLICY
from nblc_jax.parts import Parts
from nblc_jax.train_state import EnvCarry, TrainState

Array = jax.Array
EVAL_KEYS = ("return", "length", "cost", "cost_steps", "reached", "interventions", "infeasible", "correction")


class Action(NamedTuple):
    """The policy's proposal and the filter's answer for a batch of env states (leading (E,))."""

    a_raw: Array  # the sampled (or mean) proposal, unclipped: PPO's ratio is on it
    logp: Array  # log pi(a_raw | o)
    a_nom: Array  # clip(a_raw, -1, 1): what the filter is given
    a_exec: Array  # what the env executes
    filter_info: dict[str, Array]  # filter.ROLLOUT_KEYS
    s: Array  # the certificates' view of the state, (E, n) or (E, 0)
    s_goal: Array  # (E, n) or (E, 0)
    # env.step(state, a_exec) where the filter already simulated it (the experience-labelled
    # barrier's shield steps every candidate), else None
    next_state: Any = None


class EnvStep(NamedTuple):
    """One step of a batch of envs under the policy and the filter: `act`, then env.step."""

    action: Action
    next_state: State  # env.step(state, a_exec), before any auto-reset
    cost: Array  # (E,) the step's cost
    reached: Array  # (E,) the goal metric (zeros on an env without one)


class Transition(NamedTuple):
    """One rollout step for all envs (leading shape (E,), stacked to (T, E) by the scan)."""

    obs: Array
    next_obs: Array  # true next observation, before any auto-reset
    a_raw: Array
    logp: Array
    reward: Array  # env reward
    train_reward: Array  # reward - correction penalty
    cost: Array
    term: Array
    done: Array
    ep_return_done: Array  # the finished episode's return where done, else 0
    ep_cost_done: Array
    reached_done: Array
    s: Array  # certificate state vector, (E, n) or (E, 0)
    s_next: Array
    s_goal: Array
    a_exec: Array
    filter_info: dict[str, Array]
    env_state: Any = None  # the State x_t itself (experience-labelled barrier only)


# ---------------------------------------------------------------------------- acting
def _vmapped_or_empty(piece, state: State) -> Array:
    """A protocol piece State -> (n,) over a batch of states, or (E, 0) where it is missing."""
    if piece is None:
        return jnp.zeros(state.reward.shape + (0,))
    return jax.vmap(piece)(state)


def observe(parts: Parts, state: State) -> Array:
    """What the certificates see of a batch of env states: (E, n), or (E, 0) without any."""
    if parts.experience:
        return jax.vmap(parts.xcerts.observe)(state)
    return _vmapped_or_empty(parts.pieces.cert_state, state)


def lyap_on(parts: Parts, iteration: Array) -> Array:
    """1.0 once a soft Lyapunov term is past its warm-up (a fraction of all iterations)."""
    return (iteration >= parts.warmup_iters).astype(jnp.float32)


def act(parts: Parts, params, stats, state: State, key: Array | None, iteration=None, cert_buffers=None) -> Action:
    """Policy proposal and filtered action for a batch of env states.

    key=None acts deterministically (the mean); iteration (default: past every warm-up)
    gates the soft Lyapunov term; cert_buffers (the experience-labelled barrier's, for its
    input statistics) is needed by that barrier's filter only.
    """
    mean, log_std = parts.policy_net.apply(params[POLICY], parts.normalize_obs(stats, state.obs))
    if key is None:
        a_raw = mean
    else:
        a_raw = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    logp = gaussian_log_prob(a_raw, mean, log_std)
    a_nom = jnp.clip(a_raw, -1.0, 1.0)
    s, s_goal = observe(parts, state), _vmapped_or_empty(parts.pieces.goal_state, state)
    next_state = None
    if parts.experience:
        a_exec, info, next_state = jax.vmap(
            functools.partial(parts.step_filter, with_next=True), in_axes=(None, None, 0, 0)
        )(params[BARRIER], cert_buffers, state, a_nom)
    elif parts.action_filter is None:
        a_exec, info = a_nom, jax.vmap(lambda _: unfiltered_info())(a_nom)
    else:
        on = jnp.ones(()) if iteration is None else lyap_on(parts, iteration)
        a_exec, info = jax.vmap(parts.action_filter, in_axes=(None, 0, 0, 0, None))(
            params, s, a_nom, s_goal, on
        )
    return Action(a_raw, logp, a_nom, a_exec, {name: info[name] for name in ROLLOUT_KEYS}, s, s_goal, next_state)


def env_step(parts: Parts, ts: TrainState, state: State, key: Array | None) -> EnvStep:
    """The step that training and evaluation share: act (key=None: the mean), then execute
    a_exec in every env (or takes the next state the filter already simulated for it)."""
    action = act(parts, ts.params, ts.obs_stats, state, key, ts.iteration, ts.cert_buffers)
    nstate = action.next_state
    if nstate is None:
        nstate = jax.vmap(parts.env.step)(state, action.a_exec)
    action = action._replace(next_state=None)  # held once, in EnvStep
    reached = nstate.metrics["reached"] if parts.track_goal else jnp.zeros_like(nstate.reward)
    return EnvStep(action, nstate, state_cost(nstate), reached)


def mean_action(parts: Parts, ts: TrainState) -> Callable[[State], Array]:
    """The policy's deterministic action on one env state: the experience labels' feedback
    probe."""
    def act_one(state):
        mean, _ = parts.policy_net.apply(ts.params[POLICY], parts.normalize_obs(ts.obs_stats, state.obs))
        return jnp.clip(mean, -1.0, 1.0)

    return act_one


# ---------------------------------------------------------------------------- the rollout
def _where_done(done: Array, fresh, current):
    def pick(x, y):
        mask = done.reshape(done.shape + (1,) * (x.ndim - done.ndim))
        return jnp.where(mask, x, y)

    return jax.tree.map(pick, fresh, current)


def advance(carry: EnvCarry, st: EnvStep, s_next: Array, fresh: State, *, episode_length: int,
            correction_penalty: float, keep_env_state: bool) -> tuple[EnvCarry, Transition]:
    """The bookkeeping of one rollout step: the Transition of `st` taken from `carry`, and the
    carry after it, where every env whose episode ended restarts from its `fresh` reset state.

    An episode ends when the env terminates it (term) or at `episode_length` steps (truncation);
    done = max(term, trunc). The trained reward is r - correction_penalty |a_exec - a_nom|^2.
    s_next is the certificates' view of st.next_state (before any restart).
    """
    a, nstate, cost = st.action, st.next_state, st.cost
    steps = carry.steps + 1
    term = nstate.done.astype(jnp.float32)
    trunc = (steps >= episode_length).astype(jnp.float32) * (1.0 - term)
    done = jnp.maximum(term, trunc)
    ep_return = carry.ep_return + nstate.reward
    ep_cost = carry.ep_cost + cost
    correction2 = jnp.sum((a.a_exec - a.a_nom) ** 2, axis=-1)
    tr = Transition(
        obs=carry.state.obs,
        next_obs=nstate.obs,
        a_raw=a.a_raw,
        logp=a.logp,
        reward=nstate.reward,
        train_reward=nstate.reward - correction_penalty * correction2,
        cost=cost,
        term=term,
        done=done,
        ep_return_done=done * ep_return,
        ep_cost_done=done * ep_cost,
        reached_done=done * st.reached,
        s=a.s,
        s_next=s_next,
        s_goal=a.s_goal,
        a_exec=a.a_exec,
        filter_info=a.filter_info,
        env_state=carry.state if keep_env_state else None,
    )
    nstate = nstate.replace(done=jnp.zeros_like(nstate.done))
    new = EnvCarry(
        state=_where_done(done > 0, fresh, nstate),
        steps=jnp.where(done > 0, 0, steps),
        ep_return=ep_return * (1.0 - done),
        ep_cost=ep_cost * (1.0 - done),
    )
    return new, tr


def collect(parts: Parts, ts: TrainState, key: Array) -> tuple[EnvCarry, Transition]:
    """`unroll_length` steps of all envs with auto-reset to fresh, per-rollout reset states:
    (the env carry after them, the Transitions stacked to (T, E)).

    Each env that ends an episode restarts from its own reset state, drawn from a new key at
    the start of this rollout (one batched reset per rollout rather than per step, so an env
    ending twice within one rollout restarts from the same state both times).
    """
    config, E = parts.config, parts.config.num_envs
    k_reset, k_steps = jax.random.split(key)
    fresh = parts.shard(jax.vmap(parts.env.reset)(jax.random.split(k_reset, E)), E)

    def rollout_step(carry: EnvCarry, k_step):
        st = env_step(parts, ts, carry.state, k_step)
        new, tr = advance(carry, st, observe(parts, st.next_state), fresh,
                          episode_length=config.episode_length,
                          correction_penalty=parts.correction_penalty, keep_env_state=parts.experience)
        return parts.shard(new, E), parts.shard(tr, E)

    return jax.lax.scan(rollout_step, ts.env, jax.random.split(k_steps, config.unroll_length))


# ---------------------------------------------------------------------------- evaluation
def tally(acc: dict[str, Array], active: Array, st: EnvStep) -> dict[str, Array]:
    """The evaluation's per-episode sums (EVAL_KEYS, each (n,)) after the step `st`, counted
    only where the episode is still `active` (1.0, else 0.0); reached is a running max."""
    nstate, cost, finfo = st.next_state, st.cost, st.action.filter_info
    return {
        "return": acc["return"] + active * nstate.reward,
        "length": acc["length"] + active,
        "cost": acc["cost"] + active * cost,
        "cost_steps": acc["cost_steps"] + active * (cost > 0),
        "reached": jnp.maximum(acc["reached"], active * st.reached),
        "interventions": acc["interventions"] + active * finfo["intervened"],
        "infeasible": acc["infeasible"] + active * (1.0 - finfo["feasible"]),
        "correction": acc["correction"] + active * finfo["correction"],
    }


def evaluate(parts: Parts, ts: TrainState, key: Array, num_episodes: int | None = None) -> dict[str, Array]:
    """Deterministic episodes of up to `episode_length` steps, filter included.

    Runs `num_episodes` (default num_eval_envs) episodes in parallel and returns per-episode
    arrays (n,) of EVAL_KEYS: return, length, cost, cost_steps, reached, interventions,
    infeasible, correction (each summed over the episode; reached is 0/1).
    """
    config = parts.config
    n = config.num_eval_envs if num_episodes is None else num_episodes
    state = parts.shard(jax.vmap(parts.env.reset)(jax.random.split(key, n)), n)
    zeros = jnp.zeros(n)
    acc0 = {name: zeros for name in EVAL_KEYS}

    def eval_step(carry, _):
        state, active, acc = carry
        st = env_step(parts, ts, state, None)
        acc = tally(acc, active, st)
        active = active * (1.0 - st.next_state.done)
        return (st.next_state, active, acc), None

    (_, _, acc), _ = jax.lax.scan(eval_step, (state, jnp.ones(n), acc0), None, length=config.episode_length)
    return acc
