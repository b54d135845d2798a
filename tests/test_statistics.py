"""agents.statistics: the normalized score's known answers, and the statistics against rliable on a fixed table."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rliable")
from rliable import (
    library as rly,  # noqa: E402
    metrics,  # noqa: E402
)

from agents.statistics import (  # noqa: E402
    add_scores,
    group_statistics,
    iqm,
    iqm_interval,
    normalized_score,
    probability_of_improvement,
)

TABLE = np.array([[1.01, 0.99, 1.02, 1.00, 0.97], [1.03, 1.00, 0.98, 1.01, 1.02], [0.99, 1.04, 1.00, 0.96, 1.01]])


def test_the_baseline_scores_exactly_one_and_the_trivial_policy_zero() -> None:
    trivial, baseline = np.array([45.1, 0.3, 7.0]), np.array([0.4, 5.7e-7, 2.5])
    np.testing.assert_array_equal(normalized_score(baseline, trivial, baseline), [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(normalized_score(trivial, trivial, baseline), [0.0, 0.0, 0.0])
    # Half way between, and better than the baseline (a cost below its own scores above 1).
    assert normalized_score((45.1 + 0.4) / 2, 45.1, 0.4) == pytest.approx(0.5)
    assert normalized_score(0.3, 45.1, 0.4) > 1
    # Well-conditioned where the baseline's cost is ~0: a small excess cost is a small loss of score.
    assert normalized_score(5.7e-7 + 1e-4, 0.3, 5.7e-7) == pytest.approx(1 - 1e-4 / 0.3, rel=1e-9)
    # No scale where the trivial policy is not worse than the baseline.
    assert np.isnan(normalized_score(1.0, 0.5, 0.5))


def test_add_scores_per_episode() -> None:
    rows = [
        {"policy": p, "scenario": "s", "seed": k, "return": -c}
        for k in (0, 1)
        for p, c in (("adrc-mpc", 1.0 + k), ("feedforward", 11.0 + k), ("agent", 0.5 + k))
    ]
    add_scores(rows)
    got = {(r["policy"], r["seed"]): r["score"] for r in rows}
    assert got[("adrc-mpc", 0)] == got[("adrc-mpc", 1)] == 1.0
    assert got[("feedforward", 0)] == got[("feedforward", 1)] == 0.0
    assert got[("agent", 0)] == pytest.approx(1.05)
    with pytest.raises(ValueError, match="feedforward"):
        add_scores([r for r in rows if r["policy"] != "feedforward"])


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_iqm_and_intervals_are_rliables_on_a_fixed_table() -> None:
    assert iqm(TABLE) == pytest.approx(metrics.aggregate_iqm(TABLE))
    # The IQM is the mean of the middle half of the 15 scores (rliable trims 25 % each side, 3 of 15):
    # 0.99, 0.99, 1.00, 1.00, 1.00, 1.01, 1.01, 1.01, 1.02.
    assert iqm(TABLE) == pytest.approx(9.03 / 9) == pytest.approx(np.sort(TABLE, axis=None)[3:12].mean())
    ours = iqm_interval({"agent": TABLE}, reps=500, seed=3)["agent"]
    assert iqm_interval({"agent": TABLE}, reps=500, seed=3)["agent"] == ours  # reproducible
    np.random.seed(3)  # rliable's bootstrap draws from numpy's global generator
    points, cis = rly.get_interval_estimates(
        {"agent": TABLE},
        lambda x: np.array([metrics.aggregate_iqm(x)]),
        reps=500,
        random_state=np.random.RandomState(3),
    )
    assert ours == pytest.approx((points["agent"][0], cis["agent"][0, 0], cis["agent"][1, 0]))
    assert ours[1] <= ours[0] <= ours[2]
    p, low, high = probability_of_improvement({"agent": TABLE}, np.ones((1, 5)), reps=500, seed=3)["agent"]
    assert p == pytest.approx(metrics.probability_of_improvement(TABLE, np.ones_like(TABLE)))
    assert low <= p <= high
    # Above 1 on 7 of 15, ties (exactly 1) count half: P = (7 + 0.5 * 3) / 15.
    assert p == pytest.approx((7 + 1.5) / 15)


def test_group_statistics_treat_seeds_as_runs_and_episodes_as_tasks() -> None:
    rows = []
    for k in range(5):
        for policy, family, run, cost in (
            ("adrc-mpc", "adrc-mpc", "0", 1.0),
            ("feedforward", "feedforward", "0", 10.0),
            *((f"agent/seed{i}", "agent", f"seed{i}", 1.0 - 0.1 * TABLE[i, k] + 0.1) for i in range(3)),
        ):
            rows.append(
                {"policy": policy, "family": family, "run": run, "scenario": "random", "seed": k, "return": -cost}
            )
    add_scores(rows)
    table, matrices = group_statistics(rows, {"random": ["random"]}, reps=300)
    assert matrices["random"]["agent"].shape == (3, 5)
    by = {r["policy"]: r for r in table}
    assert by["adrc-mpc"]["iqm"] == by["adrc-mpc"]["ci_low"] == by["adrc-mpc"]["ci_high"] == 1.0
    assert by["feedforward"]["iqm"] == 0.0 and by["feedforward"]["p_improvement"] == 0.0
    assert by["agent"]["runs"] == 3 and by["agent"]["episodes"] == 5
