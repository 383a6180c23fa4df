"""The trainer's stages alone, on hand-built inputs: the rollout's bookkeeping (`rollout.advance`),
the evaluation's tally, the totals, lambda's step, the shuffles and epochs of the update, and
the advantages of a built `Parts`. None runs the trainer; all run un-jitted in a few seconds."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from brax.envs.base import State
from conftest import tiny_config

from envs.unicycle import Unicycle
from nblc_jax import losses, permutation
from nblc_jax.filter import ROLLOUT_KEYS
from nblc_jax.normalizer import init_stats
from nblc_jax.param_keys import COST_VALUE, VALUE
from nblc_jax.parts import build_parts
from nblc_jax.rollout import EVAL_KEYS, Action, EnvStep, Transition, advance, tally
from nblc_jax.train_state import EnvCarry, LagrangeState, Totals
from nblc_jax.update import advantages, count_totals, epoch, lagrange_step, shuffles

E = 3


def _state(obs, reward=None, done=None):
    zeros = jnp.zeros(obs.shape[0])
    return State(pipeline_state=None, obs=obs, reward=zeros if reward is None else reward,
                 done=zeros if done is None else done, metrics={}, info={})


def _filter_info(intervened=(0.0,) * E, feasible=(1.0,) * E, correction=(0.0,) * E):
    return {"intervened": jnp.asarray(intervened), "feasible": jnp.asarray(feasible),
            "correction": jnp.asarray(correction), "barrier_margin": jnp.zeros(E)}


def _env_step(next_state, a_nom, a_exec, cost, reached=(0.0,) * E):
    empty = jnp.zeros((E, 0))
    action = Action(a_raw=a_nom, logp=jnp.zeros(E), a_nom=a_nom, a_exec=a_exec,
                    filter_info=_filter_info(), s=empty, s_goal=empty)
    return EnvStep(action, next_state, jnp.asarray(cost), jnp.asarray(reached))


def test_advance_ends_episodes_and_restarts_them_from_the_fresh_states():
    """Env 0 terminates, env 1 reaches the time limit (5 steps), env 2 goes on."""
    obs = jnp.arange(E * 2.0).reshape(E, 2)
    carry = EnvCarry(_state(obs), steps=jnp.array([0, 4, 2]), ep_return=jnp.array([1.0, 2.0, 3.0]),
                     ep_cost=jnp.array([0.0, 1.0, 0.0]))
    nstate = _state(obs + 100.0, reward=jnp.array([0.5, 0.25, 1.0]), done=jnp.array([1.0, 0.0, 0.0]))
    a_nom = jnp.zeros((E, 2))
    a_exec = a_nom.at[2].set(jnp.array([0.3, 0.4]))  # env 2's action corrected by |0.5|
    st = _env_step(nstate, a_nom, a_exec, cost=[1.0, 0.0, 2.0], reached=[0.0, 1.0, 0.0])
    fresh = _state(-jnp.ones((E, 2)))
    new, tr = advance(carry, st, jnp.zeros((E, 0)), fresh, episode_length=5, correction_penalty=2.0,
                      keep_env_state=False)
    np.testing.assert_array_equal(tr.term, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(tr.done, [1.0, 1.0, 0.0])
    np.testing.assert_allclose(tr.train_reward, [0.5, 0.25, 1.0 - 2.0 * 0.25])
    np.testing.assert_allclose(tr.ep_return_done, [1.5, 2.25, 0.0])
    np.testing.assert_allclose(tr.ep_cost_done, [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(tr.reached_done, [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(tr.obs, obs)
    np.testing.assert_array_equal(tr.next_obs, obs + 100.0)  # the true next observation
    assert tr.env_state is None
    np.testing.assert_array_equal(new.state.obs, [[-1.0, -1.0], [-1.0, -1.0], [104.0, 105.0]])
    np.testing.assert_array_equal(new.state.done, jnp.zeros(E))
    np.testing.assert_array_equal(new.steps, [0, 0, 3])
    np.testing.assert_allclose(new.ep_return, [0.0, 0.0, 4.0])
    np.testing.assert_allclose(new.ep_cost, [0.0, 0.0, 2.0])


def test_tally_counts_only_active_episodes():
    acc = {name: jnp.zeros(E) for name in EVAL_KEYS}
    nstate = _state(jnp.zeros((E, 2)), reward=jnp.array([1.0, 2.0, 3.0]))
    st = _env_step(nstate, jnp.zeros((E, 2)), jnp.zeros((E, 2)), cost=[0.0, 1.0, 1.0], reached=[1.0, 1.0, 0.0])
    st = st._replace(action=st.action._replace(filter_info=_filter_info([1.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.5, 0.5, 0.0])))
    out = tally(acc, jnp.array([1.0, 1.0, 0.0]), st)
    assert tuple(out) == EVAL_KEYS
    expect = {"return": [1, 2, 0], "length": [1, 1, 0], "cost": [0, 1, 0], "cost_steps": [0, 1, 0],
              "reached": [1, 1, 0], "interventions": [1, 1, 0], "infeasible": [0, 1, 0],
              "correction": [0.5, 0.5, 0]}
    for name, value in expect.items():
        np.testing.assert_allclose(out[name], value, err_msg=name)


def _traj(T=2, **fields):
    """A Transition (T, E) of zeros but for `fields`."""
    z = jnp.zeros((T, E))
    base = dict(obs=jnp.zeros((T, E, 2)), next_obs=jnp.zeros((T, E, 2)), a_raw=jnp.zeros((T, E, 2)),
                logp=z, reward=z, train_reward=z, cost=z, term=z, done=z, ep_return_done=z,
                ep_cost_done=z, reached_done=z, s=jnp.zeros((T, E, 0)), s_next=jnp.zeros((T, E, 0)),
                s_goal=jnp.zeros((T, E, 0)), a_exec=jnp.zeros((T, E, 2)),
                filter_info={name: z for name in ROLLOUT_KEYS} | {"feasible": jnp.ones((T, E))})
    base.update({k: jnp.asarray(v, jnp.float32) for k, v in fields.items() if k != "filter_info"})
    if "filter_info" in fields:
        base["filter_info"] = {**base["filter_info"], **fields["filter_info"]}
    return Transition(**base)


def test_count_totals_adds_the_rollout():
    traj = _traj(cost=[[0, 1, 2], [0, 0, 3]], done=[[0, 1, 0], [1, 0, 0]],
                 ep_return_done=[[0, 5, 0], [2, 0, 0]], ep_cost_done=[[0, 1, 0], [0, 0, 0]],
                 reached_done=[[0, 1, 0], [0, 0, 0]],
                 filter_info={"intervened": jnp.ones((2, E)), "feasible": jnp.zeros((2, E)).at[0, 0].set(1.0),
                              "correction": jnp.full((2, E), 0.25), "guarded": jnp.zeros((2, E)).at[1, 2].set(1.0)})
    t = count_totals(Totals.zeros(jnp.asarray(1, jnp.int32)), traj)
    got = {f: float(getattr(t, f)) for f in t.__dataclass_fields__}
    assert got == {"env_steps": 6, "cost_steps": 3, "episodes": 2, "return_sum": 7, "episode_cost_sum": 1,
                   "reached": 1, "interventions": 6, "infeasible": 5, "correction_sum": 1.5, "guarded": 1,
                   "barrier_redraws": 1}
    assert t.env_steps.dtype == jnp.int32 and t.cost_steps.dtype == jnp.int32


def test_lagrange_step_ascends_on_the_finished_episodes_cost():
    tx = optax.sgd(0.5)
    lag = LagrangeState(jnp.asarray(1.0), tx.init(jnp.asarray(1.0)), jnp.asarray(7.0))
    # two episodes ended, costs 4 and 2: J_c = 3 above the limit 1, lambda += 0.5 (3 - 1)
    up = lagrange_step(lag, _traj(done=[[1, 0, 0], [0, 1, 0]], ep_cost_done=[[4, 0, 0], [0, 2, 0]]),
                       tx=tx, cost_limit=1.0)
    np.testing.assert_allclose([up.value, up.episode_cost], [2.0, 3.0])
    # none ended: the last estimate stands (7 - 10 < 0 lowers lambda, clipped at 0)
    down = lagrange_step(lag, _traj(), tx=tx, cost_limit=10.0)
    np.testing.assert_allclose([down.value, down.episode_cost], [0.0, 7.0])


@pytest.mark.parametrize("method", ["sort", "feistel"])
def test_shuffles_and_an_epoch_visit_every_row_once_in_the_shuffled_order(method):
    perms, k_mb = shuffles(jax.random.PRNGKey(0), 3, 12, method)
    assert perms.shape == (3, 12) and k_mb.shape[0] == 3
    for p in np.asarray(perms):
        np.testing.assert_array_equal(np.sort(p), np.arange(12))
    assert not np.array_equal(perms[0], perms[1])
    flat = {"x": jnp.arange(12.0), "empty": jnp.zeros((12, 0))}

    def step(carry, xs):
        mb, key = xs
        assert mb["x"].shape == (3,) and mb["empty"].shape == (3, 0)
        return carry + 1, mb["x"]

    n, seen = epoch(step, 4, flat, 0, (perms[0], k_mb[0]))
    assert int(n) == 4
    np.testing.assert_array_equal(np.asarray(seen).reshape(-1), np.asarray(perms[0], np.float32))


def test_the_feistel_permutation_is_a_permutation_and_looks_uniform():
    """Every n (powers of two and not): each of 0..n-1 once, jitted or not; over keys, each
    value lands in each position about equally often (chi-square, 5 x 5 cells)."""
    for n in (1, 2, 3, 7, 64, 1000, 8192, 8193):
        for fn in (permutation.permutation, jax.jit(permutation.permutation, static_argnums=1)):
            np.testing.assert_array_equal(np.sort(np.asarray(fn(jax.random.PRNGKey(n), n))), np.arange(n))
    perms = np.asarray(jax.vmap(lambda k: permutation.permutation(k, 5))(jax.random.split(jax.random.PRNGKey(0), 5000)))
    counts = np.stack([np.bincount(perms[:, j], minlength=5) for j in range(5)])
    chi2 = ((counts - 1000.0) ** 2 / 1000.0).sum()
    assert chi2 < 50.0, counts  # 16 degrees of freedom: P(chi2 > 50) ~ 2e-5 for a uniform draw
    with pytest.raises(ValueError):
        permutation.permutation(jax.random.PRNGKey(0), 0)


def test_advantages_of_built_parts_are_gae_of_the_value_nets():
    """ppo_lag on the unicycle: GAE of the reward and of the cost, flattened, and lambda's step."""
    parts = build_parts(tiny_config(algo="ppo_lag", reward_scaling=2.0, cost_limit=0.5), Unicycle())
    rng = np.random.default_rng(0)
    T, o = 4, parts.obs_size
    obs = jnp.asarray(rng.normal(size=(T + 1, E, o)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    params = {VALUE: parts.value_net.init(keys[0], obs[0, 0]), COST_VALUE: parts.value_net.init(keys[1], obs[0, 0])}
    done = np.zeros((T, E))
    done[1, 0] = done[3, 2] = 1.0
    traj = _traj(T, obs=obs[:-1], next_obs=obs[1:], train_reward=rng.normal(size=(T, E)),
                 cost=rng.uniform(size=(T, E)), term=done, done=done, ep_cost_done=done * 2.0)
    lagrange = LagrangeState(jnp.asarray(0.0), parts.opts.lagrange.init(jnp.asarray(0.0)), jnp.asarray(0.0))
    ts = SimpleNamespace(params=params, obs_stats=init_stats(o), lagrange=lagrange)  # what advantages reads
    flat, lagrange = advantages(parts, ts, traj)

    def gae_of(net, r):
        v = parts.value_net.apply(params[net], parts.normalize_obs(ts.obs_stats, traj.obs))
        v_next = parts.value_net.apply(params[net], parts.normalize_obs(ts.obs_stats, traj.next_obs))
        return losses.gae(r, v, v_next, traj.term, traj.done, parts.config.gamma, parts.config.gae_lambda)

    adv, target = gae_of(VALUE, 2.0 * traj.train_reward)
    adv_c, target_c = gae_of(COST_VALUE, traj.cost)
    for name, want in (("adv", adv), ("target", target), ("adv_c", adv_c), ("target_c", target_c)):
        np.testing.assert_allclose(flat[name], np.asarray(want).reshape(T * E), rtol=1e-6, err_msg=name)
    np.testing.assert_array_equal(flat["obs"], np.asarray(traj.obs).reshape(T * E, o))
    assert "s" not in flat  # no certificates in ppo_lag
    np.testing.assert_allclose(lagrange.episode_cost, 2.0)  # two episodes of cost 2 ended
    assert float(lagrange.value) > 0.0  # 2 > cost_limit: lambda rises


def test_keep_best_puts_a_violation_free_evaluation_first_where_asked():
    """Three evaluations in turn: A (return 5, no violating episode), B (return 9, one episode with
    cost 1, mean cost within the limit 1), C (return 7, none). By the constrained order B wins
    over A and stays (C's return is lower); with keep_best_violation_free, B cannot beat the
    violation-free A, and C (violation-free, higher return than A) wins."""
    from nblc_jax.train_state import Best
    from nblc_jax.trainer import filter_view, keep_best

    def ev(ret, costs):
        costs = jnp.asarray(costs, jnp.float32)
        return {"return": jnp.full(4, float(ret)), "cost": costs, "cost_steps": (costs > 0).astype(jnp.int32)}

    evaluations = [("A", ev(5, [0, 0, 0, 0])), ("B", ev(9, [1, 0, 0, 0])), ("C", ev(7, [0, 0, 0, 0]))]
    cases = [("off", False, "B"), ("on", False, "C"), ("auto", False, "B"), ("auto", True, "C")]
    for first_key, experience, kept in cases:  # auto: on for a barrier learned from the cost
        parts = SimpleNamespace(config=SimpleNamespace(cost_limit=1.0, keep_best_violation_free=first_key),
                                spec=SimpleNamespace(lyapunov="hard", needs_cost=True), experience=experience, warmup_iters=0)
        bufs = SimpleNamespace(stats=jnp.zeros(()), unsafe_seen=jnp.asarray(True), accuracy=jnp.ones(()))
        best = Best({"name": jnp.asarray(-1)}, None, filter_view(parts, bufs), jnp.asarray(-jnp.inf),
                    jnp.asarray(jnp.inf), jnp.asarray(0), jnp.asarray(False))
        for i, (name, e) in enumerate(evaluations):
            ts = SimpleNamespace(params={"name": jnp.asarray(i)}, obs_stats=None, cert_buffers=bufs,
                                 totals=SimpleNamespace(env_steps=jnp.asarray(i)), iteration=jnp.asarray(i), best=best)
            best = keep_best(parts, ts, e)
        assert evaluations[int(best.params["name"])][0] == kept, (first_key, experience, int(best.params["name"]))


def test_confirm_best_keeps_the_last_parameters_unless_they_do_worse():
    """keep_best's choice A (kept from a lucky evaluation, return 10) against the last
    parameters L on common fresh episodes: L replaces A where it does at least as well (a tie
    goes to L), A stays where L does worse (a late regression), and the kept score becomes A's
    fresh one. Without keep_best the state passes as it is."""
    from nblc_jax.train_state import Best
    from nblc_jax.trainer import confirm_best

    class TS(SimpleNamespace):
        def replace(self, **kw):
            return TS(**{**vars(self), **kw})

    def ev(ret):
        return {"return": jnp.full(4, float(ret)), "cost": jnp.zeros(4), "cost_steps": jnp.zeros(4, jnp.int32)}

    parts = SimpleNamespace(config=SimpleNamespace(cost_limit=1.0, keep_best_violation_free="off"),
                            spec=SimpleNamespace(lyapunov=None, needs_cost=False), experience=False, warmup_iters=0)
    best = Best({"name": jnp.asarray(0)}, None, None, jnp.asarray(10.0), jnp.asarray(0.0), jnp.asarray(3), jnp.asarray(True))
    ts = TS(params={"name": jnp.asarray(1)}, obs_stats=None, cert_buffers=None,
            totals=SimpleNamespace(env_steps=jnp.asarray(9)), iteration=jnp.asarray(9), best=best)
    for fresh_best, fresh_last, kept, steps in [(8.0, 8.0, 1, 9), (8.0, 8.5, 1, 9), (8.0, 7.9, 0, 3)]:
        eager = confirm_best(parts, ts, ev(fresh_best), ev(fresh_last)).best
        jitted = jax.jit(lambda b, l: confirm_best(parts, ts, b, l).best)(ev(fresh_best), ev(fresh_last))
        for out in (eager, jitted):
            assert int(out.params["name"]) == kept and int(out.env_steps) == steps, (fresh_best, fresh_last)
            assert float(out.ret) == (fresh_last if kept else fresh_best)
    assert confirm_best(parts, ts.replace(best=None), ev(1.0), ev(2.0)).best is None


def test_first_failing_step_names_what_went_non_finite_first():
    """Metrics stacked over 2 epochs x 3 minibatches: the gradient norm is NaN from step 4 on
    (epoch 1, minibatch 0), the loss from step 5 on: the first failing step names the gradient."""
    from nblc_jax.update import first_failing_step

    nan = jnp.nan
    metrics = {"ppo/policy_loss": jnp.array([[1.0, 1.0, 1.0], [1.0, nan, nan]]),
               "update/grad_norm": jnp.array([[0.5, 0.5, 0.5], [nan, nan, nan]])}
    failed, flags = first_failing_step(metrics)
    assert bool(failed) and bool(flags["update/grad_norm"]) and not bool(flags["ppo/policy_loss"])
    failed, flags = first_failing_step({k: jnp.ones((2, 3)) for k in metrics})
    assert not bool(failed) and not any(bool(v) for v in flags.values())
