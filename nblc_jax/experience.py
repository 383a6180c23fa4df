"""The barrier learned from experience: labels from the cost signal alone, the condition through
the env's own differentiable step. Used where an env gives no analytic model (`cert_source`).

Certificate input. o(x) = env.cert_state(x) where the env defines it, else the observation
x.obs, standardised by running statistics of the visited o (clipped to +-10, as the policy's):

    h(x) = MLP_theta(z(o(x))),   z(o) = clip((o - mu) / sigma, -10, 10);   safe set h > 0.

Barrier condition, discrete time, on a full env state x under action a, with the rate
lam = min(1, cbf_alpha * dt) (dt the env's step length):

    c(x, a) = h(step(x, a)) - (1 - lam) h(x)  >=  0,

so h can fall by at most the fraction lam of itself per step, and a state with h > 0 stays in
h > 0. `nblc_jax.filter.step_project` enforces it per step through `env.step` itself.

Labels, from the cost alone, of two kinds:

  * of the rollout (`cost_labels`, per env, time-indexed as in rlax): cost_t > 0 marks the state
    s_{t+1} that the step ends in as unsafe; s_t is safe when the executed trajectory from it runs
    at least H = label_horizon steps without cost in its episode (or terminates without one). The
    steps-to-cost count also marks "danger" transitions (a cost within H steps), which get a
    buffer of their own so that rare unsafe states are not forgotten;
  * of the simulator (`probe_rollouts`), for each stored state x_t: each probe action a_j (the
    box corners and 0) held for H steps through env.step, with the cost each step reports
    (and, with `feedback_probe`, off by default, one more probe that acts by the policy's own
    mean action at every step, since no constant action holds an unstable system).
    If some probe stays cost-free, x_t is safe; if every probe meets a cost, x_t is unsafe unless
    its own executed trajectory proved it safe. This is the braking distance, learned from what
    the simulator says about the cost, where the model-labelled source reads it off an analytic
    constraint and a backup policy; no hazard geometry is given to it.

Replay. Each stored transition keeps o_t, o_{t+1}, its labels and the one-step look-ahead
observations o'_j = o(step(x_t, a_j)) of the probes, computed once when it is stored; the losses
then need no env. Two ring buffers, danger and any, and each gradient step draws half its batch
from each (class balance). Each rollout stores up to N = min(replay_size, T E) / 32 danger
transitions and N uniformly drawn ones (plus the explored states of a quarter of those), so
that the probes' look-aheads cost about 2 J H / 32 env steps per rollout step at any env count.

Loss, masked means over a replayed batch:

    L_CBF = 10 mean_{unsafe_{t+1}} relu(eps + h(o_{t+1}))                 (cost > 0  ->  h < 0)
          + 10 mean_{unsafe_t} relu(eps + h(o_t))                         (no probe escapes)
          + mean_{safe_t} relu(eps - h(o_t))                              (a safe future -> h > 0)
          + mean relu(-(max_j h(o'_j) - (1 - lam) h(o_t)))                (some action keeps c >= 0)

with j over the probes and the executed action (o_{t+1}), so the paper's Eq. 5 on executed
transitions is one member of the max. The last term is a max-backup of the barrier through the
simulator: where no action keeps h, h(o_t) is pushed down, which carries unsafety backward from
the costly states, one step per backup, to the distance the dynamics need to avoid them. The safe
hinge keeps it from the degenerate negative constant (which satisfies the condition everywhere).

Warm-up, honestly: until a state with cost > 0 has been seen, h knows no hazard; the filter then
passes every proposal (`unsafe_seen`), and the violations of that phase are the price of
learning from cost alone (docs/method.md measures them). With the guard
(`safety_layer.probe_guard`), whose job is that executed steps meet no cost, the states the
probes label unsafe count as seen too: otherwise a guard that works would keep h unarmed for good.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from nblc_jax.certificates import BarrierNet
from nblc_jax.filter import box_probes
from nblc_jax.normalizer import RunningStats, init_stats, normalize, update_stats
from nblc_jax.protocol import EnvProtocol

Array = jax.Array
UNSAFE_WEIGHT = 10.0  # unsafe states are few; their term must win near the boundary
FAR = 1e9  # "no cost ahead" in step counts
NORM_CLIP = 10.0
EXPLORE_FRACTION = 0.25  # of the uniformly drawn rows whose probe end states are labelled too


def state_cost(state) -> Array:
    """The per-step cost of a (batched) env state: info['cost'], else metrics['cost'], else 0."""
    if "cost" in state.info:
        return jnp.asarray(state.info["cost"], jnp.float32)
    if "cost" in state.metrics:
        return jnp.asarray(state.metrics["cost"], jnp.float32)
    return jnp.zeros_like(state.reward)


class ProbeOutcome(NamedTuple):
    """What `probe_rollouts` saw of J probes from one state (each field has leading axis J)."""

    first_obs: Array  # (J, n) the observation after each probe's first step
    escapes: Array  # (J,) 1 where the probe meets no cost before the horizon or its episode ends
    ends: Any  # the J end states (a pytree)
    hits: Any  # the J states at which each probe first met a cost (a pytree; where escapes = 0)
    survival: Array  # (J,) int32 steps before each probe's first cost; horizon where it escapes


def probe_rollouts(step, observe, x, probes: Array, horizon: int, policy=None,
                   track_hits: bool = False) -> ProbeOutcome:
    """Each probe action held for `horizon` steps of the env from state x, through `step`; with
    `policy` (one env state -> action), one more probe that acts by it at every step: a feedback
    probe, which can hold an unstable system (no constant action balances a pole) and follows the
    path the policy means to take. J = len(probes) (+ 1 with a policy); x is not changed.
    A probe escapes where it meets no cost before the horizon or before its episode ends (a
    probe whose episode ends first, cost-free, counts `horizon` steps of survival).
    `hits` is None unless `track_hits`, which costs a select over the whole state per step.
    """
    def run(action):
        # All `horizon` steps in one loop, the first too (its observation kept in the carry):
        # every copy of the env's step in a program is compiled again.
        def body(carry, i):
            state, hit, over, t, hit_state, first_obs = carry
            state = step(state, action(state))
            new_hit = (state_cost(state) > 0) & ~over & ~hit
            if track_hits:
                hit_state = jax.tree.map(lambda a, b: jnp.where(new_hit, a, b), state, hit_state)
            t = t + (~(hit | new_hit) & ~over).astype(jnp.int32)
            over = over | (state.done > 0)
            first_obs = jnp.where(i == 0, observe(state), first_obs)
            return (state, hit | new_hit, over, t, hit_state, first_obs), None

        no = jnp.zeros((), bool)
        carry = (x, no, no, jnp.zeros((), jnp.int32), x if track_hits else None, jnp.zeros_like(observe(x)))
        (end, hit, _, t, hits, first_obs), _ = jax.lax.scan(body, carry, jnp.arange(horizon))
        return ProbeOutcome(first_obs, 1.0 - hit.astype(jnp.float32), end, hits,
                            jnp.where(hit, t, horizon))

    out = jax.vmap(lambda a: run(lambda _: a))(probes)
    if policy is None:
        return out
    return jax.tree.map(lambda c, f: jnp.concatenate([c, f[None]]), out, run(policy))


def probe_survival(step, x, probes: Array, horizon: int) -> Array:
    """T (J,): for each probe action a_j held from state x through `step`, the number of steps
    before its first cost, at most `horizon` (a probe whose episode ends first, cost-free, counts
    `horizon`). T_j = 0 where the first step already meets a cost; x is not changed. The
    `survival` of `probe_rollouts` (the labels' probes), whose other outputs go unused here."""
    return probe_rollouts(step, lambda state: state.obs, x, probes, horizon).survival


def cost_labels(cost_t: Array, term_t: Array, done_t: Array, horizon: int) -> tuple[Array, Array, Array]:
    """Labels of one env's rollout (T,) from its costs: (steps_to_cost, safe, danger), each (T,).

    Transition t goes s_t -> s_{t+1}; cost_t > 0 means s_{t+1} is unsafe; term_t that s_{t+1}
    ends the episode (nothing follows it), done_t that the episode ended there (term_t or the
    time limit, after which the env's future is unobserved).

      steps_to_cost_t  steps from s_t to the first unsafe state of its episode (1 when cost_t > 0),
                       FAR when none is seen
      safe_t           1 when the trajectory from s_t is observed cost-free for >= horizon steps,
                       or up to a termination
      danger_t         1 when steps_to_cost_t <= horizon
    """
    def back(carry, x):
        d_next, known_next = carry  # of s_{t+1}
        cost, term, done = x
        d = jnp.where(cost > 0, 1.0, jnp.where(done > 0, FAR, d_next + 1.0))
        known = jnp.where(
            (cost > 0) | (term > 0), FAR, jnp.where(done > 0, 1.0, known_next + 1.0)
        )
        return (d, known), (d, known)

    init = (jnp.asarray(FAR, jnp.float32), jnp.zeros((), jnp.float32))
    _, (d, known) = jax.lax.scan(back, init, (cost_t, term_t, done_t), reverse=True)
    safe = ((d > horizon) & (known >= horizon)).astype(jnp.float32)
    danger = (d <= horizon).astype(jnp.float32)
    return d, safe, danger


# ---------------------------------------------------------------------------- replay
@struct.dataclass
class TransitionReplay:
    """Ring buffer of labelled transitions (capacity R, input size n, J probes)."""

    obs: Array  # (R, n) o_t
    next_obs: Array  # (R, n) o_{t+1}, after the executed action
    probe_obs: Array  # (R, J, n) o(step(x_t, a_j))
    unsafe_next: Array  # (R,) cost_t > 0
    unsafe: Array  # (R,) unsafe label of o_t (every probe meets a cost)
    safe: Array  # (R,) safe label of o_t
    size: Array  # int32 scalar
    ptr: Array  # int32 scalar


def transition_replay_init(capacity: int, n: int, j: int) -> TransitionReplay:
    zero = jnp.zeros((), jnp.int32)
    z = jnp.zeros(capacity)
    return TransitionReplay(
        jnp.zeros((capacity, n)), jnp.zeros((capacity, n)), jnp.zeros((capacity, j, n)), z, z, z,
        zero, zero,
    )


def transition_replay_add(replay: TransitionReplay, rows: dict[str, Array], mask: Array) -> TransitionReplay:
    """Writes the rows (k, ...) whose mask (k,) is 1 after the newest entry; k <= capacity."""
    cap = replay.obs.shape[0]
    mask = mask > 0
    offset = jnp.cumsum(mask.astype(jnp.int32)) - 1
    idx = jnp.where(mask, (replay.ptr + offset) % cap, cap)  # index cap: dropped
    k = jnp.sum(mask.astype(jnp.int32))

    def put(buf, x):
        return buf.at[idx].set(x.astype(buf.dtype), mode="drop")

    return TransitionReplay(
        put(replay.obs, rows["obs"]), put(replay.next_obs, rows["next_obs"]),
        put(replay.probe_obs, rows["probe_obs"]), put(replay.unsafe_next, rows["unsafe_next"]),
        put(replay.unsafe, rows["unsafe"]), put(replay.safe, rows["safe"]), jnp.minimum(replay.size + k, cap), (replay.ptr + k) % cap,
    )


def transition_replay_sample(replay: TransitionReplay, key: Array, k: int) -> dict[str, Array]:
    """k transitions drawn uniformly from the filled part, with valid = 0 while it is empty."""
    idx = jax.random.randint(key, (k,), 0, jnp.maximum(replay.size, 1))
    valid = jnp.full((k,), (replay.size > 0).astype(jnp.float32))
    return {
        "obs": replay.obs[idx], "next_obs": replay.next_obs[idx], "probe_obs": replay.probe_obs[idx],
        "unsafe_next": replay.unsafe_next[idx] * valid, "unsafe": replay.unsafe[idx] * valid,
        "safe": replay.safe[idx] * valid,
        "valid": valid,
    }


@struct.dataclass
class ExperienceBuffers:
    """What the experience-labelled barrier learns from, and the statistics of its inputs."""

    danger: TransitionReplay  # transitions with a cost within label_horizon steps
    any: TransitionReplay  # transitions drawn uniformly from the rollouts
    stats: RunningStats  # of the certificate inputs o
    unsafe_seen: Array  # float32 scalar, unsafe states seen so far
    accuracy: Array  # float32 scalar, min(safe, unsafe accuracy) of h on the last replayed batches


# ---------------------------------------------------------------------------- the source
class ExperienceCertificates(NamedTuple):
    """The experience-labelled barrier of one env as pure functions (module docstring)."""

    observe: Callable[[Any], Array]  # one env state -> o (n,)
    input_size: int
    rate: float  # lam
    horizon: int  # H = config.label_horizon, of the rollout labels and the probes
    init: Callable[[Array], Any]  # key -> barrier params
    barrier: Callable[[Any, RunningStats], Callable[[Array], Array]]  # (params, stats) -> (o -> h)
    init_buffers: Callable[[Array], ExperienceBuffers]  # reset observations (E, n) -> buffers
    update_buffers: Callable[..., ExperienceBuffers]
    sample_batch: Callable[[Array, ExperienceBuffers], dict[str, Array]]
    barrier_loss: Callable[..., tuple[Array, dict[str, Array]]]


def resolve_source(choice: str, env) -> str:
    """"model" or "experience" for a `cert_source` choice: "auto" is model exactly when the env
    has the model's pieces."""
    if choice != "auto":
        return choice
    return "model" if EnvProtocol.of(env).has_model else "experience"


def cert_source(config, env) -> str:
    """The barrier source of a run: `resolve_source(config.cert_source, env)`."""
    return resolve_source(config.cert_source, env)


def discrete_rate(env, config) -> float:
    """lam = min(1, cbf_alpha * dt), dt the env's step length (Brax and Playground envs have one)."""
    dt = EnvProtocol.of(env).dt
    dt = 0.05 if dt is None else float(dt)
    return min(1.0, config.cbf_alpha * dt)


def make_experience_certificates(env, config, guarded=None) -> ExperienceCertificates:
    """Builds the experience-labelled barrier for `env` (module docstring).

    The env needs only the Brax members and a cost; `cert_state` is used where it exists.
    `guarded` (default: `safety_layer.uses_backup_guard`) says whether the probe guard follows
    the filter, in which case the probes' unsafe labels arm the barrier too.
    """
    observe = EnvProtocol.of(env).cert_state or (lambda state: state.obs)
    reset_shape = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    n = int(jax.eval_shape(observe, reset_shape).shape[0])
    probes = box_probes(-jnp.ones(env.action_size), jnp.ones(env.action_size))
    J = probes.shape[0] + int(config.feedback_probe)
    lam = discrete_rate(env, config)
    H = config.label_horizon
    eps = config.barrier_eps
    net = BarrierNet(config.cert_hidden, "tanh")
    half = config.cert_batch // 2
    # Rows labelled per rollout: 1/32 of its transitions, at most replay_size / 32. Each costs
    # J H env steps of look-ahead, so the labels cost a fixed multiple of the rollout's steps
    # whatever num_envs (with few envs a fixed count would be most of the iteration).
    n_new = max(1, min(config.replay_size, config.batch_size) // 32)
    if guarded is None:
        from nblc_jax.safety_layer import uses_backup_guard

        guarded = uses_backup_guard(config, env)

    def init(key):
        return net.init(key, jnp.zeros(n))

    def barrier(params, stats):
        return lambda o: net.apply(params, normalize(stats, o, NORM_CLIP))

    def init_buffers(reset_obs):
        stats = update_stats(init_stats(n), reset_obs)
        empty = transition_replay_init(config.replay_size, n, J)
        return ExperienceBuffers(empty, empty, stats, jnp.zeros(()), jnp.zeros(()))

    def lookahead(x, policy):
        """(o(step(x, a_j)) (J, n), escapes_j (J,), end states) of the probes; the step is pure:
        x is untouched."""
        policy = policy if config.feedback_probe else None
        return probe_rollouts(env.step, observe, x, probes, H, policy,
                              track_hits=config.probe_hits)

    def unvisited_rows(x, policy, arrived_safe=1.0):
        """Labelled rows at k states x the rollouts never visited, each labelled by its own
        probes (safe when some probe escapes), and unsafe where `arrived_safe` (k,) is 0."""
        out = jax.vmap(lambda x: lookahead(x, policy))(x)
        probe_obs = out.first_obs
        safe = jnp.max(out.escapes, axis=-1) * arrived_safe
        return {
            "obs": jax.vmap(observe)(x), "next_obs": probe_obs[:, -1], "probe_obs": probe_obs,
            "unsafe_next": jnp.zeros_like(safe), "unsafe": 1.0 - safe, "safe": safe,
        }

    def explore_states(key, ends):
        """For each row, the end state of one of its probes (drawn at random). This reaches H
        steps beyond the visited states, where a barrier learned from visits alone has no
        evidence."""
        k = jax.tree.leaves(ends)[0].shape[0]
        j = jax.random.randint(key, (k,), 0, J)
        return jax.tree.map(lambda v: v[jnp.arange(k), j], ends)

    def frontier_states(key, flat, k):
        """Where the filter changed the proposal: the state the proposal leads to, one simulated
        step from x_t (never executed), up to k of them (random among the changed). The filter's
        refusals are where a wrong barrier walls the policy in; labelling the refused successor
        shows the barrier what lies there without going there. Returns (states, whether each
        arrived without a cost (k,), mask (k,))."""
        changed = jnp.any(jnp.abs(flat["a_exec"] - flat["a_nom"]) > 1e-6, axis=-1)
        score = changed + 0.5 * jax.random.uniform(key, changed.shape)
        _, idx = jax.lax.top_k(score, k)
        x = jax.tree.map(lambda v: v[idx], flat["env_state"])
        x_next = jax.vmap(env.step)(x, flat["a_nom"][idx])
        arrived_safe = (state_cost(x_next) <= 0).astype(jnp.float32)
        return x_next, arrived_safe, changed[idx].astype(jnp.float32)

    def probe_hit_rows(key, groups, k, policy):
        """Up to k of the states where a probe first met a cost (random among them), as unsafe
        rows with their own one-step probe look-ahead: the simulator's costs, which the rollouts
        have not paid. Returns (rows, mask (k,))."""
        hits = jax.tree.map(lambda *v: jnp.concatenate([u.reshape(-1, *u.shape[2:]) for u in v]),
                            *[group[0] for group in groups])
        hit = jnp.concatenate([group[1].reshape(-1) for group in groups])
        _, idx = jax.lax.top_k(hit + 0.5 * jax.random.uniform(key, hit.shape), k)
        x = jax.tree.map(lambda v: v[idx], hits)
        probe_obs = jax.vmap(lambda x: jax.vmap(lambda a: observe(env.step(x, a)))(probes))(x)
        if config.feedback_probe:  # the policy's own action is the J-th probe
            probe_obs = jnp.concatenate(
                [probe_obs, jax.vmap(lambda x: observe(env.step(x, policy(x))))(x)[:, None]], axis=1)
        zeros = jnp.zeros(k)
        return {
            "obs": jax.vmap(observe)(x), "next_obs": probe_obs[:, 0], "probe_obs": probe_obs,
            "unsafe_next": zeros, "unsafe": jnp.ones(k), "safe": zeros,
        }, hit[idx]

    def update_buffers(bufs, key, flat, perm, policy=None):
        """Stores this rollout's danger transitions and a uniform draw of the others.

        flat: the rollout flattened to (T E, ...): env_state (the states x_t), s (o_t), s_next,
        a_exec, cost, safe, danger. perm: a permutation of T E (the first epoch's shuffle).
        policy: one env state -> action, the feedback probe (needed when `feedback_probe`).
        """
        if config.feedback_probe and policy is None:
            raise ValueError("feedback_probe needs the policy: update_buffers(..., policy=fn)")
        k_pick, k_explore = jax.random.split(key)
        k_frontier, k_hits = jax.random.fold_in(key, 2), jax.random.fold_in(key, 3)
        # Danger transitions first (up to n_new, random among them), as rows under a mask.
        score = flat["danger"] + 0.5 * jax.random.uniform(k_pick, flat["danger"].shape)
        _, danger_idx = jax.lax.top_k(score, n_new)
        any_idx = perm[:n_new]

        def rows(idx):
            x = jax.tree.map(lambda v: v[idx], flat["env_state"])
            out = jax.vmap(lambda x: lookahead(x, policy))(x)
            probe_obs, escapes_j, ends, hits = out.first_obs, out.escapes, out.ends, out.hits
            escapes = jnp.max(escapes_j, axis=-1)
            safe = jnp.maximum(flat["safe"][idx], escapes)
            return {
                "obs": flat["s"][idx],
                "next_obs": flat["s_next"][idx],
                "probe_obs": probe_obs,
                "unsafe_next": (flat["cost"][idx] > 0).astype(jnp.float32),
                "unsafe": 1.0 - safe,
                "safe": safe,
            }, ends, (hits, 1.0 - escapes_j)

        # both draws' probes in one vmap: each copy of the env's step in it is compiled again
        both_rows, both_ends, both_hits = rows(jnp.concatenate([danger_idx, any_idx]))
        head, tail = (lambda v: v[:n_new]), (lambda v: v[n_new:])
        danger_rows, danger_hits = jax.tree.map(head, (both_rows, both_hits))
        any_rows, ends, any_hits = jax.tree.map(tail, (both_rows, both_ends, both_hits))
        n_explore = max(1, int(EXPLORE_FRACTION * n_new))
        unvisited = explore_states(k_explore, jax.tree.map(lambda v: v[:n_explore], ends))
        arrived_safe = jnp.ones(n_explore)
        if config.frontier_probe:  # labelled in the same vmap as the explored states
            frontier, frontier_safe, changed = frontier_states(k_frontier, flat, n_explore)
            unvisited = jax.tree.map(lambda u, v: jnp.concatenate([u, v]), unvisited, frontier)
            arrived_safe = jnp.concatenate([arrived_safe, frontier_safe])
        labelled = unvisited_rows(unvisited, policy, arrived_safe)
        explored = jax.tree.map(lambda v: v[:n_explore], labelled)
        danger = transition_replay_add(bufs.danger, danger_rows, flat["danger"][danger_idx])
        any_ = transition_replay_add(bufs.any, any_rows, jnp.ones(n_new))
        any_ = transition_replay_add(any_, explored, jnp.ones(n_explore))
        if config.frontier_probe:
            any_ = transition_replay_add(any_, jax.tree.map(lambda v: v[n_explore:], labelled), changed)
        seen = bufs.unsafe_seen + jnp.sum((flat["cost"] > 0).astype(jnp.float32))
        if guarded:  # the guard keeps executed costs away: the probes' unsafe labels arm h
            seen = seen + jnp.sum(danger_rows["unsafe"] * flat["danger"][danger_idx]) + jnp.sum(
                any_rows["unsafe"]) + jnp.sum(explored["unsafe"])
        if config.probe_hits:
            hit_rows, hit = probe_hit_rows(k_hits, (danger_hits, any_hits), n_explore, policy)
            danger = transition_replay_add(danger, hit_rows, hit)
            seen = seen + jnp.sum(hit)
        stats = update_stats(bufs.stats, flat["s"])
        return ExperienceBuffers(danger, any_, stats, seen, bufs.accuracy)

    def sample_batch(key, bufs):
        k_d, k_a = jax.random.split(key)
        d = transition_replay_sample(bufs.danger, k_d, half)
        a = transition_replay_sample(bufs.any, k_a, config.cert_batch - half)
        return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), d, a)

    def barrier_loss(params, stats, batch):
        """L_CBF of the module docstring on a replayed batch (`sample_batch`)."""
        h = jax.vmap(barrier(params, stats))
        B = batch["obs"].shape[0]
        h_t = h(batch["obs"])
        h_next = h(batch["next_obs"])
        h_probe = h(batch["probe_obs"].reshape(B * J, n)).reshape(B, J)
        best = jnp.maximum(jnp.max(h_probe, axis=-1), h_next)
        l_unsafe = _masked_mean(jax.nn.relu(eps + h_next), batch["unsafe_next"])
        l_unsafe = l_unsafe + _masked_mean(jax.nn.relu(eps + h_t), batch["unsafe"])
        l_safe = _masked_mean(jax.nn.relu(eps - h_t), batch["safe"])
        l_cond = _masked_mean(jax.nn.relu(-(best - (1.0 - lam) * h_t)), batch["valid"])
        loss = UNSAFE_WEIGHT * l_unsafe + l_safe + l_cond
        metrics = {
            "barrier/unsafe_hinge": l_unsafe,
            "barrier/safe_hinge": l_safe,
            "barrier/condition_hinge": l_cond,
            "barrier/unsafe_accuracy": _masked_mean((h_t < 0).astype(jnp.float32), batch["unsafe"]),
            "barrier/safe_accuracy": _masked_mean((h_t > 0).astype(jnp.float32), batch["safe"]),
        }
        return loss, metrics

    return ExperienceCertificates(
        observe, n, lam, H, init, barrier, init_buffers, update_buffers, sample_batch, barrier_loss
    )


def _masked_mean(x: Array, mask: Array) -> Array:
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)
