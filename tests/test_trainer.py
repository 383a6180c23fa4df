"""The trainer: seeds vmapped equal seeds run alone, which action the PPO ratio uses, learning."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import tiny_config

from envs.unicycle import Unicycle
from nblc_jax.networks import GaussianPolicy, gaussian_log_prob
from nblc_jax.normalizer import normalize
from nblc_jax.sharding import seed_vmap
from nblc_jax.trainer import SEED_AXES, make_train, make_trainer
from nblc_jax.param_keys import BARRIER, POLICY

ENV = Unicycle()


def test_vmapped_seeds_equal_separate_runs():
    cfg = tiny_config(algo="ppo")
    train = jax.jit(make_train(cfg, ENV))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    ts_v, m_v = jax.jit(jax.vmap(make_train(cfg, ENV)))(keys)
    for i in range(2):
        ts_i, m_i = train(keys[i])
        for a, b in zip(jax.tree.leaves(ts_i.params), jax.tree.leaves(jax.tree.map(lambda x: x[i], ts_v.params))):
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose(m_i.eval["return"], m_v.eval["return"][i], rtol=1e-3, atol=1e-3)
        assert int(m_i.totals.env_steps[-1]) == int(m_v.totals.env_steps[i, -1]) == cfg.env_steps_per_seed
    # and the seeds really differ
    assert not np.allclose(jax.tree.leaves(ts_v.params)[0][0], jax.tree.leaves(ts_v.params)[0][1])
    # keep_best: each seed keeps the evaluation of highest mean return (ppo has no cost limit),
    # the newer on a tie; the one before training is no candidate
    for i in range(2):
        rets = np.asarray(m_v.eval["return"][i]).mean(-1)[1:]
        j = len(rets) - 1 - int(np.argmax(rets[::-1]))
        np.testing.assert_allclose(ts_v.best.ret[i], rets[j], rtol=1e-6)
        assert int(ts_v.best.env_steps[i]) == int(m_v.totals.env_steps[i, 1 + j])
        same = [np.array_equal(a[i], b[i]) for a, b in zip(jax.tree.leaves(ts_v.best.params), jax.tree.leaves(ts_v.params))]
        assert all(same) == (j == len(rets) - 1)
        chosen = make_trainer(cfg, ENV).selected(ts_v)
        assert chosen.params is ts_v.best.params and chosen.obs_stats is ts_v.best.obs_stats


def test_vmapped_seeds_equal_separate_runs_with_the_filter():
    """Same for nblc, over init (which pretrains the barrier) and one iteration. After init every
    parameter agrees to float noise. After the iteration a parameter may differ by up to the Adam
    steps it took: vmap changes reduction order, and Adam, dividing by sqrt(v), turns a 1e-7
    difference in a near-zero gradient into a step of +-lr, most of all in its first steps (the
    certificates' optimiser starts fresh in the first iteration, where a step is lr * sign(g)).
    The barrier's hinge gradients are sparse (most labelled states meet their margins), so for
    it only the Adam bound holds (on this key about a fifth of its entries of seed 0 differ, each
    by < lr); the policy, value and Lyapunov networks must still agree to float noise."""
    cfg = tiny_config(algo="nblc")
    tr = make_trainer(cfg, ENV)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    init_v = jax.jit(jax.vmap(tr.init))(keys)
    ts_v = jax.jit(jax.vmap(tr.iteration))(init_v)
    updates = cfg.num_minibatches * cfg.num_epochs + cfg.cert_pretrain_steps
    adam_bound = 2 * updates * max(cfg.learning_rate, cfg.cert_lr)

    def agreement(a, b):
        return np.mean(np.abs(a - b) <= 1e-4 + 1e-3 * np.abs(b))

    def flat(tree, seed=None):
        return np.concatenate([np.ravel(x if seed is None else x[seed]) for x in jax.tree.leaves(tree)])

    for i in range(2):
        init_i = jax.jit(tr.init)(keys[i])
        ts_i = jax.jit(tr.iteration)(init_i)
        for name in init_i.params:
            a0, b0 = flat(init_i.params[name]), flat(init_v.params[name], i)
            assert agreement(a0, b0) >= 0.999, name
            a, b = flat(ts_i.params[name]), flat(ts_v.params[name], i)
            assert np.max(np.abs(a - b)) <= adam_bound, name
            if name != BARRIER:
                assert agreement(a, b) >= 0.99, name
        assert int(ts_i.totals.cost_steps) == int(ts_v.totals.cost_steps[i])


def _primitives(jaxpr) -> set[str]:
    """Names of the primitives in a jaxpr and in every jaxpr nested in its equations."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for sub in jax.core.jaxprs_in_params(eqn.params):
            names |= _primitives(sub)
    return names


def test_seed_vmapped_chunk_keeps_the_warmup_branch():
    """With SEED_AXES the seeds share one iteration counter, so the filter's warm-up switch
    stays a `cond` in the seed-vmapped program (vmap over a batched counter makes it a select
    that evaluates V in every step of the warm-up) and the counter stays a scalar."""
    cfg = tiny_config(algo="nblc")
    tr = make_trainer(cfg, ENV)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    ts = jax.eval_shape(seed_vmap(tr.init, None, out_axes=SEED_AXES), keys)  # traced only
    assert ts.iteration.shape == () and ts.key.shape[0] == 2
    chunk = seed_vmap(tr.run_chunk, None, in_axes=(SEED_AXES,), out_axes=(SEED_AXES, 0))
    assert "cond" in _primitives(jax.make_jaxpr(chunk)(ts).jaxpr)
    ts_b = jax.eval_shape(jax.vmap(tr.init), keys)  # every leaf batched, the counter too
    assert ts_b.iteration.shape == (2,)
    assert "cond" not in _primitives(jax.make_jaxpr(jax.vmap(tr.run_chunk))(ts_b).jaxpr)
    ts2, m = jax.eval_shape(chunk, ts)  # traced, not compiled: the shapes are the point here
    assert ts2.iteration.shape == () and m.eval["return"].shape[0] == 2


def test_ratio_uses_the_stored_proposal_not_the_filtered_action():
    # the config of test_vmapped_seeds_equal_separate_runs_with_the_filter: init and iteration
    # then come from the compilation cache
    cfg = tiny_config(algo="nblc")
    tr = make_trainer(cfg, ENV)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    ts = jax.jit(tr.iteration)(ts)  # a trained barrier and a normaliser with data
    _, traj = jax.jit(tr.collect)(ts, jax.random.PRNGKey(1))
    policy = GaussianPolicy(cfg.policy_hidden, 2, cfg.activation, cfg.init_log_std)
    mean, log_std = policy.apply(ts.params[POLICY], normalize(ts.obs_stats, traj.obs, cfg.obs_clip))
    logp_raw = gaussian_log_prob(traj.a_raw, mean, log_std)
    np.testing.assert_allclose(logp_raw, traj.logp, rtol=1e-5, atol=1e-5)  # ratio == 1 before the update
    changed = np.asarray(traj.filter_info["intervened"]) > 0
    assert changed.any(), "the filter should act on some steps of a fresh policy"
    a_nom = np.clip(np.asarray(traj.a_raw), -1, 1)
    assert np.all(np.abs(np.asarray(traj.a_exec)[changed] - a_nom[changed]).max(-1) > 1e-6)
    logp_exec = gaussian_log_prob(traj.a_exec, mean, log_std)
    assert not np.allclose(np.asarray(logp_exec)[changed], np.asarray(traj.logp)[changed])


def test_normaliser_changes_only_after_the_update():
    cfg = tiny_config(algo="ppo")
    tr = make_trainer(cfg, ENV)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    assert float(ts.obs_stats.count) == 0.0
    ts1 = jax.jit(tr.iteration)(ts)
    assert float(ts1.obs_stats.count) == cfg.batch_size


def test_evaluation_is_deterministic_and_counts_steps():
    cfg = tiny_config(algo="ppo")
    tr = make_trainer(cfg, ENV)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    ev = jax.jit(tr.evaluate, static_argnums=2)
    a, b = ev(ts, jax.random.PRNGKey(5), 16), ev(ts, jax.random.PRNGKey(5), 16)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["return"].shape == (16,)
    assert np.all(np.asarray(a["length"]) <= cfg.episode_length)
    assert np.all(np.asarray(a["cost_steps"]) <= np.asarray(a["length"]))


def test_ppo_learns_the_unicycle():
    """PPO improves the evaluation return by at least 3 within 400k env steps (random ~0, solved
    ~16.8). No entropy bonus: the default 0.01 keeps exploring longer and learns later."""
    cfg = tiny_config(algo="ppo", entropy_coef=0.0, total_env_steps=400_000, num_envs=128, unroll_length=32,
                      num_minibatches=4, num_epochs=4, num_evals=4, num_eval_envs=32,
                      episode_length=300)
    _, m = jax.jit(make_train(cfg, ENV))(jax.random.PRNGKey(0))
    ret = np.asarray(m.eval["return"]).mean(-1)
    assert ret[-1] >= ret[0] + 3.0, ret


def test_an_annealed_learning_rate_falls_linearly_to_its_end_fraction():
    """lr_end_fraction=0: the PPO step size falls linearly over every PPO step of training, so
    the policy moves less in each iteration; it is a schedule inside the optimiser state, so a
    resumed run continues it."""
    cfg = tiny_config(algo="ppo", lr_end_fraction=0.0, num_evals=1, total_env_steps=32 * 16 * 8)
    tr = make_trainer(cfg, ENV)
    step = jax.jit(tr.iteration)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    moves = []
    for _ in range(cfg.num_iterations):
        new = step(ts)
        moves.append(max(float(jnp.max(jnp.abs(a - b))) for a, b in
                         zip(jax.tree.leaves(new.params[POLICY]), jax.tree.leaves(ts.params[POLICY]))))
        ts = new
    # Adam's steps are about lr * sign(g): the largest move tracks the schedule's mean lr.
    updates = cfg.num_epochs * cfg.num_minibatches
    total = cfg.num_iterations * updates
    mean_lr = [cfg.learning_rate * (1 - (i * updates + (updates - 1) / 2) / total) for i in range(cfg.num_iterations)]
    assert moves[-1] < 0.25 * moves[0]
    np.testing.assert_allclose(np.array(moves) / moves[0], np.array(mean_lr) / mean_lr[0], rtol=0.5)
