"""The local launcher's supervision (experiments.launch), on stand-in processes that start in
milliseconds: exit codes, a failed process stopping the others in bounded time with one line,
Ctrl-C forwarded. The launcher with real training processes is tests/test_sharding.py's."""

import os
import signal
import subprocess
import sys
import textwrap
import time

from experiments.launch import child_env, main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A stand-in for a run's process: $JAX_PROCESS_ID picks what it does (argv[1], one word per
# process): "ok" exits 0, "fail" prints a line to stderr and exits 3, "wait" sleeps until a
# signal (SIGINT: exits 130, like the runner after an interrupt).
CHILD = textwrap.dedent("""
    import os, signal, sys, time
    what = sys.argv[1].split(",")[int(os.environ["JAX_PROCESS_ID"])]
    signal.signal(signal.SIGINT, lambda *_: sys.exit(130))
    print("[Gloo] Rank 0 is connected to 1 peer ranks.", flush=True)  # left out by the launcher
    print(f"process {os.environ['JAX_PROCESS_ID']} of {os.environ['JAX_NUM_PROCESSES']} at "
          f"{os.environ['JAX_COORDINATOR_ADDRESS']}", flush=True)
    if what == "fail":
        time.sleep(0.3)
        print("boom", file=sys.stderr, flush=True)
        sys.exit(3)
    if what == "wait":
        time.sleep(120)
""")

# The launcher's module loaded from its file: the stand-ins' supervisor starts without the
# `experiments` package (which imports mujoco.mjx and jax).
SUPERVISOR = textwrap.dedent("""
    import importlib.util, sys
    spec = importlib.util.spec_from_file_location("launch", "experiments/launch.py")
    launch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch)
    Group, free_port, supervise = launch.Group, launch.free_port, launch.supervise
    cmd = [sys.executable, "-c", sys.argv[1], sys.argv[2]]
    sys.exit(supervise(Group(cmd, len(sys.argv[2].split(",")), None, free_port()), grace=5.0))
""")


def supervise(roles, interrupt=False):
    """(exit code, stdout, stderr, seconds) of the launcher's supervision of stand-ins `roles`;
    interrupt: a SIGINT to the launcher once process 0 has printed its first line."""
    proc = subprocess.Popen([sys.executable, "-c", SUPERVISOR, CHILD, roles], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = proc.stdout.readline()  # the processes have started
    t0 = time.perf_counter()
    if interrupt:
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, first + out, err, time.perf_counter() - t0


def test_the_launcher_supervises_its_processes():
    code, out, err, _ = supervise("ok,ok")
    assert code == 0 and err == "", err
    lines = out.splitlines()  # process 0's output only, gloo's notices left out
    assert len(lines) == 1 and lines[0].startswith("process 0 of 2 at 127.0.0.1:"), out

    # process 1 fails while process 0 waits: process 0 is stopped, long before its 120 s
    code, out, err, took = supervise("wait,fail")
    assert code == 3 and took < 30, (code, took)
    assert err.strip().splitlines() == ["error: process 1 of 2 exited with code 3; stopped the other 1 "
                                        "(its last line: boom)"], err

    # Ctrl-C: forwarded to all, which exit 130 as the runner does
    # (eight, so that the SIGINT comes while the later ones are still starting)
    code, out, err, took = supervise(",".join(["wait"] * 8), interrupt=True)
    assert code == 130 and took < 30, (code, took, err)


def test_bad_launcher_input_gives_one_line(capsys):
    for args, message in [(["--processes=0"], "--processes=0: must be >= 1"),
                          (["--processes=2", "--cpu-devices=0"], "--cpu-devices=0: must be >= 1"),
                          ([], "the following arguments are required: --processes")]:
        assert main([*args, "--", "--env=unicycle"]) == 2
        assert capsys.readouterr().err.strip().splitlines() == [f"error: {message}"]


def test_each_process_gets_its_own_rank_and_devices():
    env = child_env({"XLA_FLAGS": "--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0"},
                    1, 3, 5555, cpu_devices=2)
    assert env["JAX_PROCESS_ID"] == "1" and env["JAX_NUM_PROCESSES"] == "3"
    assert env["JAX_COORDINATOR_ADDRESS"] == "127.0.0.1:5555" and env["JAX_PLATFORMS"] == "cpu"
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2", "--xla_backend_optimization_level=0"]
    assert "XLA_FLAGS" not in child_env({}, 0, 2, 5555, cpu_devices=None)
