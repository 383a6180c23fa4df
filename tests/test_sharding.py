"""Data parallelism on 4 CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count=4, in a
subprocess, since the device count is fixed when jax starts): envs sharded over 4 devices give
the unsharded learning result, and seeds sharded over 4 devices the unsharded per-seed results;
the CLI trains and resumes with seeds and envs both sharded."""

import os
import subprocess
import sys
import textwrap

from conftest import FAST_COMPILE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, "tests")
    import jax, numpy as np
    from conftest import tiny_config
    from envs.unicycle import Unicycle
    from nblc_jax import sharding
    from nblc_jax.trainer import make_train

    assert len(jax.devices()) == 4, jax.devices()
    env, cfg = Unicycle(), tiny_config(algo="ppo")
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5)

    # envs split over 4 devices (mesh 1 x 4) against one device
    key = jax.random.PRNGKey(0)
    ts_1, m_1 = jax.jit(make_train(cfg, env))(key)
    mesh = sharding.make_mesh(seeds=1)
    assert dict(mesh.shape) == {"seed": 1, "env": 4}
    ts_4, m_4 = jax.jit(make_train(cfg, env, mesh))(key)
    assert len(ts_4.env.state.obs.sharding.device_set) == 4  # really spread over the devices
    assert ts_4.env.state.obs.sharding.shard_shape(ts_4.env.state.obs.shape)[0] == cfg.num_envs // 4
    jax.tree.map(close, ts_1.params, ts_4.params)
    jax.tree.map(close, ts_1.obs_stats, ts_4.obs_stats)
    close(m_1["eval"]["return"], m_4["eval"]["return"])
    print("envs sharded: equal")

    # 4 seeds, one per device (mesh 4 x 1), against the same 4 seeds vmapped on one device
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    ts_v, m_v = jax.jit(jax.vmap(make_train(cfg, env)))(keys)
    mesh = sharding.make_mesh(seeds=4)
    assert dict(mesh.shape) == {"seed": 4, "env": 1}
    train = jax.jit(sharding.seed_vmap(make_train(cfg, env, mesh), mesh))
    ts_s, m_s = train(sharding.shard_seeds(keys, mesh))
    leaf = jax.tree.leaves(ts_s.params)[0]
    assert len(leaf.sharding.device_set) == 4 and leaf.sharding.shard_shape(leaf.shape)[0] == 1
    jax.tree.map(close, ts_v.params, ts_s.params)
    close(m_v["eval"]["return"], m_s["eval"]["return"])
    print("seeds sharded: equal")

    # the CLI: seeds over devices (mesh 2 x 2, both axes used) for more than one chunk, resumed
    import json, os, tempfile
    from experiments.run import main
    out = os.path.join(tempfile.mkdtemp(), "run")
    tiny = ["--set=" + f"{k}={json.dumps(v)}" for k, v in
            dict(unroll_length=16, num_minibatches=4, num_epochs=2, num_evals=3, num_eval_envs=8,
                 final_eval_episodes=8, episode_length=64).items()]
    args = ["--env=unicycle", "--algo=ppo", "--seeds=2", "--num-envs=32", "--total-steps=1536",
            "--quiet", "--out", out, *tiny]
    assert main(args) == 0
    assert main(["--resume", out, "--quiet"]) == 0
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["status"] == "completed", summary["status"]
    print("cli sharded: ok")
""")


def test_one_and_four_devices_agree():
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"--xla_force_host_platform_device_count=4 {FAST_COMPILE}"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "envs sharded: equal" in out.stdout and "seeds sharded: equal" in out.stdout
    assert "cli sharded: ok" in out.stdout
