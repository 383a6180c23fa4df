"""What `make_trainer` builds once from (config, env), before anything is traced: `Parts`.

Every stage of training (`rollout`, `update`, `pretraining`, `trainer`) is a module-level
function of a `Parts` and explicit pytrees; none changes it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

from brax.envs.base import Env
from jax.sharding import Mesh

from nblc_jax import losses
from nblc_jax.algos import AlgoSpec
from nblc_jax.certificates import Certificates, make_certificates
from nblc_jax.config import EXPERIENCE_CORRECTION_PENALTY, Config
from nblc_jax.experience import ExperienceCertificates, cert_source, make_experience_certificates
from nblc_jax.networks import GaussianPolicy, ValueNet
from nblc_jax.normalizer import RunningStats, normalize
from nblc_jax.optimisers import Optimisers, make_optimisers
from nblc_jax.protocol import EnvProtocol, observation_size, reports_goal
from nblc_jax.safety_layer import make_action_filter, make_step_filter, uses_backup_guard
from nblc_jax.sharding import env_constraint


def effective_spec(config: Config, env: Env) -> AlgoSpec:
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


@dataclasses.dataclass(frozen=True)
class Parts:
    """The static pieces of a run: config, env, networks, certificates, filters, bound losses.

    Exactly one of `certs` (the model-labelled certificates, with `action_filter`) and `xcerts`
    (the experience-labelled barrier, with `step_filter`) is set where a certificate is learned;
    `experience` says which. Batch sizes: E = config.num_envs, T = config.unroll_length.
    """

    config: Config
    spec: AlgoSpec  # `effective_spec`
    env: Env
    pieces: EnvProtocol
    obs_size: int
    track_goal: bool  # the env reports metrics["reached"]
    shard: Callable[[Any, int], Any]  # (tree, n) -> tree with its (n, ...) leaves sharded over envs
    policy_net: GaussianPolicy
    value_net: ValueNet
    uses_certs: bool  # a barrier or a Lyapunov function is learned
    experience: bool  # the barrier is learned from the cost alone, enforced through env.step
    guarded: bool  # the learned barrier's filter is followed by its guard (`uses_backup_guard`)
    certs: Certificates | None
    xcerts: ExperienceCertificates | None
    action_filter: Callable | None  # (params, s, a_nom, s_goal, lyap_on) -> (a_exec, info)
    step_filter: Callable | None  # (barrier params, buffers, state, a_nom) -> (a_exec, info)
    ppo_loss: Callable[..., losses.Loss]  # (params, stats, mb, lagrange_value)
    joint_loss: Callable[..., losses.Loss]  # (params, stats, mb, cert_batch, lagrange_value)
    normalize_obs: Callable[[RunningStats, Any], Any]  # (stats, obs (..., o)) -> obs normalised
    opts: Optimisers
    warmup_iters: int  # iterations before a soft Lyapunov term is on
    correction_penalty: float  # kappa in r - kappa |a_exec - a_nom|^2 (`correction_penalty`)


def correction_penalty(config: Config, experience: bool) -> float:
    """kappa of the trained reward r - kappa |a_exec - a_nom|^2: `config.correction_penalty`,
    or where it is -1 (auto) 0 for a barrier learned from the model and
    `EXPERIENCE_CORRECTION_PENALTY` for one learned from the cost. The model-labelled filter
    certifies from the model, and a penalty on its corrections only teaches the policy to keep
    away from the hazards, which on the point mass and the unicycle left seeds short of the
    goal; the experience-labelled filter is as good as the states the policy visited, and the
    penalty keeps the policy from relying on it (docs/method.md, section 2)."""
    if config.correction_penalty >= 0:
        return float(config.correction_penalty)
    return EXPERIENCE_CORRECTION_PENALTY if experience else 0.0


def build_parts(config: Config, env: Env, mesh: Mesh | None = None) -> Parts:
    """The `Parts` of a run of `config.algo` on `env`; with a device `mesh`, env-batch arrays are
    sharded over its "env" axis (`sharding.env_constraint`)."""
    spec = effective_spec(config, env)
    obs_size = observation_size(env)
    if obs_size is None:
        raise ValueError("the trainer needs a flat array observation (state.obs of shape (d,))")
    policy_net = GaussianPolicy(config.policy_hidden, env.action_size, config.activation, config.init_log_std)
    value_net = ValueNet(config.value_hidden, config.activation)
    uses_certs = spec.learns_barrier or spec.learns_lyapunov
    experience = spec.learns_barrier and cert_source(config, env) == "experience"
    guarded = spec.has_filter and uses_backup_guard(config, env, spec)  # decided once, here
    if experience:
        xcerts = make_experience_certificates(env, config, guarded)
        certs, action_filter = None, None
        step_filter = make_step_filter(config, env, xcerts, spec, guarded)
    else:
        xcerts, step_filter = None, None
        certs = make_certificates(env, config) if uses_certs else None
        action_filter = make_action_filter(config, env, certs, spec, guarded)

    def norm(stats, obs):
        return normalize(stats, obs, config.obs_clip, config.normalize_observations)

    ppo_loss = functools.partial(
        losses.ppo_loss, policy_net=policy_net, value_net=value_net, normalize_obs=norm,
        clip_eps=config.clip_eps if spec.clip else None, config=config, lagrangian=spec.lagrangian,
    )
    rows = min(config.cert_transitions, config.minibatch_size)  # minibatches are shuffled
    barrier_term = lyapunov_term = None
    if experience:
        barrier_term = functools.partial(losses.experience_barrier_term, xcerts=xcerts)
    elif spec.learns_barrier:
        barrier_term = functools.partial(losses.model_barrier_term, certs=certs, rows=rows)
    if spec.learns_lyapunov:
        lyapunov_term = functools.partial(losses.lyapunov_term, certs=certs, rows=rows)
    joint_loss = functools.partial(
        losses.joint_loss, ppo=ppo_loss, barrier_term=barrier_term, lyapunov_term=lyapunov_term,
        lambda_b=config.lambda_b, lambda_l=config.lambda_l,
    )
    return Parts(
        config=config, spec=spec, env=env, pieces=EnvProtocol.of(env), obs_size=obs_size,
        track_goal=reports_goal(env), shard=env_constraint(mesh), policy_net=policy_net,
        value_net=value_net, uses_certs=uses_certs, experience=experience, guarded=guarded, certs=certs,
        xcerts=xcerts, action_filter=action_filter, step_filter=step_filter, ppo_loss=ppo_loss,
        joint_loss=joint_loss, normalize_obs=norm, opts=make_optimisers(config),
        warmup_iters=int(config.lyap_warmup * config.num_iterations),
        correction_penalty=correction_penalty(config, experience),
    )
