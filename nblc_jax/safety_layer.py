"""The action filter each algorithm puts between the policy and the env.

`make_action_filter(config, env, certs)` returns None for algorithms without a filter, else
filter(params, s, a_nom, s_goal, lyap_on) -> (a_exec, info) on one env (callers vmap), where
params are the trainer's network parameters (the learned certificates live under
`param_keys.BARRIER` and `LYAPUNOV`) and lyap_on (0 or 1) is whether a soft Lyapunov term is past
its warm-up.
For a learned barrier on an env with a closed-form model that filter ends with
`backup_guard` (`uses_backup_guard`): the picked action is checked by simulating the env's
backup policy after it, and replaced by the backup's action where that would no longer recover;
without a backup policy, with `held_probe_guard` (the box corners held through the model).
`make_step_filter` is the filter of a barrier learned from the cost alone, through the env's own
step; it ends with `probe_guard`, the same check with the labels' probe actions in place of a
backup policy.

`oracle_barrier(env, alpha1)` is the analytic barrier of `cbf_ppo`: the env's constraint d(s)
itself when its relative degree is 1, and the high-order CBF
psi(s) = grad d(s) . f(s, 0) + alpha1 d(s) when it is 2 (d does not depend on the action
directly, so the CBF condition on d alone would never act). The Lie derivative is autodiff.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from nblc_jax.config import MOTIONS
from nblc_jax.filter import (box_probes, cbf_project, change_info, clf_project, condition_in_action, step_project,
                             unfiltered_info)
from nblc_jax.param_keys import BARRIER, LYAPUNOV
from nblc_jax.protocol import EnvProtocol


def oracle_barrier(env, alpha1: float) -> Callable[[jax.Array], jax.Array]:
    degree = EnvProtocol.of(env).constraint_relative_degree
    if degree == 1:
        return env.constraint
    if degree != 2:
        raise ValueError(f"oracle barrier supports relative degree 1 or 2, got {degree}")
    m = env.action_size

    motion = motion_model(env)

    def psi(s):
        _, rate = condition_in_action(env.constraint, motion["dynamics"], s, alpha1, motion["step"], motion["dt"])
        return rate(jnp.zeros(m))

    return psi


DISCRETE_ITERS = 3  # linearise-and-project rounds for the (nonlinear) discrete-time condition


def motion_model(env, iters: int = 1, kind: str = "auto") -> dict:
    """How the conditions see the env's motion (config `motion`):

    "continuous": grad h(s) . f(s, a) + alpha h(s) >= 0 with the env's `dynamics` f, evaluated
    at the step's start; "discrete": h(s') - h(s) >= -alpha dt h(s) with s' = `integrate`(s, a),
    the env's own step, which is what keeps {h >= 0} invariant from step to step however fast
    the state moves within one; "auto": continuous where the env has `dynamics`, else discrete.
    """
    pieces = EnvProtocol.of(env)
    if kind not in MOTIONS:
        raise ValueError(f"unknown motion {kind!r}; choose one of: {', '.join(MOTIONS)}")
    lacking = pieces.missing_motion(kind)
    if lacking:
        raise ValueError(f"motion={kind!r} needs the env's {', '.join(lacking)}")
    if kind == "continuous" or (kind == "auto" and pieces.dynamics is not None):
        return {"dynamics": env.dynamics, "step": None, "dt": None, "iters": iters}
    return {"dynamics": None, "step": env.integrate, "dt": env.dt, "iters": max(iters, DISCRETE_ITERS)}


def make_action_filter(config, env, certs, spec=None, guarded=None):
    spec = config.spec if spec is None else spec
    if not spec.has_filter:
        return None
    m = env.action_size
    low, high = -jnp.ones(m), jnp.ones(m)
    pieces = EnvProtocol.of(env)
    goal_mask = pieces.goal_mask
    motion = motion_model(env, config.filter_iters, config.motion)
    oracle = oracle_barrier(env, config.oracle_alpha) if spec.barrier == "oracle" else None
    if guarded is None:
        guarded = uses_backup_guard(config, env, spec)
    guard = None
    if guarded:  # the env's backup where it has one, else its held probes (the labels' stand-in)
        guard = backup_guard(env, certs.backup_horizon) if pieces.backup_action is not None else (
            held_probe_guard(env, certs.label_horizon))

    def action_filter(params, s, a_nom, s_goal, lyap_on=1.0):
        """lyap_on in {0, 1} switches a soft Lyapunov term off during its warm-up."""
        a, info = switched(params, s, a_nom, s_goal, lyap_on)
        if guard is None:
            return a, info
        return guard(s, a, jnp.clip(a_nom, low, high), info)

    def switched(params, s, a_nom, s_goal, lyap_on):
        if spec.lyapunov != "soft" or config.lyap_warmup == 0:  # no warm-up: nothing to switch
            return filtered(params, s, a_nom, s_goal, spec.lyapunov is not None)
        # While its penalty is 0 the soft term cannot move the action, so V is not evaluated at
        # all. lyap_on is shared by the vmapped envs, so this is a real branch; vmapped over
        # seeds it becomes a select and both sides run.
        return jax.lax.cond(
            lyap_on > 0,
            lambda: filtered(params, s, a_nom, s_goal, True),
            lambda: filtered(params, s, a_nom, s_goal, False),
        )

    def filtered(params, s, a_nom, s_goal, with_lyapunov):
        V = certs.lyapunov(params[LYAPUNOV], s_goal) if with_lyapunov else None
        penalty = config.lyap_slack_penalty
        if spec.barrier is None:
            if V is None:
                return passthrough(a_nom)
            penalty = None if spec.lyapunov == "hard" else penalty
            return clf_project(
                V, motion["dynamics"], s, a_nom, c=config.lyap_c, s_goal=s_goal, a_low=low,
                a_high=high, goal_mask=goal_mask, slack_penalty=penalty, iters=motion["iters"],
                step=motion["step"], dt=motion["dt"],
            )
        h = oracle if oracle is not None else certs.barrier(params[BARRIER])
        return cbf_project(
            h, motion["dynamics"], s, a_nom, alpha=config.cbf_alpha, a_low=low, a_high=high,
            V=V, c=config.lyap_c, s_goal=s_goal, goal_mask=goal_mask,
            slack_penalty=penalty, mode=config.filter_mode,
            iters=motion["iters"], margin=config.cbf_margin, step=motion["step"], dt=motion["dt"],
            backup=pieces.backup_action, circulation=config.circulation,
        )

    def passthrough(a_nom):
        return jnp.clip(a_nom, low, high), unfiltered_info()

    return action_filter


# Brax's physics backends: an env on one of these steps a simulator, whose H-step backup rollout
# per env step costs what H env steps do (the MJX cart-pole trains at 0.18x the speed with the guard).
PHYSICS_BACKENDS = ("mjx", "generalized", "positional", "spring")
GUARD_PIECES = {"model": ("integrate",), "experience": ()}  # what each guard simulates (and the backup, if any)


def guard_pieces(spec, source: str | None) -> tuple[str, ...] | None:
    """The env pieces the guard of a barrier learned from `source` ("model" | "experience")
    simulates, or None where the algorithm (its `AlgoSpec`) learns no barrier to guard. The one
    rule that `uses_backup_guard` and `envs.check_compatible` share."""
    if spec.barrier != "learned" or source is None:
        return None
    return GUARD_PIECES[source]


def uses_backup_guard(config, env, spec=None) -> bool:
    """Whether the learned barrier's filter is followed by its guard (config `backup_guard`):
    on | off, or auto: on where the barrier is learned, the env has what the guard simulates
    (`guard_pieces`) and its step is not a physics engine's (`PHYSICS_BACKENDS`), where the
    guard's simulated steps cost a few closed-form evaluations each (docs/method.md)."""
    from nblc_jax.experience import cert_source

    spec = config.spec if spec is None else spec
    needs = guard_pieces(spec, cert_source(config, env) if spec.barrier == "learned" else None)
    able = needs is not None and not EnvProtocol.of(env).missing(list(needs))
    if config.backup_guard == "on" and not able:
        raise ValueError("backup_guard=on needs a learned barrier (and, learned from the model, "
                         "the env's integrate)")
    cheap = getattr(env, "backend", None) not in PHYSICS_BACKENDS
    return config.backup_guard == "on" or (config.backup_guard == "auto" and able and cheap)


def backup_guard(env, horizon: int):
    """The filter's last check, through the env's model: guard(s, a, a_nom, info) -> (a', info').

    With s' = integrate(s, a) and r(a) = min(d(s'), min_{k <= H} d(backup^k(s'))), the least
    constraint value d along the step and then H steps of the env's backup policy (H the
    backup's own time to its closest approach, `certificates.backup_horizon`: past it d no
    longer falls along the backup, so a longer simulation checks nothing more), a is kept
    where r(a) >= 0, and a' = backup(s) elsewhere. (Checking the
    backup's own r as well, to keep a where neither recovers, trained bit-identically on the
    quadrotor and the unicycle at twice the cost.) The learned barrier's condition says where
    its zero level set is invariant; this says, by simulation, whether the backup still has a way out after the
    step, which is what the barrier's labels mean. So a barrier that is wrong near its boundary
    (a step over the level set, a hazard entered between two steps) cannot take the state out
    of the set the backup recovers from: from a state in that set, a' leads into it again (up
    to the horizon's end).
    The info's intervened and correction are re-measured against a_nom; guarded is 1.0 where
    the backup replaced the filter's pick.
    """
    backup = EnvProtocol.of(env).backup_action
    m = env.action_size

    def recovery(s, a):
        s1 = env.integrate(s, a)

        def body(x, _):
            x = env.integrate(x, jnp.clip(backup(x), -1.0, 1.0))
            return x, env.constraint(x)

        _, d = jax.lax.scan(body, s1, None, length=horizon)
        return jnp.minimum(env.constraint(s1), jnp.min(d))

    def guard(s, a, a_nom, info):
        a_b = jnp.clip(backup(s), -jnp.ones(m), jnp.ones(m))
        use_backup = recovery(s, a) < 0
        a = jnp.where(use_backup, a_b, a)
        return a, {**info, **change_info(a, a_nom), "guarded": use_backup.astype(jnp.float32)}

    return guard


def held_probe_guard(env, horizon: int):
    """`backup_guard` for an env with a model but no backup policy: guard(s, a, a_nom, info) ->
    (a', info'), the rule of `probe_guard` through the model. With T_j(y) the steps that probe
    a_j (`filter.box_probes`) held from state y lasts before the constraint first goes negative
    (`env.integrate`, `env.constraint`), at most H (the labels' horizon, whose labels hold the
    same probes), and E(y) = max_j T_j(y) (-1 where d(y) < 0), a is kept where
    E(integrate(s, a)) >= E(s) - 1, else a' is the probe of largest T_j(s) (the nearest to a_nom
    among ties), for which that holds by construction. 2 J H model steps per env step."""
    m = env.action_size
    probes = box_probes(-jnp.ones(m), jnp.ones(m))

    def survival(y):
        def hold(b):
            def body(x, _):
                x = env.integrate(x, b)
                return x, env.constraint(x) < 0
            _, bad = jax.lax.scan(body, y, None, length=horizon)
            return jnp.where(jnp.any(bad), jnp.argmax(bad), horizon)
        return jax.vmap(hold)(probes)

    def guard(s, a, a_nom, info):
        s1 = env.integrate(s, a)
        T = jax.vmap(survival)(jnp.stack([s, s1]))
        e_x = jnp.max(T[0])
        e_next = jnp.where(env.constraint(s1) < 0, -1, jnp.max(T[1]))
        use = e_next < e_x - 1
        a = jnp.where(use, longest_probe(probes, T[0], a_nom), a)
        return a, {**info, **change_info(a, a_nom), "guarded": use.astype(jnp.float32)}

    return guard


def longest_probe(probes: jax.Array, survival: jax.Array, a_nom: jax.Array) -> jax.Array:
    """The probe (m,) of `probes` (J, m) that lasts longest from this state (its survival (J,)
    is the maximum), the nearest to a_nom among ties: the probe guards' replacement."""
    return probes[jnp.argmin(jnp.sum((probes - a_nom) ** 2, -1) + 1e9 * (survival < jnp.max(survival)))]


def probe_guard(env, horizon: int):
    """The experience-labelled filter's last check, through the env's own step alone:
    guard(x, x_next, a, a_nom, info, x_nom=None) -> (a', info', x_next'), x an env State, a
    the filter's pick, x_next = env.step(x, a) and x_nom = env.step(x, a_nom).

    With T_j(y) the steps that probe a_j (`filter.box_probes`, the labels' probes) held from
    state y lasts before its first cost, at most H (`experience.probe_survival`), and
    E(y) = max_j T_j(y) (E = -1 where y itself has a cost), a is kept where
    E(x_next) >= E(x) - 1: the pick shortens the time to a cost no constant action avoids by
    no more than the step it takes. Elsewhere a' is the probe of largest T_j(x) (the nearest
    to a_nom among ties), for which E(env.step(x, a')) >= E(x) - 1 holds by construction; so
    along the executed steps E falls by at most 1 a step, and from a state whose probes last H
    steps a cost is at least H steps away, whatever the barrier says. The barrier learned from
    the cost knows only what its data showed; this asks the simulator, as the labels do. Both
    states' probes run in one vmap (2 J H env steps). With x_nom (config `proposal_first`, the
    default) the proposal is checked first, by the same rule, in the same vmap (3 J H steps):
    where E(x_nom) >= E(x) - 1 the proposal itself is executed and the barrier's correction
    dropped, else the pick where it passes, else the probe. The learned barrier then supplies
    the correction only where the simulator finds the proposal unsafe, and cannot wall the
    policy in where the probes show a way through. The info's intervened and correction
    are re-measured against a_nom; guarded is 1.0 where the probe replaced the pick.
    """
    from nblc_jax.experience import probe_survival, state_cost

    m = env.action_size
    probes = box_probes(-jnp.ones(m), jnp.ones(m))

    def guard(x, x_next, a, a_nom, info, x_nom=None):
        states = (x, x_next) if x_nom is None else (x, x_next, x_nom)
        stacked = jax.tree.map(lambda *u: jnp.stack(u), *states)
        T = jax.vmap(lambda y: probe_survival(env.step, y, probes, horizon))(stacked)
        e = lambda i, y: jnp.where(state_cost(y) > 0, -1, jnp.max(T[i]))  # noqa: E731
        e_x, e_next = jnp.max(T[0]), e(1, x_next)
        if x_nom is not None:  # the proposal first: kept wherever it passes the check itself
            e_nom = e(2, x_nom)
            nom_ok = e_nom >= e_x - 1
            a = jnp.where(nom_ok, a_nom, a)
            x_next = jax.tree.map(lambda u, v: jnp.where(nom_ok, u, v), x_nom, x_next)
            e_next = jnp.where(nom_ok, e_nom, e_next)
        use = e_next < e_x - 1
        fallback = longest_probe(probes, T[0], a_nom)
        a = jnp.where(use, fallback, a)
        x_next = jax.tree.map(lambda b, n: jnp.where(use, b, n), env.step(x, fallback), x_next)
        return a, {**info, **change_info(a, a_nom), "guarded": use.astype(jnp.float32)}, x_next

    return guard


def make_step_filter(config, env, xcerts, spec=None, guarded=None):
    """The filter of the experience-labelled barrier (`nblc_jax.experience`), on one env:

    filter(barrier_params, buffers, x, a_nom) -> (a_exec, info), x the env's own State;
    with_next=True, (a_exec, info, env.step(x, a_exec)), the next state as the filter's shield
    already simulated it (the rollout executes it instead of stepping the env once more).

    The condition is h(o(env.step(x, a))) - (1 - lam) h(o(x)) >= 0 (`filter.step_project`).
    Until the barrier has seen a state with cost > 0 it knows no hazard, and the proposal
    passes unchanged; so it does while the barrier's accuracy on its replay is below
    `config.arm_accuracy`. Where h(x) <= 0 the barrier says the state is lost, and
    `config.lost_passes` lets the proposal pass there: where no candidate keeps the condition
    too ("infeasible", the default), or wherever h(x) <= 0 ("outside": the filter acts only
    inside {h > 0}, the set it certifies). The policy (which also learns from the cost) then
    acts, not a candidate chosen by the gradient of a barrier that is wrong there. Where
    `uses_backup_guard`, the result passes `probe_guard` last (before the barrier is armed too:
    the guard asks the simulator, not the barrier).
    """
    m = env.action_size
    low, high = -jnp.ones(m), jnp.ones(m)
    if guarded is None:
        guarded = uses_backup_guard(config, env, spec)
    guard = probe_guard(env, config.guard_horizon) if guarded else None

    def step_filter(barrier_params, bufs, x, a_nom, with_next=False):
        h_o = xcerts.barrier(barrier_params, bufs.stats)
        h = lambda state: h_o(xcerts.observe(state))  # noqa: E731
        a, info, (x_pick, x_nom) = step_project(
            h, env.step, x, a_nom, rate=xcerts.rate, a_low=low, a_high=high, margin=config.cbf_margin,
            with_next=True,
        )
        a_nom = jnp.clip(a_nom, low, high)
        armed = (bufs.unsafe_seen > 0) & (bufs.accuracy >= config.arm_accuracy)
        passes = ~armed
        if config.lost_passes != "off":  # h(x) <= 0: the barrier offers no certified recovery
            lost = info["barrier_value"] <= 0
            if config.lost_passes == "infeasible":
                lost = lost & (info["feasible"] < 1)
            passes = passes | lost
            info = {**info, "intervened": jnp.where(lost, 0.0, info["intervened"]),
                    "correction": jnp.where(lost, 0.0, info["correction"])}
        info = {k: jnp.where(armed, v, unfiltered_info()[k]) for k, v in info.items()}
        a = jnp.where(passes, a_nom, a)
        x_next = jax.tree.map(lambda p, n: jnp.where(passes, n, p), x_pick, x_nom)
        if guard is not None:
            a, info, x_next = guard(x, x_next, a, a_nom, info, x_nom if config.proposal_first else None)
        if not with_next:
            return a, info
        return a, info, x_next

    return step_filter
