"""Train several algorithms on one env and compare them on the paper's six metrics.

    python -m experiments.compare --env=unicycle [--algos=nblc,lyapunov_ppo,ppo] [--ablations]
        [--seeds=N] [--total-steps=N] [--num-envs=N] [--set KEY=VALUE ...] [--out=DIR]

Each algorithm trains as `experiments.run` would (seeds vmapped) into DIR/ALGO/. Then DIR gets
results.md and results.csv (each metric as mean +- std over seeds with a 95% t-interval; the
steps to the common bar, and to the safe bar where no evaluation episode violates, as the mean
over the seeds that reach it and how many of how many; docs/metrics.md) and
figures equivalent to the paper's: fig4_reward, fig5_violation, fig6_safety_rate,
fig7_stability, fig8_convergence, fig9_reward_to_constraint (one line per algorithm, a min-max
band over seeds), and with --ablations fig10_ablation_reward, fig11_ablation_violation.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time

import numpy as np

ABLATIONS = ("nblc_no_barrier", "nblc_no_lyapunov", "nblc_no_clip")
METRICS = [  # (key in per_seed, column title, format)
    ("eval_return", "cumulative reward (eval return)", "{:.2f}"),
    ("train_violation_rate", "constraint violation (train, per step)", "{:.5f}"),
    ("train_safety_rate", "safety rate (train)", "{:.5f}"),
    ("training_stability", "training stability", "{:.3f}"),
    ("convergence_steps", "convergence (env steps)", "{:,.0f}"),
    ("reward_to_constraint", "reward-to-constraint ratio", "{:.2f}"),
    ("eval_violation_rate", "eval violation (per step)", "{:.5f}"),
    ("eval_goal_reach_rate", "goal reach rate", "{:.3f}"),
    ("intervention_rate", "filter intervention rate", "{:.3f}"),
]
BAR_FRACTION, REACH_BAR = 0.9, 0.95  # common bar: 0.9 x best final mean return; reach >= 0.95 on goal tasks
# Two-sided 95% Student t quantiles by degrees of freedom.
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
        9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}


def t95(dof: int) -> float:
    if dof < 1:
        return float("nan")
    key = max(k for k in _T95 if k <= dof)
    return _T95[key] if dof <= 30 else 1.96


def interval(values) -> dict:
    """mean, std (ddof 1) and the 95% t-interval of the mean over seeds."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "ci_low": None, "ci_high": None, "n": 0}
    mean = float(v.mean())
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    half = t95(v.size - 1) * std / math.sqrt(v.size) if v.size > 1 else float("nan")
    return {"mean": mean, "std": std, "ci_low": mean - half, "ci_high": mean + half, "n": int(v.size)}


def steps_to_common_bar(curves: dict[str, dict]) -> tuple[float, bool, dict[str, list], dict[str, list]]:
    """The common bar over `curves` (algo -> read_curves), whether it has a reach condition, and
    each algo's per-seed metrics.steps_to_threshold to it and to the safe bar (None for a seed
    that never reaches it).

    bar = metrics.common_bar of each algo's last curve evaluation, mean over seeds; on a task with
    a goal (any eval_goal_reach_rate recorded) an evaluation must also reach the goal >= REACH_BAR.
    The safe bar is the same bar at an evaluation none of whose episodes has a violation.
    """
    from nblc_jax.metrics import common_bar, steps_to_threshold

    bar = common_bar({a: float(np.nanmean(c["eval_return_mean"][:, -1])) for a, c in curves.items()}, BAR_FRACTION)
    goal = any(not np.all(np.isnan(c["eval_goal_reach_rate"])) for c in curves.values())

    def per_seed(c, safe):
        return [steps_to_threshold(x, r, bar, rho if goal else None, REACH_BAR, v if safe else None)
                for x, r, rho, v in zip(c["env_steps"], c["eval_return_mean"], c["eval_goal_reach_rate"],
                                        c["eval_episodes_with_violation"])]

    steps = {a: per_seed(c, False) for a, c in curves.items()}
    safe_steps = {a: per_seed(c, True) for a, c in curves.items()}
    return bar, goal, steps, safe_steps


def table(summaries: dict[str, dict], common: tuple[float, bool, dict, dict] | None = None) -> tuple[list[dict], str]:
    """Rows (algo, metric, stats) and a Markdown table of `summaries` (algo -> summary.json);
    `common` (steps_to_common_bar's result) adds the rows of the common and the safe bar after
    convergence."""
    rows, md = [], []
    header = "| metric | " + " | ".join(summaries) + " |"
    md += [header, "|" + "---|" * (len(summaries) + 1)]
    for key, title, fmt in METRICS:
        cells = []
        for algo, s in summaries.items():
            stats = interval([p.get(key) for p in s["per_seed"]])
            rows.append({"algo": algo, "metric": key, **stats, "seeds": len(s["per_seed"])})
            if stats["mean"] is None:
                cells.append("n/a")
                continue
            ci = "" if math.isnan(stats["ci_low"]) else f" [{fmt.format(stats['ci_low'])}, {fmt.format(stats['ci_high'])}]"
            cells.append(f"{fmt.format(stats['mean'])} +- {fmt.format(stats['std'])}{ci}")
        md.append(f"| {title} | " + " | ".join(cells) + " |")
        if key == "convergence_steps" and common is not None:
            bar, goal, steps, safe_steps = common
            cond = f"eval return >= {bar:.2f}" + (f", goal reach >= {REACH_BAR}" if goal else "")
            for metric, per_algo, title in (
                ("steps_to_common_bar", steps, f"steps to common bar ({cond}; mean over seeds reaching it)"),
                ("steps_to_safe_bar", safe_steps, "steps to the safe bar (the same, with no evaluation episode violating)"),
            ):
                cells = []
                for algo in summaries:
                    # Stats over the seeds that reach the bar only; "n" counts them, "seeds" all seeds.
                    stats = interval(per_algo[algo])
                    rows.append({"algo": algo, "metric": metric, **stats, "seeds": len(per_algo[algo])})
                    mean = "never" if stats["mean"] is None else f"{stats['mean']:,.0f}"
                    cells.append(f"{mean} ({stats['n']}/{len(per_algo[algo])})")
                md.append(f"| {title} | " + " | ".join(cells) + " |")
            rows += [{"algo": algo, "metric": "common_bar", "mean": bar, "seeds": len(steps[algo])} for algo in summaries]
    return rows, "\n".join(md)


def figures(out: str, runs: dict[str, str], ablations: bool) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.plots import band, read_curves
    from nblc_jax.metrics import training_stability

    curves = {a: read_curves(os.path.join(d, "curves.csv")) for a, d in runs.items()}
    best = max(np.nanmean(c["eval_return_mean"][:, -1]) for c in curves.values())

    def stability_curve(c):
        r = c["eval_return_mean"]
        return np.array([[training_stability(row[: k + 1]) for k in range(row.size)] for row in r])

    def convergence_curve(c):
        r = c["eval_return_mean"]
        r0 = r[:, :1]
        return np.clip((r - r0) / max(best - np.nanmean(r0), 1e-9), 0.0, 1.0)

    panels = [
        ("fig4_reward", "evaluation return", lambda c: c["eval_return_mean"]),
        ("fig5_violation", "training violation rate (per step)", lambda c: c["train_violation_rate"]),
        ("fig6_safety_rate", "training safety rate", lambda c: 1.0 - c["train_violation_rate"]),
        ("fig7_stability", "training stability so far", stability_curve),
        ("fig8_convergence", "normalised convergence (return gain / best gain)", convergence_curve),
        ("fig9_reward_to_constraint", "reward-to-constraint ratio (eval)", lambda c: c["eval_reward_to_constraint"]),
    ]
    if ablations:
        panels += [
            ("fig10_ablation_reward", "evaluation return", lambda c: c["eval_return_mean"]),
            ("fig11_ablation_violation", "training violation rate (per step)", lambda c: c["train_violation_rate"]),
        ]
    written = []
    for name, label, fn in panels:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        chosen = curves
        if name.startswith("fig10") or name.startswith("fig11"):
            chosen = {a: c for a, c in curves.items() if a == "nblc" or a in ABLATIONS}
        for algo, c in chosen.items():
            band(ax, c["env_steps"], fn(c), label=algo)
        ax.set_xlabel("env steps per seed")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
        n_seeds = next(iter(curves.values()))["env_steps"].shape[0]
        ax.set_title(f"{name.split('_', 1)[1].replace('_', ' ')} ({n_seeds} seeds: mean, min-max band)")
        fig.tight_layout()
        path = os.path.join(out, name + ".png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def build_parser():
    from experiments.run import Parser, add_autotune_flag, add_cache_flags

    p = Parser(prog="python -m experiments.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="unicycle")
    p.add_argument("--cost-only", action="store_true", help="hide the env's model (envs.cost_only)")
    p.add_argument("--algos", default="nblc,lyapunov_ppo,ppo")
    p.add_argument("--ablations", action="store_true", help=f"add {', '.join(ABLATIONS)}")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--total-steps", type=int, default=None)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=None)
    p.add_argument("--quiet", action="store_true")
    add_cache_flags(p)
    add_autotune_flag(p)
    return p


def main(argv=None) -> int:
    from experiments.run import UsageError, autotune_level, check_counts, parse_set, set_up_cache, writable_dir

    try:  # the flags first, before jax is imported
        args = build_parser().parse_args(argv)
        check_counts(args, ("seeds", "total_steps", "num_envs"))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    level = autotune_level(args)  # before anything starts a backend
    import envs
    from nblc_jax.algos import ALGOS
    from nblc_jax.config import Config, ConfigError
    from nblc_jax.trainer import effective_spec

    try:
        algos = [a for a in args.algos.split(",") if a]
        if args.ablations:
            algos += [a for a in ABLATIONS if a not in algos]
        unknown = [a for a in algos if a not in ALGOS]
        if unknown or not algos:
            raise UsageError(f"unknown algo {(unknown or [args.algos])[0]!r}; choose from: {', '.join(ALGOS)}")
        env = envs.make(args.env)
        if args.cost_only:
            env = envs.cost_only(env)
        base = {**envs.default_overrides(args.env, args.cost_only), **parse_set(args.set)}
        if args.total_steps is not None:
            base["total_env_steps"] = args.total_steps
        if args.num_envs is not None:
            base["num_envs"] = args.num_envs
        configs = {a: Config.from_dict({**base, "algo": a}) for a in algos}
        for a, c in configs.items():
            envs.check_compatible(env, effective_spec(c, env), args.env, c.cert_source, c.motion, c.backup_guard)
        out = args.out or os.path.join("runs", f"compare-{args.env.replace(':', '_')}-{time.strftime('%Y%m%d-%H%M%S')}")
        writable_dir(out, "--out")
        set_up_cache(args)
    except (UsageError, ConfigError, envs.EnvError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from experiments.runner import Run

    t0 = time.perf_counter()
    runs = {}
    for algo, cfg in configs.items():
        run_dir = os.path.join(out, algo)
        meta = {"env": args.env, "env_kwargs": {}, "seeds": args.seeds, "seed": args.seed,
                "out": run_dir, "checkpoint_every": cfg.num_evals, "cost_only": args.cost_only,
                "xla_gpu_autotune_level": level}
        print(f"== {algo}", flush=True)
        resume = os.path.exists(os.path.join(run_dir, "summary.json"))
        if resume:
            print(f"   {run_dir} already complete; reusing it", flush=True)
        else:
            rc = Run(env, cfg, meta, quiet=args.quiet).execute()
            if rc != 0:
                return rc
        runs[algo] = run_dir
    wall = time.perf_counter() - t0
    summaries = {a: json.load(open(os.path.join(d, "summary.json"))) for a, d in runs.items()}
    from experiments.plots import read_curves

    common = steps_to_common_bar({a: read_curves(os.path.join(d, "curves.csv")) for a, d in runs.items()})
    rows, md = table(summaries, common)
    with open(os.path.join(out, "results.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["algo", "metric", "mean", "std", "ci_low", "ci_high", "n", "seeds"])
        w.writeheader()
        w.writerows(rows)
    figs = figures(out, runs, args.ablations)
    steps = next(iter(configs.values())).env_steps_per_seed
    walls = ", ".join(f"{a} {summaries[a]['wall_s']:.0f} s" for a in algos)
    head = (f"# {args.env}: {', '.join(algos)}\n\n{args.seeds} seeds, {steps:,} env steps per seed; "
            f"mean +- std over seeds [95% t-interval of the mean]. Wall time per run, from its "
            f"summary.json (a reused run's is its own): {walls}.\n\n")
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write(head + md + "\n\n" + "\n".join(f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figs) + "\n")
    print(head + md)
    print(f"\nwrote {out}/results.md, results.csv and {len(figs)} figures in {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
