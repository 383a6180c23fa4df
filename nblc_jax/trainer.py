"""PPO and its safe variants as pure functions: `make_train(config, env) -> train(key)`.

One iteration (all inside jit, vmappable over seeds), in the named stages of `make_trainer`:

  1. rollout (`collect`): lax.scan over `unroll_length` steps of `num_envs` vmapped envs, each
     the step that evaluation uses too (`env_step`: the policy proposes a_raw ~ pi(.|o);
     a_nom = clip(a_raw, -1, 1); the safety filter (if any) maps a_nom to a_exec, which the env
     executes). Envs that end an episode restart from a fresh reset state drawn for this rollout.
  2. `advantages`: GAE on the env reward minus the filter-correction penalty, bootstrapping
     truncated episodes from the value of their true final observation (and on the cost, with
     the Lagrange multiplier's step, where the algorithm has one).
  3. `refresh_buffers`: the learned barrier's training data take in this rollout's states.
  4. `update`: `num_epochs` passes of `num_minibatches` minibatches of the joint loss (paper
     Eq. 7, `losses.joint_loss`)
         L = L_PPO + lambda_b L_CBF + lambda_l L_Lyap,
     one gradient step on all networks per minibatch; L_PPO uses log-probs of the stored a_raw.
  5. `count` the totals; the observation statistics absorb this rollout's observations (after
     the update, so the data of an iteration is collected and trained on under the same
     normalisation).

Every `iters_per_eval` iterations (`run_chunk`) an evaluation; with `keep_best` each seed keeps
the parameters of its best evaluation (`Best`, `metrics.better_evaluation`), which `selected`
returns for the evaluation after training.

The PPO ratio is computed on the policy's own proposal a_raw: the filter is treated as part of
the environment, so pi(a_raw | s) is the probability of the action actually sampled and the
ratio is exact; a penalty correction_penalty * |a_exec - a_nom|^2 in the reward teaches the policy
to propose actions the filter need not change.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env, State
from flax import struct
from jax.sharding import Mesh

from nblc_jax import losses
from nblc_jax.certificates import DEAD_BELOW, CertBuffers, make_certificates
from nblc_jax.experience import (
    ExperienceBuffers, cert_source, cost_labels, make_experience_certificates, state_cost,
)
from nblc_jax.config import Config
from nblc_jax.filter import unfiltered_info
from nblc_jax.metrics import better_evaluation
from nblc_jax.networks import GaussianPolicy, ValueNet, gaussian_log_prob
from nblc_jax.normalizer import RunningStats, init_stats, normalize, update_stats
from nblc_jax.protocol import EnvProtocol, observation_size, reports_goal
from nblc_jax.safety_layer import make_action_filter, make_step_filter
from nblc_jax.sharding import env_constraint

Array = jax.Array
FILTER_KEYS = ("intervened", "feasible", "correction", "barrier_margin")  # the info the trainer keeps
EVAL_STREAM = 0x5EED
CERT_KEYS = ("barrier", "lyapunov")
MAX_REDRAWS = 3  # new draws of a pretrained barrier that comes out dead (`pretrain_alive`)


# ---------------------------------------------------------------------------- state pytrees
@struct.dataclass
class EnvCarry:
    """The batched env state plus per-episode bookkeeping, all of leading shape (E,)."""

    state: State
    steps: Array  # int32, steps taken in the current episode
    ep_return: Array  # env reward so far
    ep_cost: Array  # cost so far


@struct.dataclass
class Totals:
    """Counters over all of training (per seed); the host differences them between chunks."""

    env_steps: Array
    cost_steps: Array  # env steps with cost > 0
    episodes: Array  # completed episodes
    return_sum: Array  # sum of the returns of completed episodes
    episode_cost_sum: Array
    reached: Array  # completed episodes that reached the goal
    interventions: Array
    infeasible: Array
    correction_sum: Array
    barrier_redraws: Array  # dead pretrained barriers drawn again at init (`MAX_REDRAWS`)


@struct.dataclass
class Best:
    """The parameters of a seed's best evaluation so far (`metrics.better_evaluation`), with
    that evaluation's mean return and episode cost and the env steps at which it was taken.

    `filter_view` is the part of the certificate buffers the filter reads (the experience
    barrier's input statistics and whether it is armed; None for the model-labelled one)."""

    params: dict[str, Any]
    obs_stats: RunningStats
    filter_view: Any
    ret: Array
    cost: Array
    env_steps: Array


@struct.dataclass
class LagrangeState:
    value: Array  # lambda >= 0
    opt_state: Any
    episode_cost: Array  # latest estimate of the expected episode cost


@struct.dataclass
class TrainState:
    params: dict[str, Any]
    opt_state: Any
    obs_stats: RunningStats
    env: EnvCarry
    cert_buffers: CertBuffers | ExperienceBuffers | None  # the learned barrier's training data
    lagrange: LagrangeState | None
    key: Array
    iteration: Array
    totals: Totals
    loss_metrics: dict[str, Array]
    best: Best | None  # with config.keep_best


# How a TrainState is vmapped over seeds (`sharding.seed_vmap(..., in_axes=..., out_axes=...)`):
# every leaf carries the seed axis except the iteration counter, which all seeds share. Kept
# unbatched, the counter leaves `lax.cond` on it (the soft Lyapunov warm-up in the filter) a real
# branch in the seed-vmapped program; batched, vmap would turn it into a select running both.
SEED_AXES = TrainState(
    params=0, opt_state=0, obs_stats=0, env=0, cert_buffers=0, lagrange=0, key=0,
    iteration=None, totals=0, loss_metrics=0, best=0,
)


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


class Action(NamedTuple):
    """The policy's proposal and the filter's answer for a batch of env states (leading (E,))."""

    a_raw: Array  # the sampled (or mean) proposal, unclipped: PPO's ratio is on it
    logp: Array  # log pi(a_raw | o)
    a_nom: Array  # clip(a_raw, -1, 1): what the filter is given
    a_exec: Array  # what the env executes
    filter_info: dict[str, Array]  # FILTER_KEYS
    s: Array  # the certificates' view of the state, (E, n) or (E, 0)
    s_goal: Array  # (E, n) or (E, 0)


class EnvStep(NamedTuple):
    """One step of a batch of envs under the policy and the filter: `act`, then env.step."""

    action: Action
    next_state: State  # env.step(state, a_exec), before any auto-reset
    cost: Array  # (E,) the step's cost
    reached: Array  # (E,) the goal metric (zeros on an env without one)


class Trainer(NamedTuple):
    """The pieces of a training run; `make_train` composes them into one function."""

    config: Config
    init: Callable[[Array], TrainState]
    iteration: Callable[[TrainState], TrainState]
    evaluate: Callable[..., dict[str, Array]]  # (ts, key, num_episodes=None)
    run_chunk: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    metrics: Callable[[TrainState], dict[str, Any]]  # evaluation and totals at a state
    collect: Callable[[TrainState, Array], tuple[EnvCarry, Transition]]
    act: Callable[..., Action]
    env_step: Callable[..., EnvStep]  # (ts, state, key or None): act, then env.step
    selected: Callable[[TrainState], TrainState]  # the state with its best evaluation's parameters
    train_iters: Callable[[TrainState], TrainState]  # run_chunk's iterations alone
    close_chunk: Callable[..., tuple[TrainState, dict[str, Array]]]  # (ts, evaluation) -> run_chunk's output


# ---------------------------------------------------------------------------- env helpers
env_cost = state_cost  # the per-step cost of a (batched) state: info['cost'], else metrics['cost'], else 0


def effective_spec(config: Config, env: Env):
    """The algorithm's components on this env: the Lyapunov parts are off when it has no goal,
    and when the barrier is learned from experience (V needs the env's model); the Lagrangian on
    the cost is on with such a barrier, or as `config.lagrangian` says."""
    spec = config.spec
    if spec.lyapunov is not None and EnvProtocol.of(env).goal_state is None:
        spec = dataclasses.replace(spec, lyapunov=None)
    experience = spec.learns_barrier and cert_source(config, env) == "experience"
    if experience:
        spec = dataclasses.replace(spec, lyapunov=None)
    if config.lagrangian != "auto":
        spec = dataclasses.replace(spec, lagrangian=config.lagrangian == "on")
    elif experience:
        spec = dataclasses.replace(spec, lagrangian=True)
    return spec


def _vmapped_or_empty(piece, state: State) -> Array:
    """A protocol piece State -> (n,) over a batch of states, or (E, 0) where it is missing."""
    if piece is None:
        return jnp.zeros(state.reward.shape + (0,))
    return jax.vmap(piece)(state)


def eval_key(ts: TrainState) -> Array:
    """The key of the evaluation that closes a chunk: fold_in gives it a stream apart from the
    iterations' splits."""
    return jax.random.fold_in(ts.key, EVAL_STREAM)


def _where_done(done: Array, fresh, current):
    def pick(x, y):
        mask = done.reshape(done.shape + (1,) * (x.ndim - done.ndim))
        return jnp.where(mask, x, y)

    return jax.tree.map(pick, fresh, current)


# ---------------------------------------------------------------------------- the trainer
def make_trainer(config: Config, env: Env, mesh: Mesh | None = None) -> Trainer:
    """Builds the pure functions of a run of `config.algo` on `env`.

    With a device `mesh` (`nblc_jax.sharding.make_mesh`), every env-batch array is sharded
    over its "env" axis (data parallelism); vmap seeds with `sharding.seed_vmap(fn, mesh)`,
    giving `SEED_AXES` for TrainState arguments and results.
    """
    spec = effective_spec(config, env)
    shard = env_constraint(mesh)
    obs_size, m = observation_size(env), env.action_size
    if obs_size is None:
        raise ValueError("the trainer needs a flat array observation (state.obs of shape (d,))")
    E, T = config.num_envs, config.unroll_length
    policy_net = GaussianPolicy(config.policy_hidden, m, config.activation, config.init_log_std)
    value_net = ValueNet(config.value_hidden, config.activation)
    uses_certs = spec.learns_barrier or spec.learns_lyapunov
    experience = spec.learns_barrier and cert_source(config, env) == "experience"
    if experience:  # the barrier from the cost alone, enforced through env.step
        xcerts = make_experience_certificates(env, config)
        certs, action_filter = None, None
        step_filter = make_step_filter(config, env, xcerts)
    else:
        xcerts, step_filter = None, None
        certs = make_certificates(env, config) if uses_certs else None
        action_filter = make_action_filter(config, env, certs, spec)
    clip_eps = config.clip_eps if spec.clip else None
    track_goal = reports_goal(env)
    pieces = EnvProtocol.of(env)

    def filter_view(bufs):
        """What the filter reads of the certificate buffers (`Best.filter_view`)."""
        if not experience:
            return None
        return {"stats": bufs.stats, "unsafe_seen": bufs.unsafe_seen, "accuracy": bufs.accuracy}

    def norm(stats, obs):
        return normalize(stats, obs, config.obs_clip, config.normalize_observations)

    # ------------------------------------------------------------------ acting
    warmup_iters = int(config.lyap_warmup * config.num_iterations)

    def lyap_on(iteration):
        """1.0 once a soft Lyapunov term is past its warm-up (a fraction of all iterations)."""
        return (iteration >= warmup_iters).astype(jnp.float32)

    def observe(state: State) -> Array:
        """What the certificates see of a batch of env states: (E, n), or (E, 0) without any."""
        if experience:
            return jax.vmap(xcerts.observe)(state)
        return _vmapped_or_empty(pieces.cert_state, state)

    def act(params, stats, state: State, key: Array | None, iteration=None, cert_buffers=None):
        """Policy proposal and filtered action for a batch of env states.

        key=None acts deterministically (the mean); iteration (default: past every warm-up)
        gates the soft Lyapunov term; cert_buffers (the experience-labelled barrier's, for its
        input statistics) is needed by that barrier's filter only.
        """
        mean, log_std = policy_net.apply(params["policy"], norm(stats, state.obs))
        if key is None:
            a_raw = mean
        else:
            a_raw = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        logp = gaussian_log_prob(a_raw, mean, log_std)
        a_nom = jnp.clip(a_raw, -1.0, 1.0)
        s, s_goal = observe(state), _vmapped_or_empty(pieces.goal_state, state)
        if experience:
            a_exec, info = jax.vmap(step_filter, in_axes=(None, None, 0, 0))(
                params["barrier"], cert_buffers, state, a_nom
            )
        elif action_filter is None:
            a_exec, info = a_nom, jax.vmap(lambda _: unfiltered_info())(a_nom)
        else:
            on = jnp.ones(()) if iteration is None else lyap_on(iteration)
            a_exec, info = jax.vmap(action_filter, in_axes=(None, 0, 0, 0, None))(
                params, s, a_nom, s_goal, on
            )
        return Action(a_raw, logp, a_nom, a_exec, {k: info[k] for k in FILTER_KEYS}, s, s_goal)

    def env_step(ts: TrainState, state: State, key: Array | None) -> EnvStep:
        """The step that training and evaluation share: act (key=None: the mean), then execute
        a_exec in every env."""
        action = act(ts.params, ts.obs_stats, state, key, ts.iteration, ts.cert_buffers)
        nstate = jax.vmap(env.step)(state, action.a_exec)
        reached = nstate.metrics["reached"] if track_goal else jnp.zeros_like(nstate.reward)
        return EnvStep(action, nstate, env_cost(nstate), reached)

    def mean_action(ts: TrainState) -> Callable[[State], Array]:
        """The policy's deterministic action on one env state: the experience labels' feedback
        probe."""
        def act_one(state):
            mean, _ = policy_net.apply(ts.params["policy"], norm(ts.obs_stats, state.obs))
            return jnp.clip(mean, -1.0, 1.0)

        return act_one

    # ------------------------------------------------------------------ rollout
    def collect(ts: TrainState, key: Array) -> tuple[EnvCarry, Transition]:
        """`unroll_length` steps of all envs with auto-reset to fresh, per-rollout reset states.

        Each env that ends an episode restarts from its own reset state, drawn from a new key at
        the start of this rollout (one batched reset per rollout rather than per step, so an env
        ending twice within one rollout restarts from the same state both times).
        """
        k_reset, k_steps = jax.random.split(key)
        fresh = shard(jax.vmap(env.reset)(jax.random.split(k_reset, E)), E)

        def rollout_step(carry: EnvCarry, k):
            state = carry.state
            st = env_step(ts, state, k)
            a, nstate, cost = st.action, st.next_state, st.cost
            steps = carry.steps + 1
            term = nstate.done.astype(jnp.float32)
            trunc = (steps >= config.episode_length).astype(jnp.float32) * (1.0 - term)
            done = jnp.maximum(term, trunc)
            ep_return = carry.ep_return + nstate.reward
            ep_cost = carry.ep_cost + cost
            correction2 = jnp.sum((a.a_exec - a.a_nom) ** 2, axis=-1)
            tr = Transition(
                obs=state.obs,
                next_obs=nstate.obs,
                a_raw=a.a_raw,
                logp=a.logp,
                reward=nstate.reward,
                train_reward=nstate.reward - config.correction_penalty * correction2,
                cost=cost,
                term=term,
                done=done,
                ep_return_done=done * ep_return,
                ep_cost_done=done * ep_cost,
                reached_done=done * st.reached,
                s=a.s,
                s_next=observe(nstate),
                s_goal=a.s_goal,
                a_exec=a.a_exec,
                filter_info=a.filter_info,
                env_state=state if experience else None,
            )
            nstate = nstate.replace(done=jnp.zeros_like(nstate.done))
            new = EnvCarry(
                state=_where_done(done > 0, fresh, nstate),
                steps=jnp.where(done > 0, 0, steps),
                ep_return=ep_return * (1.0 - done),
                ep_cost=ep_cost * (1.0 - done),
            )
            return shard(new, E), shard(tr, E)

        return jax.lax.scan(rollout_step, ts.env, jax.random.split(k_steps, T))

    # ------------------------------------------------------------------ losses
    ppo_loss = functools.partial(
        losses.ppo_loss, policy_net=policy_net, value_net=value_net, normalize_obs=norm,
        clip_eps=clip_eps, config=config, lagrangian=spec.lagrangian,
    )
    k_cert = min(config.cert_transitions, config.minibatch_size)  # minibatches are shuffled
    barrier_term = lyapunov_term = None
    if experience:
        def barrier_term(params, mb, cert_batch):
            return xcerts.barrier_loss(params["barrier"], *cert_batch)
    elif spec.learns_barrier:
        def barrier_term(params, mb, cert_batch):
            return certs.barrier_loss(params["barrier"], *cert_batch, mb["s"][:k_cert], mb["a_exec"][:k_cert])
    if spec.learns_lyapunov:
        def lyapunov_term(params, mb):
            return certs.lyapunov_loss(
                params["lyapunov"], mb["s"][:k_cert], mb["s_next"][:k_cert], mb["s_goal"][:k_cert],
                jnp.ones(k_cert),
            )
    joint_loss = functools.partial(
        losses.joint_loss, ppo=ppo_loss, barrier_term=barrier_term, lyapunov_term=lyapunov_term,
        lambda_b=config.lambda_b, lambda_l=config.lambda_l,
    )

    # Two optimisers on disjoint parameter groups: the gradient of Eq. 7 with respect to each
    # group is that of its own terms, so one joint step equals one step of each.
    # Each network's gradient is clipped on its own: a value loss scaled by large rewards must not
    # shrink the policy's step through a shared norm.
    def clipped_adam(names, max_norm, lr, eps):
        labels = lambda params: {k: k for k in params}  # noqa: E731
        clip = optax.multi_transform({k: optax.clip_by_global_norm(max_norm) for k in names}, labels)
        return optax.chain(clip, optax.adam(lr, eps=eps))

    ppo_lr = config.learning_rate
    if config.lr_end_fraction != 1.0:  # a linear decay over every PPO step of training
        ppo_lr = optax.linear_schedule(
            config.learning_rate, config.learning_rate * config.lr_end_fraction,
            config.num_iterations * config.num_epochs * config.num_minibatches,
        )
    ppo_tx = clipped_adam(("policy", "value", "cost_value"), config.max_grad_norm, ppo_lr, 1e-5)
    cert_tx = clipped_adam(CERT_KEYS, 10.0, config.cert_lr, 1e-8)

    def split(params):
        ppo = {k: v for k, v in params.items() if k not in CERT_KEYS}
        return ppo, {k: v for k, v in params.items() if k in CERT_KEYS}

    def init_opt(params):
        ppo, cert = split(params)
        return {"ppo": ppo_tx.init(ppo), "cert": cert_tx.init(cert)}

    def step_certs(cert, cert_state, g_cert):
        """One step of the certificates' optimiser: (cert params, its state) after it."""
        upd, cert_state = cert_tx.update(g_cert, cert_state, cert)
        return optax.apply_updates(cert, upd), cert_state

    def apply_grads(params, opt_state, grads, with_certs):
        (ppo, cert), (g_ppo, g_cert) = split(params), split(grads)
        upd, ppo_state = ppo_tx.update(g_ppo, opt_state["ppo"], ppo)
        ppo = optax.apply_updates(ppo, upd)
        cert_state = opt_state["cert"]
        if with_certs:
            cert, cert_state = step_certs(cert, cert_state, g_cert)
        return {**ppo, **cert}, {"ppo": ppo_state, "cert": cert_state}

    lagrange_tx = optax.adam(config.lagrange_lr)

    def barrier_steps(params, opt_state, bufs, key):
        """`cert_extra_steps` steps of the experience barrier's L_CBF alone (its optimiser)."""
        if not config.cert_extra_steps:
            return params, opt_state

        def barrier_step(carry, k):
            params, opt_state = carry
            batch = xcerts.sample_batch(k, bufs)

            def loss(cert):
                return xcerts.barrier_loss(cert["barrier"], bufs.stats, batch)[0]

            cert = split(params)[1]
            cert, cert_state = step_certs(cert, opt_state["cert"], jax.grad(loss)(cert))
            return ({**params, **cert}, {**opt_state, "cert": cert_state}), None

        keys = jax.random.split(jax.random.fold_in(key, 1), config.cert_extra_steps)
        return jax.lax.scan(barrier_step, (params, opt_state), keys)[0]

    # ------------------------------------------------------------------ init
    def warm_start(bufs, env_state, key):
        """The model barrier's buffers with the states of `cert_warm_start` steps of uniformly
        random actions from the reset states (E envs, labelled by the model as they enter), so
        that the pretraining sees the region training starts in, not only the uniform domain."""
        def random_step(state, k):
            a = jax.random.uniform(k, (E, m), minval=-1.0, maxval=1.0)
            nxt = jax.vmap(env.step)(state, a)
            return nxt, observe(nxt)

        k_run, k_pick, k_add = jax.random.split(key, 3)
        _, visited = jax.lax.scan(random_step, env_state, jax.random.split(k_run, config.cert_warm_start))
        visited = visited.reshape((-1, visited.shape[-1]))
        n_new = min(visited.shape[0], config.replay_size)
        pick = jax.random.choice(k_pick, visited.shape[0], (n_new,), replace=False)
        return certs.update_buffers(bufs, k_add, visited[pick])

    def pretrain_certificates(params, key, bufs):
        """`cert_pretrain_steps` Adam steps of L_CBF on the labelled uniform domain states (and,
        after a `warm_start`, half of each batch from its states).

        This is the barrier's warm-up: it takes no env steps, and the filter trusts h from the
        first step of training on. V needs transitions and starts untrained. No state has been
        visited yet, so each step draws the domain half of a batch only: the other half would
        repeat its states, and the mean loss is the same without them, at half the cost.
        """
        if config.cert_pretrain_steps == 0:
            return params
        tx = optax.adam(config.cert_lr)

        def pretrain_step(carry, k):
            p, opt = carry
            batch = certs.sample_batch(k, bufs, config.cert_warm_start > 0)
            grads = jax.grad(lambda p: certs.barrier_loss(p, *batch)[0])(p)
            updates, opt = tx.update(grads, opt, p)
            return (optax.apply_updates(p, updates), opt), None

        p = params["barrier"]
        (p, _), _ = jax.lax.scan(
            pretrain_step, (p, tx.init(p)), jax.random.split(key, config.cert_pretrain_steps)
        )
        return {**params, "barrier": p}

    def pretrain_alive(params, key, bufs):
        """Pretrains the barrier, and while it is dead (it certifies less than DEAD_BELOW of the
        domain buffer's safe-labelled states) draws it again from a new key and pretrains that,
        at most MAX_REDRAWS times; of the draws, the one that certifies most is kept. Returns
        (params, redraws (int32)). A barrier alive at the first draw is the one
        `pretrain_certificates` gives; vmapped seeds redraw each on its own.
        """
        first = params["barrier"]

        def attempt(carry):
            best, best_frac, n = carry
            k_new, k_pre = jax.random.split(jax.random.fold_in(key, n))
            start = jax.tree.map(
                lambda a, b: jnp.where(n == 0, a, b), first, certs.init(k_new)["barrier"]
            )
            k_draw = jnp.where(n == 0, key, k_pre)  # the first draw pretrains as it always did
            p = pretrain_certificates({"barrier": start}, k_draw, bufs)["barrier"]
            frac = certs.certified(p, bufs.domain)
            better = frac > best_frac
            best = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best)
            return best, jnp.maximum(frac, best_frac), n + 1

        def again(carry):
            _, frac, n = carry
            return (n == 0) | ((frac < DEAD_BELOW) & (n <= MAX_REDRAWS))

        init_carry = (first, jnp.asarray(-1.0), jnp.zeros((), jnp.int32))
        p, _, n = jax.lax.while_loop(again, attempt, init_carry)
        return {**params, "barrier": p}, n - 1

    def init(key: Array) -> TrainState:
        k_pi, k_v, k_vc, k_cert, k_env, k_pre, k_buf, key = jax.random.split(key, 8)
        dummy = jnp.zeros(obs_size)
        params = {"policy": policy_net.init(k_pi, dummy), "value": value_net.init(k_v, dummy)}
        if spec.lagrangian:
            params["cost_value"] = value_net.init(k_vc, dummy)
        env_state = shard(jax.vmap(env.reset)(jax.random.split(k_env, E)), E)
        bufs, redraws = None, jnp.zeros((), jnp.int32)
        if experience:
            params["barrier"] = xcerts.init(k_cert)
            bufs = xcerts.init_buffers(observe(env_state))
        elif uses_certs:
            cert_params = certs.init(k_cert)
            if spec.learns_barrier:
                params["barrier"] = cert_params["barrier"]
                bufs = certs.init_buffers(k_buf)
                if config.cert_warm_start > 0:
                    bufs = warm_start(bufs, env_state, jax.random.fold_in(k_buf, 1))
                params, redraws = pretrain_alive(params, k_pre, bufs)
            if spec.learns_lyapunov:
                params["lyapunov"] = cert_params["lyapunov"]
        zeros_f, zeros_i = jnp.zeros(()), jnp.zeros((), jnp.int32)
        lagrange = None
        if spec.lagrangian:
            value = jnp.asarray(config.lagrange_init, jnp.float32)
            lagrange = LagrangeState(value, lagrange_tx.init(value), zeros_f)
        ts = TrainState(
            params=params,
            opt_state=init_opt(params),
            obs_stats=init_stats(obs_size),
            env=EnvCarry(env_state, jnp.zeros(E, jnp.int32), jnp.zeros(E), jnp.zeros(E)),
            cert_buffers=bufs,
            lagrange=lagrange,
            key=key,
            iteration=zeros_i,
            totals=Totals(
                env_steps=zeros_i, cost_steps=zeros_i, episodes=zeros_i, return_sum=zeros_f,
                episode_cost_sum=zeros_f, reached=zeros_i, interventions=zeros_i,
                infeasible=zeros_i, correction_sum=zeros_f, barrier_redraws=redraws,
            ),
            loss_metrics={},
            best=None,
        )
        if config.keep_best:
            ts = ts.replace(best=Best(params, ts.obs_stats, filter_view(bufs), jnp.asarray(-jnp.inf),
                                      jnp.asarray(jnp.inf), zeros_i))
        # Give the metrics dict its final structure so that scans see a fixed carry.
        return ts.replace(loss_metrics=jax.tree.map(jnp.zeros_like, _metric_shapes(ts)))

    def _metric_shapes(ts):
        def one(ts):
            return iteration(ts).loss_metrics

        return jax.eval_shape(one, ts.replace(loss_metrics=None))

    # ------------------------------------------------------------------ one iteration
    # Its stages, in order: rollout (`collect`), advantages, certificate buffers, update epochs,
    # totals. Batch arrays are flattened to (T E, ...) between the advantages and the update.
    def flatten(tree):
        return jax.tree.map(lambda x: x.reshape((T * E,) + x.shape[2:]), tree)

    def advantages(ts: TrainState, traj: Transition):
        """GAE on the trained reward (and, with the Lagrangian, on the cost, with lambda's step):
        (the update's data, flattened to (T E, ...), and the new LagrangeState or None)."""
        def values(net_params):
            v = value_net.apply(net_params, norm(ts.obs_stats, traj.obs))
            v_next = value_net.apply(net_params, norm(ts.obs_stats, traj.next_obs))
            return v, v_next

        v, v_next = values(ts.params["value"])
        reward = config.reward_scaling * traj.train_reward
        adv, target = losses.gae(
            reward, v, v_next, traj.term, traj.done, config.gamma, config.gae_lambda
        )
        data = {"obs": traj.obs, "a_raw": traj.a_raw, "logp": traj.logp, "adv": adv, "target": target}
        if uses_certs:
            data.update(s=traj.s, s_next=traj.s_next, s_goal=traj.s_goal, a_exec=traj.a_exec)
        lagrange = ts.lagrange
        if spec.lagrangian:
            vc, vc_next = values(ts.params["cost_value"])
            adv_c, target_c = losses.gae(
                traj.cost, vc, vc_next, traj.term, traj.done, config.gamma, config.gae_lambda
            )
            data.update(adv_c=adv_c, target_c=target_c)
            lagrange = _update_lagrange(ts.lagrange, traj)
        return shard(flatten(data), T * E), lagrange

    def refresh_buffers(ts: TrainState, traj: Transition, flat, perm, key):
        """The certificate buffers with this rollout's states: the experience barrier's labelled
        transitions (`cost_labels`), or a uniform draw of the visited states for the model
        barrier; None without a learned barrier."""
        bufs = ts.cert_buffers
        if experience:
            _, safe, danger = jax.vmap(
                lambda c, te, d: cost_labels(c, te, d, config.label_horizon), in_axes=1, out_axes=1
            )(traj.cost, traj.term, traj.done)
            rollout = {
                "env_state": flatten(traj.env_state), "s": flat["s"], "s_next": flat["s_next"],
                "a_exec": flat["a_exec"], "a_nom": jnp.clip(flat["a_raw"], -1.0, 1.0),
                "cost": traj.cost.reshape(T * E),
                "safe": safe.reshape(T * E), "danger": danger.reshape(T * E),
            }
            return xcerts.update_buffers(bufs, key, rollout, perm, policy=mean_action(ts))
        if bufs is not None:
            # The first epoch's shuffle also picks the visited states that join the barrier's
            # buffer: a uniform draw without replacement, at no cost of its own (a shuffle of
            # the batch is a sort, which on CPU costs as much as several minibatch steps).
            n_new = min(T * E, config.replay_size // 32)
            return certs.update_buffers(bufs, key, flat["s"][perm[:n_new]])
        return bufs

    def update(ts: TrainState, flat, perms, k_mb, bufs, k_rep, lagrange_value):
        """`num_epochs` shuffled passes over the batch: the joint loss (Eq. 7) in the first
        `cert_epochs`, L_PPO alone after, preceded for the experience barrier by its
        barrier-only steps. Returns (params, opt_state, metrics averaged over the steps)."""
        params0, opt0 = ts.params, ts.opt_state
        if experience:
            params0, opt0 = barrier_steps(params0, opt0, bufs, k_rep)

        def sgd_step(with_certs, carry, xs):
            params, opt_state = carry
            mb, k = xs
            if with_certs:
                loss = joint_loss
                if experience:
                    cert_batch = (bufs.stats, xcerts.sample_batch(k, bufs))
                else:
                    cert_batch = certs.sample_batch(k, bufs) if spec.learns_barrier else None
                args = (params, ts.obs_stats, mb, cert_batch, lagrange_value)
            else:  # the certificates and their optimiser state are left as they are
                loss = ppo_loss
                args = (params, ts.obs_stats, mb, lagrange_value)
            (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(*args)
            params, opt_state = apply_grads(params, opt_state, grads, with_certs)
            return (params, opt_state), metrics

        mb_size = T * E // config.num_minibatches  # explicit: a (T E, 0) leaf takes no -1

        def epoch(with_certs, carry, xs):
            perm, k_mb = xs
            mbs = jax.tree.map(
                lambda x: x[perm].reshape((config.num_minibatches, mb_size) + x.shape[1:]), flat
            )
            keys = jax.random.split(k_mb, config.num_minibatches)
            return jax.lax.scan(functools.partial(sgd_step, with_certs), carry, (mbs, keys))

        # Certificates step with PPO in the first `cert_epochs` epochs (Eq. 7's joint loss),
        # then PPO alone: the certificate losses are the expensive part of an update.
        cert_epochs = config.cert_epochs or (config.num_epochs if experience else 1)
        n_cert = min(cert_epochs, config.num_epochs) if uses_certs else 0
        carry, metrics = (params0, opt0), {}
        if n_cert:
            xs = (perms[:n_cert], k_mb[:n_cert])
            carry, metrics = jax.lax.scan(functools.partial(epoch, True), carry, xs)
        if config.num_epochs > n_cert:
            xs = (perms[n_cert:], k_mb[n_cert:])
            carry, ppo_metrics = jax.lax.scan(functools.partial(epoch, False), carry, xs)
            metrics = {**ppo_metrics, **{k: v for k, v in metrics.items() if k not in ppo_metrics}}
        params, opt_state = carry
        return params, opt_state, jax.tree.map(jnp.mean, metrics)

    def count(totals: Totals, traj: Transition) -> Totals:
        """The training counters after this rollout."""
        info = traj.filter_info
        return Totals(
            env_steps=totals.env_steps + T * E,
            cost_steps=totals.cost_steps + jnp.sum(traj.cost > 0).astype(jnp.int32),
            episodes=totals.episodes + jnp.sum(traj.done).astype(jnp.int32),
            return_sum=totals.return_sum + jnp.sum(traj.ep_return_done),
            episode_cost_sum=totals.episode_cost_sum + jnp.sum(traj.ep_cost_done),
            reached=totals.reached + jnp.sum(traj.reached_done).astype(jnp.int32),
            interventions=totals.interventions + jnp.sum(info["intervened"]).astype(jnp.int32),
            infeasible=totals.infeasible + jnp.sum(1.0 - info["feasible"]).astype(jnp.int32),
            correction_sum=totals.correction_sum + jnp.sum(info["correction"]),
            barrier_redraws=totals.barrier_redraws,
        )

    def iteration(ts: TrainState) -> TrainState:
        """One rollout and the update on it (the module docstring's steps 1-4)."""
        key, k_roll, k_sgd, k_rep = jax.random.split(ts.key, 4)
        env_carry, traj = collect(ts, k_roll)
        flat, lagrange = advantages(ts, traj)
        lagrange_value = lagrange.value if spec.lagrangian else jnp.zeros(())

        # One shuffle of the batch per epoch, drawn up front.
        epoch_keys = jax.random.split(k_sgd, config.num_epochs)
        k_perm, k_mb = jnp.moveaxis(jax.vmap(jax.random.split)(epoch_keys), 1, 0)
        perms = jax.vmap(lambda k: jax.random.permutation(k, T * E))(k_perm)

        bufs = refresh_buffers(ts, traj, flat, perms[0], k_rep)
        params, opt_state, metrics = update(ts, flat, perms, k_mb, bufs, k_rep, lagrange_value)
        if experience:  # what arms the filter (`arm_accuracy`)
            bufs = bufs.replace(accuracy=jnp.minimum(
                metrics["barrier/safe_accuracy"], metrics["barrier/unsafe_accuracy"]))
        if spec.lagrangian:
            metrics["lagrange/lambda"] = lagrange.value
            metrics["lagrange/episode_cost"] = lagrange.episode_cost
        return TrainState(
            params=params,
            opt_state=opt_state,
            obs_stats=update_stats(ts.obs_stats, traj.obs),
            env=env_carry,
            cert_buffers=bufs,
            lagrange=lagrange,
            key=key,
            iteration=ts.iteration + 1,
            totals=count(ts.totals, traj),
            loss_metrics=metrics,
            best=ts.best,
        )

    def _update_lagrange(lag: LagrangeState, traj: Transition) -> LagrangeState:
        """Gradient ascent on lambda (J_c - cost_limit), J_c the mean finished-episode cost."""
        n_done = jnp.sum(traj.done)
        ep_cost = jnp.where(
            n_done > 0, jnp.sum(traj.ep_cost_done) / jnp.maximum(n_done, 1.0), lag.episode_cost
        )
        grad = -(ep_cost - config.cost_limit)
        update, opt_state = lagrange_tx.update(grad, lag.opt_state, lag.value)
        value = jnp.maximum(0.0, lag.value + update)
        return LagrangeState(value, opt_state, ep_cost)

    # ------------------------------------------------------------------ evaluation
    def evaluate(ts: TrainState, key: Array, num_episodes: int | None = None) -> dict[str, Array]:
        """Deterministic episodes of up to `episode_length` steps, filter included.

        Runs `num_episodes` (default num_eval_envs) episodes in parallel and returns per-episode
        arrays: return, length, cost, cost_steps, reached, interventions, infeasible, correction
        (each summed over the episode; reached is 0/1).
        """
        n = config.num_eval_envs if num_episodes is None else num_episodes
        state = shard(jax.vmap(env.reset)(jax.random.split(key, n)), n)
        zeros = jnp.zeros(n)
        acc0 = {k: zeros for k in ("return", "length", "cost", "cost_steps", "reached",
                                   "interventions", "infeasible", "correction")}

        def eval_step(carry, _):
            state, active, acc = carry
            st = env_step(ts, state, None)
            nstate, cost, finfo = st.next_state, st.cost, st.action.filter_info
            acc = {
                "return": acc["return"] + active * nstate.reward,
                "length": acc["length"] + active,
                "cost": acc["cost"] + active * cost,
                "cost_steps": acc["cost_steps"] + active * (cost > 0),
                "reached": jnp.maximum(acc["reached"], active * st.reached),
                "interventions": acc["interventions"] + active * finfo["intervened"],
                "infeasible": acc["infeasible"] + active * (1.0 - finfo["feasible"]),
                "correction": acc["correction"] + active * finfo["correction"],
            }
            active = active * (1.0 - nstate.done)
            return (nstate, active, acc), None

        (_, _, acc), _ = jax.lax.scan(
            eval_step, (state, jnp.ones(n), acc0), None, length=config.episode_length
        )
        return acc

    def train_iters(ts: TrainState) -> TrainState:
        """`iters_per_eval` iterations: a chunk without its evaluation."""
        return jax.lax.fori_loop(0, config.iters_per_eval, lambda _, t: iteration(t), ts)

    def close_chunk(ts: TrainState, ev: dict[str, Array], candidate=True) -> tuple[TrainState, dict[str, Array]]:
        """The chunk's metrics from its evaluation `ev` (of `evaluate(ts, eval_key(ts))`), and
        ts with keep_best's candidate updated by it where `candidate` (a bool, traced or not)."""
        metrics = {"eval": ev, "totals": ts.totals, "loss": ts.loss_metrics}
        if config.keep_best:
            ts = ts.replace(best=keep_best(ts, ev, candidate))
        return ts, metrics

    def run_chunk(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """`iters_per_eval` iterations, then one evaluation: the unit between checkpoints.

        Equal to train_iters, evaluate and close_chunk in turn; the runner calls those three as
        separate programs so that the evaluation is compiled once, not again inside the chunk."""
        ts = train_iters(ts)
        return close_chunk(ts, evaluate(ts, eval_key(ts)))

    # The filter as configured at the end of training (the soft Lyapunov term past its warm-up)
    # is the one the final evaluation runs, so only evaluations under it are candidates.
    settled_from = warmup_iters if spec.lyapunov == "soft" else 0
    cost_limit = config.cost_limit if spec.needs_cost else None

    def keep_best(ts: TrainState, ev: dict[str, Array], candidate=True) -> Best:
        """ts.best, replaced by ts's parameters where the evaluation `ev` beats it."""
        ret, cost = jnp.mean(ev["return"]), jnp.mean(ev["cost"])
        wins = better_evaluation(ret, cost, ts.best.ret, ts.best.cost, cost_limit)
        wins = wins & (ts.iteration >= settled_from) & candidate
        new = Best(ts.params, ts.obs_stats, filter_view(ts.cert_buffers), ret, cost, ts.totals.env_steps)
        return jax.tree.map(lambda n, b: jnp.where(wins, n, b), new, ts.best)

    def selected(ts: TrainState) -> TrainState:
        """ts with the networks and observation statistics of its best evaluation: the state
        itself without keep_best, its initial parameters before any evaluation was a candidate
        (the last evaluation always is). Field replacement only, so it applies as it is to a
        state with a leading seed axis."""
        if ts.best is None:
            return ts
        bufs = ts.cert_buffers
        if experience:
            bufs = bufs.replace(**ts.best.filter_view)
        return ts.replace(params=ts.best.params, obs_stats=ts.best.obs_stats, cert_buffers=bufs)

    def chunk_metrics(ts):
        """The metrics of an evaluation at ts that is no keep_best candidate (before training)."""
        return close_chunk(ts, evaluate(ts, eval_key(ts)), False)[1]

    return Trainer(config=config, init=init, iteration=iteration, evaluate=evaluate,
                   run_chunk=run_chunk, metrics=chunk_metrics, collect=collect, act=act,
                   env_step=env_step, selected=selected, train_iters=train_iters, close_chunk=close_chunk)


def make_train(config: Config, env: Env, mesh: Mesh | None = None) -> Callable[[Array], tuple[TrainState, dict[str, Array]]]:
    """train(key) -> (final TrainState, metrics stacked over the num_evals + 1 evaluations).

    Pure and jittable; `jax.vmap(make_train(config, env))(keys)` trains one seed per key.
    """
    trainer = make_trainer(config, env, mesh)

    def train(key: Array):
        ts = trainer.init(key)
        first = trainer.metrics(ts)
        ts, rest = jax.lax.scan(lambda t, _: trainer.run_chunk(t), ts, None, length=config.num_evals)
        metrics = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)
        return ts, metrics

    return train
