"""Evaluate a trained run from its checkpoint, and draw it for planar tasks.

    python -m experiments.evaluate DIR [--episodes=N] [--seed=I] [--out=PNG]

Prints the evaluation metrics over N episodes per seed (deterministic policy, filter on), of the
parameters the run reports (each seed's best evaluation's, with `keep_best`). For an
env with `draw_layout` and `planar_state` it also draws, for seed I: the hazards, the learned
barrier's zero level set h = 0 (at rest and at speed) against the true boundary, level sets of
the learned Lyapunov function, and evaluation trajectories with the filter's interventions
marked. Default picture: DIR/evaluation.png.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nblc_jax.param_keys import BARRIER, LYAPUNOV


def trajectories(trainer, env, inner, ts, key, n: int, length: int):
    """n deterministic episodes: states (length, n, n_state) of the `inner` env (the one behind
    `envs.cost_only`, or env itself), intervened (length, n), alive (length, n)."""
    state = jax.vmap(env.reset)(jax.random.split(key, n))

    def step(carry, _):
        state, alive = carry
        st = trainer.env_step(ts, state, None)
        nxt = st.next_state
        s = jax.vmap(inner.cert_state)(state)
        return (nxt, alive * (1.0 - nxt.done)), (s, st.action.filter_info["intervened"], alive)

    _, out = jax.lax.scan(step, (state, jnp.ones(n)), None, length=length)
    return jax.device_get(out)


def draw(path, env, trainer, certs, ts, traj, title, barrier=None):
    """The picture of the module docstring; `barrier` (s -> h) overrides certs.barrier."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S, intervened, alive = traj
    lo, hi = -3.5, 3.5
    xs = np.linspace(lo, hi, 161)
    X, Y = np.meshgrid(xs, xs)
    grid = jnp.stack([X.ravel(), Y.ravel()], -1)
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    env.draw_layout(ax)
    true = np.asarray(jax.vmap(lambda xy: env.constraint(env.planar_state(xy)))(grid)).reshape(X.shape)
    ax.contour(X, Y, true, levels=[0.0], colors="tab:red", linewidths=1.5)
    handles = [plt.Line2D([], [], color="tab:red", label="true boundary d = 0")]
    if BARRIER in ts.params:
        for speed, style in ((0.0, "-"), (1.5, "--")):
            h = barrier if barrier is not None else certs.barrier(ts.params[BARRIER])
            H = np.asarray(jax.vmap(lambda xy: h(env.planar_state(xy, speed=speed)))(grid)).reshape(X.shape)
            ax.contour(X, Y, H, levels=[0.0], colors="tab:blue", linestyles=style, linewidths=1.2)
            handles.append(plt.Line2D([], [], color="tab:blue", ls=style,
                                      label=f"learned h = 0, speed {speed} heading pi/4"))
    if LYAPUNOV in ts.params and certs is not None:
        goal = env.goal_state(env.reset(jax.random.PRNGKey(0)))
        V = certs.lyapunov(ts.params[LYAPUNOV], goal)
        Vg = np.asarray(jax.vmap(lambda xy: V(env.planar_state(xy)))(grid)).reshape(X.shape)
        ax.contour(X, Y, Vg, levels=np.quantile(Vg, [0.05, 0.15, 0.3, 0.5, 0.7]), colors="tab:gray",
                   linewidths=0.6, alpha=0.7)
        handles.append(plt.Line2D([], [], color="tab:gray", lw=0.6, label="learned V level sets"))
    for e in range(S.shape[1]):
        live = alive[:, e] > 0
        ax.plot(S[live, e, 0], S[live, e, 1], lw=1.0, color="black", alpha=0.7)
        hit = live & (intervened[:, e] > 0)
        ax.scatter(S[hit, e, 0], S[hit, e, 1], s=6, color="tab:orange", zorder=3)
    handles += [plt.Line2D([], [], color="black", label="trajectories"),
                plt.Line2D([], [], color="tab:orange", marker=".", ls="", label="filter intervened")]
    ax.legend(handles=handles, loc="lower right", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_parser():
    from experiments.run import Parser

    p = Parser(prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=256, help="evaluation episodes per seed")
    p.add_argument("--seed", type=int, default=0, help="which seed to draw")
    p.add_argument("--out", default=None, help="the picture's file (default RUN_DIR/evaluation.png)")
    return p


def main(argv=None) -> int:
    from experiments.run import UsageError

    try:  # the flags first, before the env and the checkpoint are read
        args = build_parser().parse_args(argv)
        if args.episodes < 1:
            raise UsageError(f"--episodes={args.episodes}: must be >= 1")
        if args.seed < 0:
            raise UsageError(f"--seed={args.seed}: must be >= 0")
        if args.out is not None and os.path.isdir(args.out):
            raise UsageError(f"--out {args.out}: is a directory; give the picture's file name")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import envs
    from nblc_jax import metrics as M
    from nblc_jax.certificates import make_certificates
    from nblc_jax.experience import cert_source, make_experience_certificates
    from nblc_jax.checkpoint import Checkpointer
    from nblc_jax.config import Config, ConfigError, load_json_object
    from nblc_jax.protocol import EnvProtocol, reports_goal
    from nblc_jax.trainer import SEED_AXES, make_trainer
    from nblc_jax.xla_options import jit

    try:
        if not os.path.exists(os.path.join(args.run_dir, "run.json")):
            raise UsageError(f"{args.run_dir}: no run.json there (not a run directory)")
        meta = load_json_object(os.path.join(args.run_dir, "run.json"))
        config = Config.from_saved(os.path.join(args.run_dir, "config.json"))
        inner = envs.make_from_spec(meta["env"], meta.get("env_kwargs") or {})
        env = envs.cost_only(inner) if meta.get("cost_only") else inner
        ckpt = Checkpointer(os.path.join(args.run_dir, "checkpoints"))
        if ckpt.latest_step() is None:
            raise UsageError(f"{args.run_dir} has no checkpoint yet")
        if args.seed >= int(meta["seeds"]):  # (>= 0 checked with the flags)
            raise UsageError(f"--seed={args.seed}: the run has seeds 0..{int(meta['seeds']) - 1}")
    except (UsageError, ConfigError, envs.EnvError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    trainer = make_trainer(config, env)
    keys = jax.random.split(jax.random.PRNGKey(int(meta["seed"])), int(meta["seeds"]))
    like = jax.eval_shape(jax.vmap(trainer.init, out_axes=SEED_AXES), keys)
    ts, extra = ckpt.restore(jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), like))
    ckpt.close()
    chosen = None if ts.best is None else [int(x) for x in np.asarray(ts.best.env_steps).reshape(-1)]
    ts = trainer.selected(ts)  # the policy the run reports: its best evaluation's, with keep_best
    evaluate = jit(jax.vmap(trainer.evaluate, in_axes=(SEED_AXES, 0, None)), static_argnums=2)
    ev = jax.device_get(evaluate(ts, jax.vmap(lambda k: jax.random.fold_in(k, 99))(ts.key), args.episodes))
    summary = M.eval_summary(ev, reports_goal(env))
    print(json.dumps({"checkpoint": int(extra["eval_index"]), "seeds": int(meta["seeds"]),
                      **({"selected_env_steps": chosen} if chosen is not None else {}), **summary}, indent=2))
    pieces = EnvProtocol.of(inner)
    drawable = hasattr(inner, "draw_layout") and hasattr(inner, "planar_state")  # the picture's own members
    if drawable and pieces.cert_state is not None and pieces.constraint is not None:
        one = jax.tree.map(lambda x: x[args.seed], ts.replace(iteration=None)).replace(iteration=ts.iteration)
        traj = trajectories(trainer, env, inner, one, jax.random.PRNGKey(7), 12, config.episode_length)
        certs, barrier = None, None
        if cert_source(config, env) == "experience" and BARRIER in one.params:
            # h sees observations: draw it at the planar states, goal at its nominal place
            xc = make_experience_certificates(env, config)
            h_o = xc.barrier(one.params[BARRIER], one.cert_buffers.stats)
            goal = inner.reset(jax.random.PRNGKey(0)).info["goal"]
            barrier = lambda s: h_o(inner.observation_at(s, goal))  # noqa: E731
        elif BARRIER in one.params or LYAPUNOV in one.params:
            certs = make_certificates(env, config)
        path = args.out or os.path.join(args.run_dir, "evaluation.png")
        draw(path, inner, trainer, certs, one, traj, f"{meta['env']} / {config.algo}"
             f"{' (cost only)' if meta.get('cost_only') else ''}, seed {args.seed}", barrier)
        print(f"picture: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
