"""The command line: one-line errors for bad input, a run's files, and resume after a kill."""

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time

import pytest
from conftest import TINY_CLI

from experiments.killtrials import curves_without_wall, summary_without_timings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = TINY_CLI


def cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "experiments.run", *args], cwd=ROOT, capture_output=True,
        text=True, timeout=timeout, env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )


# Every flag of `python -m experiments.run` with the bad values it must refuse and the line it
# must give (exit 2, one line, no traceback). A flag added to the parser without a row fails
# `test_every_flag_is_in_the_table`.
BAD_INPUT = {
    "--env": [(["--env=nope"], "unknown env 'nope'; choose one of: cartpole, point_mass, quadrotor, unicycle"),
              (["--env=pkg_nope.mod:Env"], "cannot import pkg_nope.mod"),
              (["--env=envs.unicycle:Nope"], "envs.unicycle has no attribute Nope"),
              (["--env=brax:nope"], "unknown brax env 'nope'"),
              (["--env=brax:inverted_pendulum", "--algo=nblc"], "reports no cost")],
    "--env-kwargs": [(["--env-kwargs={bad"], "--env-kwargs is not valid JSON"),
                     (["--env-kwargs=[1]"], "--env-kwargs must be a JSON object"),
                     (["--env-kwargs", '{"wheels": 3}'], "bad --env-kwargs for unicycle")],
    "--cost-only": [(["--cost-only=1"], "--cost-only: ignored explicit argument"),
                    (["--env=brax:inverted_pendulum", "--cost-only"], "reports no cost")],
    "--algo": [(["--algo=sac"], "unknown algo 'sac'; choose one of: ppo, ppo_lag"), (["--algo="], "unknown algo ''")],
    "--seeds": [(["--seeds=abc"], "argument --seeds: invalid int value"), (["--seeds=0"], "--seeds=0: must be >= 1")],
    "--seed": [(["--seed=abc"], "argument --seed: invalid int value"), (["--seed=-1"], "--seed=-1: must be in"),
               (["--seed=99999999999999999999"], "must be in [0, 2**32 - 1]")],
    "--total-steps": [(["--total-steps=1e6"], "invalid int value"), (["--total-steps=-5"], "--total-steps=-5: must be >= 1")],
    "--num-envs": [(["--num-envs=abc"], "invalid int value"), (["--num-envs=0"], "--num-envs=0: must be >= 1")],
    "--config": [(["--config=/nonexistent.json"], "cannot read config file /nonexistent.json"),
                 (["--config=/dev/null"], "not valid JSON")],
    "--set": [(["--set", "novalue"], "--set expects KEY=VALUE, got 'novalue'"), (["--set", "=3"], "--set expects KEY=VALUE"),
              (["--set", "lerning_rate=1"], "unknown config key(s) lerning_rate (did you mean learning_rate?)"),
              (["--set", "gamma=2"], "gamma=2.0: must be in [0, 1]"), (["--set", "num_envs=abc"], "num_envs='abc': expected int"),
              (["--set", "gamma=nan"], "gamma='nan': expected float"),
              (["--set", "policy_hidden=[0]"], "expected a non-empty tuple of positive ints"),
              (["--set", "unroll_length=3", "--set", "num_minibatches=7"], "not divisible by num_minibatches=7")],
    "--out": [(["--out=/proc/nope/x"], "--out /proc/nope/x: cannot create it"),
              (["--out=/dev/null"], "--out /dev/null: exists and is not a directory")],
    "--resume": [(["--resume=/nonexistent"], "no run.json there")],
    "--checkpoint-every": [(["--checkpoint-every=0"], "--checkpoint-every=0: must be >= 1"),
                           (["--checkpoint-every=abc"], "invalid int value")],
    "--quiet": [(["--quiet=1"], "--quiet: ignored explicit argument")],
    "--distributed": [(["--distributed=1"], "--distributed: ignored explicit argument")],
    "--heartbeat-timeout": [(["--heartbeat-timeout=5"], "--heartbeat-timeout needs --distributed"),
                            (["--heartbeat-timeout=abc"], "invalid int value")],
    "--compile-cache": [(["--compile-cache=/proc/nope"], "--compile-cache /proc/nope: cannot create it")],
    "--no-compile-cache": [(["--no-compile-cache=1"], "ignored explicit argument"),
                           (["--compile-cache=/tmp", "--no-compile-cache"], "not allowed with argument --compile-cache")],
    "--gpu-autotune": [(["--gpu-autotune=1"], "--gpu-autotune: ignored explicit argument")],
}

# `python -m experiments.compare`'s flags, as above.
COMPARE_BAD_INPUT = {
    "--env": [(["--env=nope"], "unknown env 'nope'")],
    "--cost-only": [(["--cost-only=1"], "ignored explicit argument")],
    "--algos": [(["--algos=ppo,sac"], "unknown algo 'sac'"), (["--algos=,"], "unknown algo ','")],
    "--ablations": [(["--ablations=1"], "ignored explicit argument")],
    "--seeds": [(["--seeds=abc"], "invalid int value"), (["--seeds=0"], "--seeds=0: must be >= 1")],
    "--seed": [(["--seed=-1"], "--seed=-1: must be in")],
    "--total-steps": [(["--total-steps=0"], "--total-steps=0: must be >= 1")],
    "--num-envs": [(["--num-envs=abc"], "invalid int value")],
    "--set": [(["--set", "novalue"], "--set expects KEY=VALUE"), (["--set", "gamma=2"], "gamma=2.0: must be in [0, 1]")],
    "--out": [(["--out=/dev/null"], "exists and is not a directory")],
    "--quiet": [(["--quiet=1"], "ignored explicit argument")],
    "--compile-cache": [(["--compile-cache=/proc/nope"], "cannot create it")],
    "--no-compile-cache": [(["--no-compile-cache=1"], "ignored explicit argument")],
    "--gpu-autotune": [(["--gpu-autotune=1"], "ignored explicit argument")],
}
# `python -m experiments.evaluate RUN_DIR` ({run}: a run directory without a checkpoint yet) and
# `certcheck`.
EVALUATE_BAD_INPUT = {
    "run_dir": [(["/nonexistent"], "no run.json there"), (["{run}"], "has no checkpoint yet")],
    "--episodes": [(["{run}", "--episodes=0"], "--episodes=0: must be >= 1"), (["{run}", "--episodes=abc"], "invalid int value")],
    "--seed": [(["{run}", "--seed=-1"], "--seed=-1: must be >= 0")],
    "--out": [(["{run}", "--out=/tmp"], "--out /tmp: is a directory")],
}
CERTCHECK_BAD_INPUT = {
    "--env": [(["--env=nope"], "unknown env 'nope'")],
    "--algo": [(["--algo=ppo"], "--algo=ppo learns no barrier"), (["--algo=sac"], "unknown algo 'sac'")],
    "--seeds": [(["--seeds=0"], "--seeds=0: must be >= 1")],
    "--seed": [(["--seed=-1"], "--seed=-1: must be in")],
    "--test-states": [(["--test-states=abc"], "invalid int value")],
    "--set": [(["--set", "gamma=2"], "gamma=2.0: must be in [0, 1]")],
}
# `python -m experiments.bench SUITE` (its positional included), `killtrials` (the run's
# arguments after "--" under a key of their own) and `samecheck`.
LIST = "expected a comma-separated list of integers >= 1"
BENCH_BAD_INPUT = {
    "suite": [(["nope"], "argument suite: invalid choice: 'nope'"), ([], "the following arguments are required: suite")],
    "--env": [(["algos", "--env=nope"], "unknown env 'nope'; choose one of: cartpole"),
              (["time-to-safe", "--env=unicycle,nope"], "unknown env 'nope'"),
              (["scale", "--env=unicycle,cartpole"], "the scale suite takes one env (a list is for time-to-safe)")],
    "--algos": [(["algos", "--algos=ppo,sac"], "unknown algo 'sac' in --algos"),
                (["time-to-safe", "--algos=nblc,"], "unknown algo '' in --algos"),
                (["algos", "--algos=brax_ppo"], "unknown algo 'brax_ppo'"),
                (["brax", "--algos=ppo,nblc"], "--algos entry 'nblc': the brax suite times our ppo"),
                (["brax", "--algos=ppo@shuffle=bogus"], "unknown shuffle 'bogus'"),
                (["algos", "--algos=nblc@oops"], "--algos entry 'nblc@oops' expects KEY=VALUE"),
                (["time-to-safe", "--algos=ppo_lag@gamma=2"], "gamma=2.0: must be in [0, 1]"),
                (["time-to-safe", "--algos=brax_ppo@num_envs=12"], "brax_ppo: num_envs=12 is not divisible")],
    "--cost-only": [(["algos", "--cost-only=1"], "ignored explicit argument"),
                    (["time-to-safe", "--cost-only"], "--cost-only is for the algos suite")],
    "--repeats": [(["algos", "--repeats=abc"], "invalid int value"), (["algos", "--repeats=0"], "--repeats=0: must be >= 1")],
    "--total-steps": [(["brax", "--total-steps=1e6"], "invalid int value"),
                      (["time-to-safe", "--total-steps=0"], "--total-steps=0: must be >= 1")],
    "--num-evals": [(["brax", "--num-evals=abc"], "invalid int value"), (["time-to-safe", "--num-evals=-1"], "must be >= 1"),
                    (["brax", "--num-evals=1"], "the brax suite times Brax's PPO between its first and last")],
    "--eval-envs": [(["brax", "--eval-envs=abc"], "invalid int value"), (["brax", "--eval-envs=0"], "must be >= 1")],
    "--num-envs": [(["algos", "--num-envs=abc"], "invalid int value"), (["algos", "--num-envs=0"], "must be >= 1")],
    "--seeds": [(["algos", "--seeds=abc"], "invalid int value"), (["time-to-safe", "--seeds=0"], "--seeds=0: must be >= 1")],
    "--iters": [(["scale", "--iters=abc"], "invalid int value"), (["scale", "--iters=0"], "--iters=0: must be >= 1")],
    "--num-envs-list": [(["scale", "--num-envs-list=abc"], LIST), (["seeds", "--num-envs-list=4096,0"], LIST)],
    "--seeds-list": [(["seeds", "--seeds-list=1,x"], LIST), (["seeds", "--seeds-list=-8"], LIST)],
    "--contenders": [(["scale", "--contenders=ppo,sac"], "unknown --contenders entry 'sac'")],
    "--processes": [(["devices", "--processes=1,x"], LIST), (["devices", "--processes=0"], LIST),
                    (["scale", "--processes=2"], "--processes is for the devices suite")],
    "--cpu-devices": [(["devices", "--cpu-devices=abc"], "invalid int value"), (["devices", "--cpu-devices=0"], "must be >= 1")],
    "--distributed": [(["devices", "--distributed=1"], "ignored explicit argument")],
    "--out": [(["algos", "--out=/tmp"], "--out /tmp: is a directory"),
              (["algos", "--out=/nonexistent/r.json"], "directory /nonexistent does not exist")],
}
KILLTRIALS_BAD_INPUT = {
    "--trials": [(["--trials=abc"], "invalid int value"), (["--trials=-1"], "--trials=-1: must be >= 0")],
    "--seed": [(["--seed=abc"], "invalid int value")],
    "--out": [(["--out=/dev/null"], "--out /dev/null: exists and is not a directory")],
    "--rename-trials": [(["--rename-trials=abc"], "invalid int value"), (["--rename-trials=-1"], "must be >= 0")],
    "-- RUN ARGS": [(["--", "--seeds=0"], "the run's arguments: --seeds=0: must be >= 1"),
                    (["--", "--bogus"], "the run's arguments: unrecognized arguments: --bogus"),
                    (["--", "--out=/tmp/x"], "give the run's arguments without --out"),
                    (["--", "--no-compile-cache"], "without --out, --resume, --compile-cache, --no-compile-cache")],
}
SAMECHECK_BAD_INPUT = {
    "--out": [(["--out=/dev/null"], "--out /dev/null: exists and is not a directory")],
    "--ref": [(["--ref=/nonexistent"], "--ref /nonexistent: not a directory"), (["--ref={run}"], "has no finished run ppo")],
    "--compile-cache": [(["--compile-cache=/proc/nope"], "--compile-cache /proc/nope: cannot create it")],
    "--only": [(["--only=ppo,sac"], "unknown --only entry 'sac'; choose from: ppo, ppo_lag"), (["--only="], "unknown --only entry ''")],
}
TABLES = {"run": BAD_INPUT, "compare": COMPARE_BAD_INPUT, "evaluate": EVALUATE_BAD_INPUT,
          "certcheck": CERTCHECK_BAD_INPUT, "bench": BENCH_BAD_INPUT, "killtrials": KILLTRIALS_BAD_INPUT,
          "samecheck": SAMECHECK_BAD_INPUT}

# A tiny budget before each case's own flags (the last of a repeated flag counts), so that a case
# wrongly accepted trains for seconds, not a default run; {out}: a fresh directory.
TINY_BASE = ["--out={out}", "--total-steps=256", "--num-envs=8", "--seeds=1", "--quiet", "--set", "num_evals=1",
             "--set", "unroll_length=8", "--set", "num_minibatches=1"]
BENCH_BASE = ["--out={out}.json", "--repeats=1", "--iters=1", "--total-steps=256", "--num-evals=2", "--eval-envs=1",
              "--num-envs=8", "--seeds=1", "--num-envs-list=8", "--seeds-list=1"]
BASE = {"run": TINY_BASE, "compare": ["--algos=ppo", *TINY_BASE], "evaluate": [], "certcheck": ["--seeds=1"],
        "bench": BENCH_BASE, "killtrials": ["--out={out}", "--trials=0", "--rename-trials=0"],
        "samecheck": ["--out={out}", "--only=ppo"]}

# Runs each command's `main` on its cases in one process (one jax import for all of them) and
# prints [rc, stderr, stdout] per case as JSON.
TABLE_RUNNER = """
import contextlib, importlib, io, json, sys
out = []
for module, args in json.loads(sys.argv[1]):
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        rc = importlib.import_module("experiments." + module).main(args)
    out.append([rc, err.getvalue(), std.getvalue()])
print(json.dumps(out))
"""


@pytest.mark.parametrize("module", list(TABLES))
def test_every_flag_is_in_the_table(module):
    import importlib

    parser = importlib.import_module(f"experiments.{module}").build_parser()
    flags = {a.option_strings[-1] if a.option_strings else a.dest for a in parser._actions} - {"--help"}
    assert flags == {k for k in TABLES[module] if not k.startswith("-- ")}  # "-- RUN ARGS": no flag


def test_bad_input_gives_one_line_and_exit_code_2(tmp_path):
    started = tmp_path / "started"  # what a run leaves before its first checkpoint
    started.mkdir()
    (started / "run.json").write_text(json.dumps({"env": "unicycle", "env_kwargs": {}, "seeds": 2, "seed": 0}))
    (started / "config.json").write_text(json.dumps({"algo": "ppo"}))
    where = lambda a: a.replace("{out}", str(tmp_path / "run")).replace("{run}", str(started))  # noqa: E731
    cases = [(module, [where(a) for a in BASE[module] + args], message)
             for module, table in TABLES.items() for rows in table.values() for args, message in rows]
    res = subprocess.run([sys.executable, "-c", TABLE_RUNNER, json.dumps([[m, a] for m, a, _ in cases])],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "warp" not in res.stderr + res.stdout  # mujoco.mjx's import notice stays silenced
    results = json.loads(res.stdout.strip().splitlines()[-1])
    assert len(results) == len(cases)
    for (module, args, message), (rc, err, std) in zip(cases, results):
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (module, args, rc, err)
        assert "Traceback" not in err + std, (module, args)


@pytest.mark.parametrize("args", [["--bogus-flag"], ["--env=nope"], ["--env=brax:inverted_pendulum", "--algo=nblc"]])
def test_the_command_itself_answers_bad_input_in_one_line(args):
    """The same through the real command: stderr as a user sees it, exit code 2."""
    out = cli(*args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
    assert "Traceback" not in out.stderr + out.stdout and "warp" not in out.stderr + out.stdout


def test_a_mistyped_flag_is_answered_before_jax_is_imported():
    code = ("import sys\nfrom experiments import bench, killtrials, run, samecheck\n"
            "assert run.main(['--bogus-flag']) == 2\nassert bench.main(['algos', '--repeats=0']) == 2\n"
            "assert killtrials.main(['--trials=-1']) == 2\nassert samecheck.main(['--out=x', '--only=nope']) == 2\n"
            "assert 'jax' not in sys.modules, 'jax imported'\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_the_compilation_cache_flags(tmp_path):
    """--compile-cache DIR stores a compiled program in DIR; --no-compile-cache stores none, even
    where $JAX_COMPILATION_CACHE_DIR names a directory."""
    code = ("import sys, jax, jax.numpy as jnp\n"
            "from experiments.run import build_parser, set_up_cache\n"
            "set_up_cache(build_parser().parse_args(sys.argv[1:]))\n"
            "jax.jit(lambda x: 2 * x)(jnp.ones(3)).block_until_ready()\n")
    on, off = tmp_path / "on", tmp_path / "off"
    off.mkdir()
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(off)}
    for args in ([f"--compile-cache={on}"], ["--no-compile-cache"]):
        out = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
    assert os.listdir(on) and not os.listdir(off)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "nblc"
    res = cli("--env=unicycle", "--algo=nblc", "--seeds=2", f"--out={out}", *TINY)
    assert res.returncode == 0, res.stderr
    return out, res


def test_a_run_writes_its_files(finished_run):
    out, res = finished_run
    for name in ("config.json", "run.json", "curves.csv", "summary.json", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    assert any((out / "checkpoints").iterdir()) and any((out / "tb").iterdir())
    s = json.loads((out / "summary.json").read_text())
    assert s["env"] == "unicycle" and s["algo"] == "nblc" and s["seeds"] == 2
    assert s["total_env_steps"] == 2 * s["env_steps_per_seed"] >= 2 * 6144
    for key in ("violation_rate", "safety_rate"):
        assert 0.0 <= s["train"][key] <= 1.0
    assert s["train"]["violation_rate"] + s["train"]["safety_rate"] == pytest.approx(1.0)
    assert s["eval"]["episodes"] == 32 and 0 <= s["eval"]["goal_reach_rate"] <= 1
    for key in ("episode_return_mean", "episode_return_std", "violation_rate", "safety_rate",
                "episodes_with_violation"):
        assert key in s["eval"]
    assert set(s["filter"]) == {"intervention_rate", "infeasible_rate", "mean_correction", "guard_rate"}
    assert 0 <= s["filter"]["guard_rate"] <= s["filter"]["intervention_rate"]
    assert s["filter"]["intervention_rate"] > 0  # the filter acted (this is also test_tasks' unicycle run)
    assert set(s["metrics"]) == {"training_stability", "convergence_steps", "reward_to_constraint"}
    assert s["compile_s"] > 0 and s["train_env_steps_per_s"] > 0
    # keep_best: each seed's final evaluation ran the parameters of one of its evaluations
    steps = {int(r["env_steps"]) for r in csv.DictReader(open(out / "curves.csv"))} - {0}
    assert len(s["selected_env_steps"]) == 2 and set(s["selected_env_steps"]) <= steps
    assert [p["selected_env_steps"] for p in s["per_seed"]] == s["selected_env_steps"]
    rows = list(csv.DictReader(open(out / "curves.csv")))
    assert len(rows) == 2 * 5 and {r["seed"] for r in rows} == {"0", "1"}
    assert "env steps" in res.stdout and "steps/s" in res.stdout and "eval return" in res.stdout
    assert json.loads((out / "run.json").read_text())["xla_gpu_autotune_level"] == "0"  # pinned by default


def test_the_gpu_autotuner_is_pinned_unless_the_user_set_its_level():
    from nblc_jax.xla_options import pin_gpu_autotuner

    env = {}
    assert pin_gpu_autotuner(env) == "0" and env["XLA_FLAGS"] == "--xla_gpu_autotune_level=0"
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/d"}
    assert pin_gpu_autotuner(env) == "0" and env["XLA_FLAGS"] == "--xla_dump_to=/tmp/d --xla_gpu_autotune_level=0"
    env = {"XLA_FLAGS": "--xla_gpu_autotune_level=4"}
    assert pin_gpu_autotuner(env) == "4" and env["XLA_FLAGS"] == "--xla_gpu_autotune_level=4"
    env = {}  # --gpu-autotune: nothing set, XLA's own default
    assert pin_gpu_autotuner(env, pin=False) == "xla default" and env == {}


def test_an_existing_run_directory_is_not_overwritten(finished_run):
    out, _ = finished_run
    res = cli("--env=unicycle", f"--out={out}", *TINY)
    assert res.returncode == 2 and "already holds a run" in res.stderr


def test_resume_after_a_kill_is_bit_identical(finished_run, tmp_path):
    """SIGKILL at a random point (after a random number of evaluation lines, plus a random
    delay that may fall inside a chunk or a checkpoint write); resuming gives the same files."""
    reference, _ = finished_run
    out = tmp_path / "killed"
    rng = random.Random()
    after_lines, delay = rng.randint(1, 3), rng.uniform(0.0, 0.5)  # of 5 evaluations
    cmd = [sys.executable, "-m", "experiments.run", "--env=unicycle", "--algo=nblc", "--seeds=2",
           f"--out={out}", *TINY]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    seen = 0
    for line in proc.stdout:
        seen += line.startswith("[")
        if seen == after_lines:
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    where = f"killed after {after_lines} lines + {delay:.2f} s"
    assert proc.returncode == -signal.SIGKILL, where
    assert not (out / "summary.json").exists(), where
    res = cli(f"--resume={out}")
    assert res.returncode == 0, (where, res.stderr)
    assert "resuming" in res.stdout, where
    assert summary_without_timings(out) == summary_without_timings(reference)
    assert curves_without_wall(out) == curves_without_wall(reference)
    # The reference stored its traced programs (the suite's cache directory): the resumed run
    # ran them from disk, and to the same files.
    with open(out / "summary.json") as f:
        assert json.load(f)["programs_loaded"] == 4


def test_a_full_disk_stops_in_one_line_and_loses_nothing(finished_run, tmp_path):
    """A write that fails mid-run (RLIMIT_FSIZE: no file may grow past 20 kB, SIGXFSZ ignored,
    so writes fail with EFBIG as with a full disk's ENOSPC; the first checkpoint is larger):
    one line, exit 1, the curve rows kept, no half checkpoint; with room again, --resume
    finishes the run bit-identical to the uninterrupted one."""
    import resource

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    reference, _ = finished_run
    out = tmp_path / "full"
    res = subprocess.run([sys.executable, "-m", "experiments.run", "--env=unicycle", "--algo=nblc", "--seeds=2",
                          f"--out={out}", *TINY], cwd=ROOT, capture_output=True, text=True, timeout=600,
                         preexec_fn=small_files, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    # warnings (this tiny run's 20-step pretraining leaves its barriers dead) are not the error
    lines = [line for line in res.stderr.strip().splitlines() if not line.startswith("warning: ")]
    assert res.returncode == 1 and len(lines) == 1, res.stderr[-2000:]
    assert lines[0].startswith("error: cannot write the run's files: cannot write checkpoint 1") and \
        "File too large" in lines[0] and f"--resume {out}" in lines[0], lines
    assert len(curves_without_wall(out)) == 4  # evaluations 0 and 1 of both seeds, written before
    assert not [d for d in os.listdir(out / "checkpoints") if d.isdigit()]  # none finalised
    res = cli(f"--resume={out}")
    assert res.returncode == 0, res.stderr
    assert summary_without_timings(out) == summary_without_timings(reference)
    assert curves_without_wall(out) == curves_without_wall(reference)


def test_a_nan_from_the_env_stops_the_run_in_one_line_and_keeps_its_checkpoints(tmp_path):
    """The env's reward turns NaN in a few episodes (tests/faulty_env.py): exit 1 with one line
    naming the seed, the quantity and the iteration; the checkpoints of the evaluations before
    it are kept, and --resume restores the last and meets the same NaN again."""
    import re

    out = tmp_path / "nan"
    args = ["--env=tests.faulty_env:nan_after", '--env-kwargs={"field": "reward", "p": 0.015}', "--algo=ppo",
            "--seeds=2", "--seed=1", f"--out={out}", *TINY]
    first = cli(*args)
    lines = first.stderr.strip().splitlines()
    assert first.returncode == 1 and len(lines) == 1, first.stderr[-2000:]
    found = re.match(r"error: training diverged: seed \d: non-finite reward in iteration (\d+) .*before evaluation (\d+); "
                     r"data up to the last evaluation is in ", lines[0])
    assert found, lines[0]
    evaluation = int(found.group(2))
    kept = sorted(int(d) for d in os.listdir(out / "checkpoints") if d.isdigit())
    assert kept == list(range(1, evaluation))[-2:]  # the newest two good ones (max_to_keep)
    assert len(curves_without_wall(out)) == 2 * evaluation  # every good evaluation's rows, both seeds
    again = cli(f"--resume={out}")
    assert again.returncode == 1 and again.stderr.strip().splitlines()[-1] == lines[0], again.stderr[-2000:]
    assert (f"after evaluation {evaluation - 1}" in again.stdout) == (evaluation > 1), again.stdout


def test_certcheck_rejects_an_algorithm_without_a_barrier():
    bad = subprocess.run(
        [sys.executable, "-m", "experiments.certcheck", "--algo=ppo"],
        cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
        "error: --algo=ppo learns no barrier; use nblc or one of its ablations with a barrier"
    ]


def test_a_bench_contender_carries_its_settings():
    from experiments.bench import _contender
    from experiments.run import UsageError

    assert _contender("nblc") == {"algo": "nblc"}
    assert _contender("nblc@cert_extra_steps=0@cert_source=experience") == {
        "algo": "nblc", "cert_extra_steps": 0, "cert_source": "experience"}
    with pytest.raises(UsageError, match="expects KEY=VALUE"):
        _contender("nblc@oops")


def test_bench_counts_the_ppo_matmuls_and_names_the_tf32_peak():
    """Brax's networks on the unicycle (23 inputs, 2 actions): 7.61 MFLOP per env step, counted by hand."""
    from experiments.bench import BRAX_NETS, ppo_matmul_flops, tf32_peak
    from nblc_jax.config import Config

    cfg = Config(num_epochs=4, **BRAX_NETS)
    policy = 2 * (23 * 32 + 3 * 32 * 32 + 32 * 2)
    value = 2 * (23 * 256 + 4 * 256 * 256 + 256)
    assert ppo_matmul_flops(cfg, 23, 2) == policy + 2 * value + 4 * 3 * (policy + value) == 7_612_736
    assert ppo_matmul_flops(cfg, 23, 2, lagrangian=True) == policy + 4 * value + 12 * (policy + 2 * value)
    assert tf32_peak("NVIDIA H100 PCIe") == 378e12 and tf32_peak("NVIDIA H100 80GB HBM3") == 494.7e12
    assert tf32_peak("NVIDIA H200") == 494.7e12 and tf32_peak("cpu") is None


def test_time_to_safe_bar_on_hand_built_curves():
    """bench time-to-safe's bar on curves of 2 seeds x 4 evaluations: with a goal (reach >= 0.99
    and no violation), without one (return >= the common bar and no violation), the return alone,
    seeds of one process (one clock) and of one process each (Brax's), and never."""
    import numpy as np

    from experiments.time_to_safe import first_at_bar, return_bar

    nan = np.full((2, 4), np.nan)
    goal = {"process_s": np.array([[10.0, 20, 30, 40]] * 2), "env_steps": np.array([[0, 100, 200, 300]] * 2),
            "eval_return_mean": np.array([[0.0, 5, 9, 10], [1, 9, 8, 10]]),
            "eval_violation": np.array([[0.0, 0, 0.01, 0], [0, 0, 0, 0]]),
            "eval_goal_reach_rate": np.array([[0.0, 1, 1, 1], [0, 0.98, 1, 1]])}
    r = first_at_bar(goal, None)  # seed 0 at evaluation 1; seed 1 at 2 (0.98 < 0.99); both at 3 (seed 0 violates at 2)
    assert [a["eval_index"] for a in r["per_seed"]] == [1, 2]
    assert r["all_seeds"] == {"eval_index": 3, "process_s": 40.0, "env_steps": 300}
    assert first_at_bar(goal, 9.0, safe=False)["all_seeds"]["eval_index"] == 3  # the return alone: 8 < 9 at 2
    assert first_at_bar(goal, 9.0, safe=False)["per_seed"][1]["process_s"] == 20.0  # violations do not count
    assert return_bar({"a": goal, "b": {**goal, "eval_return_mean": goal["eval_return_mean"] / 2}}) == 9.0
    none = {**goal, "eval_goal_reach_rate": nan}  # no goal: the return bar instead of the reach
    r = first_at_bar(none, 9.0)
    assert [a["eval_index"] for a in r["per_seed"]] == [3, 1] and r["all_seeds"]["eval_index"] == 3
    with pytest.raises(ValueError):
        first_at_bar(none, None)
    brax = {**goal, "process_s": np.array([[10.0, 20, 30, 40], [11, 21, 31, 41.5]])}  # one process per seed
    assert first_at_bar(brax, None)["all_seeds"]["process_s"] == 41.5  # the later seed's clock
    never = {**goal, "eval_violation": np.ones((2, 4)), "eval_return_mean": nan}
    assert first_at_bar(never, None) == {"all_seeds": None, "per_seed": [None, None]}
    assert first_at_bar(never, 0.0, safe=False)["all_seeds"] is None  # a NaN return never meets it


def test_time_to_safe_keeps_what_it_measured_when_interrupted(tmp_path, monkeypatch):
    """After each contender the suite's --out holds the task scored over the contenders done, so
    an interrupted suite (here the second contender is interrupted) keeps the first's figures."""
    import argparse

    import numpy as np

    from experiments import time_to_safe as tts

    curve = {"process_s": np.array([[10.0, 20, 30]] * 2), "env_steps": np.array([[0.0, 100, 200]] * 2),
             "eval_return_mean": np.array([[0.0, 9, 10]] * 2), "eval_violation": np.zeros((2, 3)),
             "eval_goal_reach_rate": np.array([[0.0, 1, 1]] * 2)}

    def timed(task, label, args, out):
        if label == "ppo_lag":
            raise KeyboardInterrupt
        return {"curve": curve, "compile_s": 5.0, "run_wall_s": 30.0, "total_wall_s": 31.0, "seeds": 2, "command": []}

    monkeypatch.setattr(tts, "_time_ours", timed)
    monkeypatch.setattr(tts, "_machine_of", lambda env: {"cpu": "test"})
    out = tmp_path / "tts.json"
    args = argparse.Namespace(env="unicycle", algos="nblc,ppo_lag", out=str(out), child_env={})
    with pytest.raises(KeyboardInterrupt):
        tts.bench_time_to_safe(args)
    saved = json.loads(out.read_text())
    assert saved["partial"] == "unicycle: nblc of nblc,ppo_lag" and saved["machine"] == {"cpu": "test"}
    nblc = saved["tasks"]["unicycle"]["contenders"]["nblc"]
    assert nblc["to_safe"]["all_seeds"] == {"eval_index": 1, "process_s": 20.0, "env_steps": 100}
