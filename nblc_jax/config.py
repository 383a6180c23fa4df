"""One typed, frozen, validated configuration for every algorithm.

`Config(**values)` checks every field on construction and raises `ConfigError` with a one-line
message; `Config.from_dict` also rejects unknown keys, and `to_dict` / `from_dict` round-trip
through JSON. Derived sizes (iterations, batch) are properties, never stored.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import typing
from typing import Any

from nblc_jax.algos import ALGOS


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


ACTIVATIONS = ("tanh", "relu", "swish", "elu")
FILTER_MODES = ("project", "reject")
CERT_SOURCES = ("auto", "model", "experience")
MOTIONS = ("auto", "continuous", "discrete")
SWITCHES = ("auto", "on", "off")
SHUFFLES = ("sort", "feistel")
# fields that were bools and are now string choices: a bool is read as (False, True) -> these
_WERE_BOOLS = {"keep_best_violation_free": ("off", "on"), "lost_passes": ("off", "infeasible")}
LOST_PASSES = ("off", "infeasible", "outside")
# the auto correction penalty where the barrier is learned from the cost (0 where it is learned
# from the model): a filter learned from visits is uncertain, and the penalty keeps the policy
# from leaning on it
EXPERIENCE_CORRECTION_PENALTY = 0.01


@dataclasses.dataclass(frozen=True)
class Config:
    """Hyperparameters of a training run. Times are in env steps unless stated."""

    # ---- run
    algo: str = "ppo"
    total_env_steps: int = 1_000_000  # per seed; rounded up to whole iterations
    num_envs: int = 256
    unroll_length: int = 32  # env steps per env per iteration
    episode_length: int = 300  # time limit (truncation, bootstrapped)
    num_evals: int = 10  # evaluations spread over training (plus one before it)
    num_eval_envs: int = 64  # episodes per evaluation
    final_eval_episodes: int = 256  # episodes per seed in the evaluation after training
    # the evaluation after training runs the parameters of each seed's best evaluation during
    # training (`metrics.better_evaluation`), on episodes of its own key stream
    keep_best: bool = True
    # keep_best: an evaluation in which no episode violated beats one in which any did (then the
    # order of `metrics.better_evaluation`): the filter's promise as the selection's first key.
    # auto: on where the barrier is learned from the cost alone (nothing certifies it but the
    # evaluations), off otherwise; on | off (an older config's true / false read as on / off)
    keep_best_violation_free: str = "auto"
    # ---- PPO
    num_minibatches: int = 8
    num_epochs: int = 4
    # the epochs' shuffles: feistel (nblc_jax.permutation: a keyed bijection, no sort; on 2 CPU
    # cores ppo 1.5x, nblc 1.25x faster) | sort (jax.random.permutation; results before 2026-12-25)
    shuffle: str = "feistel"
    learning_rate: float = 3e-4
    # the PPO learning rate falls linearly to this fraction of itself over training (1: constant)
    lr_end_fraction: float = 1.0
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    normalize_advantage: bool = True
    normalize_observations: bool = True
    obs_clip: float = 10.0
    reward_scaling: float = 1.0
    policy_hidden: tuple[int, ...] = (64, 64)
    value_hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = -0.5
    # ---- PPO-Lagrangian (algo ppo_lag)
    cost_limit: float = 1.0  # allowed cost per episode
    lagrange_init: float = 0.001
    lagrange_lr: float = 0.035
    # the Lagrangian on the episode cost in the policy's objective: auto = the algorithm's own
    # (ppo_lag), and on for a barrier learned from experience (the policy then learns from the
    # cost as well as being filtered by a barrier that is only as good as its data)
    lagrangian: str = "auto"
    # ---- safety filter
    filter_mode: str = "project"
    # experience-labelled barrier, where h(x) <= 0 (the barrier calls the state lost): the
    # proposal passes when no candidate keeps the condition (infeasible), or wherever h(x) <= 0
    # (outside: the filter acts only inside {h > 0}, the set it certifies), instead of the
    # candidate the filter would pick; off: the filter acts everywhere (an older config's true /
    # false read as infeasible / off)
    lost_passes: str = "infeasible"
    # experience-labelled barrier: the filter acts once the barrier classifies the replayed
    # labelled states at least this well (the smaller of its safe and unsafe accuracy, over the
    # last iteration's batches); 0: from the first cost on
    arm_accuracy: float = 0.0
    cbf_alpha: float = 5.0  # class-K gain in  grad h . f + alpha h >= 0
    cbf_margin: float = 0.0  # robustness margin: grad h . f + alpha h >= margin
    # deadlock breaker of a barrier's projection (`filter.cbf_project`, docs/method.md section 3):
    # a proposal lying d past the barrier's halfspace is moved by circulation * d along that
    # halfspace's boundary, the way it leans, before it is projected; 0: off (before 2026-12-24)
    circulation: float = 2.0
    oracle_alpha: float = 3.0  # first-order gain of the oracle's high-order CBF
    lyap_c: float = 0.1  # decrease rate in  grad V . f + c |s - s_goal|^2 <= delta
    lyap_slack_penalty: float = 0.1  # p in |a - a_nom|^2 + p delta^2 (delta in action units)
    lyap_warmup: float = 0.3  # fraction of training before a soft Lyapunov term enters the filter
    # reward -= coef * |a_exec - a_nom|^2 (docs/method.md, section 2); -1: auto, 0 where the
    # barrier is learned from the env's model and EXPERIENCE_CORRECTION_PENALTY where it is
    # learned from the cost (`Parts.correction_penalty`)
    correction_penalty: float = -1.0
    filter_iters: int = 1  # linearise-and-project rounds (1 is exact for control-affine f)
    # how the barrier and Lyapunov conditions see the motion: auto | continuous (the env's
    # dynamics at the step's start) | discrete (through the env's own step, integrate); a
    # barrier learned from experience always conditions on env.step (continuous is refused)
    motion: str = "auto"
    # the guard after a learned barrier's filter, by simulation. Model-labelled barrier: the pick
    # is executed only if the env's backup policy, taken from the state it leads to, keeps the
    # constraint for the labels' horizon, else the backup's own action (`safety_layer.backup_guard`).
    # Experience-labelled: the pick is executed only if it shortens the probes' time to a cost by
    # no more than its own step, else the probe that lasts longest (`safety_layer.probe_guard`).
    # An env with a model but no backup policy: the box corners held through the model instead
    # (`safety_layer.held_probe_guard`).
    # auto: on where the barrier is learned, the env has what the guard simulates (model:
    # `integrate`; experience: its step) and its step is not a physics
    # engine's (MJX: the simulated steps cost what env steps do); on | off
    backup_guard: str = "auto"
    # the probe guard checks the policy's proposal first and executes it wherever it passes,
    # the barrier filter's pick only where it does not, the longest-lasting probe where neither
    # does (false: the pick is checked alone, the form before 2026-12-24's twenty-first session)
    proposal_first: bool = True
    # the experience guard's horizon H: each probe action is held for H steps of the env's step
    guard_horizon: int = 40
    # ---- certificates
    cert_source: str = "auto"  # auto | model (labels from the env's model) | experience (cost only)
    cert_hidden: tuple[int, ...] = (32, 32)
    cert_lr: float = 1e-3
    lambda_b: float = 1.0
    lambda_l: float = 1.0
    cert_batch: int = 256  # sampled labelled states per gradient step
    cert_transitions: int = 256  # executed transitions per gradient step (Eq. 5, Eq. 6)
    # PPO epochs whose minibatch steps also step the certificates; 0: 1 for a model-labelled
    # barrier (pretrained), every epoch for one learned from experience (no pretraining)
    cert_epochs: int = 0
    cert_pretrain_steps: int = 1000  # gradient steps on domain samples before the first env step
    # model-labelled barrier: steps of uniformly random actions from the reset states whose
    # visited states join the buffers before the pretraining (0: uniform domain states only)
    cert_warm_start: int = 0
    # experience-labelled barrier: gradient steps of L_CBF alone per iteration, on top of the
    # joint steps (it has no pretraining; its replay grows every iteration)
    cert_extra_steps: int = 256
    replay_size: int = 8192  # capacity of each labelled-state buffer (domain, visited)
    replay_perturb: float = 0.02  # jitter around visited states, as a fraction of the domain
    barrier_eps: float = 0.02  # classification margin
    barrier_dot_eps: float = 0.0  # margin in the derivative hinge
    # the model's labels g are clearances in units of certificates.constraint_scale (1 for a
    # signed distance: metres for a state in metres), whatever units the env's constraint has
    barrier_buffer: float = 0.1  # states with g < buffer are labelled unsafe
    barrier_safe_margin: float = 0.05  # states with g >= buffer + this are labelled safe
    # steps of the env's backup policy behind each label: a floor, raised to the backup's own
    # closest-approach time (`certificates.backup_horizon`); the cost labels' horizon as given
    label_horizon: int = 10
    label_delay: int = 1  # steps of worst-case action before the backup takes over
    # experience labels: the policy's own (mean) action as one more probe (measured, not the
    # default: docs/dev-notes.md)
    feedback_probe: bool = False
    # experience labels: where the filter changed the proposal, the state the proposal leads to
    # (one simulated step, never executed) is labelled by its probes too (docs/method.md 4b)
    frontier_probe: bool = True
    # experience labels: the states where a probe first meets a cost are stored as unsafe and
    # count as seen (they arm the filter); measured, not the default (docs/results.md)
    probe_hits: bool = False
    lyap_eps: float = 0.01  # eps in V = |phi(s) - phi(s_goal)|^2 + eps |s - s_goal|^2

    # ------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for name, (off, on) in _WERE_BOOLS.items():  # configs written before they were switches
            if isinstance(getattr(self, name), bool):
                object.__setattr__(self, name, on if getattr(self, name) else off)
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            kind = hints[field.name]
            if kind is bool:
                ok = isinstance(value, bool)
            elif kind is int:
                ok = isinstance(value, int) and not isinstance(value, bool)
            elif kind is float:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                if ok:
                    object.__setattr__(self, field.name, float(value))
                    ok = math.isfinite(value)
            elif kind is str:
                ok = isinstance(value, str)
            else:  # tuple[int, ...]
                if isinstance(value, list):
                    value = tuple(value)
                    object.__setattr__(self, field.name, value)
                ok = isinstance(value, tuple) and len(value) > 0 and all(
                    isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value
                )
            if not ok:
                raise ConfigError(f"{field.name}={value!r}: expected {_type_name(kind)}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        _choice("algo", self.algo, tuple(ALGOS))
        _choice("activation", self.activation, ACTIVATIONS)
        _choice("filter_mode", self.filter_mode, FILTER_MODES)
        _choice("cert_source", self.cert_source, CERT_SOURCES)
        _choice("motion", self.motion, MOTIONS)
        _choice("lagrangian", self.lagrangian, SWITCHES)
        _choice("backup_guard", self.backup_guard, SWITCHES)
        _choice("keep_best_violation_free", self.keep_best_violation_free, SWITCHES)
        _choice("shuffle", self.shuffle, SHUFFLES)
        _choice("lost_passes", self.lost_passes, LOST_PASSES)
        for name in (
            "total_env_steps", "num_envs", "unroll_length", "episode_length", "num_evals",
            "num_eval_envs", "final_eval_episodes", "num_minibatches", "num_epochs", "filter_iters",
            "cert_batch", "cert_transitions", "replay_size", "label_horizon", "guard_horizon",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)}: must be >= 1")
        for name in (
            "learning_rate", "max_grad_norm", "clip_eps", "reward_scaling", "obs_clip",
            "cert_lr", "lagrange_lr", "cbf_alpha", "oracle_alpha", "lyap_eps",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name}={getattr(self, name)}: must be > 0")
        for name in (
            "value_coef", "entropy_coef", "cost_limit", "lagrange_init", "lyap_c",
            "lyap_slack_penalty", "lambda_b", "lambda_l", "cbf_margin", "circulation",
            "cert_pretrain_steps", "replay_perturb", "label_delay", "barrier_eps", "barrier_dot_eps",
            "cert_epochs", "cert_extra_steps", "cert_warm_start",
            "barrier_buffer", "barrier_safe_margin",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}={getattr(self, name)}: must be >= 0")
        if self.correction_penalty < 0 and self.correction_penalty != -1:
            raise ConfigError(f"correction_penalty={self.correction_penalty}: must be >= 0, or -1 (auto)")
        for name in ("gamma", "gae_lambda", "lyap_warmup", "lr_end_fraction", "arm_accuracy"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name}={getattr(self, name)}: must be in [0, 1]")
        # a std beyond [e^-20, e^5] leaves the float32 Gaussian log-probs (1 / std^2 terms) ill-conditioned
        if not -20.0 <= self.init_log_std <= 5.0:
            raise ConfigError(f"init_log_std={self.init_log_std}: must be in [-20, 5]")
        if self.batch_size % self.num_minibatches:
            raise ConfigError(
                f"num_envs * unroll_length = {self.batch_size} is not divisible by "
                f"num_minibatches={self.num_minibatches}"
            )

    # ------------------------------------------------------------ derived sizes
    @property
    def batch_size(self) -> int:
        """Transitions collected per iteration (all envs)."""
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def iters_per_eval(self) -> int:
        total_iters = math.ceil(self.total_env_steps / self.batch_size)
        return max(1, math.ceil(total_iters / self.num_evals))

    @property
    def num_iterations(self) -> int:
        return self.iters_per_eval * self.num_evals

    @property
    def env_steps_per_seed(self) -> int:
        """Env steps one seed actually takes (total_env_steps rounded up)."""
        return self.num_iterations * self.batch_size

    @property
    def spec(self):
        """The algorithm's components (see `nblc_jax.algos`)."""
        return ALGOS[self.algo]

    # ------------------------------------------------------------ io
    def replace(self, **changes: Any) -> "Config":
        return Config.from_dict({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "Config":
        if not isinstance(values, dict):
            raise ConfigError(f"a config must be a JSON object, got {type(values).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            guesses = [g for k in unknown for g in difflib.get_close_matches(k, known, n=1)]
            hint = f" (did you mean {', '.join(guesses)}?)" if guesses else ""
            raise ConfigError(
                f"unknown config key(s) {', '.join(unknown)}{hint}; valid keys: {', '.join(sorted(known))}"
            )
        return cls(**values)

    @classmethod
    def from_json(cls, path: str) -> "Config":
        return cls.from_dict(load_json_object(path))

    @classmethod
    def from_saved(cls, path: str) -> "Config":
        """The config of a run directory (its config.json holds every key the code of its day
        had): a key added since then takes the value in SAVED_BEFORE, what that run did, so
        that resuming or re-evaluating an old run does not change it. A user's --config file
        takes today's defaults instead (`from_json`)."""
        values = load_json_object(path)
        return cls.from_dict({**{k: v for k, v in SAVED_BEFORE.items() if k not in values}, **values})

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


# Keys added after run directories were first written whose default changes what a run does,
# with the value a run written before the key existed ran with (`Config.from_saved`).
SAVED_BEFORE: dict[str, Any] = {"circulation": 0.0}  # the deadlock breaker, 2026-12-24


def load_json_object(path: str) -> dict[str, Any]:
    """Reads a JSON object from `path`, raising ConfigError with a one-line reason."""
    try:
        with open(path) as f:
            values = json.load(f)
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {path} is not valid JSON: {e.msg} (line {e.lineno})") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a JSON object")
    return values


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"unknown {name} {value!r}; choose one of: {', '.join(choices)}")


def _type_name(kind: Any) -> str:
    if typing.get_origin(kind) is tuple:
        return "a non-empty tuple of positive ints"
    return kind.__name__
