"""Data parallelism over devices and processes.

On 4 CPU devices of one process (XLA_FLAGS=--xla_force_host_platform_device_count=4, in a
subprocess, since the device count is fixed when jax starts): envs sharded over 4 devices give
the unsharded learning result, seeds sharded over 4 devices the unsharded per-seed results, and
the CLI trains and resumes mid-run with seeds and envs both sharded (CLI_RUNS;
NBLC_SHARDING_CLI=all for every algorithm with seeds, envs, or both sharded, or a list of them).

On 2 processes of 2 CPU devices each (jax.distributed, `experiments.launch`): a run whose
process 1 is killed stops within a bounded time with one line, and resumed gives the
parameters and files of the same run on 1 process of 4 devices.
"""

import csv
import json
import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from conftest import FAST_COMPILE, TINY_CLI

from experiments.killtrials import curves_without_wall, summary_without_timings
from nblc_jax.algos import ALGOS
from nblc_jax.checkpoint import load_arrays

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RTOL, ATOL = 2e-4, 2e-5  # float reduction order across devices
# The CLI's tiny run, shortened (later flags win): 3 evaluations, 1536 env steps per seed.
TINY = ["--env=unicycle", *TINY_CLI, "--total-steps=1536", "--set", "num_evals=3"]
# (algo, seeds) trained and resumed through the CLI on 4 devices. By default only "ppo" on the
# 2 x 2 mesh (both axes; also the reference of the two-process run): every run costs its own
# compilations, and the suite's budget holds one (the envs-only and seeds-only layouts are the
# library checks above). NBLC_SHARDING_CLI=all: every algorithm on every layout (24 runs);
# NBLC_SHARDING_CLI=ALGO,ALGO: those on every layout.
LAYOUTS = (2, 1, 4)  # 2 x 2, 1 x 4, 4 x 1 meshes
_ALGOS = os.environ.get("NBLC_SHARDING_CLI", "")  # "all", or algorithms by comma: each on every layout
CLI_RUNS = ([(a, s) for a in (ALGOS if _ALGOS == "all" else _ALGOS.split(",")) for s in LAYOUTS] if _ALGOS
            else [("ppo", 2)])
MP_RUN = ("ppo", 2)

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
    close(m_1.eval["return"], m_4.eval["return"])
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
    close(m_v.eval["return"], m_s.eval["return"])
    print("seeds sharded: equal")

    # The CLI, each (algo, seeds) of CLI_RUNS on the 4 devices: seeds=2 a 2 x 2 mesh (both axes),
    # 1 a 1 x 4 one (envs only), 4 a 4 x 1 one (seeds only). Each run is then resumed from the
    # checkpoint before its last, as after a kill during the last chunk, and must give the
    # same files again.
    import json, os, shutil
    from experiments.killtrials import curves_without_wall, summary_without_timings
    from experiments.run import main
    root, tiny, runs = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
    for algo, seeds in runs:
        out = os.path.join(root, f"{algo}-{seeds}")
        assert main([f"--algo={algo}", f"--seeds={seeds}", *tiny, "--quiet", "--out", out]) == 0
        summary, curves = summary_without_timings(out), curves_without_wall(out)
        last = max(int(d) for d in os.listdir(os.path.join(out, "checkpoints")))
        shutil.rmtree(os.path.join(out, "checkpoints", str(last)))
        os.remove(os.path.join(out, "summary.json"))
        assert main(["--resume", out, "--quiet"]) == 0
        assert summary_without_timings(out) == summary and curves_without_wall(out) == curves, (algo, seeds)
        print(f"cli {algo} seeds={seeds}: resumed, equal", flush=True)
""")


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    """The 4-device script's run directories (root/ALGO-SEEDS) and output."""
    root = tmp_path_factory.mktemp("four-devices")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"--xla_force_host_platform_device_count=4 {FAST_COMPILE}"}
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(root), json.dumps(TINY), json.dumps(CLI_RUNS)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=900 + 300 * len(CLI_RUNS))
    assert out.returncode == 0, out.stderr[-3000:]
    return root, out.stdout


def test_one_and_four_devices_agree(four_devices):
    _, stdout = four_devices
    assert "envs sharded: equal" in stdout and "seeds sharded: equal" in stdout
    for algo, seeds in CLI_RUNS:
        assert f"cli {algo} seeds={seeds}: resumed, equal" in stdout


def _close(a, b, where=""):
    """Nested JSON values equal, numbers to RTOL/ATOL."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a is not None and b is not None and math.isclose(a, b, rel_tol=RTOL, abs_tol=ATOL), (where, a, b)
    else:
        assert a == b, (where, a, b)


def _as_numbers(rows):
    return [{k: float(v) if v not in ("", None) else None for k, v in r.items()} for r in rows]


def _children(pid):
    """{JAX_PROCESS_ID: pid} of the processes the launcher `pid` started (Linux /proc)."""
    found = {}
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        for child in f.read().split():
            try:
                with open(f"/proc/{child}/environ", "rb") as e:
                    env = dict(v.split(b"=", 1) for v in e.read().split(b"\0") if b"=" in v)
            except OSError:
                continue
            if b"JAX_PROCESS_ID" in env:
                found[int(env[b"JAX_PROCESS_ID"])] = int(child)
    return found


def _rows(out):
    try:
        with open(os.path.join(out, "curves.csv")) as f:
            return sum(1 for _ in f) - 1
    except OSError:
        return 0


def _launch(*args):
    env = {**os.environ, "XLA_FLAGS": FAST_COMPILE}
    return subprocess.Popen([sys.executable, "-m", "experiments.launch", "--processes=2", "--cpu-devices=2",
                             "--grace=10", "--", *args], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the launcher's processes in /proc")
def test_two_processes_killed_and_resumed_equal_one_process(four_devices, tmp_path):
    """2 processes x 2 CPU devices (the mesh 2 x 2: seeds over the processes, envs over each
    one's devices). Process 1 is SIGKILLed at a random moment after the first checkpoint (after
    evaluation 1's rows, plus 0-0.5 s); the launcher stops process 0 within a bounded time and
    says so in one line. Resumed on 2 processes, the run ends with the parameters (the last
    checkpoint's arrays), summary.json (timings aside) and curves.csv (wall times aside) of the
    same run uninterrupted on 1 process of 4 devices."""
    root, _ = four_devices
    reference = root / f"{MP_RUN[0]}-{MP_RUN[1]}"
    out = tmp_path / "two-processes"
    run = [f"--algo={MP_RUN[0]}", f"--seeds={MP_RUN[1]}", *TINY, "--quiet", f"--out={out}"]
    proc = _launch(*run)
    delay = random.uniform(0.0, 0.5)
    while _rows(out) < 2 * MP_RUN[1] and proc.poll() is None:  # evaluations 0 and 1 written
        time.sleep(0.02)
    time.sleep(delay)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    victim = _children(proc.pid)[1]
    os.kill(victim, signal.SIGKILL)
    t_kill = time.perf_counter()
    _, err = proc.communicate(timeout=120)
    stopped_in = time.perf_counter() - t_kill
    where = f"killed {delay:.2f} s after evaluation 1's rows"
    assert proc.returncode == 1, (where, err[-2000:])
    assert err.strip().splitlines()[-1] == "error: process 1 of 2 was killed by SIGKILL; stopped the other 1", err
    assert "Traceback" not in err, err
    assert stopped_in < 15, stopped_in  # the launcher's grace is 10 s; the SIGTERM needs none of it
    assert not (out / "summary.json").exists(), where
    res = _launch(f"--resume={out}", "--quiet")
    _, err = res.communicate(timeout=600)
    assert res.returncode == 0, (where, err[-3000:])
    _close(summary_without_timings(out), summary_without_timings(reference), "summary")
    _close(_as_numbers(curves_without_wall(out)), _as_numbers(curves_without_wall(reference)), "curves")
    step = max(int(d) for d in os.listdir(reference / "checkpoints"))
    mine, theirs = load_arrays(out / "checkpoints", step), load_arrays(reference / "checkpoints", step)
    assert len(mine) == len(theirs)
    for a, b in zip(mine, theirs):
        np.testing.assert_allclose(a, b, rtol=RTOL, atol=ATOL)
