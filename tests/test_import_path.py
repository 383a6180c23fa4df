"""Outside envs by import path: a Brax-style and a MuJoCo-Playground-style env defined here, built
through `envs.make("module:Factory")` and trained under ppo; the refusal of a cost-less env by the
safe algorithms; one-line errors for bad paths."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.base import Env, State
from conftest import tiny_config
from flax import struct
from mujoco import mjx

import envs
from nblc_jax.algos import ALGOS
from nblc_jax.trainer import make_train

MODULE = __name__  # the name pytest imported this file under, importable again by that name
GOAL = 1.0
COST_FROM = 1.3  # the slider's unsafe region is x > COST_FROM


class Slider(Env):
    """A Brax-style env: x'' = 2 a on a line, toward x = GOAL from x ~ U(-1, 1.5).

    The physics state is `pipeline_state` = (x, v); the cost, 1 where x > COST_FROM, is in
    `metrics` only (with_cost=False: no cost at all).
    """

    def __init__(self, with_cost: bool = True):
        self.with_cost = with_cost

    @property
    def observation_size(self):
        return 3

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "analytic"

    def _obs(self, s):
        return jnp.concatenate([s, jnp.array([GOAL]) - s[:1]])

    def reset(self, rng):
        s = jnp.stack([jax.random.uniform(rng, (), minval=-1.0, maxval=1.5), 0.0])
        zero = jnp.zeros(())
        metrics = {"cost": zero} if self.with_cost else {}
        return State(s, self._obs(s), zero, zero, metrics, {})

    def step(self, state, action):
        x, v = state.pipeline_state
        v = v + 0.1 * 2.0 * jnp.clip(action[0], -1.0, 1.0)
        s = jnp.stack([x + 0.1 * v, v])
        metrics = dict(state.metrics)
        if self.with_cost:
            metrics["cost"] = (s[0] > COST_FROM).astype(jnp.float32)
        return state.replace(
            pipeline_state=s, obs=self._obs(s), reward=-0.1 * jnp.abs(s[0] - GOAL), metrics=metrics
        )


@struct.dataclass
class PlaygroundState:
    """MuJoCo Playground's env state: the physics is `data`, an mjx.Data."""

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


SLIDER_XML = """
<mujoco>
  <option timestep="0.05" jacobian="sparse"><flag contact="disable"/></option>
  <worldbody>
    <body><joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <geom type="sphere" size="0.1" mass="0.5" contype="0" conaffinity="0"/></body>
  </worldbody>
  <actuator><motor joint="x" gear="1" ctrlrange="-1 1" ctrllimited="true"/></actuator>
</mujoco>
"""


class PlaygroundSlider:
    """The slider in MuJoCo Playground's style (no Brax base class): an MJX model stepped twice per
    env step, physics in `state.data`, the cost in `info`, a 'terminated' done when |x| > 3."""

    def __init__(self, goal: float = GOAL):
        self.goal = goal
        self.mjx_model = mjx.put_model(mujoco.MjModel.from_xml_string(SLIDER_XML))

    @property
    def observation_size(self):
        return 3

    @property
    def action_size(self):
        return self.mjx_model.nu

    def _obs(self, data):
        return jnp.concatenate([data.qpos, data.qvel, self.goal - data.qpos])

    def reset(self, rng):
        qpos = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.5)
        data = mjx.forward(self.mjx_model, mjx.make_data(self.mjx_model).replace(qpos=qpos))
        zero = jnp.zeros(())
        return PlaygroundState(data, self._obs(data), zero, zero, {}, {"cost": zero})

    def step(self, state, action):
        data = state.data.replace(ctrl=action)
        data = jax.lax.fori_loop(0, 2, lambda _, d: mjx.step(self.mjx_model, d), data)
        x = data.qpos[0]
        cost = (x > COST_FROM).astype(jnp.float32)
        return state.replace(
            data=data, obs=self._obs(data), reward=-0.1 * jnp.abs(x - self.goal),
            done=(jnp.abs(x) > 3.0).astype(jnp.float32), info={**state.info, "cost": cost},
        )


def make_playground_slider(**kwargs):
    """A factory, as an import path may name one instead of a class."""
    return PlaygroundSlider(**kwargs)


class DictObsSlider(PlaygroundSlider):
    """Playground's asymmetric observations: a dict of arrays, which the trainer does not take."""

    @property
    def observation_size(self):
        return {"state": (3,), "privileged_state": (4,)}


# ---------------------------------------------------------------------------- tests
def test_make_builds_both_styles_with_kwargs():
    brax_style = envs.make(f"{MODULE}:Slider")
    assert isinstance(brax_style, Slider) and brax_style.with_cost
    playground = envs.make(f"{MODULE}:make_playground_slider", goal=0.5)
    assert isinstance(playground, PlaygroundSlider) and playground.goal == 0.5
    assert envs.default_overrides(f"{MODULE}:Slider") == {"episode_length": 1000}
    with pytest.raises(envs.EnvError, match="bad --env-kwargs"):
        envs.make_from_spec(f"{MODULE}:Slider", {"colour": "red"})


@pytest.mark.parametrize("factory", ["Slider", "make_playground_slider"])
def test_ppo_trains_an_env_from_an_import_path(factory):
    name = f"{MODULE}:{factory}"
    env = envs.make(name)
    cfg = tiny_config(algo="ppo", episode_length=32)
    envs.check_compatible(env, cfg.spec, name)
    assert envs.has_cost(env)
    ts, m = jax.jit(make_train(cfg, env))(jax.random.PRNGKey(0))
    assert int(m["totals"].env_steps[-1]) == cfg.env_steps_per_seed
    assert int(m["totals"].episodes[-1]) > 0
    assert int(m["totals"].cost_steps[-1]) > 0  # the cost reached the trainer (metrics / info)
    for leaf in jax.tree.leaves((m, ts.params)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_safe_algorithms_refuse_an_env_without_cost_and_ppo_trains_it():
    name = f"{MODULE}:Slider"
    env = envs.make(name, with_cost=False)
    assert not envs.has_cost(env)
    envs.check_compatible(env, ALGOS["ppo"], name)
    for algo in ("ppo_lag", "cbf_ppo", "nblc", "nblc_no_lyapunov"):
        with pytest.raises(envs.EnvError) as err:
            envs.check_compatible(env, ALGOS[algo], name)
        message = str(err.value)
        assert "no cost" in message and "--algo=ppo" in message and "\n" not in message
    _, m = jax.jit(make_train(tiny_config(algo="ppo", episode_length=32), env))(jax.random.PRNGKey(0))
    assert int(m["totals"].cost_steps[-1]) == 0


def test_the_cli_reports_a_costless_env_in_one_line(tmp_path, capsys):
    from experiments.run import main

    rc = main([f"--env={MODULE}:Slider", '--env-kwargs={"with_cost": false}', "--algo=nblc",
               f"--out={tmp_path / 'run'}", "--seeds=1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "no cost" in err
    assert not (tmp_path / "run").exists()


def test_bad_import_paths_give_one_line_errors(tmp_path, monkeypatch):
    (tmp_path / "broken_env_module.py").write_text("raise RuntimeError('boom\\nsecond line')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cases = {
        "no_such_package_xyz.envs:Env": "cannot import no_such_package_xyz.envs",
        f"{MODULE}:NoSuchEnv": "has no attribute NoSuchEnv",
        f"{MODULE}:MODULE": "not a class or factory",
        "json:JSONDecoder": "not an env (it lacks reset, step, observation_size, action_size)",
        f"{MODULE}:DictObsSlider": "flat array observations",
        "broken_env_module:Env": "importing broken_env_module failed (RuntimeError: boom)",
        ":Env": "expected the form package.module:ClassOrFactory",
        f"{MODULE}:": "expected the form package.module:ClassOrFactory",
        "not_registered": "or package.module:ClassOrFactory",
    }
    for name, expected in cases.items():
        with pytest.raises(envs.EnvError) as err:
            envs.make_from_spec(name, {})
        assert expected in str(err.value) and "\n" not in str(err.value), (name, str(err.value))
