"""The safety filter: exactness against a generic solver, invariants, edge cases, jit and no-jit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from envs.unicycle import Unicycle
from nblc_jax import projection
from nblc_jax.certificates import BarrierNet
from nblc_jax.filter import (
    best_barrier_rate, cbf_project, clf_project, lie_derivative, project_halfspace_box, project_soft,
)

ENV = Unicycle()
LOW, HIGH = -jnp.ones(2), jnp.ones(2)
VARIANTS = {"jit": jax.jit, "nojit": lambda f: f}
HYP = settings(max_examples=40, deadline=None)


def runs(variant, seed) -> bool:
    """Jitted, every example runs; un-jitted (op-by-op dispatch, slow) about one in four."""
    return variant == "jit" or seed % 4 == 0


@functools.lru_cache(maxsize=None)
def random_barrier(seed: int):
    """A random per-hazard barrier network, as the trainer builds it, shifted to cross zero."""
    net = BarrierNet((16, 16))
    params = net.init(jax.random.PRNGKey(seed), ENV.barrier_features(jnp.zeros(4)))
    return lambda s: net.apply(params, ENV.barrier_features(s)) - 0.1


@functools.lru_cache(maxsize=None)
def barrier_filter(variant: str, net_seed: int, mode: str = "project"):
    """cbf_project with random_barrier(net_seed), built once per variant so that jit compiles
    once rather than per hypothesis example."""
    h = random_barrier(net_seed)
    return VARIANTS[variant](lambda s, a: cbf_project(h, ENV.dynamics, s, a, alpha=2.0, a_low=LOW,
                                                      a_high=HIGH, mode=mode))


def random_state(rng):
    return jnp.array(
        [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi), rng.uniform(-2, 2)],
        jnp.float32,
    )


def affine_barrier_condition(h, s):
    """The barrier condition with alpha = 2 at s, c(a) = grad h(s) . f(s, a) + 2 h(s), as a float
    function, and its affine form c(a) = c0 + gc . a (exact: the unicycle is control-affine)."""
    cond = lambda a: float(lie_derivative(h, ENV.dynamics, s, jnp.asarray(a, jnp.float32))[1] + 2.0 * h(s))  # noqa: E731
    c0 = cond(np.zeros(2))
    return cond, c0, np.array([cond(np.eye(2)[i]) - c0 for i in range(2)])


def scipy_projection(x, g, b, low, high, q=None, r=None, p=None):
    """min |a - x|^2 (+ p max(0, q.a + r)^2)  s.t.  g.a >= b, box, by SLSQP from several starts."""
    x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)

    def obj(a):
        out = np.sum((a - x) ** 2)
        if q is not None:
            out += p * max(0.0, float(np.dot(q, a) + r)) ** 2
        return out

    cons = [{"type": "ineq", "fun": lambda a: np.dot(g, a) - b}]
    best = None
    for start in [np.clip(x, low, high), np.zeros_like(x), np.asarray(high), np.asarray(low)]:
        res = minimize(obj, start, method="SLSQP", bounds=list(zip(low, high)), constraints=cons,
                       options={"ftol": 1e-12, "maxiter": 500})
        if res.success and np.dot(g, res.x) >= b - 1e-7 and (best is None or res.fun < best.fun):
            best = res
    return best


# ---------------------------------------------------------------------------- exact projections
@pytest.mark.parametrize("variant", VARIANTS)
@HYP
@given(st.integers(0, 10_000))
def test_halfspace_box_projection_matches_generic_solver(variant, seed):
    if not runs(variant, seed):
        return
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 5))
    low, high = -np.ones(m), np.ones(m)
    x = rng.uniform(-1.5, 1.5, m)
    g = rng.normal(size=m) * (rng.random(m) > 0.2)
    b = rng.normal()
    proj = VARIANTS[variant](project_halfspace_box)
    a, lam, feasible = proj(jnp.asarray(x, jnp.float32), jnp.asarray(g, jnp.float32), jnp.float32(b),
                            jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32))
    a = np.asarray(a)
    assert np.all(np.isfinite(a)) and np.all(a >= low - 1e-6) and np.all(a <= high + 1e-6)
    attainable = np.sum(np.abs(g)) >= b  # max of g.a over [-1, 1]^m
    assert bool(feasible) == attainable or abs(np.sum(np.abs(g)) - b) < 1e-5
    if not attainable:
        return
    assert g @ a >= b - 1e-4
    ref = scipy_projection(x, g, b, low, high)
    assert ref is not None
    assert np.sum((a - x) ** 2) <= ref.fun + 1e-4
    np.testing.assert_allclose(a, ref.x, atol=2e-3)


@pytest.mark.parametrize("variant", VARIANTS)
@HYP
@given(st.integers(0, 10_000))
def test_soft_projection_matches_generic_solver(variant, seed):
    """m = 2 takes the closed form, m = 1 and 3 the bracketed search; degenerate g and q too."""
    if not runs(variant, seed):
        return
    rng = np.random.default_rng(seed)
    m = int(rng.choice([1, 2, 2, 3]))
    low, high = -np.ones(m), np.ones(m)
    x = rng.uniform(-1.5, 1.5, m)
    g = rng.normal(size=m) * (rng.random(m) > 0.2)
    q = rng.normal(size=m) * (rng.random() > 0.1)
    b, r = rng.normal() * 0.5, rng.normal()
    p = float(rng.uniform(0.1, 5.0))
    if np.sum(np.abs(g)) < b + 0.05:
        b = np.sum(np.abs(g)) - 0.5  # keep the hard constraint feasible
    f = VARIANTS[variant](project_soft)  # the penalty traced: one compilation per m
    a, delta, feasible = f(jnp.asarray(x, jnp.float32), jnp.asarray(q, jnp.float32), jnp.float32(r),
                           penalty=jnp.float32(p), low=jnp.asarray(low, jnp.float32), high=jnp.asarray(high, jnp.float32),
                           g=jnp.asarray(g, jnp.float32), b=jnp.float32(b))
    a = np.asarray(a)
    assert np.all(np.isfinite(a)) and np.all(a >= low - 1e-6) and np.all(a <= high + 1e-6)
    assert bool(feasible) and g @ a >= b - 1e-4
    assert float(delta) == pytest.approx(max(0.0, q @ a + r), abs=1e-4)
    ref = scipy_projection(x, g, b, low, high, q=q, r=r, p=p)
    obj = lambda z: np.sum((z - x) ** 2) + p * max(0.0, q @ z + r) ** 2  # noqa: E731
    assert obj(a) <= ref.fun + 1e-4
    np.testing.assert_allclose(a, ref.x, atol=3e-3)


# Jitted once for every example (op by op, the search's 24 rounds dominate the suite's time).
_SOFT_2D = jax.jit(projection._project_soft_2d)
_SOFT_SEARCH = {
    False: jax.jit(projection._project_soft_bisection),
    True: jax.jit(lambda x, q, r, p, low, high, g, b: projection._project_soft_bisection(x, q, r, p, low, high, None, None)),
}


@HYP
@given(st.integers(0, 10_000))
def test_soft_projection_closed_form_equals_search(seed):
    """The two solvers of `project_soft` agree at m = 2, with and without the hard halfspace,
    and both report an empty feasible set the same way."""
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.uniform(-1.5, 1.5, 2), jnp.float32)
    g = jnp.asarray(rng.normal(size=2) * (rng.random(2) > 0.2), jnp.float32)
    q = jnp.asarray(rng.normal(size=2), jnp.float32)
    q = q / jnp.linalg.norm(q)
    b, r, p = jnp.float32(rng.normal() * 1.5), jnp.float32(rng.normal()), jnp.float32(rng.uniform(0, 5))
    no_halfspace = (jnp.zeros(2), jnp.float32(0.0))  # 0 . a >= 0 holds everywhere
    for hard, as_2d in (((g, b), (g, b)), ((None, None), no_halfspace)):
        closed = _SOFT_2D(x, q, r, p, LOW, HIGH, *as_2d)
        search = _SOFT_SEARCH[hard[0] is None](x, q, r, p, LOW, HIGH, *hard)
        assert bool(closed[2]) == bool(search[2])
        np.testing.assert_allclose(closed[0], search[0], atol=2e-5)
        np.testing.assert_allclose(closed[1], search[1], atol=2e-5)


# ---------------------------------------------------------------------------- cbf_project
@pytest.mark.parametrize("variant", VARIANTS)
@HYP
@given(st.integers(0, 10_000), st.integers(0, 3))
def test_cbf_project_is_safe_minimal_and_boxed(variant, seed, net_seed):
    """Proposals inside and outside the box: the projection is from the proposal as given."""
    if not runs(variant, seed):
        return
    rng = np.random.default_rng(seed)
    h = random_barrier(net_seed)
    s = random_state(rng)
    a_nom = jnp.asarray(rng.uniform(-1, 1, 2) * rng.choice([1.0, 2.0]), jnp.float32)
    a_clip = np.clip(np.asarray(a_nom), -1, 1)
    a, info = barrier_filter(variant, net_seed)(s, a_nom)
    a = np.asarray(a)
    assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1 + 1e-6)
    assert all(np.isfinite(float(v)) for v in info.values())
    cond, c0, gc = affine_barrier_condition(h, s)
    feasible_true = c0 + np.sum(np.abs(gc)) >= 0
    if feasible_true and c0 + np.sum(np.abs(gc)) > 1e-4:
        assert float(info["feasible"]) == 1.0
        assert cond(a) >= -1e-4
        ref = scipy_projection(np.asarray(a_nom), gc, -c0, -np.ones(2), np.ones(2))
        np.testing.assert_allclose(a, ref.x, atol=2e-3)
    if cond(a_clip) >= 0:  # the box point nearest the proposal is certified: it is the answer
        np.testing.assert_allclose(a, a_clip, atol=1e-6)
        assert float(info["intervened"]) == 0.0
    assert float(info["correction"]) == pytest.approx(np.linalg.norm(a - a_clip), abs=1e-5)


def test_cbf_project_falls_back_to_the_backup_when_infeasible():
    h = lambda s: -20.0 - s[3] ** 2  # hdot = 4 v^2 - 8 v a0 <= 12 at v = 1 < 21 = -alpha h
    backup = ENV.backup_action
    s = jnp.array([0.0, -2.0, 0.0, 1.0])
    a, info = cbf_project(h, ENV.dynamics, s, jnp.array([1.0, 1.0]), alpha=1.0, a_low=LOW,
                          a_high=HIGH, backup=backup)
    assert float(info["feasible"]) == 0.0
    np.testing.assert_allclose(a, backup(s), atol=1e-6)
    a2, info2 = cbf_project(h, ENV.dynamics, s, jnp.array([1.0, 1.0]), alpha=1.0, a_low=LOW, a_high=HIGH)
    np.testing.assert_allclose(a2, [-1.0, 1.0], atol=1e-6)  # argmax of hdot = -2 v * 4 a0, a1 free


@pytest.mark.parametrize("variant", VARIANTS)
def test_no_nan_on_boundary_inside_hazards_and_flat_barriers(variant):
    flat = lambda s: jnp.zeros(())  # zero gradient everywhere, h = 0 on the boundary
    oracle = ENV.constraint  # relative degree 2: L_g h = 0
    centre = jnp.array([0.0, 0.0, 0.3, 0.0])  # inside a hazard, at its centre
    rim = jnp.array([0.5, 0.0, 0.0, 1.0])
    for h in (flat, oracle, random_barrier(0)):
        for s, goal in ((centre, jnp.zeros(4)), (rim, jnp.zeros(4)), (rim, rim)):  # at the goal: grad V = 0
            for mode in ("project", "reject"):
                f = VARIANTS[variant](lambda s, a, goal: cbf_project(
                    h, ENV.dynamics, s, a, alpha=1.0, a_low=LOW, a_high=HIGH, mode=mode,
                    V=lambda x: jnp.sum((x - goal) ** 2), c=0.1, s_goal=goal))
                a, info = f(s, jnp.array([0.7, -0.4]), goal)
                assert np.all(np.isfinite(np.asarray(a)))
                assert all(np.all(np.isfinite(np.asarray(v))) for v in info.values())


@pytest.mark.parametrize("variant", VARIANTS)
@HYP
@given(st.integers(0, 10_000))
def test_reject_keeps_safe_proposals_and_replaces_unsafe_ones(variant, seed):
    if not runs(variant, seed):
        return
    rng = np.random.default_rng(seed)
    h = random_barrier(1)
    s = random_state(rng)
    a_nom = jnp.asarray(rng.uniform(-1, 1, 2), jnp.float32)
    a, info = barrier_filter(variant, 1, "reject")(s, a_nom)
    _, hdot = lie_derivative(h, ENV.dynamics, s, a_nom)
    if float(hdot + 2.0 * h(s)) >= 0:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(a_nom))
    else:
        rate = best_barrier_rate(h, ENV.dynamics, s, LOW, HIGH)
        _, hdot_a = lie_derivative(h, ENV.dynamics, s, a)
        assert float(hdot_a) == pytest.approx(float(rate), abs=1e-4)  # the max-hdot backup


def test_clf_project_hard_meets_the_decrease_when_it_can():
    V = lambda s: (s[0] - 1.0) ** 2 + (s[1] + 0.5) ** 2 + s[3] ** 2
    s, goal = jnp.array([0.0, 0.0, 0.2, 0.5]), jnp.array([1.0, -0.5, 0.0, 0.0])
    a, info = clf_project(V, ENV.dynamics, s, jnp.array([1.0, 0.0]), c=0.01, s_goal=goal,
                          a_low=LOW, a_high=HIGH)
    _, vdot = lie_derivative(V, ENV.dynamics, s, a)
    err2 = float(jnp.sum((s - goal) ** 2))
    assert float(info["feasible"]) == 1.0 and float(vdot) + 0.01 * err2 <= 1e-4


def test_lie_derivative_by_autodiff_equals_the_analytic_one():
    c, r = jnp.array([0.0, 1.5]), 0.5
    h = lambda s: jnp.sum((s[:2] - c) ** 2) - r**2
    rng = np.random.default_rng(0)
    for _ in range(20):
        s, a = random_state(rng), jnp.asarray(rng.uniform(-1, 1, 2), jnp.float32)
        _, hdot = lie_derivative(h, ENV.dynamics, s, a)
        x, y, th, v = np.asarray(s, np.float64)
        analytic = 2 * (x - 0.0) * v * np.cos(th) + 2 * (y - 1.5) * v * np.sin(th)
        assert float(hdot) == pytest.approx(analytic, rel=1e-4, abs=1e-5)
    # and a second-order one: HOCBF psi = hdot(s, 0) + k h; its Lie derivative depends on a.
    psi = lambda s: lie_derivative(h, ENV.dynamics, s, jnp.zeros(2))[1] + 2.0 * h(s)
    s = jnp.array([0.3, 0.2, 0.7, 1.1])
    a = jnp.array([0.4, -0.6])
    _, psidot = lie_derivative(psi, ENV.dynamics, s, a)
    x, y, th, v = np.asarray(s, np.float64)
    dx, dy = x, y - 1.5
    w, acc = 3.0 * -0.6, 4.0 * 0.4 - 2.0 * v
    # psi = 2 v (dx cos th + dy sin th) + 2 (dx^2 + dy^2 - r^2)
    dpsi = (2 * acc * (dx * np.cos(th) + dy * np.sin(th))
            + 2 * v * (v * np.cos(th) ** 2 + v * np.sin(th) ** 2 + w * (-dx * np.sin(th) + dy * np.cos(th)))
            + 4 * (dx * v * np.cos(th) + dy * v * np.sin(th)))
    assert float(psidot) == pytest.approx(dpsi, rel=1e-4)


def test_filter_vmaps_over_a_batch():
    h = random_barrier(2)
    rng = np.random.default_rng(5)
    S = jnp.stack([random_state(rng) for _ in range(64)])
    A = jnp.asarray(rng.uniform(-1, 1, (64, 2)), jnp.float32)
    f = jax.jit(jax.vmap(lambda s, a: cbf_project(h, ENV.dynamics, s, a, alpha=2.0, a_low=LOW, a_high=HIGH)))
    a, info = f(S, A)
    assert a.shape == (64, 2) and info["intervened"].shape == (64,)
    single = cbf_project(h, ENV.dynamics, S[7], A[7], alpha=2.0, a_low=LOW, a_high=HIGH)[0]
    np.testing.assert_allclose(a[7], single, atol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_circulation_slides_a_head_on_proposal_along_the_boundary(variant):
    """A wall x > 0 for the single integrator ds/dt = a, the state on it, the proposal straight
    into it: the plain projection stops dead (a = 0), the circulating one slides along the wall
    (the way the proposal leans, else J's) by kappa times the depth of the proposal past the
    halfspace, and stays certified."""
    h, f = lambda s: s[0], lambda s, a: a
    s = jnp.zeros(2)
    def project(a, kappa):  # kappa is static: 0 builds the filter without the breaker
        return VARIANTS[variant](lambda a: cbf_project(
            h, f, s, a, alpha=1.0, a_low=LOW, a_high=HIGH, circulation=kappa))(a)

    head_on = jnp.array([-0.8, 0.0])
    np.testing.assert_allclose(project(head_on, 0.0)[0], [0.0, 0.0], atol=1e-6)
    a, info = project(head_on, 0.5)
    np.testing.assert_allclose(a, [0.0, 0.4], atol=1e-6)  # J (1, 0) = (0, 1), depth 0.8
    assert float(info["barrier_margin"]) >= -1e-6 and float(info["feasible"]) == 1.0
    a, _ = project(jnp.array([-0.8, -0.3]), 0.5)  # leaning down: slides down, 0.4 further
    np.testing.assert_allclose(a, [0.0, -0.7], atol=1e-6)
    a, _ = project(jnp.array([-0.8, -0.9]), 2.0)  # the box bounds the slide: a_1 >= -1
    np.testing.assert_allclose(a, [0.0, -1.0], atol=1e-6)
    certified = jnp.array([0.3, -0.2])  # inside the halfspace: passed on unchanged
    np.testing.assert_allclose(project(certified, 0.5)[0], certified, atol=1e-7)


def test_circulation_direction_is_a_unit_tangent_turning_one_way():
    from nblc_jax.filter import circulation_direction

    for g in ([1.0, 0.0], [3.0, -4.0], [1.0, 2.0, 3.0], [0.5, -1.0, 2.0, 0.1]):
        g = jnp.array(g)
        t = circulation_direction(g)
        assert abs(float(jnp.dot(g, t))) < 1e-6 and float(jnp.linalg.norm(t)) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(circulation_direction(jnp.array([2.0, 0.0])), [0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(circulation_direction(jnp.array([-2.0, 0.0])), [0.0, -1.0], atol=1e-7)
    for g in ([2.0], [0.0, 0.0, 1.0]):  # nothing to turn into: no slide
        np.testing.assert_allclose(circulation_direction(jnp.array(g)), 0.0)


@functools.lru_cache(maxsize=None)
def circulating_filter(net_seed: int):
    h = random_barrier(net_seed)
    return jax.jit(lambda s, a: cbf_project(h, ENV.dynamics, s, a, alpha=2.0, a_low=LOW, a_high=HIGH,
                                            circulation=2.0))


@HYP
@given(st.integers(0, 10_000), st.integers(0, 3))
def test_circulation_keeps_every_action_certified_and_is_the_shifted_projection(seed, net_seed):
    """With the breaker on, the action is still boxed and certified wherever any action is, and
    it is the exact projection of the proposal shifted by 2 d along the boundary, the way it leans."""
    from nblc_jax.filter import circulation_direction

    rng = np.random.default_rng(seed)
    h = random_barrier(net_seed)
    s = random_state(rng)
    a_nom = jnp.asarray(rng.uniform(-1, 1, 2) * rng.choice([1.0, 2.0]), jnp.float32)
    a, info = circulating_filter(net_seed)(s, a_nom)
    a = np.asarray(a)
    assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1 + 1e-6)
    cond, c0, gc = affine_barrier_condition(h, s)
    if c0 + np.sum(np.abs(gc)) > 1e-4:  # feasible with room: certified, and the shifted projection
        assert float(info["feasible"]) == 1.0 and cond(a) >= -1e-4
        a_clip = np.clip(np.asarray(a_nom), -1, 1)
        depth = max(0.0, -(c0 + gc @ a_clip)) / np.linalg.norm(gc)
        t = np.asarray(circulation_direction(jnp.asarray(gc, jnp.float32)))
        leans = [-1.0 if t @ a_clip < 0 else 1.0] if abs(t @ a_clip) > 1e-5 else [1.0, -1.0]  # a tie: either
        refs = [scipy_projection(np.asarray(a_nom) + 2.0 * depth * lean * t, gc, -c0, -np.ones(2), np.ones(2)).x
                for lean in leans]
        assert min(np.max(np.abs(a - ref)) for ref in refs) <= 2e-3
