"""Benchmarks, throughput and time to a safe policy, printed as tables and written as JSON. Never a timed unit test.

    python -m experiments.bench brax  [--env=brax:inverted_pendulum] [--repeats=2] [--algos=ppo,ppo@shuffle=feistel]
        our PPO (each `--algos` entry: ppo under settings of its own) against Brax's own PPO
        trainer, same env and settings, side by side;
    python -m experiments.bench algos [--env=unicycle] [--algos=ppo,nblc,...] [--seeds=1] [--repeats=3] [--cost-only]
        whole training schedules (every iteration, no evaluations) of several of our
        algorithms, side by side;
    python -m experiments.bench scale [--env=unicycle] [--num-envs=1024,4096,16384,65536]
        per env count: training env-steps/s of ppo, nblc and Brax's PPO at equal settings, the
        rollout ceiling (env step + policy forward), the rollout with the filter, compile time
        and the compiled program's device memory;
    python -m experiments.bench devices [--num-envs-list=4096] [--algos=ppo] [--processes=1,2,4 [--cpu-devices=1]]
        weak and strong scaling over the first 1, 2, 4, 8 devices (envs sharded over them);
        with --processes, weak scaling over groups of that many processes (jax.distributed on
        this machine, `experiments.launch`), each with --cpu-devices CPU devices;
    python -m experiments.bench seeds [--env=unicycle] [--num-envs=4096] [--seeds=1,8,32]
        S seeds vmapped with E envs each against one seed with S*E envs, and whether device
        memory grows with the number of training chunks;
    python -m experiments.bench time-to-safe [--env=unicycle,cartpole,...] [--algos=nblc,ppo_lag,brax_ppo]
            [--seeds=5] [--total-steps=N] [--num-evals=K]
        per task and contender, the wall clock from process start to the first safe evaluation
        at the task's bar, compile included (`experiments.time_to_safe` says how).

The throughput suites' timings exclude compilation: ours is compiled ahead of time, and Brax's
clock starts at its first progress callback (after its first evaluation, which includes its
compilation). Both then run the same number of evaluations of the same size, so evaluation work
is included equally. Repeats alternate between the contenders so that drifts in machine load
hit all of them.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from typing import TYPE_CHECKING

from experiments.time_to_safe import BRAX_PPO, TIME_TO_SAFE_ALGOS, bench_time_to_safe, brax_args

if TYPE_CHECKING:
    from nblc_jax.config import Config

# jax and the trainer are imported inside the functions that use them (`jit` there is jax.jit
# with the options a run compiles with, nblc_jax.xla_options.jit): bad flags are answered before
# jax is imported, and `time-to-safe`'s own process never starts an accelerator's backend.


def _envs():
    """The `envs` package, imported on first use: its modules hold arrays, which start JAX's
    backend, and `bench devices --distributed` must call jax.distributed.initialize before that."""
    import envs

    return envs


# The settings of NOTES' Brax reference run, in Brax's terms; the published inverted-pendulum
# hyperparameters. Our trainer gets the same sizes: one iteration collects
# batch_size * num_minibatches * unroll_length steps with num_envs envs.
BRAX_SETTINGS = dict(
    num_envs=256, batch_size=256, unroll_length=5, num_minibatches=16, num_updates_per_batch=4,
    learning_rate=3e-4, entropy_cost=1e-2, discounting=0.97, reward_scaling=10.0,
    clipping_epsilon=0.3, gae_lambda=0.95, normalize_observations=True,
)
BRAX_NETS = dict(policy_hidden=(32, 32, 32, 32), value_hidden=(256,) * 5, activation="swish")


def ours_config(s: dict, total_steps: int, episode_length: int, num_evals: int, num_eval_envs: int) -> Config:
    from nblc_jax.config import Config

    steps_per_iter = s["batch_size"] * s["num_minibatches"] * s["unroll_length"]
    return Config(
        algo="ppo", total_env_steps=total_steps, num_envs=s["num_envs"],
        unroll_length=steps_per_iter // s["num_envs"], num_minibatches=s["num_minibatches"],
        num_epochs=s["num_updates_per_batch"], learning_rate=s["learning_rate"],
        entropy_coef=s["entropy_cost"], gamma=s["discounting"], reward_scaling=s["reward_scaling"],
        clip_eps=s["clipping_epsilon"], gae_lambda=s["gae_lambda"],
        normalize_observations=s["normalize_observations"], episode_length=episode_length,
        num_evals=num_evals, num_eval_envs=num_eval_envs, **BRAX_NETS,
    )


def run_ours(env, cfg: Config, seed: int) -> dict:
    import jax
    import numpy as np

    from nblc_jax.trainer import make_trainer
    from nblc_jax.xla_options import jit

    tr = make_trainer(cfg, env)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    init = jit(tr.init).lower(key).compile()
    ts = init(key)
    chunk = jit(tr.run_chunk).lower(ts).compile()
    compile_s = time.perf_counter() - t0
    returns, t_train = [], 0.0
    for _ in range(cfg.num_evals):
        t1 = time.perf_counter()
        ts, m = chunk(ts)
        returns.append(float(np.mean(jax.device_get(m.eval["return"]))))
        t_train += time.perf_counter() - t1
    steps = cfg.env_steps_per_seed
    return {"env_steps": steps, "train_s": t_train, "steps_per_s": steps / t_train,
            "compile_s": compile_s, "final_return": returns[-1], "returns": returns}


def run_brax(env, s: dict, total_steps: int, episode_length: int, num_evals: int, num_eval_envs: int, seed: int) -> dict:
    from nblc_jax.compat import patch_jax_for_brax

    patch_jax_for_brax()
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo
    import flax.linen as nn

    factory = functools.partial(
        ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=BRAX_NETS["policy_hidden"],
        value_hidden_layer_sizes=BRAX_NETS["value_hidden"], activation=nn.swish,
    )
    log = []
    t0 = time.perf_counter()
    brax_ppo.train(
        environment=env, num_timesteps=total_steps, episode_length=episode_length,
        num_evals=num_evals + 1, num_eval_envs=num_eval_envs, seed=seed, network_factory=factory,
        progress_fn=lambda step, m: log.append((step, time.perf_counter(), float(m["eval/episode_reward"]))),
        **s,
    )
    # The clock starts after the first training epoch: Brax compiles its training step inside
    # that epoch (and its evaluation inside the first callback), so both are left out.
    (s0, t_first, _), (s1, t_last, r_last) = log[1], log[-1]
    return {"env_steps": s1 - s0, "train_s": t_last - t_first, "steps_per_s": (s1 - s0) / (t_last - t_first),
            "compile_s": t_first - t0, "final_return": r_last, "returns": [r for _, _, r in log[1:]]}


# ---------------------------------------------------------------------------- scale (GPU)
SCALE = dict(unroll_steps=80, num_minibatches=32, num_epochs=4)  # per iteration, as NOTES' GPU runs


def scale_config(env_name: str, algo: str, num_envs: int, iters: int) -> Config:
    """Our config for one env count: 80 steps per env per iteration, 32 minibatches, 4 epochs."""
    from nblc_jax.config import Config

    return Config.from_dict({
        **_envs().default_overrides(env_name), **BRAX_SETTINGS_GPU, "algo": algo, "num_envs": num_envs,
        "unroll_length": SCALE["unroll_steps"], "num_minibatches": SCALE["num_minibatches"],
        "num_epochs": SCALE["num_epochs"], "num_evals": 1, "num_eval_envs": 128,
        "total_env_steps": iters * num_envs * SCALE["unroll_steps"], **BRAX_NETS,
    })


BRAX_SETTINGS_GPU = dict(learning_rate=3e-4, entropy_coef=1e-2, gamma=0.97, reward_scaling=1.0,
                         clip_eps=0.3, gae_lambda=0.95)


def compiled_stats(compiled) -> dict:
    m = compiled.memory_analysis()
    if m is None:
        return {}
    total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    return {"device_bytes": int(total), "temp_bytes": int(m.temp_size_in_bytes)}


# Dense TF32 matrix peaks (FLOP/s, no sparsity) of the cards the project is measured on, by
# jax's device_kind; NVIDIA's data sheets (H100 SXM and H200: 494.7 TFLOP/s; H100 PCIe: 378).
TF32_PEAK = {"H100 PCIe": 378e12, "H100": 494.7e12, "H200": 494.7e12, "A100": 156e12}


def tf32_peak(device_kind: str) -> float | None:
    """The card's dense TF32 peak (FLOP/s) from `TF32_PEAK`, None for any other device."""
    for name, peak in TF32_PEAK.items():  # "H100 PCIe" before "H100"
        if name in device_kind:
            return peak
    return None


def ppo_matmul_flops(cfg: Config, obs_size: int, action_size: int, lagrangian: bool = False) -> float:
    """Matrix-multiply FLOPs per env step of the PPO networks (2 in out per dense layer and
    sample; a backward pass counted as two forwards), the certificates and the env left out:

        policy forward (rollout) + value forwards on o_t and o_{t+1} (GAE)
        + num_epochs (3 policy + 3 value) (the update, forward and backward),

    with a second value network for the cost under the Lagrangian."""
    def forward(sizes):
        return sum(2.0 * a * b for a, b in zip(sizes[:-1], sizes[1:]))

    policy = forward([obs_size, *cfg.policy_hidden, action_size])
    value = forward([obs_size, *cfg.value_hidden, 1]) * (2 if lagrangian else 1)
    return policy + 2.0 * value + cfg.num_epochs * 3.0 * (policy + value)


def time_program(fn, state, repeats: int, shardings=None) -> tuple[list[float], dict]:
    """Compiles fn(state) -> state ahead of time, runs it once, then times `repeats` calls.
    shardings: the state's, pinned on input and output (a mesh's placement kept fixed)."""
    import jax

    from nblc_jax.xla_options import jit

    t0 = time.perf_counter()
    pin = {} if shardings is None else {"in_shardings": (shardings,), "out_shardings": shardings}
    compiled = jit(fn, **pin).lower(state).compile()
    compile_s = time.perf_counter() - t0
    state = compiled(state)
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t1 = time.perf_counter()
        state = compiled(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t1)
    return times, {"compile_s": compile_s, **compiled_stats(compiled)}


def measure_training(env, cfg: Config, repeats: int, seeds: int = 1, mesh=None) -> dict:
    """env-steps/s of whole chunks (iterations + one evaluation), `seeds` vmapped, over the
    devices of `mesh` (default: one device, unsharded)."""
    import jax

    from nblc_jax import sharding
    from nblc_jax.parts import effective_spec
    from nblc_jax.protocol import observation_size
    from nblc_jax.trainer import SEED_AXES, make_trainer
    from nblc_jax.xla_options import jit

    tr = make_trainer(cfg, env, mesh)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    if mesh is not None:
        keys = sharding.shard_seeds(keys, mesh)
    ts = jit(sharding.seed_vmap(tr.init, mesh, out_axes=SEED_AXES))(keys)
    chunk = sharding.seed_vmap(lambda t: tr.run_chunk(t)[0], mesh, in_axes=(SEED_AXES,), out_axes=SEED_AXES)
    pinned = None if mesh is None else sharding.seed_shardings(ts, SEED_AXES, mesh)
    if pinned is not None:
        ts = jax.device_put(ts, pinned)
    times, stats = time_program(chunk, ts, repeats, pinned)
    steps = seeds * cfg.iters_per_eval * cfg.batch_size
    rate = steps / statistics.median(times)
    flops = ppo_matmul_flops(cfg, observation_size(env), env.action_size, effective_spec(cfg, env).lagrangian)
    peak = tf32_peak(jax.devices()[0].device_kind)
    util = {"ppo_matmul_flops_per_step": flops, "ppo_matmul_tflops": flops * rate / 1e12,
            "tf32_peak_fraction": None if peak is None else flops * rate / peak}
    return {"steps_per_s": rate, "times": times, **stats, **util}


def measure_rollout(env, cfg: Config, repeats: int) -> dict:
    """env-steps/s of rollouts alone: env step, policy forward and (if the algo has one) filter."""
    import jax

    from nblc_jax.trainer import make_trainer
    from nblc_jax.xla_options import jit

    tr = make_trainer(cfg, env)
    ts = jit(tr.init)(jax.random.PRNGKey(0))

    def rollouts(ts):
        def body(_, t):
            carry, _ = tr.collect(t, t.key)
            return t.replace(env=carry, key=jax.random.fold_in(t.key, 1))

        return jax.lax.fori_loop(0, 10, body, ts)

    times, stats = time_program(rollouts, ts, repeats)
    return {"steps_per_s": 10 * cfg.batch_size / statistics.median(times), "times": times, **stats}


def bench_scale(args) -> dict:
    env = _envs().make(args.env)
    length = _envs().default_overrides(args.env).get("episode_length", 1000)
    results = []
    for n in [int(x) for x in args.num_envs_list.split(",")]:
        row = {"num_envs": n}
        for name, fn in [
            ("ceiling", lambda: measure_rollout(env, scale_config(args.env, "ppo", n, 1), args.repeats)),
            ("rollout_filter", lambda: measure_rollout(env, scale_config(args.env, "nblc", n, 1), args.repeats)),
            ("ppo", lambda: measure_training(env, scale_config(args.env, "ppo", n, args.iters), args.repeats)),
            ("nblc", lambda: measure_training(env, scale_config(args.env, "nblc", n, args.iters), args.repeats)),
            ("brax_ppo", lambda: brax_scale(env, n, length, args.iters)),
        ]:
            if name not in args.contenders.split(","):
                continue
            try:
                row[name] = fn()
            except Exception as e:  # out of memory at the largest sizes, for one
                row[name] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
            r = row[name]
            frac = r.get("tf32_peak_fraction")
            print(f"num_envs {n:>6} {name:<15} " + (f"{r['steps_per_s']:>14,.0f} env-steps/s  compile "
                  f"{r.get('compile_s', float('nan')):6.1f} s  device {r.get('device_bytes', 0) / 2**30:6.2f} GiB"
                  + (f"  PPO matmuls {r['ppo_matmul_tflops']:.1f} TFLOP/s" if "ppo_matmul_tflops" in r else "")
                  + (f" ({frac:.1%} of the TF32 peak)" if frac is not None else "")
                  if "steps_per_s" in r else r["error"]), flush=True)
        results.append(row)
    return {"suite": "scale", "env": args.env, "scale": SCALE, "networks": BRAX_NETS, "rows": results}


def brax_scale(env, num_envs: int, length: int, iters: int) -> dict:
    """Brax's PPO at the settings of `scale_config`: batch_size * num_minibatches = 8 * num_envs."""
    s = {
        "num_envs": num_envs, "batch_size": num_envs // 4, "unroll_length": SCALE["unroll_steps"] // 8,
        "num_minibatches": SCALE["num_minibatches"], "num_updates_per_batch": SCALE["num_epochs"],
        "learning_rate": 3e-4, "entropy_cost": 1e-2, "discounting": 0.97, "reward_scaling": 1.0,
        "clipping_epsilon": 0.3, "gae_lambda": 0.95, "normalize_observations": True,
    }
    r = run_brax(env, s, 3 * iters * num_envs * SCALE["unroll_steps"], length, 3, 128, seed=0)
    return {"steps_per_s": r["steps_per_s"], "compile_s": r["compile_s"], "train_s": r["train_s"]}


def bench_seeds(args) -> dict:
    env = _envs().make(args.env)
    E = int(args.num_envs_list.split(",")[0])
    # First, while the process's peak memory is still this program's own.
    memory = memory_growth(env, scale_config(args.env, "nblc", E, args.iters))
    print(f"peak device memory after 1 chunk {memory['after_1']}, after {memory['chunks']} chunks "
          f"{memory['after_n']} (in use after them: {memory['live_after_1']}, {memory['live_after_n']})")
    rows = []
    for S in [int(x) for x in args.seeds_list.split(",")]:
        for algo in args.algos.split(","):
            vm = measure_training(env, scale_config(args.env, algo, E, args.iters), args.repeats, seeds=S)
            one = measure_training(env, scale_config(args.env, algo, S * E, args.iters), args.repeats, seeds=1)
            rows.append({"seeds": S, "envs_per_seed": E, "algo": algo, "vmapped": vm, "one_seed": one,
                         "ratio": vm["steps_per_s"] / one["steps_per_s"]})
            print(f"{algo:<6} {S:>3} seeds x {E} envs: {vm['steps_per_s']:>14,.0f}   1 seed x {S * E} envs: "
                  f"{one['steps_per_s']:>14,.0f}   ratio {rows[-1]['ratio']:.2f}", flush=True)
    return {"suite": "seeds", "env": args.env, "rows": rows, "memory": memory}


def bench_devices(args) -> dict:
    """Weak scaling (num_envs per device fixed) and strong scaling (total fixed) over the first
    1, 2, 4, 8 devices, envs sharded over a (1 x n) mesh. Efficiency = rate(n) / (n rate(1)),
    env-steps/s on n devices against n times one device's: for weak scaling at n times the
    envs, for strong scaling (the largest total throughout) the speedup over n."""
    import jax

    from nblc_jax import sharding

    env = _envs().make(args.env)
    E = int(args.num_envs_list.split(",")[0])
    counts = [n for n in (1, 2, 4, 8) if n <= len(jax.devices())]
    rows = []
    for mode in ("weak", "strong"):
        base = None
        for n in counts:
            total = E * n if mode == "weak" else E * counts[-1]
            mesh = sharding.make_mesh(1, jax.devices()[:n])
            cfg = scale_config(args.env, args.algos.split(",")[0], total, args.iters)
            r = measure_training(env, cfg, args.repeats, mesh=mesh)
            base = base or r["steps_per_s"]
            eff = r["steps_per_s"] / (n * base)  # weak: rate ratio; strong: speedup / n
            rows.append({"mode": mode, "devices": n, "num_envs": total, "steps_per_s": r["steps_per_s"],
                         "efficiency": eff, "compile_s": r["compile_s"]})
            print(f"{mode:<6} {n} devices, {total:>7} envs: {r['steps_per_s']:>14,.0f} env-steps/s  "
                  f"efficiency {eff:.2f}", flush=True)
    return {"suite": "devices", "env": args.env, "algo": args.algos.split(",")[0], "rows": rows}


def bench_devices_one(args) -> dict:
    """One row of the weak scaling over processes, measured inside the group (`--distributed`):
    envs sharded over every device of every process, `num_envs` per device."""
    import jax

    from nblc_jax import sharding

    env = _envs().make(args.env)
    n, E = len(jax.devices()), int(args.num_envs_list.split(",")[0])
    cfg = scale_config(args.env, args.algos.split(",")[0], E * n, args.iters)
    r = measure_training(env, cfg, args.repeats, mesh=sharding.make_mesh(1))
    row = {"processes": jax.process_count(), "devices": n, "num_envs": E * n, "steps_per_s": r["steps_per_s"],
           "times": r["times"], "compile_s": r["compile_s"]}
    return {"suite": "devices", "mode": "one group", "rows": [row]}


def bench_processes(args) -> dict:
    """Weak scaling over processes: for each count P of --processes a group of P processes
    (`experiments.launch`), each with --cpu-devices devices, `num_envs` per device.
    Efficiency = rate(P) / (P/P0 rate(P0)), P0 the first count."""
    import tempfile

    from experiments.launch import Group, free_port, supervise

    rows, base = [], None
    own = ["--env", args.env, "--algos", args.algos, "--num-envs-list", args.num_envs_list,
           "--repeats", str(args.repeats), "--iters", str(args.iters)]
    with tempfile.TemporaryDirectory(prefix="nblc-bench-processes-") as tmp:
        for P in [int(x) for x in args.processes.split(",")]:
            out = os.path.join(tmp, f"{P}.json")
            cmd = [sys.executable, "-m", "experiments.bench", "devices", "--distributed", *own, "--out", out]
            code = supervise(Group(cmd, P, args.cpu_devices, free_port()), grace=10.0)
            if code != 0:
                raise SystemExit(f"error: the group of {P} processes failed (exit {code})")
            with open(out) as f:
                row = json.load(f)["rows"][0]
            base = base or (row["steps_per_s"], P)
            row["efficiency"] = row["steps_per_s"] / (P / base[1] * base[0])
            rows.append(row)
            print(f"weak   {P} processes x {args.cpu_devices} devices, {row['num_envs']:>7} envs: "
                  f"{row['steps_per_s']:>14,.0f} env-steps/s  efficiency {row['efficiency']:.2f}", flush=True)
    return {"suite": "devices", "mode": "processes", "env": args.env, "algo": args.algos.split(",")[0],
            "cpu_devices_per_process": args.cpu_devices, "rows": rows}


def memory_growth(env, cfg: Config, chunks: int = 6) -> dict:
    """Peak device bytes after one chunk and after `chunks` chunks of the same compiled program."""
    import jax

    from nblc_jax.trainer import make_trainer
    from nblc_jax.xla_options import jit

    tr = make_trainer(cfg, env)
    ts = jit(tr.init)(jax.random.PRNGKey(0))
    chunk = jit(tr.run_chunk).lower(ts).compile()

    def stats():
        s = jax.devices()[0].memory_stats() or {}
        return int(s.get("peak_bytes_in_use", -1)), int(s.get("bytes_in_use", -1))

    ts, _ = chunk(ts)
    jax.block_until_ready(ts)
    peak_1, live_1 = stats()
    for _ in range(chunks - 1):
        ts, m = chunk(ts)
        jax.device_get(m)  # what the runner does: metrics leave the device after each chunk
    jax.block_until_ready(ts)
    peak_n, live_n = stats()
    # The peak is the process's: run this before anything larger, or it only shows that peak.
    return {"after_1": peak_1, "after_n": peak_n, "live_after_1": live_1, "live_after_n": live_n,
            "chunks": chunks}


def machine() -> dict:
    import jax

    return {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "device_kind": jax.devices()[0].device_kind,  # the accelerator's model, e.g. "NVIDIA H100 80GB HBM3"
            "jax": jax.__version__, "python": platform.python_version(), "date": time.strftime("%Y-%m-%d"),
            "cpu": _cpu_model(), "cpu_count": os.cpu_count()}


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what `platform` says."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def brax_contenders(args) -> dict[str, Config]:
    """Our side of the brax suite: one config per `--algos` entry of ppo ("ppo",
    "ppo@shuffle=feistel"), Brax's settings with the entry's on top; ConfigError for a bad one."""
    from experiments.run import UsageError

    length = _envs().default_overrides(args.env).get("episode_length", 1000)
    cfg = ours_config(BRAX_SETTINGS, args.total_steps, length, args.num_evals, args.eval_envs)
    ours = {}
    for entry in args.algos.split(","):
        values = _contender(entry)
        if values.pop("algo") != "ppo":
            raise UsageError(f"--algos entry {entry!r}: the brax suite times our ppo against Brax's "
                             "(entries: ppo, ppo@key=value)")
        ours["ours_" + entry] = cfg.replace(**values)
    return ours


def bench_brax(args) -> dict:
    env = _envs().make(args.env)
    ours = brax_contenders(args)
    cfg = next(iter(ours.values()))  # the settings Brax's side shares (its env steps, its length)
    length = cfg.episode_length
    rows = {**{name: [] for name in ours}, "brax_ppo": []}
    for r in range(args.repeats):
        for name, c in ours.items():
            rows[name].append(run_ours(env, c, seed=r))
        rows["brax_ppo"].append(run_brax(env, BRAX_SETTINGS, cfg.env_steps_per_seed, length,
                                         args.num_evals, args.eval_envs, seed=r))
        print(f"repeat {r}: " + ", ".join(f"{name} {rows[name][-1]['steps_per_s']:,.0f}" for name in rows)
              + " steps/s", flush=True)
    return {"suite": "brax", "env": args.env, "settings": BRAX_SETTINGS, "networks": BRAX_NETS,
            "env_steps": cfg.env_steps_per_seed, "runs": rows}


def _contender(label: str) -> dict:
    """Config values of an `--algos` entry: "nblc", or "nblc@key=value@key=value" (values as
    `--set` reads them) to time one algorithm under other settings beside itself."""
    from experiments.run import parse_set

    algo, *sets = label.split("@")
    return {"algo": algo, **parse_set(sets, f"--algos entry {label!r}")}  # UsageError for a bad one


def bench_algos(args) -> dict:
    """Each sample is one whole training schedule: all `num_iterations` iterations (no
    evaluations) from the same initial state, so that every phase of training is weighed as in
    a real run (the soft Lyapunov term, for one, enters the filter only after its warm-up).
    `--iters=N` times N iterations from the start instead. init (parameters, the certificate
    buffers and the barrier's pretraining) is timed once and reported apart.
    """
    import jax

    from nblc_jax import sharding
    from nblc_jax.config import Config
    from nblc_jax.trainer import SEED_AXES, make_trainer
    from nblc_jax.xla_options import jit

    env = _envs().make(args.env)
    if args.cost_only:  # what ppo sees is the same; nblc learns its barrier from experience
        env = _envs().cost_only(env)
    base = {**_envs().default_overrides(args.env, args.cost_only), "num_envs": args.num_envs}
    algos = args.algos.split(",")
    compiled = {}
    for algo in algos:  # compile everything first; then time samples in alternation
        cfg = Config.from_dict({**base, **_contender(algo)})
        tr = make_trainer(cfg, env)
        iters = args.iters or cfg.num_iterations
        keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
        # One seed runs unvmapped (make_train's program); several vmapped, as the runner does.
        if args.seeds == 1:
            keys, vmap, vmap_init = keys[0], (lambda f: f), (lambda f: f)
        else:
            vmap = functools.partial(sharding.seed_vmap, mesh=None, in_axes=(SEED_AXES,), out_axes=SEED_AXES)
            vmap_init = functools.partial(sharding.seed_vmap, mesh=None, out_axes=SEED_AXES)
        t0 = time.perf_counter()
        init = jit(vmap_init(tr.init)).lower(keys).compile()
        compile_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        ts0 = jax.block_until_ready(init(keys))
        init_s = time.perf_counter() - t1
        t0 = time.perf_counter()

        def schedule(t, tr=tr, n=iters):
            return jax.lax.fori_loop(0, n, lambda _, x: tr.iteration(x), t)

        run = jit(vmap(schedule)).lower(ts0).compile()
        steps = args.seeds * iters * cfg.batch_size
        compiled[algo] = (run, ts0, steps, compile_s + time.perf_counter() - t0, init_s)
    rows = {a: [] for a in algos}
    for _ in range(args.repeats):
        for algo in algos:
            run, ts0, steps, _, _ = compiled[algo]
            t1 = time.perf_counter()
            jax.block_until_ready(run(ts0))
            dt = time.perf_counter() - t1
            rows[algo].append({"steps_per_s": steps / dt, "train_s": dt})
    return {"suite": "algos", "env": args.env, "num_envs": args.num_envs, "seeds": args.seeds,
            "env_steps_per_sample": {a: compiled[a][2] for a in algos},
            "compile_s": {a: compiled[a][3] for a in algos},
            "init_s": {a: compiled[a][4] for a in algos}, "runs": rows}


def summarise(result: dict) -> None:
    runs = result["runs"]
    med = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    ref = next(iter(med))
    print(f"\n{result['suite']} benchmark on {result['env']} ({machine()['backend']}):")
    print(f"{'contender':<28}{'env-steps/s (median)':>22}{'samples':>9}   {'ratio to ' + ref:<22}{'final return':>12}")
    for k, v in med.items():
        ret = [r["final_return"] for r in runs[k] if "final_return" in r]
        ret_s = f"{statistics.median(ret):.1f}" if ret else "-"
        print(f"{k:<28}{v:>22,.0f}{len(runs[k]):>9}   {v / med[ref]:<22.2f}{ret_s:>12}")
    result["median_steps_per_s"] = med


SUITES = ("brax", "algos", "scale", "seeds", "devices", "time-to-safe")
SCALE_CONTENDERS = ("ceiling", "rollout_filter", "ppo", "nblc", "brax_ppo")
COUNTS = ("seeds", "total_steps", "num_evals", "eval_envs", "num_envs", "repeats", "iters", "cpu_devices")


def build_parser() -> argparse.ArgumentParser:
    from experiments.run import Parser

    p = Parser(prog="python -m experiments.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("suite", choices=SUITES)
    p.add_argument("--env", default=None, help="the env (default unicycle; brax: brax:inverted_pendulum); "
                   "time-to-safe: a comma-separated list, default every registered task")
    p.add_argument("--algos", default=None, help="comma-separated (default ppo,nblc; brax: ppo entries only; time-to-safe: "
                   f"{TIME_TO_SAFE_ALGOS}); an entry may carry settings: nblc@cert_extra_steps=0 (time-to-safe: "
                   "config values of that contender's runs, e.g. nblc@num_envs=512)")
    p.add_argument("--cost-only", action="store_true", help="algos: the env behind envs.cost_only")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--total-steps", type=int, default=None,
                   help="env steps (brax: default 300,000; time-to-safe: per seed, default the task's budget)")
    p.add_argument("--num-evals", type=int, default=None,
                   help="evaluations (brax: default 5; time-to-safe: the runs' num_evals, default the config's)")
    p.add_argument("--eval-envs", type=int, default=16)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--seeds", type=int, default=None,
                   help="algos: seeds vmapped in each sample (default 1); time-to-safe: seeds per run (default 5)")
    p.add_argument("--iters", type=int, default=None,
                   help="iterations per timed sample (algos: default the whole schedule; others: 10)")
    p.add_argument("--num-envs-list", default="1024,4096,16384,65536", help="scale/seeds: env counts")
    p.add_argument("--seeds-list", default="1,8,32", help="seeds: seed counts")
    p.add_argument("--contenders", default=",".join(SCALE_CONTENDERS), help="scale: what to run")
    p.add_argument("--processes", default=None, help="devices: process counts (weak scaling over processes)")
    p.add_argument("--cpu-devices", type=int, default=1, help="devices --processes: CPU devices per process")
    p.add_argument("--distributed", action="store_true", help=argparse.SUPPRESS)  # one process of a --processes group
    p.add_argument("--out", default=None, help="JSON file for the results")
    return p


def _int_list(value: str, flag: str) -> list[int]:
    from experiments.run import UsageError

    try:
        out = [int(x) for x in value.split(",")]
    except ValueError:
        out = []
    if not out or min(out) < 1:
        raise UsageError(f"{flag}={value}: expected a comma-separated list of integers >= 1")
    return out


def check_flags(args) -> None:
    """The flags on their own (no jax, no env): counts, lists, which suite a flag is for, --out."""
    from experiments.run import UsageError, check_counts

    check_counts(args, COUNTS)
    _int_list(args.num_envs_list, "--num-envs-list")
    _int_list(args.seeds_list, "--seeds-list")
    unknown = [c for c in args.contenders.split(",") if c not in SCALE_CONTENDERS]
    if unknown:
        raise UsageError(f"unknown --contenders entry {unknown[0]!r}; choose from: {', '.join(SCALE_CONTENDERS)}")
    if args.processes is not None:
        _int_list(args.processes, "--processes")
        if args.suite != "devices" or args.distributed:
            raise UsageError("--processes is for the devices suite")
    if args.suite == "brax" and args.num_evals is not None and args.num_evals < 2:
        raise UsageError(f"--num-evals={args.num_evals}: the brax suite times Brax's PPO between its "
                         "first and last evaluations, so it needs >= 2")
    if args.cost_only and args.suite != "algos":
        raise UsageError("--cost-only is for the algos suite")
    if args.env is not None and "," in args.env and args.suite != "time-to-safe":
        raise UsageError(f"--env={args.env}: the {args.suite} suite takes one env (a list is for time-to-safe)")
    if args.out is not None:
        where = os.path.dirname(os.path.abspath(args.out))
        if os.path.isdir(args.out):
            raise UsageError(f"--out {args.out}: is a directory; give the JSON file's name")
        if not os.path.isdir(where):
            raise UsageError(f"--out {args.out}: directory {where} does not exist")
        if not os.access(where, os.W_OK):
            raise UsageError(f"--out {args.out}: directory {where} is not writable")


def check_names(args) -> None:
    """--env and --algos against the registry and the algorithms (imports envs: a backend starts)."""
    from experiments.run import UsageError
    from nblc_jax.algos import ALGOS
    from nblc_jax.config import Config

    envs = _envs()
    for name in args.env.split(","):
        if name not in envs.names() and ":" not in name:
            raise UsageError(f"unknown env {name!r}; choose one of: {', '.join(envs.names())}, brax:NAME, "
                             "or package.module:ClassOrFactory")
    if args.suite == "brax":
        brax_contenders(args)  # the configs that will run, checked before anything trains
        return
    if args.suite not in ("algos", "seeds", "devices", "time-to-safe"):
        return
    known = [*ALGOS, BRAX_PPO] if args.suite == "time-to-safe" else list(ALGOS)
    for entry in args.algos.split(","):
        values = _contender(entry)
        if values["algo"] not in known:
            raise UsageError(f"unknown algo {values['algo']!r} in --algos; choose from: {', '.join(known)}")
        if values["algo"] == BRAX_PPO:
            values["algo"] = "ppo"  # Brax's PPO takes our ppo's settings (brax_args)
        for name in args.env.split(","):  # ConfigError for a bad setting, before anything trains
            cfg = Config.from_dict({**envs.default_overrides(name, args.cost_only), **values})
            if entry.split("@")[0] == BRAX_PPO:
                brax_args(cfg)


def main(argv=None) -> int:
    from experiments.run import UsageError

    try:  # the flags first, before jax is imported
        args = build_parser().parse_args(argv)
        check_flags(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.child_env = dict(os.environ)  # time-to-safe's runs: the environment as it came
    if args.suite == "time-to-safe" and "jax" not in sys.modules:
        os.environ["JAX_PLATFORMS"] = "cpu"  # this process only checks names: the runs get the accelerator whole
    from nblc_jax import multihost

    if args.distributed:
        multihost.initialize()  # before anything starts the backend
    tts = args.suite == "time-to-safe"
    args.env = args.env or (",".join(_envs().names()) if tts else "brax:inverted_pendulum" if args.suite == "brax"
                            else "unicycle")
    args.algos = args.algos or (TIME_TO_SAFE_ALGOS if tts else "ppo" if args.suite == "brax" else "ppo,nblc")
    if args.suite == "brax":
        args.total_steps, args.num_evals = args.total_steps or 300_000, args.num_evals or 5
    if args.suite == "algos":
        args.seeds = args.seeds or 1
    if args.iters is None and args.suite != "algos":
        args.iters = 10
    from nblc_jax.config import ConfigError

    suites = {"brax": bench_brax, "algos": bench_algos, "scale": bench_scale, "seeds": bench_seeds,
              "devices": bench_processes if args.processes else bench_devices_one if args.distributed else bench_devices,
              "time-to-safe": bench_time_to_safe}
    try:
        check_names(args)
        result = suites[args.suite](args)
    except (UsageError, ConfigError, _envs().EnvError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        kept = f" (what it measured is in {args.out})" if tts and args.out and os.path.exists(args.out) else ""
        print(f"error: interrupted{kept}", file=sys.stderr)
        return 130
    if "runs" in result:
        summarise(result)
    result.setdefault("machine", machine())
    if args.out and multihost.is_main():
        from experiments.run import write_json

        write_json(args.out, result)
    failed = [t for t, r in result.get("tasks", {}).items() for c in r["contenders"].values() if "error" in c]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
