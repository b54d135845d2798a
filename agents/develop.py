"""Development episodes, for choosing between configs without looking at the benchmark: the paper scenarios'
references under the *random* disturbance at development seeds (:data:`DEVELOPMENT_SEEDS`), which neither the
training (seeds below 100 and 100000 on), its evaluation (10000 on), the RL benchmark (the paper disturbance and
random seeds 20000 on) nor the robustness suite (20000-20002) runs.

``python -m agents.develop runs/distill/dagger-mpc-v3/seed0 agents/models/dagger-mpc/seed0 --scenario
double_lane_change --scenario parallel_parking`` prints, per policy and scenario, the mean cost ratio to
ADRC+MPC on the same episodes and the largest sum of squared errors per component over the seeds; ``--set
torque_limit=2`` runs every episode under a robustness condition (JSON values); ``--scenario random --seeds 700 701
...`` runs the random scenario's references, one per seed (``random_mixed``, ``random_slow`` and ``random_stop``,
the training scenarios with stationary or slow references, likewise).

On the paper's references the disturbance moves a policy's cost ratio to ADRC+MPC little, so the development
figures there come within a few ten-thousandths of the benchmark's paper episodes: a choice made on them is not
blind to those. The random scenario's references (``--scenario random``) are the development set that is.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.benchmark import evaluate, expand_policies
from agents.statistics import iqm
from agents.suite import PolicySpec, SuiteItem, write_csv
from baselines.rollout import Trajectory
from wmr_gym.references import PAPER_SCENARIOS

#: The scenarios that draw a new reference each seed: the random one and its training variants.
RANDOM_SCENARIOS = ("random", "random_mixed", "random_slow", "random_stop")

#: Reset seeds of the development episodes (the random disturbance's draw).
DEVELOPMENT_SEEDS = (700, 701, 702)


#: The columns of :func:`develop_rows`' episodes file: the start's distance and heading error (``|theta_e|``) and the
#: reference's mean speed (0 for a stationary one) say what kind of episode a row is.
EPISODE_COLUMNS = (
    "policy",
    "scenario",
    "seed",
    "cost",
    "cost_ratio",
    "terminated",
    "start_distance",
    "start_heading",
    "reference_speed",
)


def _write_episodes(
    path: str | Path,
    cost: dict[tuple[str, str], list[dict[str, Any]]],
    ratios: dict[tuple[str, str], list[float]],
    kinds: dict[str, list[Trajectory]],
) -> None:
    """Every episode as a row of :data:`EPISODE_COLUMNS`.

    :param path: the CSV file to write.
    :param cost: per (policy, scenario), the metrics rows of its episodes, in seed order.
    :param ratios: per (policy, scenario), the episodes' cost ratios to ADRC+MPC, in the same order.
    :param kinds: per scenario, ADRC+MPC's trajectories of the same episodes: the start and the reference are the
        seed's, whoever drives, and ADRC+MPC's run is the one every ratio divides by.
    """
    rows = []
    for (name, scenario), metrics in cost.items():
        for row, ratio, kind in zip(metrics, ratios[(name, scenario)], kinds[scenario], strict=True):
            travelled = np.sum(np.hypot(*np.diff(kind.reference_pose[:, :2], axis=0).T))
            rows.append(
                {
                    "policy": name,
                    "scenario": scenario,
                    "seed": row["seed"],
                    "cost": -row["return"],
                    "cost_ratio": ratio,
                    "terminated": row["terminated"],
                    "start_distance": float(np.hypot(*kind.tracking_error[0, :2])),
                    "start_heading": float(abs(kind.tracking_error[0, 2])),
                    "reference_speed": float(travelled / max(kind.t[-1] - kind.t[0], 1e-12)),
                }
            )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_csv(Path(path), rows)


def develop_rows(
    sources: Sequence[str],
    scenarios: Sequence[str],
    seeds: Sequence[int] = DEVELOPMENT_SEEDS,
    env_kwargs: dict[str, Any] | None = None,
    against: str | None = None,
    episodes: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Per policy (ADRC+MPC first) and scenario: the mean and the IQM (the benchmark's headline statistic, which a
    heavy tail of single episodes moves less) of the cost ratio to ADRC+MPC, and the largest SSE per error component
    over the seeds. A family given as its directory also gets a row of its own, pooled over seed x episode, as the
    benchmark counts it: ``<family> (<n> seeds)``.

    :param sources: baselines by name, or saved agents' run or family directories (ADRC+MPC is added).
    :param scenarios: paper scenarios whose references run, or :data:`RANDOM_SCENARIOS` (the random disturbance
        throughout).
    :param seeds: the episodes' reset seeds.
    :param env_kwargs: env keywords for every episode (a robustness condition).
    :param against: a policy of the output (a single one, or a family by its directory's name or its pooled
        row's); every row then gets the mean over episodes of its cost ratio less that policy's on the same episode
        (a family's averaged over its seeds first, so the episodes are the independent draws) and the standard error
        of that mean. On far starts the per-episode differences have heavy tails, so two policies whose means differ
        by less than a couple of standard errors are not told apart by these episodes.
    :param episodes: also write every episode here, a CSV row each (:data:`EPISODE_COLUMNS`), to see which
        episodes make a tail.
    :raises ValueError: ``against`` not among the output's policies, naming them.
    """
    specs = [s for s in expand_policies(list(sources)) if s.name != "feedforward"]
    families: dict[str, list[PolicySpec]] = defaultdict(list)
    for spec in specs:
        if spec.grouped:
            families[spec.family].append(spec)
    pooled = {family: members for family, members in families.items() if len(members) > 1}
    groups = [(s.name, [s]) for s in specs] + [
        (f"{family} ({len(members)} seeds)", members) for family, members in pooled.items()
    ]
    # Checked before any episode runs, so a misspelt name costs nothing; a family is named with or without its
    # pooled row's "(n seeds)".
    reference = {**pooled, **dict(groups)}.get(against) if against is not None else None
    if against is not None and reference is None:
        raise ValueError(
            f"--against {against!r}: not a policy of the table; choose one of {[n for n, _ in groups]} (a family by "
            "its directory's name or its pooled row's)"
        )
    cost: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    kinds: dict[str, list[Trajectory]] = {}
    for scenario in scenarios:
        item = SuiteItem(scenario, scenario, "random", tuple(seeds), dict(env_kwargs or {}))
        for spec in specs:
            cost[(spec.name, scenario)], trajectories = evaluate(spec, item)
            if spec.name == "adrc-mpc":
                kinds[scenario] = trajectories
    ratios = {
        (name, scenario): [-r["return"] / -b["return"] for r, b in zip(rows, cost[("adrc-mpc", scenario)])]
        for (name, scenario), rows in cost.items()
    }
    if episodes is not None:
        _write_episodes(episodes, cost, ratios, kinds)

    def per_episode(members: Sequence[PolicySpec], scenario: str) -> np.ndarray:
        return np.mean([ratios[(spec.name, scenario)] for spec in members], axis=0)

    out = []
    for name, members in groups:
        for scenario in scenarios:
            rows = [r for spec in members for r in cost[(spec.name, scenario)]]
            ratio = [x for spec in members for x in ratios[(spec.name, scenario)]]
            out.append(
                {
                    "policy": name,
                    "scenario": scenario,
                    "cost_ratio": float(np.mean(ratio)),
                    "iqm_cost_ratio": iqm(np.asarray(ratio)),
                    "worst": float(np.max(ratio)),
                    **{f"sse_{c}": max(float(r[f"sse_{c}"]) for r in rows) for c in ("x_e", "y_e", "theta_e")},
                    "terminations": int(sum(r["terminated"] for r in rows)),
                }
            )
            if reference is not None:
                diff = per_episode(members, scenario) - per_episode(reference, scenario)
                se = float(np.std(diff, ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
                out[-1].update(difference=float(np.mean(diff)), difference_se=se)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.develop", description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="+", help="baselines by name, or saved agents' run or family directories")
    parser.add_argument(
        "--scenario",
        action="append",
        choices=[*sorted(PAPER_SCENARIOS), *RANDOM_SCENARIOS],
        help="a paper scenario's reference, or a random scenario's references (one per seed; repeatable; default: "
        "every paper scenario)",
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=list(DEVELOPMENT_SEEDS), help="development seeds")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an env keyword for every episode (JSON value)"
    )
    parser.add_argument(
        "--against",
        metavar="POLICY",
        help="add each policy's mean per-episode difference of cost ratio to this one's, with its standard error (a "
        "policy of the table, e.g. adrc-mpc-aware)",
    )
    parser.add_argument(
        "--episodes", metavar="CSV", help="also write every episode's cost, cost ratio and kind (start, reference) here"
    )
    args = parser.parse_args(argv)
    env_kwargs: dict[str, Any] = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        try:
            env_kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            sep = ""
        if not sep:
            parser.error(f"--set {item!r}: expected KEY=VALUE with a JSON value, e.g. torque_limit=2.0")
    if args.episodes is not None:
        target = Path(args.episodes)
        # Checked before any episode runs: the file is written at the end, after what may be hours of rollouts.
        if target.is_dir() or any(p.exists() and not p.is_dir() for p in target.parents):
            parser.error(f"--episodes {args.episodes!r}: not a file path in a directory; give a CSV file's path")
    for s in args.seeds:
        if s >= 10_000:
            parser.error(
                f"--seeds {s}: seeds from 10000 on are the training's evaluation (10000-19999), the benchmark's "
                "held-out episodes (20000 on) or the distillation's robots (100000 on); pick development seeds below "
                "10000 (and not below 100, the training's)"
            )
    try:
        rows = develop_rows(
            args.policies,
            args.scenario or sorted(PAPER_SCENARIOS),
            args.seeds,
            env_kwargs,
            against=args.against,
            episodes=args.episodes,
        )
    except (TypeError, ValueError) as exc:  # gym.make names an unknown keyword in a TypeError
        parser.error(str(exc))
    extra = f" difference to {args.against} +- SE |" if args.against else ""
    print(
        "| policy | scenario | mean cost ratio | IQM cost ratio | worst | max SSE x_e | max SSE y_e | max SSE theta_e "
        f"| terminated |{extra}"
    )
    print("|---|---|---|---|---|---|---|---|---|" + ("---|" if args.against else ""))
    for r in rows:
        paired = f" {r['difference']:+.4f} +- {r['difference_se']:.4f} |" if args.against else ""
        print(
            f"| {r['policy']} | {r['scenario']} | {r['cost_ratio']:.4f} | {r['iqm_cost_ratio']:.4f} | "
            f"{r['worst']:.4f} | {r['sse_x_e']:.3g} | {r['sse_y_e']:.3g} | {r['sse_theta_e']:.3g} | "
            f"{r['terminations']} |{paired}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
