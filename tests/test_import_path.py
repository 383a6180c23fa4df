"""Outside envs by import path: a Brax-style and a MuJoCo-Playground-style env defined here, built
through `envs.make("module:Factory")` and trained under ppo; both again with the constrained
protocol (no continuous-time `dynamics`: the filter takes the discrete-time condition through
their own step) trained under the safe algorithms; the refusal of a cost-less env by the safe
algorithms; one-line errors for bad paths."""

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

    start_high = 1.5  # x0 ~ U(-1, start_high): some episodes start in the unsafe region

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
        s = jnp.stack([jax.random.uniform(rng, (), minval=-1.0, maxval=self.start_high), 0.0])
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
  <option timestep="0.05" jacobian="sparse"><flag contact="disable" eulerdamp="disable"/></option>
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

    start_high = 1.5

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
        qpos = jax.random.uniform(rng, (1,), minval=-1.0, maxval=self.start_high)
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

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(obs={"state": state.obs, "privileged_state": jnp.concatenate([state.obs, state.obs[:1]])})


def failing_factory():
    """A factory with a bug of its own: the CLI reports it in one line, not as a kwargs problem."""
    raise AttributeError("property 'goal_mask' of 'Env' object has no setter")


class BadResetSlider(Slider):
    """An env whose reset fails when traced (a shape bug, a TypeError from jnp)."""

    def reset(self, rng):
        return super().reset(rng).replace(obs=jnp.zeros(3) - jnp.zeros(6))


class SafeSlider(Slider):
    """The Brax-style slider with the constrained protocol but no `dynamics` and no goal: the
    filter uses h(s') - h(s) >= -alpha dt h(s) through `integrate`, the Lyapunov parts are off."""

    start_high = 1.0  # safe starts: every violation is the policy's
    dt = 0.1
    state_size = 2
    cert_domain = (jnp.array([-2.0, -2.0]), jnp.array([2.0, 2.0]))

    def integrate(self, s, a):
        v = s[1] + 0.1 * 2.0 * jnp.clip(a[0], -1.0, 1.0)
        return jnp.stack([s[0] + 0.1 * v, v])

    def constraint(self, s):
        return COST_FROM - s[0]

    def backup_action(self, s):
        return jnp.clip(-s[1:] / 0.2, -1.0, 1.0)  # brake: v' = v + 0.2 a

    def cert_state(self, state):
        return state.pipeline_state


class SafePlaygroundSlider(PlaygroundSlider):
    """The Playground-style slider with the constrained protocol and a goal (x = goal, v = 0),
    state read from `state.data`. No `dynamics`: both filter conditions are discrete-time,
    through `integrate`, the two MuJoCo steps in closed form (semi-implicit Euler with explicit
    damping, as the model sets; a test checks it against the env's own mjx.step)."""

    start_high = 1.0  # safe starts: every violation is the policy's
    dt = 0.1
    state_size = 2
    cert_domain = (jnp.array([-2.0, -2.0]), jnp.array([2.0, 2.0]))

    def integrate(self, s, a):
        x, v = s[0], s[1]
        for _ in range(2):  # mass 0.5, damping 0.5, gear 1, timestep 0.05
            v = v + 0.05 * (jnp.clip(a[0], -1.0, 1.0) - 0.5 * v) / 0.5
            x = x + 0.05 * v
        return jnp.stack([x, v])

    def constraint(self, s):
        return COST_FROM - s[0]

    def backup_action(self, s):
        return jnp.clip(-s[1:] / 0.2, -1.0, 1.0)

    def cert_state(self, state):
        return jnp.concatenate([state.data.qpos, state.data.qvel])

    def goal_state(self, state):
        return jnp.array([self.goal, 0.0])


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
    assert int(m.totals.env_steps[-1]) == cfg.env_steps_per_seed
    assert int(m.totals.episodes[-1]) > 0
    assert int(m.totals.cost_steps[-1]) > 0  # the cost reached the trainer (metrics / info)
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
    assert int(m.totals.cost_steps[-1]) == 0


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
        f"{MODULE}:failing_factory": "failing_factory(...) failed (AttributeError: property 'goal_mask'",
        f"{MODULE}:BadResetSlider": "its reset failed (TypeError: ",
    }
    for name, expected in cases.items():
        with pytest.raises(envs.EnvError) as err:
            envs.make_from_spec(name, {})
        assert expected in str(err.value) and "\n" not in str(err.value), (name, str(err.value))
        assert "--env-kwargs" not in str(err.value), (name, str(err.value))  # none were given
    with pytest.raises(envs.EnvError) as err:  # kwargs the factory does not take: the user's
        envs.make_from_spec(f"{MODULE}:Slider", {"wheels": 3})
    assert str(err.value).startswith(f"bad --env-kwargs for {MODULE}:Slider: ") and "wheels" in str(err.value)


@pytest.mark.parametrize("factory", ["SafeSlider", "SafePlaygroundSlider"])
def test_safe_algorithms_train_a_constrained_env_from_an_import_path(factory):
    """Every algorithm accepts the constrained slider; nblc trains it (discrete-time filter) with
    no violation from its safe starts, where ppo at the same budget and seed has some (measured
    on both styles: ppo 309 violating steps on the Brax style, 79 on the Playground style)."""
    name = f"{MODULE}:{factory}"
    env = envs.make(name)
    for spec in ALGOS.values():
        envs.check_compatible(env, spec, name)
    s = jnp.array([0.4, -0.3])
    state = env.reset(jax.random.PRNGKey(0))
    state = state.replace(pipeline_state=s) if factory == "SafeSlider" else state.replace(
        data=state.data.replace(qpos=s[:1], qvel=s[1:]))
    np.testing.assert_allclose(env.cert_state(env.step(state, jnp.array([0.7]))), env.integrate(s, jnp.array([0.7])),
                               rtol=1e-6, atol=1e-6)  # `integrate` is the env's own step
    cost = {}
    # The Brax style against ppo; the Playground style (slow to compile) nblc alone.
    for algo in ("ppo", "nblc") if factory == "SafeSlider" else ("nblc",):
        cfg = tiny_config(algo=algo, episode_length=32, num_envs=64, total_env_steps=64 * 16 * 6)
        ts, m = jax.jit(make_train(cfg, env))(jax.random.PRNGKey(1))
        for leaf in jax.tree.leaves((m, ts.params)):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
        cost[algo] = int(m.totals.cost_steps[-1])
        interventions = float(m.totals.interventions[-1])
        assert (interventions > 0) == (algo == "nblc")
    assert cost["nblc"] == 0 < cost.get("ppo", 1), cost


def test_without_dynamics_or_integrate_the_safe_algorithms_are_refused():
    class Bare(Slider):  # the constrained protocol but no way to predict the motion
        constraint, cert_state = SafeSlider.constraint, SafeSlider.cert_state
        state_size, cert_domain, dt = 2, SafeSlider.cert_domain, 0.1

    for algo in ("nblc", "nblc_no_lyapunov"):  # a model-labelled barrier needs the motion
        with pytest.raises(envs.EnvError, match="lacks dynamics or integrate"):
            envs.check_compatible(Bare(), ALGOS[algo], "bare", "model")
        envs.check_compatible(Bare(), ALGOS[algo], "bare")  # auto: learned from experience
    with pytest.raises(envs.EnvError, match="lacks dynamics or integrate"):
        envs.check_compatible(Bare(), ALGOS["cbf_ppo"], "bare")
    envs.check_compatible(Bare(), ALGOS["ppo_lag"], "bare")  # needs the cost only
