"""Throughput benchmarks, printed as a table and written as JSON. Never a timed unit test.

    python -m experiments.bench brax  [--env=brax:inverted_pendulum] [--repeats=2]
        our PPO against Brax's own PPO trainer, same env and settings, side by side;
    python -m experiments.bench algos [--env=unicycle] [--algos=ppo,nblc,...] [--repeats=3]
        training iterations of several of our algorithms, side by side.

Timings exclude compilation: ours is compiled ahead of time, and Brax's clock starts at its
first progress callback (after its first evaluation, which includes its compilation). Both then
run the same number of evaluations of the same size, so evaluation work is included equally.
Repeats alternate between the contenders so that drifts in machine load hit all of them.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import jax
import numpy as np

import envs
from nblc_jax.config import Config
from nblc_jax.trainer import make_trainer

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
    tr = make_trainer(cfg, env)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    init = jax.jit(tr.init).lower(key).compile()
    ts = init(key)
    chunk = jax.jit(tr.run_chunk).lower(ts).compile()
    compile_s = time.perf_counter() - t0
    returns, t_train = [], 0.0
    for _ in range(cfg.num_evals):
        t1 = time.perf_counter()
        ts, m = chunk(ts)
        returns.append(float(np.mean(jax.device_get(m["eval"]["return"]))))
        t_train += time.perf_counter() - t1
    steps = cfg.env_steps_per_seed
    return {"env_steps": steps, "train_s": t_train, "steps_per_s": steps / t_train,
            "compile_s": compile_s, "final_return": returns[-1], "returns": returns}


def run_brax(env, s: dict, total_steps: int, episode_length: int, num_evals: int, num_eval_envs: int, seed: int) -> dict:
    from nblc_jax.compat import patch_jax_for_brax

    patch_jax_for_brax()
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo
    import functools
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
    (s0, t_first, _), (s1, t_last, r_last) = log[0], log[-1]
    return {"env_steps": s1 - s0, "train_s": t_last - t_first, "steps_per_s": (s1 - s0) / (t_last - t_first),
            "compile_s": t_first - t0, "final_return": r_last, "returns": [r for _, _, r in log[1:]]}


def machine() -> dict:
    return {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "jax": jax.__version__, "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}


def bench_brax(args) -> dict:
    env = envs.make(args.env)
    length = envs.default_overrides(args.env).get("episode_length", 1000)
    cfg = ours_config(BRAX_SETTINGS, args.total_steps, length, args.num_evals, args.eval_envs)
    rows = {"ours_ppo": [], "brax_ppo": []}
    for r in range(args.repeats):
        rows["ours_ppo"].append(run_ours(env, cfg, seed=r))
        rows["brax_ppo"].append(run_brax(env, BRAX_SETTINGS, cfg.env_steps_per_seed, length,
                                         args.num_evals, args.eval_envs, seed=r))
        print(f"repeat {r}: ours {rows['ours_ppo'][-1]['steps_per_s']:,.0f} steps/s, "
              f"brax {rows['brax_ppo'][-1]['steps_per_s']:,.0f} steps/s", flush=True)
    return {"suite": "brax", "env": args.env, "settings": BRAX_SETTINGS, "networks": BRAX_NETS,
            "env_steps": cfg.env_steps_per_seed, "runs": rows}


def bench_algos(args) -> dict:
    env = envs.make(args.env)
    base = {**envs.default_overrides(args.env), "num_envs": args.num_envs}
    algos = args.algos.split(",")
    compiled = {}
    for algo in algos:  # compile everything first; then time iterations in alternation
        cfg = Config.from_dict({**base, "algo": algo})
        tr = make_trainer(cfg, env)
        key = jax.random.PRNGKey(0)
        t0 = time.perf_counter()
        ts = jax.jit(tr.init)(key)
        step = jax.jit(lambda t, tr=tr: jax.lax.fori_loop(0, args.iters, lambda _, x: tr.iteration(x), t))
        step = step.lower(ts).compile()
        ts = step(ts)  # warm up, and leave the first iterations' transients out of the timing
        jax.block_until_ready(ts)
        compiled[algo] = (step, ts, cfg, time.perf_counter() - t0)
    rows = {a: [] for a in algos}
    for r in range(args.repeats):
        for algo in algos:
            step, ts, cfg, _ = compiled[algo]
            t1 = time.perf_counter()
            ts = step(ts)
            jax.block_until_ready(ts)
            dt = time.perf_counter() - t1
            compiled[algo] = (step, ts, cfg, compiled[algo][3])
            rows[algo].append({"steps_per_s": args.iters * cfg.batch_size / dt, "train_s": dt})
    return {"suite": "algos", "env": args.env, "num_envs": args.num_envs, "iters_per_sample": args.iters,
            "compile_s": {a: compiled[a][3] for a in algos}, "runs": rows}


def summarise(result: dict) -> None:
    runs = result["runs"]
    med = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    ref = next(iter(med))
    print(f"\n{result['suite']} benchmark on {result['env']} ({machine()['backend']}):")
    print(f"{'contender':<20}{'env-steps/s (median)':>22}{'samples':>9}   {'ratio to ' + ref:<22}{'final return':>12}")
    for k, v in med.items():
        ret = [r["final_return"] for r in runs[k] if "final_return" in r]
        ret_s = f"{statistics.median(ret):.1f}" if ret else "-"
        print(f"{k:<20}{v:>22,.0f}{len(runs[k]):>9}   {v / med[ref]:<22.2f}{ret_s:>12}")
    result["median_steps_per_s"] = med


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("suite", choices=["brax", "algos"])
    p.add_argument("--env", default=None)
    p.add_argument("--algos", default="ppo,nblc")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--total-steps", type=int, default=300_000)
    p.add_argument("--num-evals", type=int, default=5)
    p.add_argument("--eval-envs", type=int, default=16)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--iters", type=int, default=10, help="iterations per timed sample (algos)")
    p.add_argument("--out", default=None, help="JSON file for the results")
    args = p.parse_args(argv)
    args.env = args.env or ("brax:inverted_pendulum" if args.suite == "brax" else "unicycle")
    result = bench_brax(args) if args.suite == "brax" else bench_algos(args)
    summarise(result)
    result["machine"] = machine()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
