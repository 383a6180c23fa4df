"""The config: validation with one-line errors, derived sizes, JSON round trip."""

import dataclasses
import json
import typing

import pytest

from nblc_jax.config import Config, ConfigError


@pytest.mark.parametrize(
    "values, match",
    [
        ({"algo": "sac"}, "unknown algo 'sac'; choose one of: ppo, ppo_lag"),
        ({"num_envs": 0}, "num_envs=0: must be >= 1"),
        ({"num_envs": 2.5}, "num_envs=2.5: expected int"),
        ({"learning_rate": -1.0}, "learning_rate=-1.0: must be > 0"),
        ({"gamma": 1.5}, "gamma=1.5: must be in"),
        ({"lr_end_fraction": -0.1}, "lr_end_fraction=-0.1: must be in"),
        ({"feedback_probe": 1}, "feedback_probe=1: expected bool"),
        ({"normalize_observations": "yes"}, "expected bool"),
        ({"policy_hidden": [64, 0]}, "non-empty tuple of positive ints"),
        ({"clip_eps": float("nan")}, "clip_eps=nan: expected float"),
        ({"filter_mode": "magic"}, "unknown filter_mode"),
        ({"motion": "implicit"}, "unknown motion"),
        ({"lagrangian": "yes"}, "unknown lagrangian 'yes'; choose one of: auto, on, off"),
        ({"cert_extra_steps": -1}, "cert_extra_steps=-1: must be >= 0"),
        ({"circulation": -1.0}, "circulation=-1.0: must be >= 0"),
        ({"num_envs": 10, "unroll_length": 3, "num_minibatches": 4}, "not divisible"),
    ],
)
def test_invalid_values_raise_one_line_errors(values, match):
    with pytest.raises(ConfigError, match=match) as err:
        Config(**values)
    assert "\n" not in str(err.value)


def test_unknown_keys_are_rejected_with_the_valid_ones_listed():
    with pytest.raises(ConfigError, match="unknown config key\\(s\\) lr; valid keys: .*learning_rate"):
        Config.from_dict({"lr": 1e-3})
    with pytest.raises(ConfigError, match="lerning_rate \\(did you mean learning_rate\\?\\); valid keys"):
        Config.from_dict({"lerning_rate": 1e-3})


def test_json_round_trip_and_replace(tmp_path):
    c = Config(algo="nblc", policy_hidden=(32, 32), learning_rate=1e-3)
    path = tmp_path / "c.json"
    path.write_text(c.to_json())
    back = Config.from_json(str(path))
    assert back == c and back.policy_hidden == (32, 32)
    assert c.replace(num_envs=8).num_envs == 8 and c.num_envs == 256
    with pytest.raises(Exception):
        c.num_envs = 3  # frozen
    # a config of the version before keep_best_violation_free and lost_passes were switches loads
    old = {**c.to_dict(), "keep_best_violation_free": True, "lost_passes": True}
    assert Config.from_dict(old).keep_best_violation_free == "on"
    assert Config.from_dict(old).lost_passes == "infeasible"
    assert Config.from_dict({**old, "lost_passes": False}).lost_passes == "off"
    with pytest.raises(ConfigError, match="lost_passes"):
        Config.from_dict({**old, "lost_passes": "sometimes"})


def test_malformed_config_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        Config.from_json(str(bad))
    arr = tmp_path / "arr.json"
    arr.write_text(json.dumps([1, 2]))
    with pytest.raises(ConfigError, match="must hold a JSON object"):
        Config.from_json(str(arr))
    with pytest.raises(ConfigError, match="cannot read config file"):
        Config.from_json(str(tmp_path / "missing.json"))


def test_derived_sizes():
    c = Config(total_env_steps=10_000, num_envs=10, unroll_length=10, num_minibatches=5, num_evals=3)
    assert c.batch_size == 100 and c.minibatch_size == 20
    assert c.iters_per_eval == 34 and c.num_iterations == 102
    assert c.env_steps_per_seed == 10_200 >= c.total_env_steps


def _wrong_type(kind):
    """A value of another type than the field's (a bool is no int here, a string no number)."""
    return {bool: 1, int: "3", float: "x", str: 3}.get(kind, "64,64")  # tuples: a string


def _out_of_range(name, kind):
    """A value of the field's type outside its range, or None where every value is in range."""
    if kind is str:
        return "no-such-choice"
    if kind in (int, float):
        if name == "init_log_std":
            return 100.0
        if name == "correction_penalty":  # -1 is its auto
            return -0.5
        return kind(-1)
    if kind is bool:
        return None
    return [64, 0]  # tuple[int, ...]: a non-positive width


def test_every_field_rejects_a_wrong_type_and_an_out_of_range_value():
    """Table-driven over every field of Config: a new field without validation fails here."""
    hints = typing.get_type_hints(Config)
    fields = [f.name for f in dataclasses.fields(Config)]
    checked = 0
    for name in fields:
        kind = hints[name]
        cases = [_wrong_type(kind)] + ([v] if (v := _out_of_range(name, kind)) is not None else [])
        for value in cases:
            with pytest.raises(ConfigError) as err:
                Config.from_dict({name: value})
            assert str(err.value).startswith(f"{name}=") or f" {name} " in f" {err.value} ", (name, value, err.value)
            assert "\n" not in str(err.value)
            checked += 1
    unit = [n for n in fields if hints[n] is float and Config(**{n: 0.5}) and not _accepts(n, 1.5)]
    assert set(unit) == {"gamma", "gae_lambda", "lyap_warmup", "lr_end_fraction", "arm_accuracy"}
    bools = [n for n in fields if hints[n] is bool]
    assert checked == 2 * len(fields) - len(bools)  # a bool has no out-of-range value
    for name in fields:  # a key one letter off gets the field named back
        with pytest.raises(ConfigError, match=f"\\(did you mean {name}\\?\\)"):
            Config.from_dict({name + "x": 1})


def _accepts(name, value):
    try:
        Config(**{name: value})
        return True
    except ConfigError:
        return False


def test_the_auto_correction_penalty_follows_the_barrier_source():
    """-1 (the default): 0 for a barrier learned from the model, the experience value for one
    learned from the cost; any value >= 0 is used as given; other negatives are refused."""
    from nblc_jax.config import EXPERIENCE_CORRECTION_PENALTY
    from nblc_jax.parts import correction_penalty

    assert Config().correction_penalty == -1
    assert correction_penalty(Config(), experience=False) == 0.0
    assert correction_penalty(Config(), experience=True) == EXPERIENCE_CORRECTION_PENALTY > 0
    assert correction_penalty(Config(correction_penalty=0.2), experience=False) == 0.2
    assert correction_penalty(Config(correction_penalty=0.0), experience=True) == 0.0
    with pytest.raises(ConfigError, match="correction_penalty=-0.5: must be >= 0, or -1"):
        Config(correction_penalty=-0.5)


def test_a_run_directory_written_before_a_key_existed_keeps_its_old_behaviour(tmp_path):
    """from_saved (run directories) fills a missing key with what the old run did; from_json
    (a user's --config file) with today's default."""
    from nblc_jax.config import SAVED_BEFORE

    old = Config().to_dict()
    for key in SAVED_BEFORE:
        old.pop(key)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(old))
    saved, fresh = Config.from_saved(str(path)), Config.from_json(str(path))
    for key, value in SAVED_BEFORE.items():
        assert getattr(saved, key) == value and getattr(fresh, key) == getattr(Config(), key) != value
    path.write_text(json.dumps({**old, "circulation": 3.0}))  # a key the file has is kept
    assert Config.from_saved(str(path)).circulation == 3.0
