"""Checkpoints round-trip a training-state-like pytree, zero-size arrays (as in MJX data) included."""

import jax.numpy as jnp
import numpy as np

from nblc_jax.checkpoint import Checkpointer


def test_round_trip_with_zero_size_leaves(tmp_path):
    state = {"w": jnp.arange(6.0).reshape(2, 3), "act": jnp.zeros((4, 0)), "n": jnp.int32(7),
             "nested": (jnp.ones(3), jnp.zeros((0,), jnp.int32))}
    ckpt = Checkpointer(str(tmp_path / "ckpt"))
    ckpt.save(3, state, {"eval_index": 3})
    like = {"w": jnp.zeros((2, 3)), "act": jnp.zeros((4, 0)), "n": jnp.int32(0),
            "nested": (jnp.zeros(3), jnp.zeros((0,), jnp.int32))}
    restored, extra = ckpt.restore(like)
    ckpt.close()
    assert extra == {"eval_index": 3}
    np.testing.assert_array_equal(restored["w"], state["w"])
    np.testing.assert_array_equal(restored["nested"][0], state["nested"][0])
    assert int(restored["n"]) == 7
    assert restored["act"].shape == (4, 0) and restored["nested"][1].shape == (0,)
