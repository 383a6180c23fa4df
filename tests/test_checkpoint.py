"""Checkpoints round-trip a training-state-like pytree, zero-size arrays (as in MJX data) included."""

import jax.numpy as jnp
import numpy as np
import pytest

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


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax's aborted reads
def test_a_checkpoint_of_another_state_is_refused_in_one_line(tmp_path):
    """A state with one more array (a newer TrainState) or another shape (another config)."""
    from nblc_jax.checkpoint import CheckpointMismatch

    ckpt = Checkpointer(str(tmp_path / "c"))
    ckpt.save(1, {"a": jnp.ones(3), "b": jnp.zeros((2, 2))}, {"eval_index": 1})
    for like in ({"a": jnp.ones(3), "b": jnp.zeros((2, 2)), "c": jnp.ones(1)},
                 {"a": jnp.ones(4), "b": jnp.zeros((2, 2))}):
        with pytest.raises(CheckpointMismatch, match="does not fit this run's training state") as err:
            ckpt.restore(like)
        assert "\n" not in str(err.value)
    ckpt.close()
