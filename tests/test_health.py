"""Numerical faults: a NaN forced into a parameter, an observation, the barrier's value, a loss
term, a gradient or the env's cost is caught in the iteration that meets it and named first
(`trainer.finite_checks`, `train_state.Health`); the command line stops on it (tests/test_cli.py)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config
from faulty_env import nan_after

import envs
from nblc_jax.param_keys import BARRIER, POLICY
from nblc_jax.train_state import first_non_finite
from nblc_jax.trainer import iteration, make_trainer


@functools.lru_cache
def _trainer(algo: str, env_name: str = "unicycle"):
    env = envs.make("unicycle") if env_name == "unicycle" else nan_after(field=env_name, after=1)
    trainer = make_trainer(tiny_config(algo=algo), env)
    return trainer, trainer.init(jax.random.PRNGKey(0))


def _after(parts, ts, n=2):
    """The health after n iterations (jitted once per parts)."""
    step = jax.jit(functools.partial(iteration, parts))
    for _ in range(n):
        ts = step(ts)
    health = jax.device_get(ts.health)
    return int(health.iteration), first_non_finite(health.flags)


def _nan_leaf(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return jax.tree.unflatten(treedef, [leaves[0].at[...].set(jnp.nan), *leaves[1:]])


def _poison_loss(value=False, grad=False):
    """A loss whose metrics (value=True) or gradient (grad=True, value unchanged) are NaN."""

    @jax.custom_vjp
    def nan_grad(x):
        return x

    nan_grad.defvjp(lambda x: (x, None), lambda _, g: (g * jnp.nan,))

    def wrap(loss):
        def poisoned(*args):
            total, metrics = loss(*args)
            if value:
                metrics = {**metrics, "ppo/policy_loss": metrics["ppo/policy_loss"] * jnp.nan}
            return (nan_grad(total) if grad else total), metrics
        return poisoned

    return wrap


def test_healthy_iterations_raise_no_flag():
    trainer, ts = _trainer("nblc")
    assert int(ts.health.iteration) == -1 and not any(bool(v) for v in ts.health.flags.values())
    assert _after(trainer.parts, ts) == (-1, [])


@pytest.mark.parametrize("fault, first", [
    ("parameter", "parameters/policy"),
    ("observation", "observation"),
    ("barrier value", "loss/barrier/"),  # finite parameters, an overflowing output
])
def test_a_nan_in_the_state_is_named_in_the_iteration_that_meets_it(fault, first):
    trainer, ts = _trainer("nblc")
    if fault == "parameter":
        ts = ts.replace(params={**ts.params, POLICY: _nan_leaf(ts.params[POLICY])})
    elif fault == "observation":
        ts = ts.replace(env=ts.env.replace(state=ts.env.state.replace(obs=ts.env.state.obs.at[3].set(jnp.nan))))
    else:  # every kernel of the barrier x 1e37: the tanh units saturate, the output overflows
        big = jax.tree.map(lambda x: x * 1e37 if x.ndim == 2 else x, ts.params[BARRIER])
        assert all(np.isfinite(x).all() for x in jax.tree.leaves(big))
        ts = ts.replace(params={**ts.params, BARRIER: big})
    it, names = _after(trainer.parts, ts)
    assert it == 0 and names and names[0].startswith(first), names


@pytest.mark.parametrize("fault, first", [
    ("loss", "loss/ppo/policy_loss"),
    ("gradient", "loss/update/grad_norm"),
    ("cost", "cost"),
])
def test_a_nan_in_a_loss_a_gradient_or_the_cost_is_named_first(fault, first):
    trainer, ts = _trainer("ppo", "cost" if fault == "cost" else "unicycle")
    parts = trainer.parts
    if fault != "cost":
        poisoned = _poison_loss(value=fault == "loss", grad=fault == "gradient")(parts.ppo_loss)
        parts = dataclasses.replace(parts, ppo_loss=poisoned)
    it, names = _after(parts, ts, n=1)
    assert it == 0 and names[0] == first, names
    if fault == "gradient":  # the loss itself stayed finite; the update spread the NaN
        assert "loss/ppo/policy_loss" not in names and any(n.startswith("updated parameters/") for n in names)
