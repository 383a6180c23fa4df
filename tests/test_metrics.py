"""The convergence metrics of nblc_jax.metrics: steps to a common bar versus the old, self-relative one."""

import numpy as np
import pytest

from nblc_jax import metrics as M

X = np.array([1000.0, 2000.0, 3000.0, 4000.0, 5000.0])


def test_never_reaching_the_bar_gives_none():
    assert M.steps_to_threshold(X, [0.0, 1.0, 2.0, 3.0, 4.0], threshold=4.5) is None
    assert M.steps_to_threshold(X, [np.nan] * 5, threshold=-1e9) is None


def test_first_crossing_is_returned_not_a_later_one():
    # Crosses at 2000, falls back below, crosses again at 4000: the first counts.
    assert M.steps_to_threshold(X, [0.0, 9.0, 1.0, 9.0, 9.0], threshold=9.0) == 2000.0
    assert M.steps_to_threshold(X, [5.0, 0.0, 0.0, 0.0, 0.0], threshold=5.0) == 1000.0


def test_reach_condition_delays_the_crossing():
    r = [10.0, 10.0, 10.0, 10.0, 10.0]
    reach = [0.2, 0.9, np.nan, 0.96, 1.0]
    assert M.steps_to_threshold(X, r, 9.0) == 1000.0
    assert M.steps_to_threshold(X, r, 9.0, reach=reach, reach_threshold=0.95) == 4000.0
    assert M.steps_to_threshold(X, r, 9.0, reach=[0.5] * 5, reach_threshold=0.95) is None
    # Without a reach threshold (a task without a goal) the reach rates are not used.
    assert M.steps_to_threshold(X, r, 9.0, reach=[0.0] * 5) == 1000.0


def test_safe_bar_skips_evaluations_with_a_violating_episode():
    # Clears the return bar from 1000 on, but by crossing the constraint until 3000: the safe
    # bar is the first evaluation with no violating episode (a NaN count never clears it).
    r = [10.0, 10.0, 10.0, 10.0, 10.0]
    assert M.steps_to_threshold(X, r, 9.0, violating=[12, 3, 1, np.nan, 0]) == 5000.0
    assert M.steps_to_threshold(X, r, 9.0, violating=[0, 0, 0, 0, 0]) == 1000.0
    assert M.steps_to_threshold(X, r, 9.0, violating=[1] * 5) is None
    reach = [0.2, 0.96, 0.96, 0.96, 0.2]
    assert M.steps_to_threshold(X, r, 9.0, reach=reach, reach_threshold=0.95, violating=[0, 1, 0, 0, 0]) == 3000.0
    with pytest.raises(ValueError, match="violating"):
        M.steps_to_threshold(X, r, 9.0, violating=[0, 0])


def test_common_bar_uses_the_best_method():
    assert M.common_bar({"ppo": 20.0, "nblc": 100.0, "lag": 50.0}) == pytest.approx(90.0)
    assert M.common_bar({"ppo": 20.0, "nblc": 100.0}, fraction=0.5) == pytest.approx(50.0)
    assert M.common_bar({"a": np.nan, "b": 10.0}) == pytest.approx(9.0)


def test_common_bar_for_a_non_positive_best_stays_below_it():
    bar = M.common_bar({"a": -10.0, "b": -40.0})
    assert bar == pytest.approx(-11.0) and bar <= -10.0
    assert M.common_bar({"a": 0.0, "b": -5.0}) == 0.0
    with pytest.raises(ValueError):
        M.common_bar({"a": np.nan})


def test_old_convergence_of_a_flat_zero_curve_is_its_first_step():
    # Self-relative: a method that learns nothing "converges" at once. This is why steps to a
    # common bar exists: the same curve never reaches the bar set by a method that learns.
    flat, learns = np.zeros(5), np.array([0.0, 20.0, 60.0, 95.0, 100.0])
    assert M.convergence_steps(X, flat) == 1000.0
    bar = M.common_bar({"flat": flat[-1], "learns": learns[-1]})
    assert M.steps_to_threshold(X, flat, bar) is None
    assert M.steps_to_threshold(X, learns, bar) == 4000.0


@pytest.mark.parametrize("ret, cost, best_ret, best_cost, limit, wins", [
    (5.0, 9.0, 4.0, 0.0, None, True),  # no limit: return alone
    (4.0, 0.0, 4.0, 0.0, None, True),  # a tie goes to the newer
    (3.0, 0.0, 4.0, 0.0, None, False),
    (1.0, 0.5, 9.0, 2.0, 1.0, True),  # within the limit beats outside it, whatever the return
    (9.0, 2.0, 1.0, 0.5, 1.0, False),
    (5.0, 1.0, 4.0, 0.0, 1.0, True),  # both within: by return
    (3.0, 0.0, 4.0, 1.0, 1.0, False),
    (0.0, 2.0, 9.0, 3.0, 1.0, True),  # both outside: by cost
    (9.0, 3.0, 0.0, 2.0, 1.0, False),
    (1.0, 0.0, -np.inf, np.inf, 1.0, True),  # anything beats the initial best
    (1.0, 5.0, -np.inf, np.inf, 1.0, True),
])
def test_better_evaluation_orders_by_the_constrained_problem(ret, cost, best_ret, best_cost, limit, wins):
    assert bool(M.better_evaluation(ret, cost, best_ret, best_cost, limit)) is wins


def test_compare_table_reports_the_common_and_the_safe_bar():
    from experiments.compare import steps_to_common_bar, table

    x = np.tile(X, (2, 1))
    # "fast" clears the bar at 2000 on both seeds while violating until 4000; "safe" clears it
    # at 3000 with no violating episode; the bar is 0.9 x 10.
    curves = {
        "fast": {"env_steps": x, "eval_return_mean": np.tile([0.0, 10.0, 10.0, 10.0, 10.0], (2, 1)),
                 "eval_goal_reach_rate": np.ones((2, 5)),
                 "eval_episodes_with_violation": np.tile([0, 5, 5, 0, 0], (2, 1))},
        "safe": {"env_steps": x, "eval_return_mean": np.tile([0.0, 0.0, 10.0, 10.0, 10.0], (2, 1)),
                 "eval_goal_reach_rate": np.ones((2, 5)),
                 "eval_episodes_with_violation": np.zeros((2, 5))},
    }
    bar, goal, steps, safe = steps_to_common_bar(curves)
    assert bar == pytest.approx(9.0) and goal
    assert steps == {"fast": [2000.0, 2000.0], "safe": [3000.0, 3000.0]}
    assert safe == {"fast": [4000.0, 4000.0], "safe": [3000.0, 3000.0]}
    summaries = {a: {"per_seed": [{"convergence_steps": 1.0}] * 2} for a in curves}
    rows, md = table(summaries, (bar, goal, steps, safe))
    got = {(r["algo"], r["metric"]): r["mean"] for r in rows}
    assert got[("fast", "steps_to_safe_bar")] == 4000.0 and got[("safe", "steps_to_common_bar")] == 3000.0
    assert "| steps to the safe bar" in md and "4,000 (2/2)" in md
