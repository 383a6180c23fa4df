"""Checkpoints round-trip a training-state-like pytree, zero-size arrays (as in MJX data) included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nblc_jax.checkpoint import Checkpointer


@pytest.mark.parametrize("packed", [True, False], ids=["packed", "per-leaf"])
def test_round_trip_with_zero_size_leaves(tmp_path, monkeypatch, packed):
    """Both forms (one array per dtype in one process; per leaf under several processes) round-trip,
    with mixed dtypes, and `load_arrays` reads the same leaves back."""
    from nblc_jax import checkpoint

    if not packed:
        monkeypatch.setattr(checkpoint, "_packable", lambda leaves: False)
    state = {"w": jnp.arange(6.0).reshape(2, 3), "act": jnp.zeros((4, 0)), "n": jnp.int32(7),
             "nested": (jnp.ones(3), jnp.zeros((0,), jnp.int32)), "k": jnp.array([3, 4], jnp.uint32),
             "b": jnp.array([True, False, True]), "v": -jnp.arange(4.0)}
    ckpt = Checkpointer(str(tmp_path / "ckpt"))
    ckpt.save(3, state, {"eval_index": 3})
    like = jax.tree.map(jnp.zeros_like, state)
    restored, extra = ckpt.restore(like)
    ckpt.close()
    assert (tmp_path / "ckpt" / "3" / "layout").is_dir() == packed
    assert extra == {"eval_index": 3}
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    read = checkpoint.load_arrays(str(tmp_path / "ckpt"), 3)
    want = [x for x in jax.tree.leaves(state) if x.size > 0]
    assert len(read) == len(want)
    for got, w in zip(read, want):
        np.testing.assert_array_equal(got, w)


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
