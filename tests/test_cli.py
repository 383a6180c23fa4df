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


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env=nope"], "unknown env 'nope'; choose one of: cartpole, point_mass, quadrotor, unicycle"),
        (["--algo=sac"], "unknown algo 'sac'; choose one of: ppo, ppo_lag"),
        (["--bogus-flag"], "unrecognized arguments: --bogus-flag"),
        (["--num-envs=0"], "--num-envs=0: must be >= 1"),
        (["--seeds=abc"], "argument --seeds: invalid int value"),
        (["--set", "lerning_rate=1"], "unknown config key(s) lerning_rate"),
        (["--set", "gamma=2"], "gamma=2.0: must be in [0, 1]"),
        (["--env-kwargs={bad"], "--env-kwargs is not valid JSON"),
        (["--env-kwargs", '{"wheels": 3}'], "bad --env-kwargs for unicycle"),
        (["--env=brax:nope"], "unknown brax env 'nope'"),
        (["--env=brax:inverted_pendulum", "--algo=nblc"], "reports no cost"),
        (["--resume=/nonexistent"], "no run.json there"),
        (["--compile-cache=/proc/nope"], "--compile-cache /proc/nope: cannot create it"),
    ],
)
def test_bad_input_gives_one_line_and_exit_code_2(args, message):
    out = cli(*args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], out.stderr
    assert "Traceback" not in out.stderr + out.stdout
    assert "warp" not in out.stderr + out.stdout  # mujoco.mjx's import notice stays silenced


def test_a_mistyped_flag_is_answered_before_jax_is_imported():
    code = ("import sys\nfrom experiments.run import main\n"
            "assert main(['--bogus-flag']) == 2\nassert 'jax' not in sys.modules, 'jax imported'\n")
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


def test_malformed_config_file(tmp_path):
    path = tmp_path / "c.json"
    path.write_text('{"num_envs": 8,')
    out = cli(f"--config={path}")
    assert out.returncode == 2 and "not valid JSON" in out.stderr and "Traceback" not in out.stderr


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
    assert set(s["filter"]) == {"intervention_rate", "infeasible_rate", "mean_correction"}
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

    assert _contender("nblc") == {"algo": "nblc"}
    assert _contender("nblc@cert_extra_steps=0@cert_source=experience") == {
        "algo": "nblc", "cert_extra_steps": 0, "cert_source": "experience"}
    with pytest.raises(SystemExit, match="expects KEY=VALUE"):
        _contender("nblc@oops")
