"""Checks the barrier's pretraining per seed, before any training: what the pretrained h certifies.

    python -m experiments.certcheck --env=unicycle [--algo=nblc] [--seeds=10] [--seed=0]
        [--test-states=2048] [--set KEY=VALUE ...]

For each seed (keys as in `experiments.run`: seed i uses split(PRNGKey(seed), seeds)[i]) it runs
the trainer's `init`, vmapped over seeds as a run does (so the barrier is the one that run's
filter starts with), then labels `--test-states` uniform states of the env's certificate domain
with the env's model (`certificates.labels`) and prints, per seed:

    certified  = fraction of the states labelled safe on which h > 0
    false_safe = fraction of the states labelled unsafe on which h > 0
    redraws    = how often `init` drew the barrier again because it came out dead

A seed that certifies less than half of its safe states is marked DEAD: its filter would fall
back to the backup action almost everywhere. `init` itself checks this on its domain buffer and
draws a dead barrier again (at most `trainer.MAX_REDRAWS` times), so a DEAD seed here is one that
stayed dead after every redraw, or one that the test states judge differently. Exit codes: 0
(also with dead seeds: this reports), 2 bad input.
"""

from __future__ import annotations

import sys
from typing import Sequence


def check(env, config, keys, test_states: int) -> list[dict[str, float]]:
    """Per-seed {"certified", "false_safe", "redraws"} of the barrier `init` pretrains (and draws
    again while dead), for keys (S, 2)."""
    import jax
    import jax.numpy as jnp

    from nblc_jax import sharding
    from nblc_jax.certificates import make_certificates
    from nblc_jax.param_keys import BARRIER
    from nblc_jax.trainer import SEED_AXES, make_trainer
    from nblc_jax.xla_options import jit

    trainer = make_trainer(config, env)
    init = sharding.seed_vmap(trainer.init, mesh=None, out_axes=SEED_AXES)
    ts = jit(init)(keys)  # as a run compiles it
    certs = make_certificates(env, config)
    low, high = env.cert_domain
    states = jax.random.uniform(jax.random.PRNGKey(123), (test_states, low.shape[0]), minval=low, maxval=high)
    unsafe, safe, _ = certs.labels(states)

    @jax.jit
    @jax.vmap
    def rates(params):
        positive = (jax.vmap(certs.barrier(params))(states) > 0).astype(jnp.float32)
        frac = lambda mask: jnp.sum(positive * mask) / jnp.maximum(jnp.sum(mask), 1.0)  # noqa: E731
        return frac(safe), frac(unsafe)

    certified, false_safe = jax.device_get(rates(ts.params[BARRIER]))
    redraws = jax.device_get(ts.totals.barrier_redraws)
    return [
        {"certified": float(c), "false_safe": float(f), "redraws": int(r)}
        for c, f, r in zip(certified, false_safe, redraws)
    ]


def build_parser():
    from experiments.run import DEFAULT_ALGO, Parser

    p = Parser(prog="python -m experiments.certcheck", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="unicycle")
    p.add_argument("--algo", default=DEFAULT_ALGO, help="an algorithm with a learned barrier")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-states", type=int, default=2048)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from experiments.run import UsageError, check_counts, parse_set

    try:  # the flags first, before jax is imported
        args = build_parser().parse_args(argv)
        check_counts(args, ("seeds", "test_states"))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import envs
    from nblc_jax.certificates import DEAD_BELOW, make_certificates
    from nblc_jax.config import Config, ConfigError

    try:
        config = Config.from_dict({**envs.default_overrides(args.env), "algo": args.algo, **parse_set(args.set)})
        if not config.spec.learns_barrier:
            raise UsageError(f"--algo={args.algo} learns no barrier; use nblc or one of its ablations with a barrier")
        env = envs.make_from_spec(args.env, {})
        envs.check_compatible(env, config.spec, args.env, config.cert_source, config.motion, config.backup_guard)
        from nblc_jax.experience import cert_source

        if cert_source(config, env) != "model":
            raise UsageError(f"env {args.env} has no model to label states with: its barrier is learned "
                             "from experience during training, with no pretraining to check")
    except (UsageError, ConfigError, envs.EnvError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import jax

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.seeds)
    rows = check(env, config, keys, args.test_states)
    horizon = make_certificates(env, config).label_horizon
    print(f"{args.env} / {args.algo}: barrier after {config.cert_pretrain_steps} pretraining steps, "
          f"labels over {horizon} steps, {args.test_states} test states")
    for i, r in enumerate(rows):
        flag = "  DEAD" if r["certified"] < DEAD_BELOW else ""
        print(f"seed {i}: certified {r['certified']:.3f}  false_safe {r['false_safe']:.3f}  "
              f"redraws {r['redraws']}{flag}")
    dead = sum(r["certified"] < DEAD_BELOW for r in rows)
    print(f"{dead} of {len(rows)} seeds dead (certify < {DEAD_BELOW:.0%} of the safe states)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
