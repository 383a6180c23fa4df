"""`python -m experiments.bench time-to-safe`: the wall clock from process start to a safe policy.

Per task (default every registered one) and contender, the seconds from starting a fresh process
to its first evaluation at the bar, compile included: no evaluation violation on any seed and, on
a task with a goal, goal reach >= 0.99 on every seed; on a task without one, eval return >=
`metrics.common_bar` of the contenders' final returns (0.9 R*). Each contender trains in a fresh
process, one at a time, compile cache off: ours through `experiments.run --no-compile-cache` (the
time from curves.csv's process_s), Brax's PPO trainer at our ppo config's settings, one process
per seed (`brax_curve`). Also reported: env steps at the bar, each seed's own time, the time to the
same return bar safe or not, compile seconds and the whole process's wall. docs/performance.md
describes the suite; `bar_met` and `first_at_bar` are pure functions of the curves.
"""

from __future__ import annotations

import functools
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time

TIME_TO_SAFE_ALGOS = "nblc,ppo_lag,brax_ppo"
BRAX_PPO = "brax_ppo"  # Brax's own PPO trainer (brax.training.agents.ppo), a time-to-safe contender
REACH_BAR = 0.99  # goal reach of the bar, on a task with a goal
RETURN_FRACTION = 0.9  # the return bar: metrics.common_bar of the contenders' final returns
# A Brax contender's process: Brax's PPO on one seed (brax_curve).
BRAX_CHILD = "import sys; from experiments.time_to_safe import brax_curve; sys.exit(brax_curve(*sys.argv[1:]))"


def has_goal(curve: dict) -> bool:
    """Whether a curve records a goal reach rate (NaN throughout on a task without a goal)."""
    import numpy as np

    return not bool(np.all(np.isnan(np.asarray(curve["eval_goal_reach_rate"], np.float64))))


def bar_met(curve: dict, return_bar: float | None, safe: bool = True, goal: bool | None = None):
    """(seeds, K) booleans: whether each seed's evaluation k meets the bar.

    curve: arrays (seeds, K) in evaluation order: "eval_return_mean", "eval_violation" (0 exactly
    when no evaluation step of that seed violated: our runs' eval_violation_rate, Brax's mean
    episode cost), "eval_goal_reach_rate" (NaN on a task without a goal).
    safe=True, the time-to-safe bar: no evaluation violation and, on a task with a goal, goal
    reach >= REACH_BAR; on a task without one, eval return >= return_bar instead of the reach.
    safe=False: eval return >= return_bar alone (the same return, safe or not). NaN never meets it.
    goal: whether the task has a goal (default: whether this curve records a reach rate).
    """
    import numpy as np

    goal = has_goal(curve) if goal is None else goal
    ret = np.asarray(curve["eval_return_mean"], np.float64)
    if return_bar is None and not (safe and goal):
        raise ValueError("a bar on the return needs return_bar")
    if not safe:
        return ret >= return_bar
    ok = np.asarray(curve["eval_violation"], np.float64) == 0
    if goal:
        return ok & (np.asarray(curve["eval_goal_reach_rate"], np.float64) >= REACH_BAR)
    return ok & (ret >= return_bar)


def first_at_bar(curve: dict, return_bar: float | None, safe: bool = True, goal: bool | None = None) -> dict:
    """The first evaluation meeting the bar (`bar_met`) on every seed at once, and on each seed.

    curve: as for bar_met, with "process_s" (seconds since the process that trained the seed
    started) and "env_steps". Returns {"all_seeds": AT or None, "per_seed": [AT or None, ...]},
    None where no evaluation meets it ("never"), AT = {"eval_index", "process_s", "env_steps"};
    all_seeds' process_s is the latest over the seeds at that evaluation (the seeds of one of
    our runs share a process and a clock; Brax's PPO trains one seed per process).
    """
    import numpy as np

    met = bar_met(curve, return_bar, safe, goal)
    t = np.asarray(curve["process_s"], np.float64)
    x = np.asarray(curve["env_steps"], np.float64)

    def at(k, seeds):
        return {"eval_index": int(k), "process_s": float(np.max(t[seeds, k])), "env_steps": int(np.max(x[seeds, k]))}

    per_seed = []
    for i in range(met.shape[0]):
        hit = np.flatnonzero(met[i])
        per_seed.append(at(hit[0], [i]) if hit.size else None)
    every = np.flatnonzero(met.all(axis=0))
    return {"all_seeds": at(every[0], slice(None)) if every.size else None, "per_seed": per_seed}


def return_bar(curves: dict[str, dict]) -> float:
    """metrics.common_bar (RETURN_FRACTION) of each contender's final return (its last
    evaluation, mean over seeds)."""
    import numpy as np

    from nblc_jax.metrics import common_bar

    finals = {k: float(np.nanmean(np.asarray(c["eval_return_mean"], np.float64)[:, -1])) for k, c in curves.items()}
    return common_bar(finals, RETURN_FRACTION)


def brax_args(cfg) -> dict:
    """Brax's `ppo.train` arguments for our config `cfg` (ours_config's inverse): per iteration
    num_envs envs step unroll_length times, the batch is split into num_minibatches and seen
    num_epochs times; the same losses' coefficients, episode length and evaluation size, the
    policy's mean evaluated. Brax masks truncated steps out of its advantages where we bootstrap
    them, and keeps its learning rate constant (our lr_end_fraction is 1 by default)."""
    from experiments.run import UsageError

    if cfg.num_envs % cfg.num_minibatches:
        raise UsageError(f"{BRAX_PPO}: num_envs={cfg.num_envs} is not divisible by num_minibatches="
                         f"{cfg.num_minibatches} (Brax splits the batch by whole envs)")
    return dict(
        num_envs=cfg.num_envs, batch_size=cfg.num_envs // cfg.num_minibatches, unroll_length=cfg.unroll_length,
        num_minibatches=cfg.num_minibatches, num_updates_per_batch=cfg.num_epochs, learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_coef, discounting=cfg.gamma, reward_scaling=cfg.reward_scaling,
        clipping_epsilon=cfg.clip_eps, gae_lambda=cfg.gae_lambda, normalize_observations=cfg.normalize_observations,
        max_grad_norm=cfg.max_grad_norm, normalize_advantage=cfg.normalize_advantage,
        vf_loss_coefficient=cfg.value_coef, episode_length=cfg.episode_length,
        num_eval_envs=cfg.num_eval_envs, deterministic_eval=True,
    )


def brax_curve(env_name: str, values: str, seed: str, out: str) -> int:
    """Brax's PPO trainer on one seed, in a fresh process (`bench time-to-safe`'s Brax contender):
    our `ppo` config for the task (its defaults, then the JSON object `values`) as Brax's
    arguments (`brax_args`), compiled afresh (no persistent cache). Writes to `out` after every
    evaluation {"train_start_s", "rows": [{"process_s", "env_steps", "eval_return_mean",
    "eval_violation" (the mean episode cost), "eval_goal_reach_rate"}]}, times from process start."""
    from experiments.run import process_age, write_json
    from nblc_jax.compat import patch_jax_for_brax
    from nblc_jax.config import Config
    from nblc_jax.xla_options import use_compilation_cache

    use_compilation_cache(None)  # as the runs' --no-compile-cache: compile everything afresh
    patch_jax_for_brax()
    import flax.linen as nn
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    import envs
    cfg = Config.from_dict({**envs.default_overrides(env_name), **json.loads(values), "algo": "ppo"})
    env = envs.make(env_name)
    factory = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=cfg.policy_hidden,
                                value_hidden_layer_sizes=cfg.value_hidden, activation=getattr(nn, cfg.activation))
    result = {"train_start_s": process_age(), "rows": []}

    def progress(step, m):
        reach = m.get("eval/episode_reached")  # the share of episodes that reached the goal (it ends them)
        result["rows"].append({
            "process_s": process_age(), "env_steps": int(step), "eval_return_mean": float(m["eval/episode_reward"]),
            "eval_violation": float(m.get("eval/episode_cost", math.nan)),
            "eval_goal_reach_rate": None if reach is None else float(reach)})
        write_json(out, result, indent=None)

    brax_ppo.train(environment=env, num_timesteps=cfg.env_steps_per_seed, num_evals=cfg.num_evals + 1,
                   seed=int(seed), network_factory=factory, progress_fn=progress, **brax_args(cfg))
    return 0


def _last_line(text: str) -> str:
    """A failed process's message: its last exception line (JAX prints a notice after it), else
    its last line."""
    import re

    lines = [line for line in text.strip().splitlines() if line.strip()]
    errors = [line for line in lines if re.match(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt)\b", line)]
    return (errors or lines or [""])[-1][:300]


def _time_ours(task: str, label: str, args, out: str) -> dict:
    """One of our algorithms through `experiments.run` in a fresh process, compile cache off."""
    from experiments.plots import read_curves

    algo, *sets = label.split("@")
    cmd = [sys.executable, "-m", "experiments.run", f"--env={task}", f"--algo={algo}", f"--out={out}", "--quiet",
           "--no-compile-cache"]
    cmd += [f"--seeds={args.seeds}"] if args.seeds else []
    cmd += [f"--total-steps={args.total_steps}"] if args.total_steps else []
    cmd += ["--set", f"num_evals={args.num_evals}"] if args.num_evals else []
    for item in sets:
        cmd += ["--set", item]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=args.child_env)
    total = time.perf_counter() - t0
    if res.returncode != 0:
        return {"error": f"exit {res.returncode}: {_last_line(res.stderr)}", "total_wall_s": total, "command": cmd}
    with open(os.path.join(out, "summary.json")) as f:
        summary = json.load(f)
    c = read_curves(os.path.join(out, "curves.csv"))
    curve = {"process_s": c["process_s"], "env_steps": c["env_steps"], "eval_return_mean": c["eval_return_mean"],
             "eval_violation": c["eval_violation_rate"], "eval_goal_reach_rate": c["eval_goal_reach_rate"]}
    return {"curve": curve, "compile_s": summary["compile_s"], "run_wall_s": summary["wall_s"], "total_wall_s": total,
            "seeds": summary["seeds"], "command": cmd}


def _time_brax(task: str, label: str, args, out: str) -> dict:
    """Brax's PPO, one fresh process per seed (`brax_curve`), one after the other."""
    import numpy as np

    from experiments.run import DEFAULT_SEEDS, parse_set

    _, *sets = label.split("@")
    values = parse_set(sets)
    if args.total_steps:
        values["total_env_steps"] = args.total_steps
    if args.num_evals:
        values["num_evals"] = args.num_evals
    os.makedirs(out, exist_ok=True)
    seeds, compile_s, total = [], [], []
    for i in range(args.seeds or DEFAULT_SEEDS):
        path = os.path.join(out, f"seed{i}.json")
        cmd = [sys.executable, "-c", BRAX_CHILD, task, json.dumps(values), str(i), path]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, env=args.child_env)
        total.append(time.perf_counter() - t0)
        if res.returncode != 0:
            return {"error": f"seed {i}: exit {res.returncode}: {_last_line(res.stderr)}", "total_wall_s": sum(total),
                    "command": cmd}
        with open(path) as f:
            r = json.load(f)
        seeds.append(r["rows"])
        t = [row["process_s"] for row in r["rows"]]
        # Brax compiles inside its loop (its first two epochs ran far slower than the rest on
        # the CPU): an estimate, its train() less every epoch at the pace of the fastest one.
        fastest = min(b - a for a, b in zip(t[1:], t[2:])) if len(t) > 2 else None
        compile_s.append(None if fastest is None else t[-1] - r["train_start_s"] - (len(t) - 1) * fastest)
    if len({len(rows) for rows in seeds}) != 1:
        return {"error": f"the seeds ran {sorted({len(rows) for rows in seeds})} evaluations", "total_wall_s": sum(total)}
    curve = {k: np.array([[np.nan if row[k] is None else row[k] for row in rows] for rows in seeds], np.float64)
             for k in ("process_s", "env_steps", "eval_return_mean", "eval_violation", "eval_goal_reach_rate")}
    return {"curve": curve, "compile_s": compile_s, "total_wall_s": sum(total), "total_wall_s_per_seed": total,
            "seeds": len(seeds), "command": cmd[:3] + ["TASK", "VALUES", "SEED", "OUT"]}


def _score(contenders: dict[str, dict]) -> dict:
    """The bar for one task over its contenders' curves, and each one's first evaluation at it."""
    import numpy as np

    curves = {k: r["curve"] for k, r in contenders.items() if "curve" in r}
    goal = any(has_goal(c) for c in curves.values())
    bar = return_bar(curves) if curves else None
    for k, c in curves.items():
        contenders[k]["to_safe"] = first_at_bar(c, bar, safe=True, goal=goal)
        contenders[k]["to_return_bar"] = first_at_bar(c, bar, safe=False)
        contenders[k]["final_return"] = float(np.nanmean(np.asarray(c["eval_return_mean"], np.float64)[:, -1]))
        contenders[k]["curve"] = {key: [[None if math.isnan(v) else v for v in row] for row in np.asarray(a, np.float64).tolist()]
                                  for key, a in c.items()}
    return {"goal": goal, "return_bar": bar, "contenders": contenders}


def _seconds(at) -> str:
    return "never" if at is None else f"{at['process_s']:.1f}"


def print_time_to_safe(task: str, scored: dict) -> None:
    bar = scored["return_bar"]
    cond = (f"goal reach >= {REACH_BAR}" if scored["goal"] else f"eval return >= {bar:.2f}") + " and no evaluation violation"
    print(f"\ntime-to-safe on {task} ({cond}; seconds from process start; return bar {bar:.2f}):" if bar is not None
          else f"\ntime-to-safe on {task}: no contender finished")
    w = max([12, *(len(k) + 2 for k in scored["contenders"])])
    print(f"{'contender':<{w}}{'to safe, all seeds':>19}{'env steps':>12}  {'per seed':<26}{'to return bar':>14}"
          f"{'compile':>9}{'total wall':>12}")
    for label, r in scored["contenders"].items():
        if "error" in r:
            print(f"{label:<{w}}error: {r['error']}")
            continue
        safe = r["to_safe"]
        steps = "-" if safe["all_seeds"] is None else f"{safe['all_seeds']['env_steps']:,}"
        per = ", ".join(_seconds(a) for a in safe["per_seed"])
        comp = r["compile_s"] if not isinstance(r["compile_s"], list) else statistics.median(
            [c for c in r["compile_s"] if c is not None] or [math.nan])
        print(f"{label:<{w}}{_seconds(safe['all_seeds']):>19}{steps:>12}  {per[:25]:<26}"
              f"{_seconds(r['to_return_bar']['all_seeds']):>14}{comp:>9.1f}{r['total_wall_s']:>12.1f}")


def bench_time_to_safe(args) -> dict:
    """Per task (--env, a comma list) and contender (--algos): a fresh process trains it (ours
    through `experiments.run --no-compile-cache`, Brax's PPO through `brax_curve`, one process per
    seed), one contender at a time, and the first evaluation meeting the bar is read from its
    curve: seconds from process start (curves.csv's process_s), env steps, compile and total wall."""
    import copy
    import shutil

    from experiments.run import write_json

    root = tempfile.mkdtemp(prefix="nblc-time-to-safe-")
    machine, tasks = _machine_of(args.child_env), {}

    def result(partial=None):
        return {"suite": "time-to-safe", "tasks": tasks, **({"partial": partial} if partial else {}),
                "bar": {"reach": REACH_BAR, "return_fraction": RETURN_FRACTION, "violations": 0,
                        "on": "every seed at one evaluation (all_seeds); each seed alone (per_seed)"},
                "compile_cache": "off: our runs with --no-compile-cache, Brax's with jax_compilation_cache_dir None",
                "machine": machine}

    try:
        for task in args.env.split(","):
            contenders = {}
            for label in args.algos.split(","):
                print(f"{task} / {label}: training in a fresh process ...", flush=True)
                out = os.path.join(root, task.replace(":", "_").replace("/", "_"), label.replace("/", "_"))
                timed = _time_brax if label.split("@")[0] == BRAX_PPO else _time_ours
                contenders[label] = timed(task, label, args, out)
                if "error" in contenders[label]:
                    print(f"  error: {contenders[label]['error']}", flush=True)
                # What is measured so far survives an interrupted suite: the task scored over the
                # contenders done (its return bar may move when the rest are in).
                if args.out:
                    write_json(args.out, {**result(f"{task}: {', '.join(contenders)} of {args.algos}"),
                                          "tasks": {**tasks, task: _score(copy.deepcopy(contenders))}})
            tasks[task] = _score(contenders)
            print_time_to_safe(task, tasks[task])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return result()


def _machine_of(env: dict) -> dict:
    """machine() as the contenders' processes see it (this one keeps off the accelerator)."""
    code = "import json; from experiments.bench import machine; print(json.dumps(machine()))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        return {"error": _last_line(res.stderr)}
    return json.loads(res.stdout.strip().splitlines()[-1])
