"""The traced programs kept on disk (`nblc_jax.program_cache`): a stored program runs without
tracing and gives what jax.jit gives; anything in its key that changes, or a damaged entry,
traces again."""

import importlib
import os
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nblc_jax import program_cache


class Pair(NamedTuple):
    x: jax.Array
    n: jax.Array


def _traced_counter():
    calls = []

    def fn(pair, scale):
        calls.append(1)  # runs once per trace, never per call
        return {"y": jnp.sin(pair.x) * scale, "n": pair.n + 1, "none": None}

    return fn, calls


def _args():
    return Pair(jnp.arange(3.0), jnp.asarray(2, jnp.int32)), jnp.asarray(1.5)


def test_a_stored_program_runs_without_tracing_and_equals_jit(tmp_path):
    fn, calls = _traced_counter()
    args = _args()
    expected = jax.jit(fn)(*args)
    first = program_cache.prepare(fn, args, name="f", description={"a": 1}, directory=str(tmp_path))
    assert not first.loaded and len(calls) == 2 and len(os.listdir(tmp_path)) == 1
    second = program_cache.prepare(fn, args, name="f", description={"a": 1}, directory=str(tmp_path))
    assert second.loaded and len(calls) == 2  # not traced again
    out = second.compile()(*args)
    assert jax.tree.structure(out) == jax.tree.structure(expected) and out["none"] is None
    np.testing.assert_array_equal(out["y"], expected["y"])
    assert int(out["n"]) == 3
    assert jax.tree.map(lambda a: (a.shape, a.dtype), second.out) == jax.tree.map(lambda a: (a.shape, a.dtype), expected)


def test_a_change_of_description_shapes_or_a_damaged_entry_traces_again(tmp_path):
    fn, calls = _traced_counter()
    args = _args()
    d = str(tmp_path)
    program_cache.prepare(fn, args, name="f", description={"a": 1}, directory=d)
    assert not program_cache.prepare(fn, args, name="f", description={"a": 2}, directory=d).loaded
    assert not program_cache.prepare(fn, args, name="g", description={"a": 1}, directory=d).loaded
    longer = (Pair(jnp.arange(4.0), args[0].n), args[1])
    assert not program_cache.prepare(fn, longer, name="f", description={"a": 1}, directory=d).loaded
    assert len(os.listdir(d)) == 4
    for name in os.listdir(d):
        with open(os.path.join(d, name), "wb") as f:
            f.write(b"not a program")
    again = program_cache.prepare(fn, args, name="f", description={"a": 1}, directory=d)
    assert not again.loaded
    np.testing.assert_array_equal(again.compile()(*args)["y"], jnp.sin(args[0].x) * args[1])
    assert program_cache.prepare(fn, args, name="f", description={"a": 1}, directory=d).loaded  # rewritten
    assert not program_cache.prepare(fn, args, name="f", description={"a": 1}, directory=None).loaded


def test_the_code_fingerprint_sees_an_edited_module(tmp_path, monkeypatch):
    """A module outside site-packages (this project, a user's env) is part of the key by its
    source; editing it changes the key."""
    (tmp_path / "user_env_mod.py").write_text("SCALE = 1.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("user_env_mod")
    try:
        before = program_cache.code_fingerprint()
        assert program_cache.code_fingerprint() == before
        (tmp_path / "user_env_mod.py").write_text("SCALE = 2.50\n")
        assert program_cache.code_fingerprint() != before
    finally:
        sys.modules.pop(module.__name__, None)
