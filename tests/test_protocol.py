"""The env protocol read once (`nblc_jax.protocol.EnvProtocol`): what each registered task and its
cost-only view provide, and what the compatibility check refuses for want of a piece."""

import pytest

import envs
from nblc_jax.algos import ALGOS
from nblc_jax.protocol import MODEL_PIECES, EnvProtocol, observation_size, reports_cost, reports_goal


@pytest.mark.parametrize("name", ["unicycle", "quadrotor"])
def test_registered_tasks_have_the_model_and_their_cost_only_view_only_dt(name):
    env = envs.make(name)
    full, bare = EnvProtocol.of(env), EnvProtocol.of(envs.cost_only(env))
    assert full.has_model and full.missing(MODEL_PIECES) == []
    assert not bare.has_model and bare.dt == env.dt
    assert bare.missing(MODEL_PIECES) == ["cert_domain", "cert_state", "constraint", "state_size"]
    assert reports_cost(env) and reports_cost(envs.cost_only(env)) and reports_goal(env)
    # the observation's size traced from reset (Brax's own property runs a reset eagerly)
    assert observation_size(env) == observation_size(envs.cost_only(env)) == env.observation_size


class _Bare:
    """The unicycle's Brax members and cost, and only the protocol pieces given here."""

    def __init__(self, **pieces):
        inner = envs.make("unicycle")
        self.reset, self.step = inner.reset, inner.step
        self.observation_size, self.action_size = inner.observation_size, inner.action_size
        self.__dict__.update(pieces)


def test_a_piece_set_to_none_counts_as_missing_and_the_check_names_what_is_missing():
    inner = envs.make("unicycle")
    assert EnvProtocol.of(_Bare()).missing(MODEL_PIECES) == sorted(MODEL_PIECES)
    assert EnvProtocol.of(_Bare(dynamics=None, integrate=inner.integrate)).has_motion
    assert not EnvProtocol.of(_Bare(dynamics=None)).has_motion
    with pytest.raises(envs.EnvError, match="lacks constraint, dynamics or integrate, which"):
        envs.check_compatible(_Bare(), ALGOS["cbf_ppo"], "bare")
    model = {p: getattr(inner, p) for p in MODEL_PIECES if p != "dt"}
    with pytest.raises(envs.EnvError, match="lacks dt, which"):
        envs.check_compatible(_Bare(**model, integrate=inner.integrate), ALGOS["nblc"], "bare", "model")
    envs.check_compatible(_Bare(), ALGOS["nblc"], "bare")  # learns from the cost: nothing missing


def test_the_motion_setting_picks_the_condition_and_the_check_asks_for_its_piece():
    """config `motion`: auto (continuous where the env has dynamics), continuous or discrete."""
    from nblc_jax.safety_layer import motion_model

    inner = envs.make("unicycle")
    assert motion_model(inner)["dynamics"] is not None
    discrete = motion_model(inner, kind="discrete")
    assert discrete["dynamics"] is None and discrete["step"] == inner.integrate and discrete["dt"] == inner.dt
    model = {p: getattr(inner, p) for p in MODEL_PIECES}
    stepped = _Bare(**model, integrate=inner.integrate)  # no dynamics
    assert motion_model(stepped)["dynamics"] is None
    with pytest.raises(ValueError, match="needs the env's dynamics"):
        motion_model(stepped, kind="continuous")
    with pytest.raises(envs.EnvError, match="lacks dynamics, which"):
        envs.check_compatible(stepped, ALGOS["nblc"], "bare", "model", "continuous")
    envs.check_compatible(stepped, ALGOS["nblc"], "bare", "model", "discrete")
    with pytest.raises(envs.EnvError, match="lacks integrate, which"):
        envs.check_compatible(_Bare(**model, dynamics=inner.dynamics), ALGOS["nblc"], "bare", "model", "discrete")
