"""Traced and lowered programs kept on disk (`jax.export`), so that a second run of the same
code, config and shapes skips Python tracing and lowering, not only XLA's compile.

JAX's persistent compilation cache (`xla_options.use_compilation_cache`) saves the XLA compile
only: its key is a hash of the lowered program, so every process still traces and lowers each
program to compute it. On the MJX tasks that is most of a warm start (the MJX step is traced and
batched everywhere it runs: the rollout, the filter, the labels, the evaluation). A `Program`
here is what tracing and lowering produce, the StableHLO of `jax.export.Exported` with the
output's tree structure, stored under a key of everything that determines it:

    key = sha256(program name, the caller's `description` (config, env, seeds, ...), the input
                 leaves' shapes and dtypes, `code_fingerprint()`, jax's config values, the
                 Python version, backend, device kind, device and process counts)

`code_fingerprint()` hashes the source of every imported module outside the interpreter's own
directories (this project when installed editable, a user's env module) and the versions of
the installed packages programs are built from. Anything else a program depends on (a data file
an env reads, an installed package edited in place) is not in the key: the caller decides where
the cache applies (the CLI: registered tasks and `brax:` envs, one device, one process).

Cold or warm, the compiled program is `jax.jit(exported.call)` on the flat input leaves, so a
run that loads an entry runs the very program of the run that stored it. An entry that cannot be
read or whose inputs do not match is rebuilt; one that cannot be written is skipped (it costs
the next process a trace, nothing in this one). Serialising needs the `flatbuffers` package;
without it `available()` is False and callers trace as before.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import sys
import sysconfig
from typing import Any, Callable, NamedTuple

import jax

# Installed distributions whose code goes into the programs: their versions stand for their source.
PACKAGES = ("nblc-jax", "jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "chex",
            "numpy", "ml_dtypes")
SUFFIX = ".jaxprog"
_FORMAT = 1  # the layout of an entry (below); bump on change
_NOT_TRACING = ("cache", "log_compiles", "explain", "traceback")  # jax config names left out of the key


def available() -> bool:
    """Whether programs can be serialised here (`jax.export` needs the `flatbuffers` package)."""
    try:
        import flatbuffers  # noqa: F401
    except ImportError:
        return False
    return True


@functools.cache
def _system_dirs() -> tuple[str, ...]:
    paths = sysconfig.get_paths()
    dirs = {paths[k] for k in ("stdlib", "platstdlib", "purelib", "platlib") if k in paths}
    return tuple(sorted(os.path.realpath(d) + os.sep for d in dirs))


@functools.cache
def _outside_system(path: str) -> str | None:
    """The real path of a module file outside the interpreter's directories, else None."""
    real = os.path.realpath(path)
    return None if real.startswith(_system_dirs()) else real


@functools.cache
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def code_fingerprint() -> str:
    """sha256 of the code programs are traced from: the source of every imported module that
    lives outside the interpreter's standard library and site-packages, and `PACKAGES`' versions."""
    h = hashlib.sha256()
    for name in PACKAGES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)};".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=-;".encode())
    files = set()
    for module in list(sys.modules.values()):
        path = getattr(module, "__file__", None)
        real = _outside_system(path) if path and path.endswith(".py") else None
        if real is not None and os.path.isfile(real):
            files.add(real)
    for path in sorted(files):
        st = os.stat(path)
        h.update(f"{path}:{_file_digest(path, st.st_mtime_ns, st.st_size)};".encode())
    return h.hexdigest()


def _avals(leaves) -> list[jax.ShapeDtypeStruct]:
    return [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]


def program_key(name: str, description: Any, leaves) -> str:
    """The entry name of program `name` for `description` (JSON-able) on input `leaves`."""
    device = jax.devices()[0]
    tracing = {k: repr(v) for k, v in jax.config.values.items() if not any(t in k for t in _NOT_TRACING)}
    blob = json.dumps({
        "format": _FORMAT, "name": name, "description": description,
        "inputs": [(list(a.shape), str(a.dtype)) for a in _avals(leaves)],
        "code": code_fingerprint(), "jax_config": tracing, "python": sys.version,
        "backend": jax.default_backend(), "device": getattr(device, "device_kind", str(device)),
        "devices": jax.device_count(), "processes": jax.process_count(),
    }, sort_keys=True, default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


class Program(NamedTuple):
    """A traced and lowered program on flat inputs: its `jax.export.Exported`, the input and
    output tree structures, and whether it was loaded from disk."""

    exported: Any
    in_tree: Any
    out_tree: Any
    loaded: bool

    @property
    def out(self):
        """The output's structure, as a tree of ShapeDtypeStructs."""
        return jax.tree.unflatten(self.out_tree, _avals(self.exported.out_avals))

    def compile(self, **jit_kwargs) -> Callable:
        """The program compiled (`jax.jit(exported.call, **jit_kwargs)`), called with arguments
        of the structure it was made for; returns the output tree."""
        compiled = jax.jit(self.exported.call, **jit_kwargs).lower(*_avals(self.exported.in_avals)).compile()
        in_tree, out_tree = self.in_tree, self.out_tree

        def call(*args):
            leaves, tree = jax.tree.flatten(args)
            if tree != in_tree:
                raise TypeError(f"program called with {tree}, made for {in_tree}")
            return jax.tree.unflatten(out_tree, compiled(*leaves))

        return call


def _load(path: str, avals) -> tuple[Any, Any] | None:
    from jax import export

    try:
        with open(path, "rb") as f:
            entry = pickle.load(f)
        exported = export.deserialize(bytearray(entry["exported"]))
        out_tree = entry["out_tree"]
    except Exception:  # noqa: BLE001 - a partial, corrupt or foreign entry: rebuild it
        return None
    if [(a.shape, a.dtype) for a in exported.in_avals] != [(a.shape, a.dtype) for a in avals]:
        return None
    return exported, out_tree


def _save(path: str, exported, out_tree) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(tmp, "wb") as f:
            pickle.dump({"exported": bytes(exported.serialize()), "out_tree": out_tree}, f)
        os.replace(tmp, path)
    except (OSError, pickle.PicklingError, TypeError, AttributeError):
        if os.path.exists(tmp):
            os.remove(tmp)


def prepare(fn: Callable, args: tuple, *, name: str, description: Any, directory: str | None) -> Program:
    """`fn` traced and lowered for `args` (a tuple of pytrees of arrays or ShapeDtypeStructs),
    or loaded from `directory` where an entry of the same key is there (None: traced, not kept).
    """
    from jax import export

    leaves, in_tree = jax.tree.flatten(args)
    avals = _avals(leaves)
    path = os.path.join(directory, program_key(name, description, leaves) + SUFFIX) if directory else None
    hit = _load(path, avals) if path and os.path.exists(path) else None
    if hit is not None:
        return Program(hit[0], in_tree, hit[1], True)
    box = {}

    def flat(*xs):
        out_leaves, box["out_tree"] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
        return out_leaves

    exported = export.export(jax.jit(flat))(*avals)
    if path:
        _save(path, exported, box["out_tree"])
    return Program(exported, in_tree, box["out_tree"], False)
