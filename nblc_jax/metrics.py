"""Metrics of a run, computed from what the trainer records; plain NumPy, usable on their own
(`better_evaluation`, which the trainer calls inside jit, in jax.numpy).

Evaluation arrays hold one entry per episode (the `evaluate` layout: return, length, cost,
cost_steps, reached, interventions, infeasible, correction). Totals are the trainer's cumulative counters.
All rates are fractions of env steps unless named per episode.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax.numpy as jnp
import numpy as np


def _f(x) -> float:
    return float(np.asarray(x))


def eval_summary(ev: Mapping[str, Any], has_goal: bool = True) -> dict[str, Any]:
    """Summary of evaluation episodes (arrays of any shape, one entry per episode).

    violation_rate = sum(steps with cost > 0) / sum(episode steps); safety_rate = 1 - that;
    goal_reach_rate = fraction of episodes that reached the goal (None without a goal);
    episodes_with_violation = count of episodes with at least one such step.
    """
    ret = np.asarray(ev["return"], np.float64).ravel()
    length = np.asarray(ev["length"], np.float64).ravel()
    cost = np.asarray(ev["cost_steps"], np.float64).ravel()
    steps = max(length.sum(), 1.0)
    violation = cost.sum() / steps
    out = {
        "episodes": int(ret.size),
        "episode_return_mean": float(ret.mean()),
        "episode_return_std": float(ret.std()),
        "episode_length_mean": float(length.mean()),
        "violation_rate": float(violation),
        "safety_rate": float(1.0 - violation),
        "goal_reach_rate": float(np.asarray(ev["reached"]).mean()) if has_goal else None,
        "episodes_with_violation": int((cost > 0).sum()),
        "reward_to_constraint": reward_to_constraint(ret, cost),
    }
    if "interventions" in ev:
        out["intervention_rate"] = float(np.asarray(ev["interventions"]).sum() / steps)
    return out


def better_evaluation(ret, cost, best_ret, best_cost, cost_limit: float | None = None):
    """Whether an evaluation with mean episode return `ret` and mean episode cost `cost` beats
    the best so far (`best_ret`, `best_cost`). Scalars or arrays; jittable.

    Without a cost limit, by return. With one, the constrained problem's order: an evaluation
    within the limit (cost <= cost_limit) beats one outside it; two within it compare by return,
    two outside it by cost. Ties go to the newer evaluation.
    """
    by_return = ret >= best_ret
    if cost_limit is None:
        return by_return
    feasible, best_feasible = cost <= cost_limit, best_cost <= cost_limit
    return jnp.where(feasible != best_feasible, feasible, jnp.where(feasible, by_return, cost <= best_cost))


def train_summary(totals: Any) -> dict[str, Any]:
    """Training-time rates over all env steps of all seeds, from cumulative counters.

    `totals` has the fields of `nblc_jax.train_state.Totals`, each of shape (seeds,) or scalar.
    """
    steps = max(_f(np.sum(totals.env_steps)), 1.0)
    episodes = max(_f(np.sum(totals.episodes)), 1.0)
    violation = _f(np.sum(totals.cost_steps)) / steps
    return {
        "env_steps": int(np.sum(totals.env_steps)),
        "violation_rate": violation,
        "safety_rate": 1.0 - violation,
        "episodes": int(np.sum(totals.episodes)),
        "episode_return_mean": _f(np.sum(totals.return_sum)) / episodes,
        "episode_cost_mean": _f(np.sum(totals.episode_cost_sum)) / episodes,
    }


def filter_summary(totals: Any) -> dict[str, float]:
    """Filter rates over all training steps: intervention, infeasibility, mean correction, and
    the guard's overrides (`safety_layer.backup_guard` or `probe_guard`)."""
    steps = max(_f(np.sum(totals.env_steps)), 1.0)
    return {
        "intervention_rate": _f(np.sum(totals.interventions)) / steps,
        "infeasible_rate": _f(np.sum(totals.infeasible)) / steps,
        "mean_correction": _f(np.sum(totals.correction_sum)) / steps,
        "guard_rate": _f(np.sum(totals.guarded)) / steps,
    }


def totals_delta(new: Any, old: Any) -> dict[str, np.ndarray]:
    """Per-seed differences of two snapshots of the cumulative counters (a chunk's own counts)."""
    return {k: np.asarray(getattr(new, k)) - np.asarray(getattr(old, k)) for k in new.__dataclass_fields__}


# ---------------------------------------------------------------------------- curve metrics
def training_stability(returns: np.ndarray) -> float:
    """1 - (mean drop between consecutive evaluations) / (range of the curve), in [0, 1].

    The paper gives no formula. A curve that never falls scores 1; one that gives back its
    whole range at every step scores 0. returns: (K,) evaluation returns in training order.
    """
    r = np.asarray(returns, np.float64)
    if r.size < 2:
        return 1.0
    span = r.max() - r.min()
    if span <= 0:
        return 1.0
    drops = np.maximum(0.0, r[:-1] - r[1:])
    return float(1.0 - drops.mean() / span)


def convergence_steps(env_steps: np.ndarray, returns: np.ndarray, tol: float = 0.1) -> float:
    """Env steps at which the return first comes within tol of its final value and stays there.

    "Within tol" is |R_k - R_final| <= tol * max(|R_final|, range of the curve / 10), so a final
    return near zero still has a meaningful band. The band is relative to the curve's own final
    return: a curve that learns nothing (flat) "converges" at its first evaluation. To compare
    methods, use steps_to_threshold with one common_bar for all of them.
    """
    r, x = np.asarray(returns, np.float64), np.asarray(env_steps, np.float64)
    final = r[-1]
    band = tol * max(abs(final), (r.max() - r.min()) / 10.0, 1e-12)
    inside = np.abs(r - final) <= band
    # First index from which every later evaluation is inside the band.
    outside = np.nonzero(~inside)[0]
    k = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(x[min(k, len(x) - 1)])


def steps_to_threshold(
    env_steps: np.ndarray,
    returns: np.ndarray,
    threshold: float,
    reach: np.ndarray | None = None,
    reach_threshold: float | None = None,
    violating: np.ndarray | None = None,
) -> float | None:
    """Env steps of the first evaluation that clears a fixed bar; None if no evaluation does.

    Over evaluations k = 1..K in training order at env steps x_k with returns R_k (and goal-reach
    rates rho_k, and counts v_k of evaluation episodes with a violation):
    k* = min{k : R_k >= threshold and rho_k >= reach_threshold and v_k = 0}, result x_{k*}.
    The reach condition applies only when both `reach` and `reach_threshold` are given, the
    violation condition only when `violating` is (the safe bar: a policy that clears the return
    bar by crossing the constraint does not count). A NaN return, reach or count never clears
    the bar. Unlike convergence_steps the bar is not taken from the curve itself, so one bar
    ranks all methods and a curve that stays below it gives None.
    """
    x, r = np.asarray(env_steps, np.float64), np.asarray(returns, np.float64)
    if x.shape != r.shape:
        raise ValueError(f"env_steps {x.shape} and returns {r.shape} differ in shape")
    ok = r >= threshold
    if reach is not None and reach_threshold is not None:
        rho = np.asarray(reach, np.float64)
        if rho.shape != r.shape:
            raise ValueError(f"reach {rho.shape} and returns {r.shape} differ in shape")
        ok &= rho >= reach_threshold
    if violating is not None:
        v = np.asarray(violating, np.float64)
        if v.shape != r.shape:
            raise ValueError(f"violating {v.shape} and returns {r.shape} differ in shape")
        ok &= v == 0
    hit = np.flatnonzero(ok)
    return float(x[hit[0]]) if hit.size else None


def common_bar(final_returns_by_method: Mapping[str, float], fraction: float = 0.9) -> float:
    """One return bar for all methods compared: R* - (1 - fraction) |R*|.

    R* = max over methods of the final return (each the mean over seeds); NaN entries are
    skipped. For R* > 0 the bar is fraction * R*. For R* <= 0, fraction * R* would lie above R*
    (0.9 * -10 = -9), a bar the best method itself need not reach, so the bar is instead
    (1 - fraction) |R*| below R* (-11 for R* = -10); for R* = 0 it is 0.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction={fraction}: must be in (0, 1]")
    finals = np.asarray([v for v in final_returns_by_method.values()], np.float64)
    finals = finals[~np.isnan(finals)]
    if finals.size == 0:
        raise ValueError("common_bar: no method has a final return")
    best = float(finals.max())
    # Same value as R* - (1 - fraction)|R*|, written so that 0.9 * 100 is exactly 90.
    return fraction * best if best > 0 else (2.0 - fraction) * best


def reward_to_constraint(returns, violation_steps, eps: float = 1.0) -> float:
    """The paper's Table 2 ratio per episode, averaged: mean_e R_e / (V_e + eps).

    R_e = sum_t r_t and V_e = sum_t 1{cost_t > 0} over episode e. eps = 1 counts "no violation"
    as one violating step, so the ratio stays finite and a safe episode scores its return.
    """
    r = np.asarray(returns, np.float64).ravel()
    v = np.asarray(violation_steps, np.float64).ravel()
    return float(np.mean(r / (v + eps)))


def curve_metrics_from_csv(path: str) -> dict[str, Any]:
    """training_stability and convergence_steps (means over seeds) from a run's curves.csv."""
    import csv

    per_seed: dict[str, list[tuple[float, float]]] = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            per_seed.setdefault(row["seed"], []).append(
                (float(row["env_steps"]), float(row["eval_return_mean"]))
            )
    stab, conv = [], []
    for points in per_seed.values():
        x, r = np.array(points).T
        stab.append(training_stability(r))
        conv.append(convergence_steps(x, r))
    return {
        "training_stability": float(np.mean(stab)) if stab else None,
        "convergence_steps": float(np.mean(conv)) if conv else None,
    }
