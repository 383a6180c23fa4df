"""Kill a training run with SIGKILL at random moments, resume it, compare it with an uninterrupted one.

    python -m experiments.killtrials [--trials=20] [--rename-trials=4] [--seed=0] [--out=DIR] [-- RUN ARGS...]

One reference run of `experiments.run` (default: a tiny two-seed `nblc` unicycle run), then
`trials` runs of the same command, each killed with SIGKILL (no handler runs): the even trials
at a moment drawn uniformly over the first 80% of the reference's wall time, compiling afresh
(`--no-compile-cache`), so that start-up and compilation are hit; the odd ones, with the
programs in a shared cache, a random 0-1 s after a random row of curves.csv is written, so that
training chunks, evaluations and checkpoint writes are hit. Then `rename-trials` runs that kill
themselves at orbax's rename that completes a checkpoint (a random one), just before it and just
after it in turn: the moment a checkpoint becomes visible. Each killed run is then resumed
with `--resume` and its `summary.json` (timings aside) and `curves.csv` (wall times aside)
compared with the reference's. A run that finished before its kill is compared too (the same
command twice must give the same files). Prints one line per trial and a tally; exit 1 if any
run differs or fails to resume.
"""

from __future__ import annotations

import csv
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

# The tiny run's flags (tests/conftest.py's TINY_CLI is this list): 6144 env steps, tiny sizes.
TINY_FLAGS = [
    "--num-envs=32", "--total-steps=6144", "--set", "unroll_length=16", "--set", "num_minibatches=4",
    "--set", "num_epochs=2", "--set", "num_evals=4", "--set", "num_eval_envs=8",
    "--set", "final_eval_episodes=16", "--set", "episode_length=64", "--set", "cert_pretrain_steps=20",
    "--set", "replay_size=512", "--set", "cert_batch=64",
]
TINY_RUN = ["--env=unicycle", "--algo=nblc", "--seeds=2", *TINY_FLAGS]
TIMINGS = ("wall_s", "compile_s", "programs_loaded", "train_s", "train_env_steps_per_s")
WALL_COLUMNS = ("wall_s", "process_s")  # curves.csv's clocks


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "experiments.run", *args], capture_output=True, text=True, **kw)


def summary_without_timings(out):
    """A run directory's summary.json without its wall-clock entries."""
    with open(os.path.join(out, "summary.json")) as f:
        s = json.load(f)
    return {k: v for k, v in s.items() if k not in TIMINGS}


def curves_without_wall(out):
    """A run directory's curves.csv rows without their wall-clock columns."""
    with open(os.path.join(out, "curves.csv")) as f:
        return [{k: v for k, v in r.items() if k not in WALL_COLUMNS} for r in csv.DictReader(f)]


def _seeds(out) -> int:
    with open(os.path.join(out, "run.json")) as f:
        return int(json.load(f)["seeds"])


def _rows(out):
    path = os.path.join(out, "curves.csv")
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return max(0, sum(1 for _ in f) - 1)


def _after_rows(out, rows, delay):
    """A `when` for _kill_after: `delay` seconds after the run's curves.csv first holds `rows` rows."""
    first = []

    def when(t):
        if not first and _rows(out) >= rows:
            first.append(t)
        return bool(first) and t >= first[0] + delay

    return when


# `experiments.run` with orbax's rename of a finished checkpoint directory wrapped: at the rename
# of checkpoint argv[1] the process SIGKILLs itself, argv[2] "before" or "after" the rename.
AT_RENAME = """
import os, signal, sys
from orbax.checkpoint._src.path import async_path
step, when = sys.argv[1], sys.argv[2]
rename = async_path.rename

async def killing_rename(src, dst):
    hit = os.path.basename(str(dst)) == step
    if hit and when == "before":
        os.kill(os.getpid(), signal.SIGKILL)
    out = await rename(src, dst)
    if hit:
        os.kill(os.getpid(), signal.SIGKILL)
    return out

async_path.rename = killing_rename
from experiments.run import main
sys.exit(main(sys.argv[3:]))
"""


def _kill_after(proc, when, poll=0.02) -> bool:
    """SIGKILLs proc at the first poll at which when(seconds since start) holds; False if it
    exited first."""
    t0 = time.perf_counter()
    while proc.poll() is None:
        if when(time.perf_counter() - t0):
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(poll)
    return False


def build_parser():
    from experiments.run import Parser

    p = Parser(prog="python -m experiments.killtrials", description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    p.add_argument("--out", default=None, help="directory for the runs (default: a temporary one)")
    p.add_argument("--rename-trials", type=int, default=4,
                   help="more trials, each killed at the rename that completes a random checkpoint, "
                        "just before or just after it (alternately)")
    return p


OWN_RUN_FLAGS = ("--out", "--resume", "--compile-cache", "--no-compile-cache")  # killtrials sets these


def check_run_args(run_args) -> None:
    """The run's arguments as `experiments.run` checks its flags (no jax); raises UsageError."""
    from experiments.run import RUN_COUNTS, UsageError, check_counts
    from experiments.run import build_parser as run_parser

    if any(a.split("=")[0] in OWN_RUN_FLAGS for a in run_args):
        raise UsageError(f"give the run's arguments without {', '.join(OWN_RUN_FLAGS)}")
    try:
        run = run_parser().parse_args(run_args)
        check_counts(run, RUN_COUNTS)
    except UsageError as e:
        raise UsageError(f"the run's arguments: {e}") from None


def main(argv=None) -> int:
    from experiments.run import UsageError, writable_dir

    argv = sys.argv[1:] if argv is None else argv
    run_args = argv[argv.index("--") + 1:] if "--" in argv else TINY_RUN
    own = argv[:argv.index("--")] if "--" in argv else argv
    try:
        args = build_parser().parse_args(own)
        for name in ("trials", "rename_trials"):
            if getattr(args, name) < 0:
                raise UsageError(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 0")
        check_run_args(run_args)
        if args.out is not None:
            writable_dir(args.out, "--out")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    root = args.out or tempfile.mkdtemp(prefix="nblc-kills-")
    cache = os.path.join(root, "jax-cache")
    rng = random.Random(args.seed)

    ref = os.path.join(root, "reference")
    t0 = time.perf_counter()
    res = _run([*run_args, f"--out={ref}", "--quiet", "--no-compile-cache"])
    span = time.perf_counter() - t0
    if res.returncode == 2:  # bad input the flags alone did not show (an unknown env, say): its one line
        print(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else "error: the reference run: bad input",
              file=sys.stderr)
        return 2
    if res.returncode != 0:
        print(f"error: the reference run failed:\n{res.stderr.strip()[-2000:]}", file=sys.stderr)
        return 1
    print(f"reference: {span:.1f} s ({ref})")
    summary, curves = summary_without_timings(ref), curves_without_wall(ref)

    def matches(out):
        return summary_without_timings(out) == summary and curves_without_wall(out) == curves
    tally = {"identical": 0, "differ": 0, "resume failed": 0, "finished before the kill": 0}
    for i in range(args.trials + args.rename_trials):
        out = os.path.join(root, f"trial{i:02d}")
        cmd = [sys.executable, "-m", "experiments.run", *run_args, f"--out={out}", "--quiet"]
        if i >= args.trials:  # at a checkpoint's completing rename
            step, when = rng.randint(1, len(curves) // max(1, _seeds(ref)) - 1), ("before", "after")[i % 2]
            proc = subprocess.Popen([sys.executable, "-c", AT_RENAME, str(step), when, *cmd[3:],
                                     f"--compile-cache={cache}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            proc.wait()
            killed = proc.returncode == -signal.SIGKILL
            where = f"{when} the rename of checkpoint {step}"
        elif i % 2 == 0:  # a moment of the wall clock: mostly start-up and compilation
            at = rng.uniform(0.0, 0.8 * span)  # the machine's speed drifts: keep the kill inside the run
            proc = subprocess.Popen([*cmd, "--no-compile-cache"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            killed = _kill_after(proc, lambda t: t >= at)
            where = f"at {at:5.1f} s"
        else:  # a moment of training: after `rows` evaluations, plus a delay into the next chunk
            rows, delay = rng.randint(1, len(curves) - 1), rng.uniform(0.0, 1.0)
            proc = subprocess.Popen([*cmd, f"--compile-cache={cache}"], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
            killed = _kill_after(proc, _after_rows(out, rows, delay))
            where = f"{delay:.2f} s after curve row {rows}"
        if not killed:
            same = proc.returncode == 0 and matches(out)
            if i < args.trials and i % 2 == 0:
                span = min(span, at)  # a faster machine than the reference's: draw later kills earlier
            outcome = "finished before the kill" if same else "differ"
            print(f"trial {i:2d}: kill {where}: {outcome}", flush=True)
            tally[outcome] += 1
            continue
        written = _rows(out)
        if not os.path.exists(os.path.join(out, "run.json")):
            # killed before the run directory held its metadata: nothing to resume, start again
            shutil.rmtree(out, ignore_errors=True)
            res = _run([*run_args, f"--out={out}", "--quiet", f"--compile-cache={cache}"])
        else:
            res = _run([f"--resume={out}", "--quiet", f"--compile-cache={cache}"])
        if res.returncode != 0:
            outcome = "resume failed"
        elif matches(out):
            outcome = "identical"
        else:
            outcome = "differ"
        print(f"trial {i:2d}: killed {where} ({written} curve rows written): {outcome}"
              + (f"\n  {res.stderr.strip().splitlines()[-1]}" if outcome == "resume failed" else ""), flush=True)
        tally[outcome] += 1
    print("tally: " + ", ".join(f"{k} {v}" for k, v in tally.items()))
    return 0 if tally["differ"] == tally["resume failed"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
