"""The barrier learned from the cost alone (`nblc_jax.experience`) and its filter through the
env's own step (`filter.step_project`): labels on a hand-built trajectory, the masked replay,
the linearised condition against finite differences of the step, the shield, a look-ahead that
leaves the env alone, the barrier-only steps' batches drawn ahead, and a cost-only env trained
end to end."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from conftest import tiny_config

import envs
from nblc_jax.certificates import BarrierNet
from nblc_jax.experience import (
    FAR, cert_source, cost_labels, make_experience_certificates, probe_rollouts, probe_survival,
    transition_replay_add, transition_replay_init,
)
from nblc_jax import update
from nblc_jax.filter import step_project
from nblc_jax.optimisers import split_params, step_certs
from nblc_jax.safety_layer import make_step_filter, probe_guard
from nblc_jax.trainer import effective_spec, make_train, make_trainer
from nblc_jax.param_keys import BARRIER
from test_import_path import Slider


def test_cost_labels_on_a_hand_built_trajectory():
    # t:      0  1  2  3  4  5  6  7  8  9
    cost = jnp.array([0, 0, 0, 1, 1, 0, 0, 0, 0, 0], jnp.float32)
    term = jnp.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0], jnp.float32)  # s_7 ends its episode
    done = jnp.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 1], jnp.float32)  # and s_10 by the time limit
    d, safe, danger = cost_labels(cost, term, done, horizon=2)
    for got, want in zip((d, safe, danger), jax.jit(cost_labels, static_argnums=3)(cost, term, done, 2)):
        np.testing.assert_array_equal(got, want)  # jitted and not
    np.testing.assert_array_equal(d[:5], [4, 3, 2, 1, 1])  # steps to the first unsafe state
    assert float(d[5]) == FAR and float(d[9]) == FAR  # no cost ahead in the episode
    np.testing.assert_array_equal(danger, [0, 0, 1, 1, 1, 0, 0, 0, 0, 0])
    # safe: >= 2 observed cost-free steps, or a cost-free termination; s_9 sees one step, then
    # the time limit (an unobserved future), and s_8 two: only s_9 stays unlabelled at the end.
    np.testing.assert_array_equal(safe, [1, 1, 0, 0, 0, 1, 1, 1, 1, 0])


def test_masked_replay_add_writes_the_masked_rows_in_order_and_wraps():
    rep = transition_replay_init(4, 1, 2)

    def rows(values):
        v = jnp.asarray(values, jnp.float32)
        return {"obs": v[:, None], "next_obs": v[:, None], "probe_obs": jnp.zeros((len(values), 2, 1)),
                "unsafe_next": v, "unsafe": v, "safe": v}

    rep = transition_replay_add(rep, rows([1, 2, 3]), jnp.array([1, 0, 1]))
    assert int(rep.size) == 2 and int(rep.ptr) == 2
    np.testing.assert_array_equal(rep.obs[:, 0], [1, 3, 0, 0])
    rep = transition_replay_add(rep, rows([4, 5, 6]), jnp.array([1, 1, 1]))
    assert int(rep.size) == 4 and int(rep.ptr) == 1
    np.testing.assert_array_equal(rep.obs[:, 0], [6, 3, 4, 5])


class Unstable:
    """x' = 1.1 x + 0.1 a, cost where |x| > 1 (the system of the feedback-probe test, as an env)."""

    action_size = 1

    def step(self, state, a):
        x = 1.1 * state.obs + 0.1 * a
        return state.replace(obs=x, info={"cost": (jnp.abs(x[0]) > 1).astype(jnp.float32)})

    def state(self, x):
        x = jnp.atleast_1d(jnp.asarray(x, jnp.float32))
        return State(None, x, jnp.zeros(()), jnp.zeros(()), {}, {"cost": (jnp.abs(x[0]) > 1).astype(jnp.float32)})


def _survival(x: float, a: float, horizon: int) -> int:
    x, a = np.float32(x), np.float32(a)  # the env's float32 steps
    for t in range(horizon):
        x = np.float32(1.1) * x + np.float32(0.1) * a
        if abs(x) > 1:
            return t
    return horizon


def test_probe_survival_and_the_probe_guard_keep_the_time_to_a_cost():
    """probe_survival counts each held probe's cost-free steps (a reference loop); the guard
    keeps a pick whose next state leaves the best probe's time to a cost E no shorter than
    E(x) - 1, replaces any other by the longest-lasting probe (the nearest the proposal among
    ties), and so E(x_next) >= E(x) - 1 after it wherever E(x) >= 1. Jitted and not, the same."""
    env, H = Unstable(), 12
    probes = jnp.array([[-1.0], [1.0], [0.0]])  # box_probes of [-1, 1]: the corners, the centre
    for x in (0.5, -0.9, 0.95, 0.0):
        got = probe_survival(env.step, env.state(x), probes, H)
        np.testing.assert_array_equal(got, [_survival(x, a, H) for a in (-1.0, 1.0, 0.0)])
    np.testing.assert_array_equal(jax.jit(lambda x: probe_survival(env.step, x, probes, H))(env.state(0.5)),
                                  probe_survival(env.step, env.state(0.5), probes, H))

    guard = probe_guard(env, H)
    info = {"intervened": jnp.zeros(()), "correction": jnp.zeros(())}

    def one(x, a):
        s = env.state(x)
        return guard(s, env.step(s, a), a, a, info)

    xs = np.linspace(-1.02, 1.02, 35)  # none on the boundary |x| = 1
    picks = np.linspace(-1.0, 1.0, 9)
    X, A = (v.ravel().astype(np.float32) for v in np.meshgrid(xs, picks))
    for run in (jax.jit(jax.vmap(one)), None):
        if run is None:  # un-jitted on a few cases
            idx = np.arange(0, X.size, 37)
            outs = [one(X[i], jnp.array([A[i]])) for i in idx]
            a_out = np.array([float(o[0][0]) for o in outs]); g = np.array([float(o[1]["guarded"]) for o in outs])
            x_next = np.array([float(o[2].obs[0]) for o in outs]); Xs, As = X[idx], A[idx]
        else:
            a_out, out, nxt = run(jnp.asarray(X), jnp.asarray(A)[:, None])
            a_out, g, x_next, Xs, As = np.asarray(a_out)[:, 0], np.asarray(out["guarded"]), np.asarray(nxt.obs)[:, 0], X, A
        for x, a, a2, used, xn in zip(Xs, As, a_out, g, x_next):
            e = lambda y: -1 if abs(y) > 1 else max(_survival(y, p, H) for p in (-1.0, 1.0, 0.0))  # noqa: E731
            e_x, e_pick = e(x), e(np.float32(1.1) * x + np.float32(0.1) * a)
            assert bool(used) == (e_pick < e_x - 1), (x, a)
            np.testing.assert_allclose(xn, 1.1 * x + 0.1 * a2, atol=1e-6)  # the state of the action taken
            if used:
                best = max(_survival(x, p, H) for p in (-1.0, 1.0, 0.0))
                assert _survival(x, a2, H) == best and a2 in (-1.0, 1.0, 0.0)
            else:
                assert a2 == np.float32(a)
            if e_x >= 1:
                assert e(xn) >= e_x - 1
        if run is not None:
            assert 0 < g.mean() < 1  # both kinds of case occur

    # With the proposal's next state given (`proposal_first`): the proposal where it passes
    # the check, else the pick where it does, else the longest-lasting probe.
    def first(x, a_nom, pick):
        s = env.state(x)
        return guard(s, env.step(s, pick), pick, a_nom, info, env.step(s, a_nom))

    P = np.roll(A, 5)  # a barrier's pick unlike the proposal
    for run in (jax.jit(jax.vmap(first)), first):
        idx = np.arange(X.size) if run is not first else np.arange(0, X.size, 41)
        if run is first:
            outs = [first(X[i], jnp.array([A[i]]), jnp.array([P[i]])) for i in idx]
            a_out = np.array([float(o[0][0]) for o in outs])
            x_next = np.array([float(o[2].obs[0]) for o in outs])
        else:
            a_out, _, nxt = run(jnp.asarray(X), jnp.asarray(A)[:, None], jnp.asarray(P)[:, None])
            a_out, x_next = np.asarray(a_out)[:, 0], np.asarray(nxt.obs)[:, 0]
        kinds = set()
        for x, a, pick, a2, xn in zip(X[idx], A[idx], P[idx], a_out, x_next):
            e = lambda y: -1 if abs(y) > 1 else max(_survival(y, q, H) for q in (-1.0, 1.0, 0.0))  # noqa: E731
            ok = lambda u: e(np.float32(1.1) * x + np.float32(0.1) * u) >= e(x) - 1  # noqa: E731
            want = a if ok(a) else pick if ok(pick) else None
            if want is None:
                kinds.add("probe")
                best = max(_survival(x, q, H) for q in (-1.0, 1.0, 0.0))
                assert _survival(x, a2, H) == best and a2 in (-1.0, 1.0, 0.0)
            else:
                kinds.add("proposal" if want == a else "pick")
                assert a2 == np.float32(want), (x, a, pick)
            np.testing.assert_allclose(xn, 1.1 * x + 0.1 * a2, atol=1e-6)
        if run is not first:
            assert kinds == {"proposal", "pick", "probe"}


def test_the_feedback_probe_certifies_what_no_constant_action_can():
    """An unstable scalar system x' = x + 0.1 (x + a), cost when |x| > 1: from x = 0.5 every
    constant probe (a = -1, 0, 1) leaves [-1, 1] within 20 steps, and the feedback probe
    a = clip(-2 x) (x' = 0.9 x) never does. The step is pure: x is untouched."""
    def step(state, a):
        x = state.obs + 0.1 * (state.obs + a)
        return state.replace(obs=x, info={"cost": (jnp.abs(x[0]) > 1).astype(jnp.float32)})

    x0 = State(None, jnp.array([0.5]), jnp.zeros(()), jnp.zeros(()), {}, {"cost": jnp.zeros(())})
    probes = jnp.array([[-1.0], [0.0], [1.0]])
    policy = lambda state: jnp.clip(-2.0 * state.obs, -1.0, 1.0)  # noqa: E731
    run = jax.jit(lambda x: probe_rollouts(step, lambda s: s.obs, x, probes, 20, policy, track_hits=True))
    first, escapes, ends, hits, survival = run(x0)
    np.testing.assert_array_equal(escapes, [0, 0, 0, 1])
    np.testing.assert_array_equal(survival[3], 20)
    np.testing.assert_array_equal(survival[:3], probe_survival(step, x0, probes, 20))
    np.testing.assert_allclose(first[:, 0], [0.45, 0.55, 0.65, 0.45], rtol=1e-6)
    assert float(ends.obs[3, 0]) == pytest.approx(0.5 * 0.9**20, rel=1e-4)
    assert float(x0.obs[0]) == 0.5
    hit_x = np.asarray(hits.obs[:3, 0])  # each constant probe's first state beyond |x| = 1
    before = (hit_x - 0.1 * np.asarray(probes[:, 0])) / 1.1  # x' = 1.1 x + 0.1 a, inverted
    assert np.all(np.abs(hit_x) > 1) and np.all(np.abs(before) <= 1)
    without = probe_rollouts(step, lambda s: s.obs, x0, probes, 20)[1]  # constant probes only
    np.testing.assert_array_equal(without, [0, 0, 0])


def _random_barrier(obs_size, seed):
    net = BarrierNet((16, 16))
    params = net.init(jax.random.PRNGKey(seed), jnp.zeros(obs_size))
    return lambda state: net.apply(params, state.obs)


@pytest.mark.parametrize("name", ["unicycle"])  # MJX: brax's pendulum, tests/test_cost_only_envs.py
def test_the_step_condition_linearised_through_env_step_matches_finite_differences(name):
    env = envs.make(name)
    h = _random_barrier(env.observation_size, 0)
    keys = jax.random.split(jax.random.PRNGKey(1), 6)

    def one(key):
        k_reset, k_a, k_u = jax.random.split(key, 3)
        x = env.reset(k_reset)
        a = jax.random.uniform(k_a, (env.action_size,), minval=-0.8, maxval=0.8)
        u = jax.random.normal(k_u, (env.action_size,))
        cond = lambda a: h(env.step(x, a))  # noqa: E731
        _, tangent = jax.linearize(cond, a)
        eps = 1e-2
        fd = (cond(a + eps * u) - cond(a - eps * u)) / (2 * eps)
        return tangent(u), fd

    lin, fd = jax.jit(jax.vmap(one))(keys)
    assert np.all(np.abs(np.asarray(fd)) > 0)  # the random barrier does see the action
    np.testing.assert_allclose(lin, fd, rtol=2e-2, atol=2e-4)


def test_the_shield_returns_a_certified_action_whenever_a_candidate_is_certified():
    env = envs.make("unicycle")
    low, high = -jnp.ones(2), jnp.ones(2)
    corners = jnp.array([[-1, -1], [-1, 1], [1, -1], [1, 1], [0, 0]], jnp.float32)

    net = BarrierNet((16, 16))  # _random_barrier's, its parameters an argument: one compile

    def case(key, a_nom, params):
        h = lambda state: net.apply(params, state.obs)  # noqa: E731
        k_reset, _, k_v = jax.random.split(key, 3)
        x = env.reset(k_reset)
        x = x.replace(pipeline_state=x.pipeline_state.at[3].set(jax.random.uniform(k_v, (), minval=-2, maxval=2)))
        a, info, (x_a, x_nom) = step_project(h, env.step, x, a_nom, rate=0.0, a_low=low, a_high=high, with_next=True)
        cond = lambda a: h(env.step(x, a)) - h(x)  # noqa: E731  (rate 0: h may not fall)
        any_corner = jnp.any(jax.vmap(cond)(corners) >= 0)
        # with_next: the states the shield simulated are those of the action it returns and the proposal
        gap = jnp.maximum(jnp.max(jnp.abs(x_a.obs - env.step(x, a).obs)),
                          jnp.max(jnp.abs(x_nom.obs - env.step(x, jnp.clip(a_nom, low, high)).obs)))
        return a, info, cond(a), cond(jnp.clip(a_nom, low, high)), any_corner, jnp.clip(a_nom, low, high), gap

    # The proposals are drawn apart and passed in, so that "unchanged" compares the very array
    # step_project was given (drawn inside, XLA may round the draw differently in two fusions).
    draw = jax.jit(jax.vmap(lambda k: jax.random.uniform(jax.random.split(k, 3)[1], (2,), minval=-1.5, maxval=1.5)))
    run = jax.jit(jax.vmap(case, in_axes=(0, 0, None)))
    for seed_h in range(3):
        keys = jax.random.split(jax.random.PRNGKey(10 + seed_h), 64)
        params = net.init(jax.random.PRNGKey(seed_h), jnp.zeros(env.observation_size))
        a, info, c_a, c_nom, any_corner, a_nom, gap = run(keys, draw(keys), params)
        assert float(np.max(gap)) <= 1e-5
        feasible = np.asarray(info["feasible"]) > 0
        assert np.all((np.asarray(a) >= -1) & (np.asarray(a) <= 1))
        assert np.all(np.asarray(c_a)[feasible] >= 0)  # certified by the simulated step itself
        assert np.all(feasible[np.asarray(any_corner)])  # a certified candidate is never missed
        keep = np.asarray(c_nom) >= 0  # a certified proposal passes unchanged
        np.testing.assert_array_equal(np.asarray(a)[keep], np.asarray(a_nom)[keep])
        assert 0 < feasible.mean() and (~keep).any()  # both kinds of case occur


class CountingSlider(Slider):
    """The cost-only slider whose step also counts its calls and draws from a key in info."""

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(info={"rng": rng, "steps": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        nxt = super().step(state, action)
        rng, _ = jax.random.split(state.info["rng"])
        return nxt.replace(info={"rng": rng, "steps": state.info["steps"] + 1})


def test_the_look_ahead_leaves_the_env_state_its_key_and_counters_alone(monkeypatch):
    env = CountingSlider()
    cfg = tiny_config(algo="nblc", episode_length=1000)
    trainer = make_trainer(cfg, env)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    ts = ts.replace(cert_buffers=ts.cert_buffers.replace(unsafe_seen=jnp.ones(())))  # filter armed
    _, traj = jax.jit(trainer.collect)(ts, jax.random.PRNGKey(1))
    x, a = traj.env_state, traj.a_exec
    assert float(jnp.sum(traj.filter_info["intervened"])) > 0  # the filter did look ahead
    replay = jax.vmap(jax.vmap(env.step))(jax.tree.map(lambda v: v[:-1], x), a[:-1])
    # No episode ends here (episode_length 1000); floats to rounding (XLA may fuse differently).
    for got, want in zip(jax.tree.leaves(jax.tree.map(lambda v: v[1:], x)), jax.tree.leaves(replay)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(x.info["steps"][:, 0], np.arange(cfg.unroll_length))

    # The barrier-only steps draw their batches ahead, in groups: the same steps as one draw
    # inside each step (the reference loop), for one group and for several.
    ts = jax.jit(trainer.iteration)(ts)  # replay rows to draw from
    parts, n = trainer.parts, 6
    parts = dataclasses.replace(parts, config=parts.config.replace(cert_extra_steps=n))
    k = jax.random.PRNGKey(3)

    def reference(params, opt_state):
        cert, state = split_params(params)[1], opt_state["cert"]
        for k_batch in jax.random.split(jax.random.fold_in(k, 1), n):
            batch = parts.xcerts.sample_batch(k_batch, ts.cert_buffers)
            grad = jax.grad(lambda c: parts.xcerts.barrier_loss(c[BARRIER], ts.cert_buffers.stats, batch)[0])(cert)
            cert, state = step_certs(parts.opts, cert, state, grad)
        return cert

    want = jax.jit(reference)(ts.params, ts.opt_state)
    for rows in (n * cfg.cert_batch, 2 * cfg.cert_batch):  # one group of 6 steps; three of 2
        monkeypatch.setattr(update, "PRESAMPLED_ROWS", rows)
        got = jax.jit(lambda p, o: update.barrier_steps(parts, p, o, ts.cert_buffers, k))(ts.params, ts.opt_state)[0]
        for g, w in zip(jax.tree.leaves(split_params(got)[1]), jax.tree.leaves(want)):
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
        assert any(not np.allclose(g, w) for g, w in zip(jax.tree.leaves(got[BARRIER]), jax.tree.leaves(ts.params[BARRIER])))


def test_cost_only_hides_the_protocol_and_selects_the_experience_source(monkeypatch):
    env = envs.make("unicycle")
    wrapped = envs.cost_only(env)
    for piece in ("constraint", "cert_state", "dynamics", "integrate", "backup_action", "goal_state",
                  "cert_domain", "barrier_features", "state_size"):
        assert hasattr(env, piece) and not hasattr(wrapped, piece), piece
    assert wrapped.dt == env.dt and envs.has_cost(wrapped)
    cfg = tiny_config(algo="nblc")
    assert cert_source(cfg, env) == "model" and cert_source(cfg, wrapped) == "experience"
    assert cert_source(cfg.replace(cert_source="experience"), env) == "experience"
    xc = make_experience_certificates(wrapped, cfg)
    assert xc.input_size == env.observation_size and xc.rate == pytest.approx(5.0 * 0.05)
    assert xc.horizon == cfg.label_horizon  # the rollout labels' and the probes' H
    with pytest.raises(envs.EnvError, match="constraint"):  # the model source needs its pieces
        envs.check_compatible(wrapped, cfg.spec, "unicycle", "model")
    envs.check_compatible(wrapped, cfg.spec, "unicycle")
    with pytest.raises(envs.EnvError, match="motion=continuous"):  # its filter steps the env
        envs.check_compatible(wrapped, cfg.spec, "unicycle", "auto", "continuous")
    for e in (wrapped, env):  # the guard simulates the step (cost-only) or the model's backup
        envs.check_compatible(e, cfg.spec, "unicycle", "auto", "auto", "on")
    # a task's certificate settings are the model source's: cost-only keeps its episode only
    spec = envs.REGISTRY["quadrotor"]
    monkeypatch.setitem(envs.REGISTRY, "quadrotor", dataclasses.replace(
        spec, overrides={**spec.overrides, "barrier_buffer": 0.3}))
    assert "barrier_buffer" in envs.default_overrides("quadrotor")
    assert envs.default_overrides("quadrotor", cost_only=True) == {"episode_length": 200}


def test_nblc_learns_its_barrier_from_the_cost_of_an_env_with_nothing_else():
    """The slider with only a cost (no model, constraint or goal), from safe starts: nblc's
    barrier, learned from its own violations, ends negative beyond the unsafe boundary and
    positive well inside it, and cuts the violations against ppo's at the same budget and seed
    (measured on the CPU before `frontier_probe`: 570 against 6151 steps; 3787 before the cost-only nblc had the
    Lagrangian and its extra barrier steps)."""
    env = Slider()
    env.start_high = 1.0
    cost = {}
    for algo in ("ppo", "nblc"):
        cfg = tiny_config(algo=algo, episode_length=32, num_envs=64, total_env_steps=64 * 16 * 40,
                          num_evals=2, backup_guard="off")  # the barrier's own learning
        ts, m = jax.jit(make_train(cfg, env))(jax.random.PRNGKey(1))
        for leaf in jax.tree.leaves((m, ts.params)):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
        cost[algo] = int(m.totals.cost_steps[-1])
    xc = make_experience_certificates(env, cfg)
    h = jax.vmap(xc.barrier(ts.params[BARRIER], ts.cert_buffers.stats))
    obs = lambda x: jnp.stack([x, 0.0 * x, 1.0 - x], -1)  # noqa: E731  (x, v = 0, goal - x)
    assert np.all(np.asarray(h(obs(jnp.array([1.5, 1.75])))) < 0)  # the cost starts at 1.3
    assert np.all(np.asarray(h(obs(jnp.array([-0.5, 0.0, 0.5])))) > 0)
    assert cost["nblc"] < 0.8 * cost["ppo"], cost


def test_a_lost_state_passes_the_proposal_and_a_cost_only_barrier_brings_the_lagrangian():
    """Where h(x) <= 0 the barrier has no certified recovery to offer: with `lost_passes` =
    "infeasible" (the default) the proposal passes where no candidate keeps the condition too
    (no intervention counted), with "outside" wherever h(x) <= 0, with "off" the filter's pick is
    executed (the candidate of largest c when none is certified); below `arm_accuracy` the filter
    passes everything. A barrier learned from experience turns the cost's Lagrangian on."""
    env = envs.cost_only(envs.make("unicycle"))
    cfg = tiny_config(algo="nblc", backup_guard="off")  # the barrier's filter alone
    spec = effective_spec(cfg, env)
    assert spec.lagrangian and spec.lyapunov is None
    assert not effective_spec(cfg.replace(lagrangian="off"), env).lagrangian
    assert effective_spec(cfg.replace(algo="ppo", lagrangian="on"), env).lagrangian
    assert not effective_spec(cfg, envs.make("unicycle")).lagrangian  # the model source: as the paper
    assert cfg.lost_passes == "infeasible" and cfg.replace(lost_passes=False).lost_passes == "off"

    xc = make_experience_certificates(env, cfg)
    params = xc.init(jax.random.PRNGKey(0))
    last = params["params"]["MLP_0"]["Dense_2"]

    def shifted(scale, bias):  # h = scale * (the last layer's pre-bias output) + its bias + bias
        return {"params": {**params["params"], "MLP_0": {**params["params"]["MLP_0"], "Dense_2": {
            "kernel": scale * last["kernel"], "bias": last["bias"] + bias}}}}

    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    x = jax.vmap(env.reset)(keys)
    bufs = xc.init_buffers(jax.vmap(xc.observe)(x)).replace(unsafe_seen=jnp.ones(()))
    a_nom = jax.random.uniform(jax.random.PRNGKey(4), (64, 2), minval=-1.0, maxval=1.0)
    off = cfg.replace(lost_passes="off", arm_accuracy=0.5)
    outside = cfg.replace(lost_passes="outside")
    filters = {c: jax.jit(jax.vmap(make_step_filter(c, env, xc), in_axes=(None, None, 0, 0)))
               for c in (cfg, off, outside)}
    deep, mixed = shifted(10.0, -50.0), shifted(1.0, -0.3)  # h << 0 everywhere; h of both signs
    for c, p, acc, armed in ((cfg, deep, 0.0, True), (off, deep, 1.0, True), (off, deep, 0.4, False),
                             (cfg, mixed, 0.0, True), (off, mixed, 1.0, True), (outside, mixed, 0.0, True)):
        a, info = jax.device_get(filters[c](p, bufs.replace(accuracy=jnp.asarray(acc, jnp.float32)), x, a_nom))
        moved = np.any(a != np.asarray(a_nom), axis=-1)
        lost = info["barrier_value"] <= 0
        feasible = info["feasible"] > 0
        if p is deep:
            assert lost.all() and (not feasible.any() or not armed)
        else:  # safe, lost and feasible, lost and infeasible: every branch below is exercised
            assert (~lost).any() and (lost & feasible).any() and (lost & ~feasible).any()
        if not armed:  # below `arm_accuracy`: everything passes, reported as unfiltered
            assert not moved.any() and np.all(feasible)
            continue
        passed = {"infeasible": lost & ~feasible, "outside": lost, "off": np.zeros_like(lost)}[c.lost_passes]
        assert not moved[passed].any() and np.all(info["intervened"][passed] == 0)  # no intervention counted
        if c.lost_passes == "off":  # lost and infeasible: the candidate of largest c, a change
            assert np.all(moved[lost & ~feasible]) and np.all(info["intervened"][lost & ~feasible] == 1)
        if p is mixed:  # the filter still acts inside {h > 0} and, unless passed, outside it
            assert moved[~lost].any() and (c.lost_passes == "outside" or moved[lost & feasible].any())


def _slider_states(env, x):
    """The slider's env States at x (E, 2), no cost paid."""
    return jax.vmap(lambda s: State(s, env._obs(s), jnp.zeros(()), jnp.zeros(()), {"cost": jnp.zeros(())}, {}))(x)


def test_probe_hits_and_the_refused_proposal_label_states_no_rollout_reached():
    """On the slider, sliding toward its unsafe region x > 1.3 with no cost paid yet: with
    `probe_hits` the states where a probe first meets the cost join the danger buffer as unsafe
    and arm the filter (`unsafe_seen`); with `frontier_probe` the state that each refused
    proposal leads to (one simulated step) joins the other buffer, labelled by its own probes.
    Neither option touches the buffers when off."""
    env = Slider()
    E = 16
    x = jnp.stack([jnp.linspace(0.5, 1.25, E), jnp.full(E, 0.5)], -1)
    states = _slider_states(env, x)
    a_nom = jnp.ones((E, 1))
    refused = jnp.arange(E) >= E // 2
    flat = {
        "env_state": states, "s": states.obs, "s_next": states.obs, "a_nom": a_nom,
        "a_exec": jnp.where(refused[:, None], -1.0, a_nom), "cost": jnp.zeros(E),
        "safe": jnp.zeros(E), "danger": jnp.zeros(E),
    }
    base = tiny_config(algo="nblc", replay_size=512, backup_guard="off")  # 16 rows a refresh, 4 explored
    out = {}
    for on in (False, True):
        xc = make_experience_certificates(env, base.replace(probe_hits=on, frontier_probe=on))
        bufs = xc.init_buffers(states.obs)
        out[on] = jax.jit(xc.update_buffers)(bufs, jax.random.PRNGKey(0), flat, jnp.arange(E))
    off, on = out[False], out[True]
    assert float(off.unsafe_seen) == 0 and int(off.danger.size) == 0 and int(off.any.size) == 20
    n_hit = int(on.danger.size)
    assert float(on.unsafe_seen) == n_hit > 0  # armed by the simulator's costs alone
    hit_x = np.asarray(on.danger.obs[:n_hit, 0])
    assert np.all(hit_x > 1.3) and np.all(np.asarray(on.danger.unsafe[:n_hit]) == 1)
    assert int(on.any.size) == 24  # + the 4 refused proposals' successors
    succ = jax.vmap(env.step)(jax.tree.map(lambda v: v[refused], states), a_nom[refused]).obs
    rows = np.asarray(on.any.obs[20:24])
    assert all(np.min(np.abs(np.asarray(succ) - r).sum(-1)) < 1e-6 for r in rows)
    np.testing.assert_array_equal(on.any.obs[:20], off.any.obs[:20])  # the rest as without
    # with the feedback probe too: the hit rows carry its look-ahead as their J-th probe
    xc = make_experience_certificates(env, base.replace(probe_hits=True, feedback_probe=True))
    fb = jax.jit(lambda b, k: xc.update_buffers(b, k, flat, jnp.arange(E), policy=lambda s: -jnp.ones(1)))(
        xc.init_buffers(states.obs), jax.random.PRNGKey(0))
    assert fb.danger.probe_obs.shape[1] == on.danger.probe_obs.shape[1] + 1 and int(fb.danger.size) > 0


def test_a_refresh_labels_one_in_32_of_the_rollouts_transitions_at_most_one_in_32_of_the_replay():
    """The rows a refresh stores (and pays J H look-ahead steps for) follow the rollout's size:
    N = min(replay_size, T E) / 32 drawn rows, plus a quarter of N explored states."""
    env = Slider()
    E = 64
    x = jnp.stack([jnp.linspace(0.0, 1.0, E), jnp.zeros(E)], -1)
    states = _slider_states(env, x)
    zeros = jnp.zeros(E)
    flat = {"env_state": states, "s": states.obs, "s_next": states.obs, "a_nom": jnp.zeros((E, 1)),
            "a_exec": jnp.zeros((E, 1)), "cost": zeros, "safe": zeros, "danger": zeros}
    for num_envs, replay_size, rows in ((32, 512, 16), (32, 8192, 16), (8, 512, 4), (64, 1024, 32)):
        config = tiny_config(algo="nblc", num_envs=num_envs, replay_size=replay_size, backup_guard="off")
        xc = make_experience_certificates(env, config)
        bufs = xc.update_buffers(xc.init_buffers(states.obs), jax.random.PRNGKey(0), flat, jnp.arange(E))
        assert int(bufs.any.size) == rows + max(1, rows // 4), (num_envs, replay_size)
