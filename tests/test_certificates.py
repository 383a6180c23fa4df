"""The certificates on their own: V's positive definiteness, the losses' labels and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from envs.unicycle import Unicycle
from nblc_jax.certificates import make_certificates, replay_add, replay_init, replay_sample
from nblc_jax.param_keys import BARRIER, LYAPUNOV

CONFIG = tiny_config(algo="nblc")  # the `certs` fixture's


@pytest.fixture(scope="module")
def certs(request):
    env = Unicycle()
    c = make_certificates(env, CONFIG)
    return env, c, c.init(jax.random.PRNGKey(0))


@pytest.mark.parametrize("seed", range(3))
def test_lyapunov_is_zero_on_the_goal_set_and_positive_off_it(certs, seed):
    env, c, _ = certs
    params = make_certificates(env, CONFIG).init(jax.random.PRNGKey(seed))
    goal = jnp.array([2.4, 2.6, 0.0, 0.0])
    V = c.lyapunov(params[LYAPUNOV], goal)
    for theta, speed in ((-2.0, 0.0), (0.0, 1.5), (1.3, -0.7)):  # heading, speed free at the goal
        assert float(V(jnp.array([2.4, 2.6, theta, speed]))) == pytest.approx(0.0, abs=1e-10)
    rng = np.random.default_rng(seed)
    for _ in range(50):
        s = jnp.asarray(rng.uniform(-3, 3, 4), jnp.float32)  # off the goal position
        assert float(V(s)) > 0.0


def test_labels_follow_the_braking_backup(certs):
    env, c, _ = certs
    # 0.2 m clear of the hazard at (-1.5, -1.5), on its left: driving straight at it at 2 m/s
    # needs 0.31 m to brake, so the backup rollout enters the 0.1 m buffer: unsafe. (Labels are
    # in units of `constraint_scale`, 1 for the unicycle's signed distance.)
    x, y = -1.5 - 0.5 - 0.2, -1.5
    states = jnp.array([
        [0.0, 0.0, 0.0, 0.0],        # a hazard centre
        [-3.0, 0.0, 0.0, 0.0],       # far, at rest
        [x, y, 0.0, 2.0],            # 0.2 m away, fast, heading in
        [x, y, 0.0, 0.0],            # 0.2 m away, at rest
        [x, y, np.pi, 2.0],          # 0.2 m away, fast, heading out
        [x + 0.15, y, 0.0, 0.0],     # 0.05 m away: inside the buffer
    ])
    unsafe, safe, g = c.labels(states)
    np.testing.assert_array_equal(np.asarray(unsafe), [1, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(safe), [0, 1, 0, 1, 1, 0])
    metres = np.asarray(g) * c.constraint_scale
    # At rest the label is 0.2 m less what one step of worst-case acceleration, then braking, costs.
    assert metres[2] < 0.1 and 0.18 < metres[3] < 0.2


def test_barrier_loss_hinges_by_hand(certs):
    env, c, params = certs
    zero = jax.tree.map(jnp.zeros_like, params[BARRIER])  # every h_k = 0
    from envs.unicycle import SENSED

    h0 = -0.01 * np.log(SENSED)  # the soft-min of the sensed hazards' zeros
    centre = jnp.array([[0.0, 0.0, 0.0, 0.0]])  # g = -0.5 m, in units of sigma -0.5 / sigma
    far = jnp.array([[-3.0, 0.0, 0.0, 0.0]])
    g_centre, g_far = c.clearance(centre), c.clearance(far)
    g0 = -0.5 / c.constraint_scale
    assert float(g_centre[0]) == pytest.approx(g0, abs=1e-5)  # at rest: braking keeps it there
    _, m = c.barrier_loss(zero, centre, g_centre)
    # unsafe fit: |h - (g - buffer - eps)| = |h0 - (g0 - 0.1 - 0.02)|
    assert float(m["barrier/unsafe_fit"]) == pytest.approx(abs(h0 - g0 + 0.12), abs=1e-5)
    _, m = c.barrier_loss(zero, far, g_far)
    assert float(m["barrier/safe_hinge"]) == pytest.approx(0.02 - h0, abs=1e-5)
    both = jnp.concatenate([centre, far])
    grads = jax.grad(lambda p: c.barrier_loss(p, both, c.clearance(both))[0])(params[BARRIER])
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))


def test_lyapunov_decrease_rate_counts_the_transitions_that_meet_eq6(certs):
    env, c, params = certs
    goal = jnp.array([2.5, 2.5, 0.0, 0.0])
    V = c.lyapunov(params[LYAPUNOV], goal)
    rng = np.random.default_rng(0)
    s = jnp.asarray(rng.uniform(-3, 3, (8, 4)), jnp.float32)
    s_tp1 = jnp.concatenate([goal + 0.01 * (s[:5] - goal), s[5:] + (s[5:] - goal)])  # in, out
    valid = jnp.array([1, 1, 1, 1, 0, 1, 1, 0], jnp.float32)
    loss, m = c.lyapunov_loss(params[LYAPUNOV], s, s_tp1, jnp.broadcast_to(goal, s.shape), valid)
    err2 = np.sum((np.asarray(env.goal_mask) * np.asarray(s - goal)) ** 2, -1)
    held = np.array([float(V(b)) - float(V(a)) for a, b in zip(s, s_tp1)]) + CONFIG.lyap_c * env.dt * err2 <= 0
    assert held[:5].all() and not held[5:].any()  # V near zero at the goal, larger further out
    assert float(m["lyapunov/decrease_rate"]) == pytest.approx(4 / 6)  # of the 6 valid ones
    assert float(loss) > 0


def test_replay_ring_buffer():
    r = replay_init(4, 2)
    r = replay_add(r, jnp.arange(6.0).reshape(3, 2), jnp.arange(3.0))
    assert int(r.size) == 3 and int(r.ptr) == 3
    r = replay_add(r, jnp.full((2, 2), 9.0), jnp.full(2, 7.0))
    assert int(r.size) == 4 and int(r.ptr) == 1
    np.testing.assert_array_equal(r.states[0], [9.0, 9.0])  # wrapped around
    assert float(r.clearance[0]) == 7.0
    states, g = replay_sample(r, jax.random.PRNGKey(0), 100)
    assert states.shape == (100, 2) and g.shape == (100,)
    stored = {tuple(s) + (c,) for s, c in zip(np.asarray(r.states).tolist(), np.asarray(r.clearance).tolist())}
    assert {tuple(s) + (c,) for s, c in zip(np.asarray(states).tolist(), np.asarray(g).tolist())} <= stored


def test_buffers_are_labelled_on_entry(certs):
    env, c, _ = certs
    bufs = c.init_buffers(jax.random.PRNGKey(1))
    n = bufs.domain.states.shape[0]
    assert int(bufs.domain.size) == n and int(bufs.visited.size) == 0
    np.testing.assert_allclose(bufs.domain.clearance[:16], c.clearance(bufs.domain.states[:16]), atol=1e-6)
    visited = jnp.tile(jnp.array([[-3.0, 0.0, 0.0, 0.0]]), (64, 1))
    bufs = c.update_buffers(bufs, jax.random.PRNGKey(2), visited)
    assert int(bufs.visited.size) == 64
    np.testing.assert_allclose(bufs.visited.clearance[:64], c.clearance(bufs.visited.states[:64]), atol=1e-6)
    states, g = c.sample_batch(jax.random.PRNGKey(3), bufs)
    assert states.shape[0] == g.shape[0] == 64  # tiny_config's cert_batch


@pytest.mark.parametrize("algo", ["nblc", "nblc_no_barrier"])
def test_the_filter_leaves_v_out_during_its_warm_up(certs, algo):
    """lyap_on = 0 must give the filter without V (the branch that skips evaluating V), and
    lyap_on = 1 the filter with it, under jit with lyap_on traced (a real lax.cond)."""
    from nblc_jax.filter import cbf_project, clf_project
    from nblc_jax.safety_layer import make_action_filter

    env, c, params = certs
    config = tiny_config(algo=algo, backup_guard="off")  # the projection's switch, unguarded
    filt = jax.jit(make_action_filter(config, env, c))
    goal = jnp.array([2.5, 2.5, 0.0, 0.0])
    V = c.lyapunov(params[LYAPUNOV], goal)
    h = c.barrier(params[BARRIER])
    box = dict(a_low=-jnp.ones(2), a_high=jnp.ones(2))
    lyap = dict(c=config.lyap_c, s_goal=goal, goal_mask=env.goal_mask, slack_penalty=config.lyap_slack_penalty)
    if algo == "nblc":
        common = dict(alpha=config.cbf_alpha, backup=env.backup_action, circulation=config.circulation, **box)
        ref_off = jax.jit(lambda s, a: cbf_project(h, env.dynamics, s, a, **common))
        ref_on = jax.jit(lambda s, a: cbf_project(h, env.dynamics, s, a, V=V, **common, **lyap))
    else:
        ref_on = jax.jit(lambda s, a: clf_project(V, env.dynamics, s, a, **box, **lyap))
    rng = np.random.default_rng(0)
    moved = 0
    for _ in range(20):
        s = jnp.asarray(rng.uniform([-3, -3, -np.pi, -2], [3, 3, np.pi, 2]), jnp.float32)
        a = jnp.asarray(rng.uniform(-1, 1, 2), jnp.float32)
        a_off, _ = filt(params, s, a, goal, jnp.float32(0.0))
        a_on, _ = filt(params, s, a, goal, jnp.float32(1.0))
        if algo == "nblc":
            want_off, want_on = ref_off(s, a)[0], ref_on(s, a)[0]
        else:
            want_off = a  # no barrier and no Lyapunov term yet: the proposal passes
            want_on = ref_on(s, a)[0]
        # Both jitted (eager differs by float32 rounding, up to 1e-4 where a box face is nearly
        # active); the Lyapunov term moves the action by > 1e-4.
        np.testing.assert_allclose(np.asarray(a_off), np.asarray(want_off), atol=1e-5)
        np.testing.assert_allclose(np.asarray(a_on), np.asarray(want_on), atol=1e-5)
        moved += float(jnp.sum(jnp.abs(a_on - a_off))) > 1e-4
    assert moved > 0  # the Lyapunov term does change some actions once it is on


@pytest.mark.parametrize("features", ["own", "none"])
def test_pretrained_barrier_certifies_the_clear_states(features):
    """The trainer's barrier pretraining (through `experiments.certcheck.check`, which runs a
    run's init), for the seed whose barrier stayed negative everywhere when the unicycle's
    barrier features were in metres (seed 1 of --seed=10): after it, h > 0 on most states
    labelled safe and on almost none labelled unsafe. Also with the env's barrier features
    hidden, as an env that has none: on the raw state every seed's barrier came out dead
    (certified 0.01-0.04 after 3 redraws); the default inputs (`barrier_inputs`) keep it alive."""
    import envs
    from experiments.certcheck import check
    from nblc_jax.config import Config

    env = envs.make("unicycle")
    if features == "none":
        env.barrier_features = None
    config = Config.from_dict({**envs.default_overrides("unicycle"), "algo": "nblc"})
    (row,) = check(env, config, jax.random.split(jax.random.PRNGKey(10), 10)[1:2], 2048)
    assert row["certified"] > 0.9
    assert row["false_safe"] < 0.05
    assert row["redraws"] == 0


def test_barrier_inputs_without_features_are_the_state_the_constraint_and_its_drift_rate():
    """An env without `barrier_features`: h sees (cert_features(s), d(s), grad d(s) . f(s, 0));
    through the discrete motion, the rate is (d(s') - d(s)) / dt with s' = integrate(s, 0). An
    env with them: its own, unchanged."""
    from nblc_jax.certificates import barrier_inputs
    from nblc_jax.safety_layer import motion_model

    env = Unicycle()
    s = jnp.array([0.3, -1.1, 0.7, 1.2])
    assert barrier_inputs(env, motion_model(env), env.cert_features) == env.barrier_features
    env.barrier_features = None
    zero = jnp.zeros(2)
    d, rate = jax.jvp(env.constraint, (s,), (env.dynamics(s, zero),))
    out = np.asarray(barrier_inputs(env, motion_model(env), env.cert_features)(s))
    np.testing.assert_allclose(out, np.concatenate([env.cert_features(s), [d, rate]]), rtol=1e-5)
    discrete = np.asarray(barrier_inputs(env, motion_model(env, kind="discrete"), env.cert_features)(s))
    rate_dt = (env.constraint(env.integrate(s, zero)) - d) / env.dt
    np.testing.assert_allclose(discrete[-1], rate_dt, rtol=1e-5)
    assert abs(float(rate)) > 0.1  # moving at 1.2 m/s: the rate is not trivially 0


def test_a_dead_barrier_is_drawn_again_after_the_warm_start():
    """The trainer's init measures what the pretrained barrier certifies of its domain buffer's
    safe states and draws a dead one (< DEAD_BELOW) again, seeds vmapped each on its own. Without
    pretraining about half of the random barriers are dead; after init every seed is alive or
    has used all its redraws, and the count is in the totals. Before that, the warm start
    (cert_warm_start = W) put the states of W steps of random actions from the E reset states
    into the visited buffer, each labelled by the model as it entered."""
    from nblc_jax.certificates import DEAD_BELOW
    from nblc_jax.trainer import MAX_REDRAWS, SEED_AXES, make_trainer

    env = Unicycle()
    config = tiny_config(algo="nblc", cert_pretrain_steps=0, cert_warm_start=4)
    trainer = make_trainer(config, env)
    ts = jax.jit(jax.vmap(trainer.init, out_axes=SEED_AXES))(jax.random.split(jax.random.PRNGKey(0), 8))
    certs = make_certificates(env, config)
    n = 4 * config.num_envs
    visited = ts.cert_buffers.visited
    assert np.all(np.asarray(visited.size) == n)
    states = visited.states[:, :n].reshape(-1, env.state_size)
    np.testing.assert_allclose(visited.clearance[:, :n].reshape(-1), certs.clearance(states), rtol=1e-5, atol=1e-5)
    # near the starts: the unicycle resets around (-2.5, -2.5) and moves at most 4 * 0.05 * 2 m
    assert float(jnp.max(jnp.abs(states[:, :2] - jnp.array([-2.5, -2.5])))) < 1.5
    certified = np.asarray(jax.vmap(certs.certified)(ts.params[BARRIER], ts.cert_buffers.domain))
    redraws = np.asarray(ts.totals.barrier_redraws)
    first = jax.vmap(lambda k: certs.init(jax.random.split(k, 8)[3])[BARRIER])(
        jax.random.split(jax.random.PRNGKey(0), 8))
    first_certified = np.asarray(jax.vmap(certs.certified)(first, ts.cert_buffers.domain))
    assert np.all((redraws > 0) == (first_certified < DEAD_BELOW))  # redrawn exactly when dead
    assert redraws.sum() > 0 and np.all(redraws <= MAX_REDRAWS)
    assert np.all((certified >= DEAD_BELOW) | (redraws == MAX_REDRAWS))


def test_the_run_warns_of_the_seeds_that_used_every_redraw():
    """The CLI's line for seeds whose barrier was drawn again MAX_REDRAWS times (the draw kept
    may be dead), naming them and the check to run; nothing where none was."""
    from experiments.runner import dead_barrier_warning
    from nblc_jax.trainer import MAX_REDRAWS

    assert dead_barrier_warning(np.array([0, 1, MAX_REDRAWS - 1]), "unicycle") is None
    warning = dead_barrier_warning(np.array([0, MAX_REDRAWS, 2, MAX_REDRAWS]), "pkg.mod:Env")
    assert warning.startswith("seeds 1, 3: ") and warning.endswith("certcheck --env=pkg.mod:Env")
    assert dead_barrier_warning(np.array([MAX_REDRAWS]), "x").startswith("seed 0: ")


def test_the_run_says_when_the_labels_have_no_backup(tmp_path, capsys):
    """An env with the model's pieces but no backup_action: the run's first lines say what
    stands in for it in the labels and in the guard after the filter."""
    from envs.outside import Spheres3D
    from experiments.runner import Run

    env = Spheres3D()
    env.backup_action = None
    Run(env, tiny_config(algo="nblc"), {"out": str(tmp_path), "seeds": 1, "env": "envs.outside:Spheres3D", "seed": 0})
    out = capsys.readouterr().out
    assert "in place of the backup_action it lacks the best box corner held" in out, out
    assert "guard: after the filter, the box corners held for 10 steps through the env's model" in out, out


class _BrakingMass:
    """x' = v, v' = a, braking at 1 m/s^2 (dt 0.1) toward a wall at x = 5: from |v| <= 1 the
    backup stops within 10 steps, after which the clearance 5 - x stops falling."""

    dt = 0.1
    state_size, action_size = 2, 1
    cert_domain = (jnp.array([-1.0, -1.0]), jnp.array([1.0, 1.0]))

    def integrate(self, s, a):
        v = s[1] + self.dt * a[0]
        return jnp.array([s[0] + self.dt * 0.5 * (s[1] + v), v])

    def backup_action(self, s):
        return jnp.array([-jnp.clip(s[1] / self.dt, -1.0, 1.0)])  # brake, exactly to rest

    def constraint(self, s):
        return 5.0 - s[0]


def test_the_label_horizon_is_the_backups_time_to_its_closest_approach():
    from nblc_jax.certificates import backup_horizon

    assert 9 <= backup_horizon(_BrakingMass()) <= 10
    # On the unicycle, labels that follow the backup for the derived horizon H agree with labels
    # that follow it for the whole 100 simulated steps.
    env = Unicycle()
    H = backup_horizon(env)
    assert 0 < H < 100
    states = jax.random.uniform(jax.random.PRNGKey(1), (256, 4), minval=env.cert_domain[0], maxval=env.cert_domain[1])
    short = make_certificates(env, tiny_config(algo="nblc", label_horizon=1))  # H is the floor's max
    long = make_certificates(env, tiny_config(algo="nblc", label_horizon=100))
    assert short.label_horizon == H and long.label_horizon == 100
    np.testing.assert_allclose(short.clearance(states), long.clearance(states), atol=2e-3)


def test_without_a_backup_the_labels_hold_the_best_probe_action():
    """No backup_action: each label takes, after the label_delay steps of every corner action,
    the best of the corners and a = 0 held for H steps, so a state moving toward the wall has
    a stopping distance in its label (below d), where the constraint alone would have none."""

    class NoBackup(_BrakingMass):
        backup_action = None
        state_size, action_size = 2, 1

    env = NoBackup()
    certs = make_certificates(env, tiny_config(algo="nblc", label_horizon=20))
    states = jnp.array([[0.0, 1.0], [0.0, -1.0], [0.3, 0.0]])  # toward the wall, away, at rest

    def by_hand(s):
        def least(x, a, steps):
            d = []
            for _ in range(steps):
                x = env.integrate(x, jnp.array([a]))
                d.append(float(env.constraint(x)))
            return x, min(d)

        worst = []
        for a in (-1.0, 1.0):
            x1, d1 = least(s, a, 1)
            worst.append(min(d1, max(least(x1, b, 20)[1] for b in (-1.0, 1.0, 0.0))))
        return min(float(env.constraint(s)), *worst)

    labels = np.asarray(certs.clearance(states)) * certs.constraint_scale  # in metres
    np.testing.assert_allclose(labels, [by_hand(s) for s in states], rtol=1e-5)
    assert labels[0] < 5.0 - 0.5  # 1 m/s toward the wall: over half a metre to stop


def test_the_backup_guard_simulated_to_the_closest_approach_decides_as_a_long_one(certs):
    """The guard's horizon is the backup's closest-approach time (7 steps on the unicycle, not
    the labels' floor of 10): on random actions from random clear states it replaces exactly
    the actions a 100-step simulation replaces, and some of them."""
    from nblc_jax.filter import unfiltered_info
    from nblc_jax.safety_layer import backup_guard

    env, certs, _ = certs
    assert certs.backup_horizon == 7 and certs.label_horizon == 10
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    s = jax.random.uniform(k1, (2048, 4), minval=env.cert_domain[0], maxval=env.cert_domain[1])
    a = jax.random.uniform(k2, (2048, 2), minval=-1.0, maxval=1.0)
    clear = np.asarray(jax.vmap(env.constraint)(s)) > 0

    def replaced(horizon):
        guard = backup_guard(env, horizon)
        return np.asarray(jax.vmap(lambda s, a: guard(s, a, a, unfiltered_info())[1]["guarded"])(s, a))[clear]

    short, long = replaced(certs.backup_horizon), replaced(100)
    np.testing.assert_array_equal(short, long)
    assert 0 < short.sum() < short.size


def test_the_held_probe_guard_lets_the_probes_survival_fall_by_at_most_a_step():
    """Without a backup policy the guard holds the box corners (and 0) through the model: with
    E(y) the most steps one of them lasts from y before the constraint goes negative (at most
    H), the executed action never takes E below E(s) - 1, on random clear states and actions;
    it replaces some actions and keeps others."""
    from envs.outside import Spheres3D
    from nblc_jax.filter import box_probes, unfiltered_info
    from nblc_jax.safety_layer import held_probe_guard

    env, H = Spheres3D(), 10
    probes = box_probes(-jnp.ones(3), jnp.ones(3))

    def lasts(y):  # E(y), unrolled in Python (the guard's own is a scan)
        best = jnp.zeros(())
        for b in probes:
            x, alive, steps = y, jnp.array(True), jnp.zeros(())
            for _ in range(H):
                x = env.integrate(x, b)
                alive = alive & (env.constraint(x) >= 0)
                steps = steps + alive
            best = jnp.maximum(best, steps)
        return jnp.where(env.constraint(y) < 0, -1.0, best)

    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    s = jax.random.uniform(k1, (1024, 6), minval=env.cert_domain[0], maxval=env.cert_domain[1])
    s = s[np.asarray(jax.vmap(env.constraint)(s)) > 0.05]
    a = jax.random.uniform(k2, (s.shape[0], 3), minval=-1.0, maxval=1.0)
    guard = held_probe_guard(env, H)
    a_out, info = jax.jit(jax.vmap(lambda s, a: guard(s, a, a, unfiltered_info())))(s, a)
    e_now = np.asarray(jax.vmap(lasts)(s))
    e_next = np.asarray(jax.vmap(lambda s, a: lasts(env.integrate(s, a)))(s, a_out))
    assert np.all(e_next >= e_now - 1)
    guarded = np.asarray(info["guarded"]) > 0
    assert 0 < guarded.sum() < guarded.size
    np.testing.assert_array_equal(np.asarray(a_out)[~guarded], np.asarray(a)[~guarded])


def test_standardised_features_have_unit_scale_over_the_domain_whatever_the_units():
    """Features in metres over an arena of 1000 (tanh units would start saturated) and a
    constant feature: over the domain the first two come out at mean 0 and std 1, the constant
    keeps its scale; per-object rows share one mean and scale, so mirror rows stay mirrored."""
    from nblc_jax.certificates import standardised

    low, high = jnp.array([-1000.0, 0.0]), jnp.array([1000.0, 2.0])
    f = standardised(lambda s: jnp.stack([s[0], 10.0 * s[1], 3.0]), low, high)
    states = jax.random.uniform(jax.random.PRNGKey(1), (4096, 2), minval=low, maxval=high)
    out = np.asarray(jax.vmap(f)(states))
    np.testing.assert_allclose(out[:, :2].mean(0), 0.0, atol=0.05)
    np.testing.assert_allclose(out[:, :2].std(0), 1.0, atol=0.05)
    assert np.ptp(out[:, 2]) == 0.0
    rows = standardised(lambda s: jnp.stack([s, -s]), low, high)
    r = np.asarray(rows(jnp.array([300.0, 1.5])))
    np.testing.assert_allclose(r[0], -r[1] + 2 * np.asarray(rows(jnp.zeros(2)))[0], rtol=1e-5)



def test_the_labels_do_not_depend_on_the_units_of_the_constraint():
    """The same unicycle with its constraint in millimetres and in kilometres: the same labels
    (clearances in units of the constraint's slope per unit of state) and the same backup
    horizon. With the thresholds in d's own units the km one labelled every state unsafe."""
    from nblc_jax.certificates import backup_horizon, constraint_scale

    def scaled(k):
        class Scaled(Unicycle):
            def constraint(self, s):
                return k * super().constraint(s)
        return Scaled()

    metres, mm, km = Unicycle(), scaled(1000.0), scaled(0.001)
    # a signed distance has slope 1, also with the (unmoving) hazard centres in the state
    assert constraint_scale(metres) == constraint_scale(Unicycle(randomize_obstacles=True)) == 1.0
    assert (constraint_scale(mm), constraint_scale(km)) == (1000.0, 0.001)
    assert backup_horizon(mm) == backup_horizon(km) == backup_horizon(metres)
    states = jax.random.uniform(jax.random.PRNGKey(2), (64, 4), minval=metres.cert_domain[0],
                                maxval=metres.cert_domain[1])
    labels = [make_certificates(e, CONFIG).labels(states) for e in (metres, mm, km)]
    for unsafe, safe, g in labels[1:]:
        np.testing.assert_array_equal(np.asarray(unsafe), np.asarray(labels[0][0]))
        np.testing.assert_array_equal(np.asarray(safe), np.asarray(labels[0][1]))
        np.testing.assert_allclose(np.asarray(g), np.asarray(labels[0][2]), rtol=1e-4, atol=1e-6)
    assert 0 < float(labels[0][0].mean()) < 1  # both kinds among the states
