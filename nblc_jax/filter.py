"""The per-step safety filter: exact projections of a proposed action onto certified actions.

Everything here acts on one state s (n,) and one action a (m,); callers vmap over envs. All
functions are pure, jit- and vmap-able, and never return NaN for finite inputs.

The barrier condition for a barrier h and dynamics f is

    c_b(a) = grad h(s) . f(s, a) + alpha h(s) >= 0,

and the Lyapunov decrease condition for V with goal s_goal (coordinates selected by goal_mask) is

    c_l(a) = grad V(s) . f(s, a) + c |goal_mask * (s - s_goal)|^2 <= 0.

Both are affine in a when f is control-affine; `linearize_condition` takes the value and the
gradient in a by autodiff (one jax.jvp for the Lie derivative, jax.linearize in a), which is
exact in that case and a first-order model otherwise. The projections onto the resulting
halfspaces and the box are in `nblc_jax.projection`.

`cbf_project(..., circulation=kappa)` also breaks the projection's deadlock: a proposal pointing
past the barrier's halfspace is slid along its boundary before it is projected.

`step_project` is the filter of an env known only through its step: the discrete-time condition
h(step(x, a)) - (1 - rate) h(x) >= 0 on the env's full state x, linearised through the step,
projected, and checked by a shield of simulated candidates.
"""

from __future__ import annotations

import itertools
from typing import Any, Callable

import jax
import jax.numpy as jnp

from nblc_jax.projection import dot, project_halfspace_box, project_soft

Array = jax.Array


# ---------------------------------------------------------------------------- building blocks
def lie_derivative(fn: Callable[[Array], Array], dynamics, s: Array, a: Array) -> tuple[Array, Array]:
    """(fn(s), grad fn(s) . f(s, a)), by one forward-mode jvp through fn."""
    return jax.jvp(fn, (s,), (dynamics(s, a),))


def condition_in_action(
    fn: Callable[[Array], Array], dynamics, s: Array, gain: float, step=None, dt: float | None = None
) -> tuple[Array, Callable[[Array], Array]]:
    """fn(s) and the map a -> (rate of fn along the motion from s under a) + gain * fn(s).

    Continuous time (dynamics given): the rate is grad fn(s) . f(s, a). grad fn(s) is taken once,
    by reverse mode; the map then only runs the dynamics, so evaluating and linearising it in a
    is cheap however large the network behind fn, and exact in a for control-affine f.
    Discrete time (dynamics None, the env's differentiable `step` and its `dt` given): the rate
    is (fn(step(s, a)) - fn(s)) / dt, so `>= -gain fn(s)` reads
    fn(s_{t+1}) - fn(s_t) >= -gain dt fn(s_t). It is nonlinear in a: callers linearise and iterate.
    """
    if dynamics is not None:
        value, grad = jax.value_and_grad(fn)(s)
        return value, lambda a: dot(grad, dynamics(s, a)) + gain * value
    if step is None or dt is None:
        raise ValueError("give either dynamics, or step and dt for the discrete-time condition")
    value = fn(s)
    return value, lambda a: (fn(step(s, a)) - value) / dt + gain * value


def linearize_condition(cond: Callable[[Array], Array], a0: Array) -> tuple[Array, Array]:
    """Affine model of a scalar condition in the action: cond(a) ~ value + grad . (a - a0).

    Returns (value at a = 0 of the affine model, grad), so that cond(a) ~ value + grad . a.
    """
    value, grad = jax.value_and_grad(cond)(a0)
    return value - dot(grad, a0), grad


# ---------------------------------------------------------------------------- public filters
def cbf_project(
    h: Callable[[Array], Array],
    dynamics: Callable[[Array, Array], Array],
    s: Array,
    a_nom: Array,
    *,
    alpha: float,
    a_low: Array,
    a_high: Array,
    V: Callable[[Array], Array] | None = None,
    c: float | None = None,
    s_goal: Array | None = None,
    goal_mask: Array | None = None,
    slack_penalty: float = 1.0,
    mode: str = "project",
    iters: int = 1,
    margin: float = 0.0,
    backup: Callable[[Array], Array] | None = None,
    step: Callable[[Array, Array], Array] | None = None,
    dt: float | None = None,
    circulation: float = 0.0,
) -> tuple[Array, dict[str, Array]]:
    """Filters one proposed action through a control barrier function (and optionally a CLF).

    mode="project" solves the CLF-CBF quadratic program

        min_{a, delta}  |a - a_nom|^2 + slack_penalty * delta^2
        s.t.  grad h(s) . f(s, a) + alpha h(s) >= margin                    (hard)
              c_l(a) / |grad_a c_l| <= delta                                 (soft; only with V)
              a_low <= a <= a_high

    with c_l(a) = grad V(s) . f(s, a) + c |goal_mask * (s - s_goal)|^2. Dividing c_l by its
    gradient in a measures the Lyapunov violation as a distance in action space, so the
    penalty does not depend on the learned scale of V: where neither the box nor the barrier
    binds, the action moves slack_penalty / (1 + slack_penalty) of the way to the Lyapunov
    halfspace.

    exactly for control-affine f (the conditions are affine in a); for other f it linearises
    the conditions in a around the current solution and re-solves, `iters` times. When no
    action in the box satisfies the barrier condition, `feasible` is 0 and the backup action is
    returned.

    mode="reject" keeps a_nom when it satisfies the barrier condition and otherwise returns the
    backup action.

    The backup is `backup(s)` when given (a policy safe by construction, such as braking), else
    argmax_{a in box} grad h . f(s, a), which satisfies the condition whenever any action does.

    Args:
      h: barrier, s (n,) -> scalar; the safe set is h > 0.
      dynamics: continuous-time f, (s (n,), a (m,)) -> ds/dt (n,).
      s: state (n,). a_nom: proposed action (m,), inside the box or not: the projection is
        from a_nom as given (so for a proposal outside the box it is the nearest certified
        action, not the nearest to its clipped copy); the linearisation point, mode="reject" and
        the info use clip(a_nom), the action the env would execute unfiltered.
      alpha: class-K gain. a_low, a_high: action box (m,).
      V, c, s_goal, goal_mask: Lyapunov function s -> scalar, decrease rate, goal state (n,),
        and the goal coordinates (n,) of 0/1 (default all ones).
      slack_penalty: p, the price of the Lyapunov slack.
      mode: "project" or "reject". iters: linearisation rounds (1 is exact for affine f).
      margin: robustness margin >= 0 of the barrier condition; a positive margin absorbs the
        error of executing the continuous-time condition over a discrete step.
      backup: optional fallback policy s -> a (m,).
      step, dt: with dynamics=None, the env's differentiable discrete step (s, a) -> s' and its
        length: the conditions become discrete-time, e.g. h(s') - h(s) >= -alpha dt h(s) + margin
        dt, linearised in a and re-solved `iters` times.
      circulation: kappa >= 0, the deadlock breaker of mode="project" (0: off). A proposal that
        lies a distance d past the barrier's halfspace {gb . a + b0 >= 0} is first moved by
        kappa d along t = +-`circulation_direction(gb)`, which is parallel to that halfspace's
        boundary, and then projected as above; the sign is that of t . clip(a_nom), the way the
        proposal already leans along the boundary (+ where it leans neither way). Without it a
        proposal pointing straight into the barrier (a = -s gb) is projected onto the boundary's
        foot and the state can come to rest there; the shifted proposal slides along it. The
        action returned is the exact projection of the shifted proposal onto the same certified
        set, so it is certified exactly as the unshifted one would be; where the shifted problem
        is infeasible the unshifted solution is kept. Cost: a second projection.

    Returns:
      (a_safe (m,), info) with scalar entries: intervened (1.0 when a_safe != clip(a_nom)),
      feasible, correction |a_safe - clip(a_nom)|, barrier_margin (the barrier condition at
      a_safe, less margin),
      barrier_value h(s), lyapunov_slack (the soft constraint's violation at a_safe, 0 without V).
    """
    a_given, a_nom = a_nom, jnp.clip(a_nom, a_low, a_high)
    h_s, barrier_rate = condition_in_action(h, dynamics, s, alpha, step, dt)
    barrier_condition = lambda a: barrier_rate(a) - margin  # noqa: E731

    lyap_condition = None
    if V is not None:
        lyap_condition = _lyapunov_condition(V, dynamics, s, s_goal, c, goal_mask, step, dt)

    def fallback(gb):
        if backup is not None:
            return jnp.clip(backup(s), a_low, a_high)
        return jnp.where(gb > 0, a_high, jnp.where(gb < 0, a_low, a_nom))

    if mode == "reject":
        _, gb = linearize_condition(barrier_condition, a_nom)
        ok = barrier_condition(a_nom) >= 0.0
        a_backup = fallback(gb)
        a = jnp.where(ok, a_nom, a_backup)
        feasible = jnp.where(ok, True, barrier_condition(a_backup) >= 0.0)
    elif mode == "project":
        def project_from(origin, a, b0, gb):
            """origin projected with the barrier condition linearised at a as b0 + gb . x >= 0."""
            if lyap_condition is None:
                a, _, feasible = project_halfspace_box(origin, gb, -b0, a_low, a_high)
            else:
                r, q = _lyapunov_halfspace(lyap_condition, a)
                a, _, feasible = project_soft(origin, q, r, slack_penalty, a_low, a_high, gb, -b0)
            return a, feasible, gb

        def round_at(a, origin=a_given):
            return project_from(origin, a, *linearize_condition(barrier_condition, a))

        a, feasible, gb = _rounds(round_at, a_nom, iters)
        if circulation > 0 and a_nom.shape[-1] >= 2:
            # the slide, from the condition linearised at the unshifted solution a; the shifted
            # proposal is then projected again from a, its first round on that same linearisation
            b0, gb = linearize_condition(barrier_condition, a)
            depth = jnp.maximum(0.0, -(b0 + dot(gb, a_nom))) / jnp.maximum(jnp.sqrt(dot(gb, gb)), 1e-12)
            t = circulation_direction(gb)
            lean = jnp.where(dot(t, a_nom) < 0, -1.0, 1.0)  # the way the proposal already turns
            shifted = a_given + circulation * depth * lean * t
            first = project_from(shifted, a, b0, gb)
            a_c, feasible_c, _ = _rounds(lambda x: round_at(x, shifted), a, iters, first=first)
            a = jnp.where(feasible & feasible_c & (depth > 0), a_c, a)
        a = jnp.where(feasible, a, fallback(gb))
    else:
        raise ValueError(f"unknown filter mode {mode!r}; choose project or reject")

    slack = jnp.maximum(0.0, lyap_condition(a)) if lyap_condition is not None else jnp.zeros(())
    return a, _info(a, a_nom, feasible, barrier_condition(a), h_s, slack)


def clf_project(
    V: Callable[[Array], Array],
    dynamics: Callable[[Array, Array], Array],
    s: Array,
    a_nom: Array,
    *,
    c: float,
    s_goal: Array,
    a_low: Array,
    a_high: Array,
    goal_mask: Array | None = None,
    slack_penalty: float | None = None,
    iters: int = 1,
    step: Callable[[Array, Array], Array] | None = None,
    dt: float | None = None,
) -> tuple[Array, dict[str, Array]]:
    """Filters an action through a Lyapunov decrease condition alone.

    With slack_penalty=None the condition is hard (the paper's Eq. 1 as written):

        min_a |a - a_nom|^2  s.t.  grad V(s) . f(s, a) + c |goal_mask * (s - s_goal)|^2 <= 0,  box;

    when no action satisfies it, the action minimising the left side is returned (feasible 0).
    With a number p it is soft: min |a - a_nom|^2 + p delta^2, delta the violation in action
    units (as in `cbf_project`).

    Returns (a_safe, info) with the keys of `cbf_project`; barrier entries are 0.
    """
    a_given, a_nom = a_nom, jnp.clip(a_nom, a_low, a_high)
    cond = _lyapunov_condition(V, dynamics, s, s_goal, c, goal_mask, step, dt)

    def round_at(a):
        r, q = _lyapunov_halfspace(cond, a)
        if slack_penalty is None:
            a, _, feasible = project_halfspace_box(a_given, -q, r, a_low, a_high)
        else:
            a, _, feasible = project_soft(a_given, q, r, slack_penalty, a_low, a_high)
        return a, feasible, q

    a, feasible, _ = _rounds(round_at, a_nom, iters)
    return a, _info(a, a_nom, feasible, jnp.zeros(()), jnp.zeros(()), jnp.maximum(0.0, cond(a)))


def step_project(
    h: Callable[[Any], Array],
    step: Callable[[Any, Array], Any],
    x: Any,
    a_nom: Array,
    *,
    rate: float,
    a_low: Array,
    a_high: Array,
    margin: float = 0.0,
    probes: Array | None = None,
    with_next: bool = False,
):
    """Filters one proposed action through the barrier condition of the env's own step.

    For a full env state x (any pytree: a Brax `State`, say) and its pure, differentiable step,

        c(a) = h(step(x, a)) - (1 - rate) h(x) - margin  >=  0,

    the discrete-time barrier condition (h over env states, e.g. a network of the observation).
    The problem solved is  min_a |a - clip(a_nom)|^2  s.t.  c(a) >= 0,  a_low <= a <= a_high
    (the proposal clipped to the box first, as the trainer's already are):

      1. c is linearised at the proposal by `jax.linearize` through `step` (one forward pass and
         m tangents) and the proposal projected exactly onto that halfspace and the box;
      2. c is linearised again at that solution (which checks the first prediction against the
         simulated c there) and the proposal re-projected: the fix for a poor linearisation;
      3. a shield: the proposal, both projections and the `probes` (default the box corners and
         0) are stepped in one vmap, and the nearest to a_nom of those with c >= 0 is returned;
         if none has (`feasible` = 0), the one with the largest c: the best recovery on offer.

    So the action returned is certified by the simulated step itself whenever any candidate is,
    never by the linear model alone. `step` is only evaluated: x, its RNG and its counters are
    not advanced (a Brax or Playground step is a pure function of its arguments).

    Args:
      h: barrier over env states, x -> scalar; the safe set is h > 0.
      step: the env's step, (x, a (m,)) -> next x.
      x: the env state. a_nom: proposed action (m,).
      rate: lam in (0, 1], the fraction of h that may be lost per step.
      a_low, a_high: action box (m,). margin: >= 0, tightens the condition.
      probes: (J, m) candidate actions of the shield.

      with_next: also return the next states the shield simulated, so that the caller need not
        step the env again to execute the action it picks.

    Returns:
      (a_safe (m,), info) with the keys of `cbf_project`: barrier_margin is c(a_safe) as
      simulated, barrier_value h(x), lyapunov_slack 0. With with_next, (a_safe, info,
      (step(x, a_safe), step(x, clip(a_nom)))), both as the shield stepped them.
    """
    m = a_nom.shape[-1]
    a_nom = jnp.clip(a_nom, a_low, a_high)
    h_x = h(x)
    def cond_next(a):
        x_next = step(x, a)
        return h(x_next) - (1.0 - rate) * h_x - margin, x_next

    cond = lambda a: cond_next(a)[0]  # noqa: E731

    def project_at(a0):
        c0, tangent = jax.linearize(cond, a0)
        g = jax.vmap(tangent)(jnp.eye(m, dtype=a0.dtype))
        a, _, _ = project_halfspace_box(a_nom, g, dot(g, a0) - c0, a_low, a_high)
        return a

    a1 = project_at(a_nom)
    a2 = project_at(a1)
    if probes is None:
        probes = box_probes(a_low, a_high)
    candidates = jnp.concatenate([jnp.stack([a_nom, a1, a2]), jnp.clip(probes, a_low, a_high)])
    c, x_next = jax.vmap(cond_next)(candidates)
    ok = c >= 0.0
    dist = jnp.sum((candidates - a_nom) ** 2, axis=-1)
    feasible = jnp.any(ok)
    pick = jnp.where(feasible, jnp.argmin(jnp.where(ok, dist, jnp.inf)), jnp.argmax(c))
    a = candidates[pick]
    info = _info(a, a_nom, feasible, c[pick], h_x, jnp.zeros(()))
    if not with_next:
        return a, info
    at = lambda i: jax.tree.map(lambda v: v[i], x_next)  # noqa: E731
    return a, info, (at(pick), at(0))  # candidate 0 is clip(a_nom)


def _rounds(round_at, a0: Array, iters: int, first=None):
    """`iters` linearise-and-project rounds a -> round_at(a) = (a', feasible, gradient), from a0;
    `first`, when given, is round_at(a0) already computed.

    Past the first, the rounds run in a loop rather than unrolled: each unrolled copy of the
    projection (and of the env's step it linearises through) is compiled again.
    """
    out = round_at(a0) if first is None else first
    if iters > 1:
        out = jax.lax.fori_loop(1, iters, lambda _, carry: round_at(carry[0]), out)
    return out


def circulation_direction(g: Array) -> Array:
    """J g / |J g| for the fixed skew-symmetric J that pairs the action axes (0, 1), (2, 3), ...
    as (a_0, a_1) -> (-a_1, a_0): a unit vector orthogonal to g (g . J g = 0 for any skew J),
    a quarter turn of g in each pair. (..., m) -> (..., m); 0 where J g = 0 (m = 1, or an odd
    m's last axis alone in g)."""
    m = g.shape[-1]
    pairs = m - m % 2
    jg = jnp.stack([-g[..., 1:pairs:2], g[..., 0:pairs:2]], axis=-1).reshape(g.shape[:-1] + (pairs,))
    jg = jnp.concatenate([jg, jnp.zeros(g.shape[:-1] + (m - pairs,), g.dtype)], axis=-1)
    norm = jnp.sqrt(dot(jg, jg))[..., None]
    return jnp.where(norm > 1e-12, jg / jnp.where(norm > 1e-12, norm, 1.0), 0.0)


def box_probes(a_low: Array, a_high: Array) -> Array:
    """Probe actions of a box, (J, m): its corners and centre for m <= 3, else the centres of its
    faces and its centre (the shield's candidates, and the experience labels' probes)."""
    m = a_low.shape[-1]
    mid = 0.5 * (a_low + a_high)
    if m <= 3:
        bits = jnp.array(list(itertools.product([0.0, 1.0], repeat=m)))
        corners = a_low + bits * (a_high - a_low)
    else:
        eye = jnp.eye(m)
        corners = jnp.concatenate([mid + eye * (a_high - mid), mid - eye * (mid - a_low)])
    return jnp.concatenate([corners, mid[None]])


def best_barrier_rate(
    h: Callable[[Array], Array],
    dynamics: Callable[[Array, Array], Array] | None,
    s: Array,
    a_low: Array,
    a_high: Array,
    step: Callable[[Array, Array], Array] | None = None,
    dt: float | None = None,
    with_value: bool = False,
) -> Array | tuple[Array, Array]:
    """max_{a in box} of the rate of h (see `condition_in_action`), linearised at a = 0.

    Exact for control-affine continuous-time dynamics; first order for the discrete-time rate.
    with_value=True returns (h(s), that maximum), sharing the evaluation of h.
    """
    value, rate = condition_in_action(h, dynamics, s, 0.0, step, dt)
    hdot0, ga = jax.value_and_grad(rate)(jnp.zeros_like(a_low))
    best = hdot0 + jnp.sum(jnp.maximum(ga * a_high, ga * a_low))
    return (value, best) if with_value else best


def _unit_halfspace(r: Array, q: Array) -> tuple[Array, Array]:
    """Rescales q . a + r so that |q| = 1: its value is then a distance in action units."""
    norm = jnp.sqrt(jnp.sum(q**2))
    scale = jnp.where(norm > 1e-12, 1.0 / jnp.where(norm > 1e-12, norm, 1.0), 0.0)
    return r * scale, q * scale


def _lyapunov_halfspace(cond: Callable[[Array], Array], a: Array) -> tuple[Array, Array]:
    """The Lyapunov condition cond(a) <= 0 linearised at a, as r + q . a <= 0 with |q| = 1 (its
    value a violation in action units): one round of `cbf_project` and `clf_project`."""
    return _unit_halfspace(*linearize_condition(cond, a))


def _lyapunov_condition(V, dynamics, s, s_goal, c, goal_mask, step=None, dt=None):
    """a -> (rate of V under a) + c |goal_mask * (s - s_goal)|^2."""
    mask = jnp.ones_like(s) if goal_mask is None else goal_mask
    err2 = jnp.sum((mask * (s - s_goal)) ** 2)
    _, vdot = condition_in_action(V, dynamics, s, 0.0, step, dt)
    return lambda a: vdot(a) + c * err2


# The filters' info, scalars per state. The trainer keeps ROLLOUT_KEYS of every step
# (`rollout.Action.filter_info`): what the totals count, and the margin at the executed action.
# guarded: 1.0 where a guard (`safety_layer.backup_guard`, `probe_guard`) replaced the filter's pick
# (0 from the filters here)
ROLLOUT_KEYS = ("intervened", "feasible", "correction", "barrier_margin", "guarded")
INFO_KEYS = ROLLOUT_KEYS + ("barrier_value", "lyapunov_slack")


def unfiltered_info() -> dict[str, Array]:
    """The info (keys INFO_KEYS) of a proposal passed on unchanged: no intervention, feasible."""
    return {k: jnp.zeros(()) for k in INFO_KEYS} | {"feasible": jnp.ones(())}


def change_info(a, a_nom) -> dict[str, Array]:
    """intervened (1.0 where a differs from the clipped proposal a_nom) and correction |a - a_nom|."""
    correction = jnp.sqrt(jnp.sum((a - a_nom) ** 2))
    return {"intervened": (correction > 1e-6).astype(jnp.float32), "correction": correction}


def _info(a, a_nom, feasible, margin, barrier_value, lyapunov_slack) -> dict[str, Array]:
    """A filter's info (INFO_KEYS) for the action a it returns in place of the clipped a_nom."""
    return {
        **change_info(a, a_nom),
        "feasible": jnp.asarray(feasible, jnp.float32),
        "barrier_margin": margin,
        "barrier_value": barrier_value,
        "lyapunov_slack": lyapunov_slack,
        "guarded": jnp.zeros(()),
    }
