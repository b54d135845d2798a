"""Normalized scores and their statistics over seeds x episodes (Agarwal et al. 2021, "Deep RL at the Edge of the
Statistical Precipice", through their library ``rliable``).

**The normalized score** of an episode (a scenario and a reset seed) is

    ``score = (C_trivial - C) / (C_trivial - C_baseline)``

with ``C`` the episode's cost (minus the return: the paper's cost (26) integrated, plus the early-end penalty),
``C_baseline`` ADRC+MPC's cost on the same episode and ``C_trivial`` the trivial policy's: the reference
feed-forward ``u_c = u_r`` with no feedback (:class:`baselines.terminal_controller.FeedForwardPolicy`). So ADRC+MPC
scores exactly 1 and the feed-forward exactly 0 on every episode; above 1 beats ADRC+MPC. Unlike a cost ratio it is
well-conditioned where ADRC+MPC's cost is nearly zero (the lane change starts on the reference: 5.7e-7), because
the feed-forward's cost there is not (a millimetre of offset is a tiny fraction of what no feedback costs). The
flip side: the feed-forward is poor, so the scale is wide; a score of 0.99 means 1 % of the gap between no feedback
and ADRC+MPC, which can still be a cost ratio of 1.5 against ADRC+MPC. Read it beside the raw metrics.

**Statistics** per policy and scenario group: a score matrix of ``runs x tasks`` (runs = the agent's training
seeds, tasks = the group's episodes: the paper scenarios, or the held-out random references), and then with
``rliable``: the interquartile mean (IQM) and its 95 % stratified-bootstrap confidence interval, the probability of
improvement over ADRC+MPC ``P(X > Y)`` with its interval, and score-distribution performance profiles.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

#: The policy that scores 1, and the one that scores 0.
BASELINE = "adrc-mpc"
TRIVIAL = "feedforward"
#: Bootstrap repetitions (rliable's default is 50,000; 2,000 gives CI ends stable to ~1e-3 of the score here).
DEFAULT_REPS = 2000
#: Performance profiles' thresholds.
DEFAULT_TAUS = np.linspace(0.9, 1.05, 61)
#: What a table says where a score does not exist: the feed-forward is not worse than ADRC+MPC on the episode (the
#: lane change that starts on its reference, an episode cut short), so the score has no scale.
NO_SCORE = "n/a: feed-forward not worse"


def has_score(value: Any) -> bool:
    """Whether ``value`` is a score (a finite number; NaN where :func:`normalized_score` has no scale, also as
    read back from a CSV file)."""
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def format_score(value: Any, fmt: str = ".6f") -> str:
    """A score for a table: the number in ``fmt``, or :data:`NO_SCORE` where there is none (never a bare
    ``nan``)."""
    return f"{float(value):{fmt}}" if has_score(value) else NO_SCORE


def normalized_score(cost: Any, trivial_cost: Any, baseline_cost: Any) -> np.ndarray:
    """``(trivial_cost - cost) / (trivial_cost - baseline_cost)`` elementwise; NaN where the trivial policy is not
    worse than the baseline (no scale to measure on).

    :param cost: the policy's episode cost(s) (minus the return).
    :param trivial_cost: the trivial policy's cost on the same episode(s).
    :param baseline_cost: ADRC+MPC's cost on the same episode(s).
    """
    c, c0, c1 = (np.asarray(x, dtype=np.float64) for x in (cost, trivial_cost, baseline_cost))
    gap = c0 - c1
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.where(gap > 0, (c0 - c) / np.where(gap > 0, gap, 1.0), np.nan)
    return score


def add_scores(rows: list[dict[str, Any]], baseline: str = BASELINE, trivial: str = TRIVIAL) -> None:
    """Add ``score`` (normalized score) and ``cost_ratio`` (cost over the baseline's) to every row in place.

    Rows are the benchmark's episodes (``policy``, ``scenario``, ``seed``, ``return``); the baseline's and the trivial
    policy's rows on the same ``(scenario, seed)`` must be among them.

    :raises ValueError: an episode without the baseline's or the trivial policy's row.
    """
    costs: dict[str, dict[tuple[str, int], float]] = defaultdict(dict)
    for row in rows:
        costs[row["policy"]][(row["scenario"], row["seed"])] = -float(row["return"])
    for name in (baseline, trivial):
        if name not in costs:
            raise ValueError(f"the normalized score needs the {name!r} policy's episodes among the rows")
    for row in rows:
        key = (row["scenario"], row["seed"])
        if key not in costs[baseline] or key not in costs[trivial]:
            raise ValueError(f"episode {key} has no {baseline!r} or {trivial!r} row")
        c, c1 = -float(row["return"]), costs[baseline][key]
        row["score"] = float(normalized_score(c, costs[trivial][key], c1))
        row["cost_ratio"] = c / c1 if c1 > 0 else math.nan


def summarize_scores(
    summary: list[dict[str, Any]], rows: Iterable[dict[str, Any]], by: tuple[str, ...] = ("policy", "scenario")
) -> None:
    """Set each summary row's ``score_mean`` and ``score_std`` (:func:`baselines.metrics.summarize`'s, which a
    single missing score makes NaN) over its episodes that have a score, and ``score_episodes`` to their count;
    NaN where none has.

    :param summary: rows of :func:`baselines.metrics.summarize` over ``rows``, grouped by ``by``.
    :param rows: the episode rows with ``score`` (:func:`add_scores`).
    """
    scores: dict[tuple[Any, ...], list[float]] = defaultdict(list)
    for row in rows:
        if has_score(row.get("score")):
            scores[tuple(row[k] for k in by)].append(float(row["score"]))
    for s in summary:
        values = scores.get(tuple(s[k] for k in by), [])
        s["score_mean"] = float(np.mean(values)) if values else math.nan
        s["score_std"] = float(np.std(values)) if values else math.nan
        s["score_episodes"] = len(values)


def score_matrix(rows: Iterable[dict[str, Any]], family: str, tasks: Sequence[tuple[str, int]]) -> np.ndarray:
    """The ``runs x tasks`` score matrix of one policy family (rows with ``family`` = ``family``; runs are its
    ``run`` values in sorted order, tasks the given ``(scenario, seed)`` episodes).

    :raises ValueError: a run without a score for one of the tasks.
    """
    by_run: dict[Any, dict[tuple[str, int], float]] = defaultdict(dict)
    for row in rows:
        if row["family"] == family:
            by_run[row["run"]][(row["scenario"], row["seed"])] = row["score"]
    if not by_run:
        raise ValueError(f"no rows of policy family {family!r}")
    matrix = np.empty((len(by_run), len(tasks)))
    for i, run in enumerate(sorted(by_run, key=str)):
        for j, task in enumerate(tasks):
            if task not in by_run[run]:
                raise ValueError(f"{family} run {run!r} has no score on episode {task}")
            matrix[i, j] = by_run[run][task]
    return matrix


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all entries (rliable's ``aggregate_iqm``: the mean of the middle 50 %)."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.asarray(scores, dtype=np.float64)))


def _random_state(seed: int) -> np.random.RandomState:
    return np.random.RandomState(seed)


def _quiet(fn: Any, *args: Any, seed: int = 0, **kwargs: Any) -> Any:
    """Call rliable reproducibly: its stratified bootstrap draws its indices from numpy's *global* generator
    (``np.random.choice``, whatever ``random_state`` says), so that generator is seeded with ``seed`` for the call
    and restored after it; arch's FutureWarning about ``random_state`` (which rliable 1.2 passes) is silenced."""
    import warnings

    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning, module="arch")
            return fn(*args, **kwargs)
    finally:
        np.random.set_state(saved)


def iqm_interval(
    matrices: Mapping[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = 0, confidence: float = 0.95
) -> dict[str, tuple[float, float, float]]:
    """IQM and its stratified-bootstrap confidence interval per matrix (``rliable.library.get_interval_estimates``,
    runs resampled within each task).

    :return: ``name -> (iqm, low, high)``.
    """
    from rliable import library as rly, metrics

    def aggregate(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x)])

    points, intervals = _quiet(
        rly.get_interval_estimates,
        dict(matrices),
        aggregate,
        seed=seed,
        reps=reps,
        confidence_interval_size=confidence,
        random_state=_random_state(seed),
    )
    return {k: (float(points[k][0]), float(intervals[k][0, 0]), float(intervals[k][1, 0])) for k in matrices}


def probability_of_improvement(
    matrices: Mapping[str, np.ndarray],
    reference: np.ndarray,
    reps: int = DEFAULT_REPS,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict[str, tuple[float, float, float]]:
    """``P(X > Y)`` of each matrix ``X`` over ``reference`` ``Y`` (ADRC+MPC's scores, all 1): per task the
    Mann-Whitney statistic over runs, averaged over tasks (``rliable.metrics.probability_of_improvement``), with its
    stratified-bootstrap interval. A deterministic reference has one run; it is repeated to each matrix's runs.

    :return: ``name -> (probability, low, high)``.
    """
    from rliable import library as rly, metrics

    pairs = {
        k: (np.asarray(x, float), np.broadcast_to(np.asarray(reference, float)[:1], np.shape(x)).copy())
        for k, x in matrices.items()
    }
    points, intervals = _quiet(
        rly.get_interval_estimates,
        pairs,
        metrics.probability_of_improvement,
        seed=seed,
        reps=reps,
        confidence_interval_size=confidence,
        random_state=_random_state(seed),
    )
    return {k: (float(points[k]), float(intervals[k][0, 0]), float(intervals[k][1, 0])) for k in matrices}


def _single_run_improvement(matrix: np.ndarray, reference: np.ndarray) -> float:
    """``P(X > Y)`` of a one-run matrix over the reference's first run (rliable's statistic, no bootstrap)."""
    from rliable import metrics

    return float(
        _quiet(metrics.probability_of_improvement, np.asarray(matrix, float), np.asarray(reference, float)[:1])
    )


def performance_profiles(
    matrices: Mapping[str, np.ndarray],
    taus: np.ndarray = DEFAULT_TAUS,
    reps: int = DEFAULT_REPS,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score-distribution performance profiles (fraction of runs x tasks with score > tau) and their intervals
    (``rliable.library.create_performance_profile``)."""
    from rliable import library as rly

    return _quiet(rly.create_performance_profile, dict(matrices), taus, seed=seed, reps=reps)


def group_statistics(
    rows: list[dict[str, Any]],
    groups: Mapping[str, Sequence[str]],
    reps: int = DEFAULT_REPS,
    seed: int = 0,
    baseline: str = BASELINE,
) -> tuple[list[dict[str, Any]], dict[str, dict]]:
    """Per scenario group and policy family: IQM and CI of the normalized score, probability of improvement over
    the baseline, median and mean score, the share of episodes above the baseline, and the IQM of the cost ratio.

    Only episodes with a score count (the score does not exist where the feed-forward is not worse than the
    baseline, on every policy alike): ``episodes`` is how many have one and ``unscored_episodes`` how many do not.
    A group with none has one row per family with NaN statistics and ``note`` :data:`NO_SCORE` (else ``note`` is
    empty), and no matrix.

    :param rows: the benchmark's episode rows with ``score``, ``family`` and ``run`` (:func:`add_scores`).
    :param groups: ``group name -> scenario labels`` (e.g. ``{"paper": [...], "random (held out)": [...]}``).
    :return: ``(table, matrices)``: one summary row per group and family, and ``group -> family -> matrix``.
    """
    table: list[dict[str, Any]] = []
    all_matrices: dict[str, dict[str, np.ndarray]] = {}
    for group, labels in groups.items():
        grouped = [r for r in rows if r["scenario"] in labels]
        if not grouped:
            continue
        episodes = sorted({(r["scenario"], r["seed"]) for r in grouped if r["family"] == baseline})
        scored = {(r["scenario"], r["seed"]) for r in grouped if r["family"] == baseline and has_score(r["score"])}
        tasks = [t for t in episodes if t in scored]
        unscored = len(episodes) - len(tasks)
        families = list(dict.fromkeys(r["family"] for r in grouped))
        if not tasks:
            for family in families:
                n_runs = len({r["run"] for r in grouped if r["family"] == family})
                table.append(
                    {
                        "group": group,
                        "policy": family,
                        "runs": n_runs,
                        "episodes": 0,
                        "unscored_episodes": unscored,
                        "iqm": math.nan,
                        "ci_low": math.nan,
                        "ci_high": math.nan,
                        "median": math.nan,
                        "mean": math.nan,
                        "min": math.nan,
                        "p_improvement": math.nan,
                        "p_improvement_low": math.nan,
                        "p_improvement_high": math.nan,
                        "share_better": math.nan,
                        "cost_ratio_iqm": math.nan,
                        "note": NO_SCORE,
                    }
                )
            continue
        grouped = [r for r in grouped if (r["scenario"], r["seed"]) in scored]
        matrices = {f: score_matrix(grouped, f, tasks) for f in families}
        all_matrices[group] = matrices
        # A family of one run (a deterministic baseline) resamples to itself: its interval is its point, so the
        # bootstrap (rliable's, a second or more per family and group) runs for the families of several runs only.
        sampled = {f: m for f, m in matrices.items() if m.shape[0] > 1}
        intervals = iqm_interval(sampled, reps, seed) if sampled else {}
        improvement = probability_of_improvement(sampled, matrices[baseline], reps, seed) if sampled else {}
        for family, matrix in matrices.items():
            if family not in sampled:
                point = iqm(matrix)
                p = _single_run_improvement(matrix, matrices[baseline])
                intervals[family], improvement[family] = (point, point, point), (p, p, p)
        for family, matrix in matrices.items():
            ratio_of = {(r["run"], r["scenario"], r["seed"]): r["cost_ratio"] for r in grouped if r["family"] == family}
            runs = sorted({k[0] for k in ratio_of}, key=str)
            ratios = np.array([[ratio_of[(run, *t)] for t in tasks] for run in runs], dtype=float)
            point, low, high = intervals[family]
            p, p_low, p_high = improvement[family]
            table.append(
                {
                    "group": group,
                    "policy": family,
                    "runs": matrix.shape[0],
                    "episodes": matrix.shape[1],
                    "unscored_episodes": unscored,
                    "iqm": point,
                    "ci_low": low,
                    "ci_high": high,
                    "median": float(np.median(matrix)),
                    "mean": float(np.mean(matrix)),
                    "min": float(np.min(matrix)),
                    "p_improvement": p,
                    "p_improvement_low": p_low,
                    "p_improvement_high": p_high,
                    "share_better": float(np.mean(matrix > 1.0)),
                    "cost_ratio_iqm": iqm(ratios) if np.all(np.isfinite(ratios)) else math.nan,
                    "note": "",
                }
            )
    return table, all_matrices


def _number(value: Any, fmt: str, why: str) -> str:
    """A statistic for a table, or ``why`` where it is not a number."""
    return f"{float(value):{fmt}}" if has_score(value) else why


def statistics_markdown(table: Sequence[dict[str, Any]]) -> str:
    """The group statistics as a markdown table; a group without a scored episode says :data:`NO_SCORE` in its
    cells, and the episodes without a score are counted beside the ones with."""
    lines = [
        "| group | policy | runs x episodes | IQM score [95 % CI] | median | min | P(better than adrc-mpc) "
        "[95 % CI] | episodes above 1 | IQM cost ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in table:
        unscored = int(s.get("unscored_episodes") or 0)
        size = f"{s['runs']} x {s['episodes']}" + (f" (+{unscored} without a score)" if unscored else "")
        if not has_score(s["iqm"]):
            cells = [NO_SCORE] * 5 + [_number(s["cost_ratio_iqm"], ".4f", "n/a: no episode with a score")]
        else:
            cells = [
                f"{s['iqm']:.6f} [{s['ci_low']:.6f}, {s['ci_high']:.6f}]",
                f"{s['median']:.6f}",
                f"{s['min']:.6f}",
                f"{s['p_improvement']:.2f} [{s['p_improvement_low']:.2f}, {s['p_improvement_high']:.2f}]",
                f"{100 * s['share_better']:.0f} %" + (" of those with a score" if unscored else ""),
                _number(s["cost_ratio_iqm"], ".4f", "n/a: adrc-mpc's cost is 0 on an episode"),
            ]
        lines.append(f"| {s['group']} | {s['policy']} | {size} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def per_scenario_scores(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scenario label and family: IQM, min and max of the normalized score over the runs x episodes that
    have one (``n`` of them; ``unscored`` without), NaN where none has."""
    cells: dict[tuple[str, str], list[float]] = defaultdict(list)
    unscored: dict[tuple[str, str], int] = defaultdict(int)
    for r in rows:
        key = (r["scenario"], r["family"])
        cells[key]  # every cell, in the rows' order, scored or not
        if has_score(r["score"]):
            cells[key].append(float(r["score"]))
        else:
            unscored[key] += 1
    return [
        {
            "scenario": s,
            "policy": f,
            "n": len(v),
            "unscored": unscored[(s, f)],
            "iqm": iqm(np.array(v)) if v else math.nan,
            "min": float(np.min(v)) if v else math.nan,
            "max": float(np.max(v)) if v else math.nan,
        }
        for (s, f), v in cells.items()
    ]


def plot_performance_profiles(
    matrices: Mapping[str, np.ndarray], path: str | Path, title: str = "", taus: np.ndarray = DEFAULT_TAUS
) -> Path:
    """Draw the performance profiles of ``matrices`` to ``path`` (rliable's plot)."""
    from rliable import plot_utils

    from baselines.plots import _pyplot

    plt = _pyplot()
    profiles, cis = performance_profiles(matrices, taus)
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=cis,
        ax=ax,
        colors=dict(zip(matrices, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3)),
        xlabel="normalized score (0 = feed-forward, 1 = ADRC+MPC)",
        ylabel="fraction of runs x episodes with score > tau",
    )
    ax.axvline(1.0, color="k", lw=0.8, ls=":")
    ax.legend(list(matrices), fontsize=8, loc="lower left")
    ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
