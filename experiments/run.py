"""Train one algorithm on one env, several seeds vmapped, with live progress and a run directory.

    python -m experiments.run --env=unicycle [--algo=nblc] [--seeds=N] [--total-steps=N]
        [--num-envs=N] [--out=DIR] [--config=FILE] [--set KEY=VALUE ...] [--resume DIR]
        [--distributed [--heartbeat-timeout=S]]

Writes to the run directory: config.json, run.json, curves.csv (one row per evaluation and
seed, appended as training goes), summary.json, curves.png, checkpoints/ (orbax), tb/
(TensorBoard). Exit codes: 0 done, 1 training diverged (NaN) or another process of a
--distributed run failed, 2 bad input, 130 interrupted.

--distributed: one of several processes of one run (jax.distributed; every process gets the same
arguments, process 0 writes the files). On one machine `python -m experiments.launch` starts them;
docs/performance.md gives the commands under SLURM and elsewhere.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Sequence

DEFAULT_ALGO = "nblc"
DEFAULT_SEEDS = 5
_IMPORTED = time.perf_counter()  # process_age's fallback where /proc is not there


def write_json(path: str, obj: Any, indent: int | None = 2) -> None:
    """obj as JSON at path, replacing the file whole or not at all (a temporary beside it,
    renamed; removed again if the write fails)."""
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=indent)
        os.replace(tmp, path)
    except OSError:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def process_age() -> float:
    """Seconds since this process started: on Linux from the kernel's start time of the process
    (/proc/self/stat, in clock ticks of 10 ms, against CLOCK_BOOTTIME), so interpreter start-up
    and every import are counted; elsewhere since this module was imported."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22 of proc(5): starttime
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start
    except (OSError, ValueError, IndexError, AttributeError):
        return time.perf_counter() - _IMPORTED


class UsageError(Exception):
    """A user mistake on the command line: reported in one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print usage and exit; we raise instead
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m experiments.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="unicycle", help="registered name, brax:NAME or module:Factory")
    p.add_argument("--env-kwargs", default=None, help="JSON object of env constructor arguments")
    p.add_argument("--cost-only", action="store_true",
                   help="hide the env's model, constraint and goal (envs.cost_only): certificates from the cost alone")
    p.add_argument("--algo", default=None, help=f"algorithm (default {DEFAULT_ALGO})")
    p.add_argument("--seeds", type=int, default=None, help=f"seeds trained at once (default {DEFAULT_SEEDS})")
    p.add_argument("--seed", type=int, default=0, help="base seed; seed i uses key split(seed)[i]")
    p.add_argument("--total-steps", type=int, default=None, help="env steps per seed")
    p.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed")
    p.add_argument("--config", default=None, help="JSON file of config values")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value (JSON literal), repeatable")
    p.add_argument("--out", default=None, help="run directory (default runs/ENV-ALGO-TIME)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--checkpoint-every", type=int, default=1, help="evaluations between checkpoints")
    p.add_argument("--quiet", action="store_true", help="no per-evaluation progress lines")
    p.add_argument("--distributed", action="store_true",
                   help="one of several processes: jax.distributed.initialize() from $JAX_COORDINATOR_ADDRESS, "
                        "$JAX_NUM_PROCESSES, $JAX_PROCESS_ID or the cluster manager (docs/performance.md)")
    p.add_argument("--heartbeat-timeout", type=int, default=None, metavar="S",
                   help="with --distributed: a process silent for S s is declared dead and the others stop "
                        "with an error (default JAX's, 100)")
    add_cache_flags(p)
    add_autotune_flag(p)
    return p


def add_autotune_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gpu-autotune", action="store_true",
                   help="let XLA's GPU autotuner pick kernels per machine: about 15%% faster training on a GPU, "
                        "but a seed's curves then differ between runs and machines (default: off, "
                        "nblc_jax.xla_options.pin_gpu_autotuner)")


def autotune_level(args) -> str:
    """XLA's GPU autotune level for this process, set before any backend starts: off ("0") unless
    --gpu-autotune, or $XLA_FLAGS sets a level of its own, which is kept."""
    from nblc_jax.xla_options import pin_gpu_autotuner

    return pin_gpu_autotuner(pin=not args.gpu_autotune)


def add_cache_flags(p: argparse.ArgumentParser) -> None:
    p = p.add_mutually_exclusive_group()
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="JAX's persistent compilation cache (default $JAX_COMPILATION_CACHE_DIR, "
                        "else ~/.cache/nblc_jax/jax): a second run of the same programs loads them")
    p.add_argument("--no-compile-cache", action="store_true", help="compile everything afresh, cache nothing")


def set_up_cache(args) -> None:
    """Turns the compilation cache on as the flags say; an unusable directory is a usage error."""
    from nblc_jax.xla_options import default_cache_dir, use_compilation_cache

    if args.no_compile_cache:
        use_compilation_cache(None)
        return
    path = args.compile_cache or default_cache_dir()
    writable_dir(path, "--compile-cache", " (or pass --no-compile-cache)")
    use_compilation_cache(path)


def writable_dir(path: str, flag: str, hint: str = "") -> None:
    """Makes directory `path` where it is missing; UsageError where it cannot be made or written."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"{flag} {path}: exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag} {path}: cannot create it ({e.strerror or e})") from None
    if not os.access(path, os.W_OK):
        raise UsageError(f"{flag} {path}: not writable{hint}")


def parse_set(items: Sequence[str], what: str = "--set") -> dict[str, Any]:
    """{key: value} of KEY=VALUE items, each value JSON where it parses, else the string."""
    out = {}
    for item in items:
        if "=" not in item:
            raise UsageError(f"{what} expects KEY=VALUE, got {item!r}")
        key, raw = item.split("=", 1)
        if not key.strip():
            raise UsageError(f"{what} expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


RUN_COUNTS = ("seeds", "total_steps", "num_envs", "checkpoint_every")  # this command's count flags


def check_counts(args, names: Sequence[str]) -> None:
    """The count flags `names` (attributes of args, None where not given) are >= 1, and the
    base seed, where the command has one, is one PRNGKey takes; raises UsageError."""
    for name in names:
        value = getattr(args, name)
        if value is not None and value < 1:
            raise UsageError(f"--{name.replace('_', '-')}={value}: must be >= 1")
    if hasattr(args, "seed") and not 0 <= args.seed < 2**32:
        raise UsageError(f"--seed={args.seed}: must be in [0, 2**32 - 1]")


def resolve(args) -> tuple[Any, Any, dict[str, Any]]:
    """(env, config, run metadata) from the parsed arguments; raises on bad input."""
    import envs
    from nblc_jax.config import Config, load_json_object

    if args.resume:
        meta_path = os.path.join(args.resume, "run.json")
        if not os.path.exists(meta_path):
            raise UsageError(f"--resume {args.resume}: no run.json there (not a run directory)")
        meta = load_json_object(meta_path)
        config = Config.from_saved(os.path.join(args.resume, "config.json"))
        env = envs.make_from_spec(meta["env"], meta.get("env_kwargs") or {})
        if meta.get("cost_only"):
            env = envs.cost_only(env)
        meta["out"] = args.resume
        return env, config, meta

    env_kwargs = {}
    if args.env_kwargs:
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as e:
            raise UsageError(f"--env-kwargs is not valid JSON: {e.msg}") from None
        if not isinstance(env_kwargs, dict):
            raise UsageError("--env-kwargs must be a JSON object")
    values: dict[str, Any] = dict(envs.default_overrides(args.env, args.cost_only))
    values["algo"] = DEFAULT_ALGO
    if args.config:
        values.update(load_json_object(args.config))
    if args.algo is not None:
        values["algo"] = args.algo
    if args.total_steps is not None:
        values["total_env_steps"] = args.total_steps
    if args.num_envs is not None:
        values["num_envs"] = args.num_envs
    values.update(parse_set(args.set))
    config = Config.from_dict(values)
    env = envs.make_from_spec(args.env, env_kwargs)
    if args.cost_only:
        env = envs.cost_only(env)
    from nblc_jax.trainer import effective_spec

    envs.check_compatible(env, effective_spec(config, env), args.env, config.cert_source, config.motion, config.backup_guard)
    seeds = args.seeds if args.seeds is not None else DEFAULT_SEEDS
    from nblc_jax import sharding

    try:
        sharding.check_divisible(sharding.make_mesh(seeds), config.num_envs)
    except ValueError as e:
        raise UsageError(f"{e} (seeds go one per device where they divide the device count)") from None
    out = args.out or os.path.join(
        "runs", f"{args.env.replace(':', '_').replace('.', '_')}-{config.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    writable_dir(out, "--out")  # made here (the runner would), so that a bad --out stops before compiling
    meta = {"env": args.env, "env_kwargs": env_kwargs, "seeds": seeds, "seed": args.seed,
            "out": out, "checkpoint_every": args.checkpoint_every, "cost_only": args.cost_only}
    return env, config, meta


def _is_main() -> bool:
    """Process 0, or the only process (also when jax.distributed did not start)."""
    import jax

    return jax.process_index() == 0


def _usage_error(e: Exception, show: bool = True) -> int:
    """A user mistake: one line on stderr (where `show`), exit code 2."""
    if show:
        print(f"error: {e}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    try:  # the flags first, before jax is imported: a mistyped one is answered at once
        args = build_parser().parse_args(argv)
        if args.heartbeat_timeout is not None and (not args.distributed or args.heartbeat_timeout < 1):
            raise UsageError("--heartbeat-timeout needs --distributed and a value >= 1")
        if not args.resume:
            check_counts(args, RUN_COUNTS)
    except UsageError as e:
        return _usage_error(e)
    level = autotune_level(args)  # before anything starts a backend
    from nblc_jax.multihost import DistributedError, initialize

    try:
        if args.distributed:
            initialize(heartbeat_s=args.heartbeat_timeout)  # before anything touches a device
    except DistributedError as e:
        return _usage_error(e)
    import envs  # its modules hold arrays: the backend starts here, after jax.distributed
    from nblc_jax.config import ConfigError

    try:
        env, config, meta = resolve(args)
        set_up_cache(args)
    except (UsageError, ConfigError, envs.EnvError) as e:  # every process meets the same error
        return _usage_error(e, show=not args.distributed or _is_main())
    meta["xla_gpu_autotune_level"] = level  # this process's: a resumed run records its own
    from experiments.runner import Run

    return Run(env, config, meta, quiet=args.quiet).execute(resume=bool(args.resume))


if __name__ == "__main__":
    sys.exit(main())
