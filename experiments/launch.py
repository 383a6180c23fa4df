"""Start one run as several processes on this machine (jax.distributed with a local coordinator).

    python -m experiments.launch --processes=N [--cpu-devices=K] [--grace=S] -- RUN ARGS...

Starts N copies of `python -m experiments.run --distributed RUN ARGS...`, process i with
$JAX_PROCESS_ID=i, $JAX_NUM_PROCESSES=N and $JAX_COORDINATOR_ADDRESS on a free port of
127.0.0.1 (process 0 serves it). --cpu-devices=K gives every process K CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=K, JAX_PLATFORMS=cpu); without it each
process sees what the environment gives it. Process 0's output is passed through (gloo's
connection notices left out); the others' stderr is kept and shown only if that process fails.

Ctrl-C (SIGINT) or SIGTERM is forwarded to every process once; those still running S seconds
later are killed. When one process fails (non-zero exit or a signal) while others run, the
others are stopped at once (SIGTERM, then SIGKILL after S seconds) and one line says which
failed and how. Exit code: the processes' own where they agree (0 done, 1 diverged, 2 bad
input, 130 interrupted), else the first failure's (1 for a signal). The processes die with the
launcher (Linux: PR_SET_PDEATHSIG), so a killed launcher leaves none behind.
"""

from __future__ import annotations

import argparse
import collections
import os
import signal
import socket
import subprocess
import sys
import threading
import time

GLOO_NOTICE = "[Gloo] Rank "  # gloo prints one line per connection it makes


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise UsageError(message)


def free_port() -> int:
    """A TCP port of 127.0.0.1 free now (the OS's pick; another program could take it before
    process 0 binds it, which then fails in one line)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(base: dict[str, str], i: int, n: int, port: int, cpu_devices: int | None) -> dict[str, str]:
    """The environment of process i of n."""
    env = {**base, "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}", "JAX_COORDINATOR_BIND_ADDRESS": f"127.0.0.1:{port}",
           "JAX_NUM_PROCESSES": str(n), "JAX_PROCESS_ID": str(i), "PYTHONUNBUFFERED": "1"}
    if cpu_devices is not None:
        flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
        env["XLA_FLAGS"] = " ".join([f"--xla_force_host_platform_device_count={cpu_devices}", *flags])
        env["JAX_PLATFORMS"] = "cpu"
    return env


def _die_with_parent():
    """Runs in the child before exec: SIGKILL it when the launcher dies (Linux only)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _pump(stream, sink, keep: collections.deque | None):
    """Copies a child's lines to `sink` (None: drop), gloo's notices left out; keeps the last
    lines in `keep`."""
    for line in iter(stream.readline, ""):
        if line.startswith(GLOO_NOTICE):
            continue
        if keep is not None:
            keep.append(line.rstrip("\n"))
        if sink is not None:
            sink.write(line)
            sink.flush()
    stream.close()


def describe(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class Group:
    """The N processes of a run and their output pumps."""

    def __init__(self, cmd: list[str], n: int, cpu_devices: int | None, port: int):
        self.cmd, self.n, self.cpu_devices, self.port = cmd, n, cpu_devices, port
        self.procs, self.tails, self.pumps = [], [], []

    def start(self) -> None:
        """Starts the processes and their pumps (supervise calls it once its signal handlers
        are in place, so that a Ctrl-C during the start is handled like any other)."""
        for i in range(self.n):
            p = subprocess.Popen(self.cmd, env=child_env(dict(os.environ), i, self.n, self.port, self.cpu_devices),
                                 text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                                 preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
            tail = collections.deque(maxlen=20)
            out, err = (sys.stdout, sys.stderr) if i == 0 else (None, None)
            pumps = [threading.Thread(target=_pump, args=(p.stdout, out, None), daemon=True),
                     threading.Thread(target=_pump, args=(p.stderr, err, tail), daemon=True)]
            self.procs.append(p)
            self.tails.append(tail)
            self.pumps += pumps
            for t in pumps:
                t.start()

    def codes(self) -> list[int | None]:
        return [p.poll() for p in self.procs]

    def signal_all(self, sig, first: int = 0) -> None:
        """Sends `sig` to processes first.. that are still running."""
        for p in self.procs[first:]:
            if p.poll() is None:
                try:
                    p.send_signal(sig)
                except ProcessLookupError:
                    pass

    def wait_all(self, grace: float) -> None:
        """Waits up to `grace` s for every process, then SIGKILLs the rest."""
        end = time.monotonic() + grace
        while time.monotonic() < end and any(c is None for c in self.codes()):
            time.sleep(0.05)
        self.signal_all(signal.SIGKILL)
        for p in self.procs:
            p.wait()
        for t in self.pumps:
            t.join(timeout=2)


def supervise(group: Group, grace: float, poll: float = 0.05) -> int:
    """Starts the group and waits for it; stops it when one process fails or a signal comes.
    Exit code."""
    n = group.n
    stop: list[int] = []
    told = [0]  # how many processes have been sent the SIGINT

    def on_signal(sig, _frame):
        if stop:  # a second Ctrl-C: no more waiting
            group.signal_all(signal.SIGKILL)
        stop.append(sig)
        told[0] = len(group.procs)
        group.signal_all(signal.SIGINT)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        group.start()
        while True:
            codes = group.codes()
            if stop:
                group.signal_all(signal.SIGINT, told[0])  # those started after the signal came (once each)
                group.wait_all(grace)
                return 130
            if all(c is not None for c in codes):
                break
            failed = [i for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:
                time.sleep(0.2)  # the others may be exiting too (the same bad input, say)
                codes = group.codes()
                if all(c is not None for c in codes):
                    break
                first = failed[0]
                group.signal_all(signal.SIGTERM)
                group.wait_all(grace)
                last = next((line for line in reversed(group.tails[first]) if line.strip()), "")
                print(f"error: process {first} of {n} {describe(codes[first])}; stopped the other "
                      f"{n - 1}" + (f" (its last line: {last})" if first and last else ""), file=sys.stderr, flush=True)
                return codes[first] if codes[first] > 0 else 1
            time.sleep(poll)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    group.wait_all(grace)
    if len(set(codes)) == 1:
        return codes[0] if codes[0] >= 0 else 1
    first = next(i for i, c in enumerate(codes) if c != 0)
    last = next((line for line in reversed(group.tails[first]) if line.strip()), "")
    print(f"error: process {first} of {n} {describe(codes[first])}, the others with "
          f"{sorted(set(codes) - {codes[first]})}" + (f" (its last line: {last})" if first and last else ""),
          file=sys.stderr, flush=True)
    return codes[first] if codes[first] > 0 else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    own, run_args = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = _Parser(prog="python -m experiments.launch", description=__doc__.split("\n\n")[0])
    p.add_argument("--processes", type=int, required=True, help="how many processes")
    p.add_argument("--cpu-devices", type=int, default=None, help="CPU devices per process (forced; JAX_PLATFORMS=cpu)")
    p.add_argument("--grace", type=float, default=10.0, help="seconds a stopped process gets before SIGKILL")
    try:
        args = p.parse_args(own)
        if args.processes < 1:
            raise UsageError(f"--processes={args.processes}: must be >= 1")
        if args.cpu_devices is not None and args.cpu_devices < 1:
            raise UsageError(f"--cpu-devices={args.cpu_devices}: must be >= 1")
        if args.grace < 0:
            raise UsageError(f"--grace={args.grace}: must be >= 0")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cmd = [sys.executable, "-m", "experiments.run", "--distributed", *[a for a in run_args if a != "--distributed"]]
    return supervise(Group(cmd, args.processes, args.cpu_devices, free_port()), args.grace)


if __name__ == "__main__":
    sys.exit(main())
