"""Neural barrier h_theta and Lyapunov function V_psi, their losses, and the states they learn on.

Both see the env's state vector s (n,) through smooth features: `barrier_features(s)` for h
(per-object rows (K, d) give a soft-min over K copies of one small network), `cert_features(s)`
for V. V's default to s itself; h's to (cert_features(s), d(s), the rate of d at a = 0), d the
env's constraint (`barrier_inputs`). The barrier's features are standardised over the certificate
domain (`standardised`), so that no env needs to scale them by hand.

Barrier:   h(s) = MLP_theta(F_b(s)), or -tau logsumexp_k(-MLP_theta(F_b(s)_k) / tau);  safe set h > 0.
Lyapunov:  V(s) = |A_psi(F(s), F(s_g)) e|^2 + eps |e|^2,   e = (s - s_g)[goal coordinates] (d,),
           A_psi an MLP output reshaped to (k, d), k = cert_hidden[-1] // d,
so V >= eps |e|^2 > 0 off the goal set {e = 0} and V = 0 exactly on it, for any psi (positive
definite by construction, with a learned state-dependent metric A^T A). The goal coordinates
are those where the env's goal mask m is 1.

Labels. The clearance label of a state is computed with the env's own model:

    g(s) = min over the box-corner actions a of the least constraint value along
           `label_delay` steps of a, then H steps of the env's backup policy,

i.e. how close to a hazard the system can be forced if the filter reacts `label_delay` steps late
and then falls back to its safe-by-construction backup (braking, for a car), with
H = max(label_horizon, `backup_horizon(env)`), the backup's own time to its closest approach.
Without a backup policy the best of the probe actions held for the H steps stands in for it
(max over the box corners and a = 0, each held constant). g is measured in units of sigma,
the constraint's slope per unit of state (`constraint_scale`: 1 for a signed distance), so that
the thresholds below do not depend on the units d is written in. "unsafe" is g < buffer and
"safe" is g >= buffer + safe_margin: the buffer inflates the hazards so that the learned
boundary keeps its distance.
Labels are computed once, when a state enters a buffer, not in every gradient step.

Losses (masked means over a batch of labelled states):

  L_CBF = 10 mean_unsafe |h - (g - buffer - eps_b)|                 (h tracks the clearance)
        + mean_safe relu(eps_b - h)                                 (h > 0 where safe)
        + mean relu(eps_d - (max_{a in box} h_dot(s, a) + alpha max(h, 0)))
              (a certifying action exists where h >= 0, and h can be raised where h < 0)
        + mean_{executed, h >= 0} relu(-(grad h . f(s_t, a_t) + alpha h(s_t)))   (paper Eq. 5)

  L_Lyap = mean relu(V(s_{t+1}) - V(s_t) + c dt |m * (s_t - s_g)|^2)          (paper Eq. 6)

On unsafe states h is fitted to the clearance rather than only bounded by it: a bound leaves the
slope of h free, and with relative degree 2 the slope in the velocity is what the filter acts
through. L_Lyap is taken on the executed, filtered transitions only, so V becomes a Lyapunov
function of the safe closed loop the policy runs. A term asking for a decreasing action at every
state (a generic CLF) was tried and dropped: such a V ignores the hazards, and even as a soft
constraint it pulls the car into them against the barrier.

The derivative terms differentiate h and V with respect to s by autodiff (jax.jvp) through the
env's dynamics; their parameter gradients are second-order and also autodiff.
"""

from __future__ import annotations

import functools
import itertools
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from nblc_jax.filter import best_barrier_rate, box_probes, condition_in_action
from nblc_jax.networks import MLP
from nblc_jax.param_keys import BARRIER, LYAPUNOV
from nblc_jax.protocol import EnvProtocol
from nblc_jax.safety_layer import motion_model

Array = jax.Array
UNSAFE_WEIGHT = 10.0  # unsafe states are few; their term must win near the boundary
DEAD_BELOW = 0.5  # a barrier that certifies less of the model's safe states than this is dead


class BarrierNet(nn.Module):
    """features (d,) -> h;  or per-object features (K, d) -> softmin_k h_k, one shared MLP.

    The soft-min -tau logsumexp(-h_k / tau) is at most min_k h_k: it only shrinks the safe set.
    """

    hidden: tuple[int, ...]
    activation: str = "tanh"
    tau: float = 0.01

    @nn.compact
    def __call__(self, features: Array) -> Array:
        h = MLP(self.hidden, 1, self.activation)(features)[..., 0]
        if features.ndim == 1:
            return h
        return -self.tau * jax.nn.logsumexp(-h / self.tau, axis=-1)


class LyapunovPhi(nn.Module):
    """features (..., f) -> A (..., k, d), the state-dependent metric of V (d goal coordinates)."""

    hidden: tuple[int, ...]
    shape: tuple[int, int]  # (k, d)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, features: Array) -> Array:
        k, d = self.shape
        return MLP(self.hidden, k * d, self.activation)(features).reshape(features.shape[:-1] + (k, d))


# ---------------------------------------------------------------------------- state buffers
@struct.dataclass
class Replay:
    """Ring buffer of labelled states: states (R, n) and their clearance labels (R,)."""

    states: Array
    clearance: Array
    size: Array  # int32 scalar
    ptr: Array  # int32 scalar


def replay_init(capacity: int, n: int) -> Replay:
    zero = jnp.zeros((), jnp.int32)
    return Replay(jnp.zeros((capacity, n)), jnp.zeros(capacity), zero, zero)


def replay_add(replay: Replay, states: Array, clearance: Array) -> Replay:
    """Writes states (k, n) with labels (k,), k <= capacity, after the newest entry."""
    cap, k = replay.states.shape[0], states.shape[0]
    idx = (replay.ptr + jnp.arange(k)) % cap
    return Replay(
        replay.states.at[idx].set(states),
        replay.clearance.at[idx].set(clearance),
        jnp.minimum(replay.size + k, cap),
        (replay.ptr + k) % cap,
    )


def replay_sample(replay: Replay, key: Array, k: int) -> tuple[Array, Array]:
    """k labelled states drawn uniformly from the filled part (zeros while empty)."""
    idx = jax.random.randint(key, (k,), 0, jnp.maximum(replay.size, 1))
    return replay.states[idx], replay.clearance[idx]


@struct.dataclass
class CertBuffers:
    """The barrier's training states: uniform draws on the env's domain, and visited states."""

    domain: Replay
    visited: Replay


# ---------------------------------------------------------------------------- certificates
class Certificates(NamedTuple):
    """The certificate networks of one env, as pure functions of their parameters."""

    init: Callable[[Array], dict[str, Any]]
    barrier: Callable[[Any], Callable[[Array], Array]]  # params -> (s -> h(s))
    lyapunov: Callable[[Any, Array], Callable[[Array], Array]]  # (params, s_goal) -> (s -> V(s))
    clearance: Callable[[Array], Array]  # states (B, n) -> labels g (B,)
    labels: Callable[[Array], tuple[Array, Array, Array]]  # states -> (unsafe, safe, g)
    barrier_loss: Callable[..., tuple[Array, dict[str, Array]]]
    lyapunov_loss: Callable[..., tuple[Array, dict[str, Array]]]
    init_buffers: Callable[[Array], CertBuffers]
    update_buffers: Callable[[CertBuffers, Array, Array], CertBuffers]
    sample_batch: Callable[..., tuple[Array, Array]]  # (key, bufs, visited=True) -> (states, g)
    certified: Callable[[Any, Replay], Array]  # (barrier params, replay) -> certified fraction
    label_horizon: int  # backup steps behind each label: config's floor or `backup_horizon`
    backup_horizon: int  # the backup's own time to its closest approach (`backup_horizon`), >= 1
    constraint_scale: float  # sigma: labels are clearances in units of it (`constraint_scale`)


def _probe_actions(m: int) -> Array:
    """The corners of [-1, 1]^m for m <= 3, else the 2m face centres +-e_i (and 0)."""
    if m <= 3:
        return jnp.array(list(itertools.product([-1.0, 1.0], repeat=m)))
    eye = jnp.eye(m)
    return jnp.concatenate([eye, -eye, jnp.zeros((1, m))])


STANDARDISE_SAMPLES = 4096  # domain states the barrier's input statistics are taken over
BACKUP_SAMPLES = 256  # domain states the backup's closest approach is measured from
BACKUP_MAX_STEPS = 100  # how long the backup is simulated for it (5 s at dt = 0.05)


def domain_samples(low: Array, high: Array, samples: int) -> Array:
    """`samples` uniform states of the box [low, high] (samples, n), from one fixed key: the
    host-side surveys of the domain (feature statistics, the backup's rollouts, the constraint's
    slope) all see the same states."""
    return jax.random.uniform(jax.random.PRNGKey(0), (samples,) + jnp.shape(low), minval=low, maxval=high)


def standardised(features: Callable[[Array], Array], low: Array, high: Array,
                 samples: int = STANDARDISE_SAMPLES) -> Callable[[Array], Array]:
    """s -> (features(s) - mu) / sigma, mu and sigma (d,) the mean and standard deviation of each
    feature over `samples` states drawn uniformly from the box [low, high] (over the object rows
    too, for per-object features (K, d), so that rows stay comparable). A feature constant over
    the box keeps sigma = 1.

    The barrier's tanh units then start in their linear range whatever the env's units: inputs
    in metres over an arena of 100 would saturate them and leave a constant, dead barrier.
    """
    states = domain_samples(low, high, samples)
    f = jax.vmap(features)(states)
    axes = tuple(range(f.ndim - 1))
    mu, sigma = jnp.mean(f, axes), jnp.std(f, axes)
    sigma = jnp.where(sigma > 1e-6, sigma, 1.0)
    return lambda s: (features(s) - mu) / sigma


def barrier_inputs(env, motion: dict, features: Callable[[Array], Array]) -> Callable[[Array], Array]:
    """What the barrier network sees of s, before `standardised`: the env's `barrier_features(s)`
    where it has them, else (features(s), d(s), d_dot_0(s)) (d + 2,), with d the env's constraint
    and d_dot_0 its rate along the motion with a = 0 (`condition_in_action`: grad d . f(s, 0), or
    (d(s') - d(s)) / dt through the env's step).

    The constraint is what the labels measure clearance from, so a network given it need not
    rebuild the hazards' shape from the raw state within its pretraining; its drift rate is the
    first term of a high-order barrier (relative degree 2), toward which the labels' braking
    distance bends h. A plain MLP of the raw state of an env with five spherical hazards came out
    dead on 5 of 5 seeds, after every redraw; with these two inputs on none (docs/method.md,
    section 4).
    """
    pieces = EnvProtocol.of(env)
    if pieces.barrier_features is not None:
        return pieces.barrier_features
    zero = jnp.zeros(env.action_size)

    def inputs(s):
        d, rate = condition_in_action(env.constraint, motion["dynamics"], s, 0.0, motion["step"], motion["dt"])
        return jnp.concatenate([features(s), jnp.stack([d, rate(zero)])])

    return inputs


@functools.lru_cache(maxsize=16)  # per env object: a trainer, its checks and its tests share it
def _backup_rollouts(env, samples: int = BACKUP_SAMPLES, max_steps: int = BACKUP_MAX_STEPS):
    """From `samples` uniform states of `env.cert_domain` (a fixed key), the backup policy
    simulated for `max_steps` steps of `env.integrate`: d along each rollout (samples,
    max_steps + 1) and which state coordinates moved on any of them (n,) bool, as numpy
    arrays; None without a backup. One jitted program, run once on the host."""
    backup = EnvProtocol.of(env).backup_action
    if backup is None:
        return None
    low, high = env.cert_domain
    states = domain_samples(low, high, samples)

    @jax.jit
    @jax.vmap
    def rollout(s0):
        def body(s, _):
            s = env.integrate(s, backup(s))
            return s, (env.constraint(s), s != s0)

        _, (d, moved) = jax.lax.scan(body, s0, None, length=max_steps)
        return jnp.concatenate([env.constraint(s0)[None], d]), jnp.any(moved, axis=0)

    d, moved = jax.device_get(rollout(states))
    return np.asarray(d), np.any(moved, axis=0)


@functools.lru_cache(maxsize=16)
def constraint_scale(env, samples: int = STANDARDISE_SAMPLES) -> float:
    """sigma = median over `samples` uniform states of `env.cert_domain` (a fixed key) of
    |P grad d(s)|, P the state coordinates the env's motion moves, rounded to 3 significant
    digits: the constraint's units per unit of state, the unit the labels are measured in.

    A clearance label is g(s) / sigma, a distance in the state's own units, so that
    `barrier_buffer`, `barrier_safe_margin` and `barrier_eps` mean the same whatever units the
    env writes d in: for a signed distance (the protocol's d, and every registered task's)
    sigma is 1 exactly; the same unicycle with d in kilometres had every state labelled unsafe
    (g < 0.1 km), with d in millimetres its barrier certified about half its safe states. A
    slope, not a magnitude over the domain: a domain far larger than the reachable states does
    not inflate the buffer. P leaves out the coordinates the motion never changes (hazard
    centres carried in the state): those the backup's rollouts of `backup_horizon` leave
    unchanged (so no physics step is compiled for this alone), else, without a backup, those
    where `dynamics` is 0 for every box corner and a = 0, else none. 1 where the slope is 0 or
    not finite (a piecewise-constant d). Runs once, on the host, when the certificates are built.
    """
    pieces = EnvProtocol.of(env)
    low, high = env.cert_domain
    states = domain_samples(low, high, samples)
    grads = jax.device_get(jax.jit(jax.vmap(jax.grad(env.constraint)))(states))
    rollouts = _backup_rollouts(env, BACKUP_SAMPLES, BACKUP_MAX_STEPS)  # computed for the horizon anyway
    if rollouts is not None:
        mask = rollouts[1]
    elif pieces.dynamics is not None:
        probes = box_probes(-jnp.ones(env.action_size), jnp.ones(env.action_size))
        moves = jax.jit(jax.vmap(lambda s: jax.vmap(lambda a: env.dynamics(s, a) != 0)(probes)))
        mask = np.any(jax.device_get(moves(states[:BACKUP_SAMPLES])), axis=(0, 1))
    else:
        mask = np.ones(low.shape[0], bool)
    slope = np.median(np.linalg.norm(np.where(mask, np.asarray(grads, np.float64), 0.0), axis=-1))
    return float(f"{slope:.3g}") if np.isfinite(slope) and slope > 0 else 1.0


@functools.lru_cache(maxsize=16)
def backup_horizon(env, samples: int = BACKUP_SAMPLES, max_steps: int = BACKUP_MAX_STEPS,
                   tol: float = 1e-3) -> int:
    """Steps the env's backup policy needs to make its closest approach to a hazard.

    From `samples` uniform states of `env.cert_domain` (a fixed key) with constraint d > 0, the
    backup is simulated for `max_steps` steps of `env.integrate` (`_backup_rollouts`); per
    state, t* is the first step at which the running minimum of d comes within `tol` of its
    minimum over all the steps (after t*, the backup has brought the system to rest or away: d
    no longer falls). Returns max over the states of t* (0 without a backup). `tol` is in units
    of `constraint_scale`. A label that follows the backup for fewer steps misses the closest
    approach of some states and calls them safer than they are. Runs once, on the host, when
    the certificates are built.
    """
    rollouts = _backup_rollouts(env, samples, max_steps)  # positional, as constraint_scale calls it
    if rollouts is None:
        return 0
    d = rollouts[0]
    running = np.minimum.accumulate(d, axis=1)
    t = np.argmax(running <= running[:, -1:] + d.dtype.type(tol * constraint_scale(env)), axis=1)
    return int(np.max(np.where(d[:, 0] > 0, t, 0)))


def make_certificates(env, config) -> Certificates:
    """Builds the barrier and Lyapunov networks, labels and losses for `env` (module docstring).

    The env provides `dynamics`, `state_size`, `cert_domain`, `constraint` and optionally
    `cert_features`, `barrier_features`, `goal_mask`, `backup_action` and `integrate`.
    """
    pieces = EnvProtocol.of(env)
    features = pieces.cert_features or (lambda s: s)
    n, m = env.state_size, env.action_size
    a_low, a_high = -jnp.ones(m), jnp.ones(m)
    goal_mask = jnp.ones(n) if pieces.goal_mask is None else pieces.goal_mask
    backup = pieces.backup_action
    barrier_net = BarrierNet(config.cert_hidden, "tanh")
    goal_idx = np.flatnonzero(np.asarray(goal_mask))  # the d coordinates that define the goal
    d_goal = max(1, goal_idx.size)
    phi_net = LyapunovPhi(config.cert_hidden, (max(1, config.cert_hidden[-1] // d_goal), d_goal), "tanh")
    alpha, eps_b, eps_d = config.cbf_alpha, config.barrier_eps, config.barrier_dot_eps
    buffer, safe_margin = config.barrier_buffer, config.barrier_safe_margin
    lyap_c, lyap_eps, dt = config.lyap_c, config.lyap_eps, env.dt
    domain_low, domain_high = env.cert_domain
    probes = _probe_actions(m)
    held_probes = box_probes(a_low, a_high)  # the corners (face centres for m > 3) and 0: the held-probe guard's
    motion = motion_model(env, kind=config.motion)
    f, step, step_dt = motion["dynamics"], motion["step"], motion["dt"]
    b_features = standardised(barrier_inputs(env, motion, features), domain_low, domain_high)
    # label_horizon is a floor; the backup's own closest-approach time extends it (section 4 of
    # docs/method.md): 7 steps on the planar tasks, 40 on the quadrotor.
    t_closest = max(1, backup_horizon(env))
    horizon = max(config.label_horizon, t_closest)
    sigma = constraint_scale(env)

    def init(key):
        kb, kl = jax.random.split(key)
        f = features(jnp.zeros(n))
        return {
            BARRIER: barrier_net.init(kb, b_features(jnp.zeros(n))),
            LYAPUNOV: phi_net.init(kl, jnp.concatenate([f, f])),
        }

    def barrier(params):
        return lambda s: barrier_net.apply(params, b_features(s))

    def lyapunov(params, s_goal):
        f_goal = features(s_goal)

        def V(s):
            e = (s - s_goal)[goal_idx]
            A = phi_net.apply(params, jnp.concatenate([features(s), f_goal]))
            # |A e|^2 as a sum of products: vmapped, a (k, d) @ (d,) is a tiny GEMM per env.
            return jnp.sum(jnp.sum(A * e, axis=-1) ** 2) + lyap_eps * jnp.sum(e**2)

        return V

    # ------------------------------------------------------------------ labels
    def clearance_one(s):
        def rollout(s, policy, steps):
            def body(s, _):
                s = env.integrate(s, policy(s))
                return s, env.constraint(s)

            return jax.lax.scan(body, s, None, length=steps)

        def recovery(s1):
            if backup is not None:
                return jnp.min(rollout(s1, backup, horizon)[1])
            # No backup policy: the best of the held probe actions (and rest) stands in for one.
            held = lambda b: jnp.min(rollout(s1, lambda _: b, horizon)[1])  # noqa: E731
            return jnp.max(jax.vmap(held)(held_probes))

        def after_probe(a):
            s1, g1 = rollout(s, lambda _: a, config.label_delay)
            return jnp.minimum(jnp.min(g1, initial=jnp.inf), recovery(s1))

        return jnp.minimum(env.constraint(s), jnp.min(jax.vmap(after_probe)(probes))) / sigma

    def clearance(states):
        return jax.vmap(clearance_one)(states)

    def split_labels(g):
        return (g < buffer).astype(jnp.float32), (g >= buffer + safe_margin).astype(jnp.float32)

    def labels(states):
        g = clearance(states)
        return (*split_labels(g), g)

    # ------------------------------------------------------------------ losses
    def barrier_loss(params, states, g, executed_s=None, executed_a=None):
        """L_CBF on labelled states (B, n), g (B,) and, optionally, executed pairs (s_t, a_t)."""
        h = barrier(params)
        unsafe, safe = split_labels(g)
        h_s, rate = jax.vmap(
            lambda s: best_barrier_rate(h, f, s, a_low, a_high, step, step_dt, with_value=True)
        )(states)
        l_unsafe = _masked_mean(jnp.abs(h_s - (g - buffer - eps_b)), unsafe)
        l_safe = _masked_mean(jax.nn.relu(eps_b - h_s), safe)
        l_dot = jnp.mean(jax.nn.relu(eps_d - (rate + alpha * jnp.maximum(h_s, 0.0))))
        loss = UNSAFE_WEIGHT * l_unsafe + l_safe + l_dot
        metrics = {
            "barrier/unsafe_fit": l_unsafe,
            "barrier/safe_hinge": l_safe,
            "barrier/dot_hinge": l_dot,
            "barrier/unsafe_accuracy": _masked_mean((h_s < 0).astype(jnp.float32), unsafe),
            "barrier/safe_accuracy": _masked_mean((h_s > 0).astype(jnp.float32), safe),
        }
        if executed_s is not None:
            def executed_condition(s, a):
                h_s, cond = condition_in_action(h, f, s, alpha, step, step_dt)
                return h_s, cond(a)

            h_ex, cond_ex = jax.vmap(executed_condition)(executed_s, executed_a)
            ex_active = jax.lax.stop_gradient((h_ex >= 0).astype(jnp.float32))
            l_eq5 = _masked_mean(jax.nn.relu(-cond_ex), ex_active)
            loss = loss + l_eq5
            metrics["barrier/eq5_hinge"] = l_eq5
        return loss, metrics

    def lyapunov_loss(params, s_t, s_tp1, s_goal, valid):
        """Paper Eq. 6 on executed transitions s_t -> s_tp1 (B, n) toward goals s_goal (B, n)."""

        def per_sample(s, s_next, goal):
            V = lyapunov(params, goal)
            err2 = jnp.sum((goal_mask * (s - goal)) ** 2)
            return jax.nn.relu(V(s_next) - V(s) + lyap_c * dt * err2)

        hinge = jax.vmap(per_sample)(s_t, s_tp1, s_goal)
        l_eq6 = _masked_mean(hinge, valid)
        held = jax.lax.stop_gradient(_masked_mean((hinge <= 0).astype(jnp.float32), valid))
        return l_eq6, {"lyapunov/eq6_hinge": l_eq6, "lyapunov/decrease_rate": held}

    # ------------------------------------------------------------------ buffers
    def uniform(key, k):
        return jax.random.uniform(key, (k, n), minval=domain_low, maxval=domain_high)

    def init_buffers(key):
        """A domain buffer filled with `replay_size` labelled uniform states; no visited ones."""
        states = uniform(key, config.replay_size)
        domain = replay_add(replay_init(config.replay_size, n), states, clearance(states))
        return CertBuffers(domain, replay_init(config.replay_size, n))

    def update_buffers(bufs, key, visited_states):
        """Adds fresh uniform states and jittered copies of visited states (k, n), labelled."""
        k_dom, k_jit = jax.random.split(key)
        fresh = uniform(k_dom, visited_states.shape[0] // 4)
        jitter = config.replay_perturb * (domain_high - domain_low)
        near = visited_states + jitter * jax.random.normal(k_jit, visited_states.shape)
        near = jnp.clip(near, domain_low, domain_high)
        return CertBuffers(
            replay_add(bufs.domain, fresh, clearance(fresh)),
            replay_add(bufs.visited, near, clearance(near)),
        )

    def sample_batch(key, bufs, visited=True):
        """cert_batch labelled states: half from the domain buffer, half near visited states.

        visited=False (static) returns the domain half alone, for callers that know no state
        has been visited yet (the pretraining): the full batch would repeat each of its states.
        """
        k_dom, k_vis = jax.random.split(key)
        half = config.cert_batch // 2
        s_dom, g_dom = replay_sample(bufs.domain, k_dom, config.cert_batch - half)
        if not visited:
            return s_dom, g_dom
        s_vis, g_vis = replay_sample(bufs.visited, k_vis, half)
        empty = bufs.visited.size == 0  # until states are visited, both halves are uniform
        s_vis = jnp.where(empty, s_dom[:half], s_vis)
        g_vis = jnp.where(empty, g_dom[:half], g_vis)
        return jnp.concatenate([s_dom, s_vis]), jnp.concatenate([g_dom, g_vis])

    def certified(params, replay):
        """The fraction of the replay's safe-labelled states on which h > 0 (a scalar).

        A barrier below DEAD_BELOW is dead: its filter would brake almost everywhere."""
        valid = (jnp.arange(replay.states.shape[0]) < replay.size).astype(jnp.float32)
        _, safe = split_labels(replay.clearance)
        positive = (jax.vmap(barrier(params))(replay.states) > 0).astype(jnp.float32)
        return _masked_mean(positive, safe * valid)

    return Certificates(
        init, barrier, lyapunov, clearance, labels, barrier_loss, lyapunov_loss,
        init_buffers, update_buffers, sample_batch, certified, horizon, t_closest, sigma,
    )


def _masked_mean(x: Array, mask: Array) -> Array:
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)
