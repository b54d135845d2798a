"""The robustness benchmark: every policy under model mismatch, sensing noise, latency and torque limits.

Each *condition* breaks one assumption of the model-based controller at a few *levels*, from none to severe, with
everything else at the paper's setting; one combined "realistic" setting breaks them all at once. Every
(policy, condition, level) runs the four paper scenarios (the lane change cut to :data:`LANE_CHANGE_DURATION`)
and a few held-out random references, measured by :func:`baselines.rollout.rollout` and
:mod:`baselines.metrics`, fanned out through :func:`agents.parallel.run_tasks` (a local process pool or Ray).

=================  ==============================================  ==========================================
condition          what breaks (env keyword)                       default levels
=================  ==============================================  ==========================================
``mass``           the true robot's mass and inertia are heavier   +0, 15, 30, 50 % on ``m`` and ``I0``
                   than the nominal model (``plant_robot``)        together
``pose_noise``     Gaussian noise on the measured pose the policy  std 0, 1, 2.5, 5 cm on ``x``, ``y`` and
                   sees (``observation_noise``)                    0, 0.01, 0.025, 0.05 rad on ``theta``
``delay``          the command acts k control steps late           0, 1, 3, 5 steps (0 ... 50 ms)
                   (``action_delay``)
``torque_limit``   wheel torque saturation (``torque_limit``)      none, 16, 6, 2 N m
``realistic``      all of them, moderate (:data:`REALISTIC`)        none, realistic
=================  ==============================================  ==========================================

The torque levels are set from a measurement: ADRC+MPC's wheel torque peaks at 18.6-19.3 N m in the circle's
first control step (its 3.6 m start error; about 21 N m in regulation's), and its 99th percentile after 2 s is
1.6 N m. So 16 N m clips the start only, 2 N m clips it for long and grazes the tracking phase.

Four levels per condition, three random references and a 40 s lane change keep a run of ADRC+MPC, the terminal
controller and the PI-servo variant to about 10 minutes on 2 cores (the shared machine's budget); every number is
an argument.

The MPC over the PI servo (``inner_loop="pi"``, :data:`PI_SERVO`) runs beside ADRC+MPC under ``mass`` (and
``torque_limit`` and ``realistic``), so the paper's claim that the ESO rejects model error is measured, not
assumed. ADRC+MPC always runs: every ratio is
against it at the same level.

Outputs in ``out_dir``: ``robustness.csv`` (one row per condition, level, policy and scenario, plus an ``all``
row over every episode), ``robustness-episodes.csv`` (one row per episode), ``robustness.md`` (per condition: mean
cost, its ratio to ADRC+MPC, RMSE of each error, failures, max constraint value, solve fallbacks) and
``<condition>.png`` (cost against level, one line per policy, one panel per scenario). The cost is minus the
return: the paper's cost (26) integrated over the episode, plus the early-end penalty of a terminated episode.
The ``all`` row's ratio is of summed costs over the same episodes (so the costly circle and regulation weigh the
most; the per-scenario rows have the rest).

Command line: ``python -m agents.robustness --policy adrc-mpc --policy terminal --out results/robustness``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np

from agents.parallel import BACKENDS, run_tasks
from agents.suite import (
    SuiteItem,
    build_policy,
    expand_sources,
    observation_kwargs,
    rollouts,
    seed_run,
    split_compensation,
    write_csv,
)
from wmr_gym.model import RobotParams
from wmr_gym.references import PAPER_SCENARIOS
from wmr_gym.rules import REALISTIC_CONDITIONS

#: The policy every ratio is against.
BASELINE = "adrc-mpc"
#: The normalized score's zero (:mod:`agents.statistics`).
TRIVIAL = "feedforward"
#: Seeds of the held-out random references: the first of ``wmr-benchmark``'s held-out seeds (never trained on).
RANDOM_SEEDS = (20_000, 20_001, 20_002)
#: The lane change (100 s at 1 m/s) is cut to 40 s to fit the budget: x from 0 to 40 m, the approach and the rise
#: of the first lane change, its steepest part included.
LANE_CHANGE_DURATION = 40.0
NOMINAL = RobotParams()


@dataclass(frozen=True)
class Level:
    """One level of a condition: a label, the value on the figure's axis and the env keywords it sets."""

    label: str
    value: float
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Condition:
    """A condition: a name, a title, the axis label of its figure and its levels, mildest first."""

    name: str
    title: str
    axis: str
    levels: tuple[Level, ...]


@dataclass(frozen=True)
class PolicyVariant:
    """A policy of the benchmark.

    :param label: its name in tables and figures.
    :param source: a baseline's name (:data:`baselines.policies.BASELINES`) or a saved agent's directory.
    :param env_kwargs: env keywords it runs with (e.g. ``{"inner_loop": "pi"}``).
    :param conditions: the conditions it runs under (None: all).
    """

    label: str
    source: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    conditions: tuple[str, ...] | None = None


#: One scenario of the suite, run once per seed (:class:`agents.suite.SuiteItem`, the benchmark's too).
ScenarioItem = SuiteItem


#: ADRC+MPC's outer loop over the PI servo, under model mismatch, torque limits and the realistic setting (the
#: PI's high linear gain asks for several times ADRC's torque, so a limit is part of a fair comparison).
PI_SERVO = PolicyVariant("mpc over PI servo", BASELINE, {"inner_loop": "pi"}, ("mass", "torque_limit", "realistic"))

#: The combined setting (:data:`wmr_gym.rules.REALISTIC_CONDITIONS`): 15 % heavier than nominal and a further
#: +-5 % per episode on every parameter, 1 cm / 0.01 rad pose noise and 0.02 m/s, 0.02 rad/s velocity noise,
#: 5 mm/s encoder noise, one step of delay, 8 N m motors.
REALISTIC: dict[str, Any] = REALISTIC_CONDITIONS


def _percent(p: float) -> str:
    return f"+{100 * p:g} %"


def make_conditions(
    mass: Sequence[float] = (0.0, 0.15, 0.3, 0.5),
    pose_noise: Sequence[float] = (0.0, 0.01, 0.025, 0.05),
    delay: Sequence[int] = (0, 1, 3, 5),
    torque_limit: Sequence[float | None] = (None, 16.0, 6.0, 2.0),
    realistic: bool = True,
) -> list[Condition]:
    """The conditions with the given levels (an empty sequence drops a condition).

    :param mass: relative excess of the true mass and inertia ``m``, ``I0`` over the nominal robot's.
    :param pose_noise: std of the pose noise on ``x`` and ``y`` [m]; ``theta``'s is the same number in rad.
    :param delay: action delays [control steps].
    :param torque_limit: wheel torque limits [N m] (None: no limit).
    :param realistic: add the combined :data:`REALISTIC` condition.
    """
    conditions = []
    if mass:
        conditions.append(
            Condition(
                "mass",
                "Model mismatch: heavier robot",
                "true m and I0 over nominal",
                tuple(
                    Level(
                        _percent(p),
                        100 * p,
                        {} if p == 0 else {"plant_robot": RobotParams(m=NOMINAL.m * (1 + p), I0=NOMINAL.I0 * (1 + p))},
                    )
                    for p in mass
                ),
            )
        )
    if pose_noise:
        conditions.append(
            Condition(
                "pose_noise",
                "Pose measurement noise",
                "pose noise std [cm, 0.01 rad]",
                tuple(
                    Level(f"{100 * s:g} cm", 100 * s, {} if s == 0 else {"observation_noise": (s, s, s, 0.0, 0.0)})
                    for s in pose_noise
                ),
            )
        )
    if delay:
        conditions.append(
            Condition(
                "delay",
                "Command latency",
                "action delay [control steps of 10 ms]",
                tuple(Level(f"{k} steps", k, {} if k == 0 else {"action_delay": int(k)}) for k in delay),
            )
        )
    if torque_limit:
        conditions.append(
            Condition(
                "torque_limit",
                "Wheel torque limit",
                "torque limit [N m]",
                tuple(
                    Level(
                        "none" if lim is None else f"{lim:g} N m",
                        math.inf if lim is None else lim,
                        {} if lim is None else {"torque_limit": float(lim)},
                    )
                    for lim in torque_limit
                ),
            )
        )
    if realistic:
        conditions.append(
            Condition(
                "realistic",
                "Combined realistic setting",
                "every option at once",
                (Level("none", 0.0), Level("realistic", 1.0, dict(REALISTIC))),
            )
        )
    return conditions


def make_suite(
    random_seeds: Sequence[int] = RANDOM_SEEDS,
    lane_change_duration: float | None = LANE_CHANGE_DURATION,
    duration: float | None = None,
    paper_seeds: Sequence[int] = (0,),
) -> list[ScenarioItem]:
    """The paper's four scenarios (paper disturbance) and the held-out random references (random disturbance).

    :param lane_change_duration: the lane change's duration [s] (None: its full 100 s).
    :param duration: cut every episode to this many seconds (smoke runs), None: each scenario's own.
    :param paper_seeds: the paper scenarios' seeds (they are deterministic without noise; with noise each seed is
        one noise realization).
    """
    items = []
    for name in PAPER_SCENARIOS:
        extra: dict[str, Any] = {}
        if name == "double_lane_change" and lane_change_duration is not None:
            extra["duration"] = float(lane_change_duration)
        if duration is not None:
            extra["duration"] = min(float(duration), extra.get("duration", math.inf))
        items.append(ScenarioItem(name, name, "paper", tuple(paper_seeds), extra))
    if random_seeds:
        extra = {} if duration is None else {"duration": float(duration)}
        items.append(ScenarioItem("random (held out)", "random", "random", tuple(random_seeds), extra))
    return items


def as_variant(policy: str | Path | PolicyVariant) -> PolicyVariant:
    """A :class:`PolicyVariant` from a baseline's name or one agent's directory: a seed directory of a family
    (``<family>/seed<k>``) is labelled ``<family>/seed<k>``, as ``wmr-benchmark`` names it; any other directory by
    its name; with ``+aware`` after it, ``<family>+aware/seed<k>`` (:func:`agents.suite.split_compensation`)."""
    if isinstance(policy, PolicyVariant):
        return policy
    text = str(policy)
    from baselines.policies import BASELINES

    if text in BASELINES:
        return PolicyVariant(text, text)
    head, compensation = split_compensation(text)
    suffix = "" if compensation is None else f"+{compensation}"
    path = Path(head)
    if not path.exists():
        raise ValueError(
            f"policy {text!r} is neither a baseline {list(BASELINES)} nor an existing agent directory (optionally "
            "with +aware)"
        )
    directory = path if path.is_dir() else path.parent
    try:
        config = json.loads((directory / "config.json").read_text())
    except (OSError, ValueError):
        config = {}  # loading the agent in its job names what is wrong with the file
    options = observation_kwargs(config) if isinstance(config, dict) else {}
    found = seed_run(path)
    if found is not None:
        return PolicyVariant(f"{found[0]}{suffix}/{found[1]}", text, options)
    return PolicyVariant(directory.name + suffix, text, options)


def expand_variants(policies: Sequence[str | Path | PolicyVariant]) -> list[PolicyVariant]:
    """Variants of every policy: a family's directory (seed directories holding ``config.json``, as shipped in
    ``agents/models/<family>/``) becomes one variant per seed."""
    return [as_variant(p) for p, _, _ in expand_sources(policies)]


def family_of(label: str) -> tuple[str, str]:
    """``(family, run)`` of a variant's label: ``"ppo-x/seed3"`` is run ``seed3`` of ``ppo-x``; others run ``0``."""
    family, _, run = label.partition("/")
    return (family, run) if run else (label, "0")


# --- one job: a policy under one setting on one scenario -------------------------------------------------------


def _make_policy(source: str, env: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the MPC warns over a non-ADRC servo: that is the point
        return build_policy(source, env)


class _SaturationCounter(gym.Wrapper):
    """Counts the steps whose ``info["torque_saturated"]`` is set; everything else passes through."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.saturated = 0

    def reset(self, **kwargs: Any) -> Any:
        self.saturated = 0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.saturated += bool(out[4].get("torque_saturated", False))
        return out


def run_job(variant: PolicyVariant, item: ScenarioItem, env_kwargs: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Run ``variant`` on every seed of ``item`` with the level's ``env_kwargs``; one metrics row per episode.

    A module-level function, so :func:`agents.parallel.run_tasks` ships it to workers; the policy is built in the
    worker.
    """
    from baselines.metrics import episode_metrics

    env = item.make_env(**{**variant.env_kwargs, **env_kwargs})
    counter = _SaturationCounter(env)
    policy = _make_policy(variant.source, env)
    rows = []
    for seed, traj, wall in rollouts(policy, counter, item.seeds, variant.label):
        m = episode_metrics(traj)
        rows.append(
            {
                "policy": variant.label,
                "scenario": item.label,
                "seed": seed,
                "cost": -m["return"],
                "terminated": bool(m["terminated"]),
                "steps": m["steps"],
                "rmse_x_e": m["rmse_x_e"],
                "rmse_y_e": m["rmse_y_e"],
                "rmse_theta_e": m["rmse_theta_e"],
                "max_constraint_value": m["max_constraint_value"],
                "fallbacks": m["fallbacks"],
                "peak_wheel_torque": float(np.max(np.abs(traj.wheel_torques))) if traj.wheel_torques.size else math.nan,
                "saturated_steps": counter.saturated,
                "wall_s": wall,
            }
        )
    env.close()
    return rows


# --- the whole benchmark ---------------------------------------------------------------------------------------


def _key(kwargs: Mapping[str, Any]) -> str:
    return repr(sorted(kwargs.items()))


def plan_jobs(
    variants: Sequence[PolicyVariant], conditions: Sequence[Condition], suite: Sequence[ScenarioItem]
) -> tuple[list[tuple[PolicyVariant, ScenarioItem, dict[str, Any]]], dict[tuple, int]]:
    """The distinct jobs, and for each (condition, level index, variant label, scenario label) the index of the
    job that measures it: a setting shared by several conditions (every condition's "none") runs once."""
    jobs: list[tuple[PolicyVariant, ScenarioItem, dict[str, Any]]] = []
    index: dict[tuple, int] = {}
    where: dict[tuple, int] = {}
    for condition in conditions:
        for li, level in enumerate(condition.levels):
            for variant in variants:
                if variant.conditions is not None and condition.name not in variant.conditions:
                    continue
                for item in suite:
                    key = (variant.label, item.label, _key(level.env_kwargs))
                    if key not in index:
                        index[key] = len(jobs)
                        jobs.append((variant, item, dict(level.env_kwargs)))
                    where[(condition.name, li, variant.label, item.label)] = index[key]
    return jobs, where


def _expected_cost(item: ScenarioItem) -> float:
    """A rough size of a job (simulated seconds), to start the longest first."""
    default = {"double_lane_change": 100.0, "circle": 30.0, "parallel_parking": 25.0}.get(item.scenario, 20.0)
    return float(item.env_kwargs.get("duration", default)) * len(item.seeds)


def run_robustness(
    policies: Sequence[str | Path | PolicyVariant] = (BASELINE, "terminal"),
    out_dir: str | Path = "results/robustness",
    conditions: Sequence[Condition] | None = None,
    suite: Sequence[ScenarioItem] | None = None,
    pi_servo: bool = True,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    runner: Callable[..., list[dict[str, Any]]] = run_job,
    figures: bool = True,
    scores: bool = True,
    reps: int = 500,
) -> list[dict[str, Any]]:
    """Run every policy under every condition and level, and write the tables and figures to ``out_dir``.

    :param policies: baseline names or saved agents' directories (or :class:`PolicyVariant`); ADRC+MPC is added if
        missing.
    :param conditions: the conditions and levels (default :func:`make_conditions`).
    :param suite: the scenarios (default :func:`make_suite`).
    :param pi_servo: add :data:`PI_SERVO` (the MPC over the PI servo, under ``mass``).
    :param backend: ``"serial"``, ``"local"`` (a process pool) or ``"ray"`` (:func:`agents.parallel.run_tasks`).
    :param workers: the pool's size (default: the CPU count), or Ray's CPUs.
    :param address: a Ray cluster's address (``"auto"``); None starts a local instance.
    :param runner: the job function (a stand-in in tests); it must be picklable for the process backends.
    :param figures: write the figures.
    :param scores: also run the feed-forward policy and write the normalized scores' statistics
        (:func:`robustness_statistics`; ``robustness-statistics.csv`` and ``.md``).
    :param reps: bootstrap replications of the statistics (rliable's bootstrap takes about a second per 100
        replications, family and group here: 500 keeps them to a few minutes).
    :return: the aggregated rows (those of ``robustness.csv``).
    :raises ValueError: an unknown backend or policy.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not known; valid choices: {list(BACKENDS)}")
    if scores:
        from wmr_gym.validation import check_whole

        check_whole("reps", reps, low=1)  # before the runs, not after them
    variants = expand_variants(policies)
    if BASELINE not in [v.label for v in variants]:
        variants.insert(0, PolicyVariant(BASELINE, BASELINE))
    if scores and TRIVIAL not in [v.label for v in variants]:
        variants.insert(1, PolicyVariant(TRIVIAL, TRIVIAL))
    if pi_servo and PI_SERVO.label not in [v.label for v in variants]:
        variants.append(PI_SERVO)
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise ValueError(f"policies must have distinct names, got {labels}")
    conditions = list(make_conditions() if conditions is None else conditions)
    suite = list(make_suite() if suite is None else suite)
    jobs, where = plan_jobs(variants, conditions, suite)
    order = sorted(range(len(jobs)), key=lambda i: -_expected_cost(jobs[i][1]))
    results = run_tasks(runner, [jobs[i] for i in order], backend=backend, workers=workers, address=address)
    by_job = {job: rows for job, rows in zip(order, results)}
    episodes = []
    for (condition, li, _, _), job in where.items():
        level = next(c for c in conditions if c.name == condition).levels[li]
        for row in by_job[job]:
            episodes.append(
                {"condition": condition, "level": level.label, "level_index": li, "level_value": level.value, **row}
            )
    rows = aggregate(episodes, conditions, labels, [item.label for item in suite])
    write_outputs(out_dir, episodes, rows, conditions, labels, [item.label for item in suite], figures=figures)
    if scores:
        write_statistics(out_dir, robustness_statistics(episodes, conditions, reps=reps))
    return rows


def _score_rows(episodes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per distinct episode (every condition's "none" level is the same setting, run once), in the form of
    :func:`agents.statistics.add_scores`: the task is ``"<condition> <level>: <scenario>"`` and its seed."""
    rows, seen = [], set()
    for e in episodes:
        none = int(e["level_index"]) == 0
        setting = "none" if none else f"{e['condition']} {e['level']}"
        key = (setting, e["policy"], e["scenario"], e["seed"])
        if key in seen:
            continue
        seen.add(key)
        family, run = family_of(str(e["policy"]))
        rows.append(
            {
                "policy": e["policy"],
                "family": family,
                "run": run,
                "setting": setting,
                "condition": "none" if none else e["condition"],
                "scenario": f"{setting}: {e['scenario']}",
                "seed": e["seed"],
                "return": -float(e["cost"]),
            }
        )
    return rows


def robustness_statistics(
    episodes: Sequence[Mapping[str, Any]], conditions: Sequence[Condition], reps: int = 500, seed: int = 0
) -> list[dict[str, Any]]:
    """The normalized score's statistics (:func:`agents.statistics.group_statistics`: IQM and its 95 %
    stratified-bootstrap interval over runs x episodes, probability of improvement over ADRC+MPC) per group:
    ``"robustness suite"`` (every level but the nominal one, of every condition: the episodes are the tasks),
    each condition's levels but the nominal one, and ``"nominal"``.

    The score is 0 for the feed-forward ``u_c = u_r`` and 1 for ADRC+MPC on the same episode under the same
    setting (:func:`agents.statistics.normalized_score`). A family enters a group only if it ran every episode of
    it (the MPC over the PI servo runs under some conditions only).

    :param episodes: the rows of ``robustness-episodes.csv``, ``adrc-mpc``'s and ``feedforward``'s among them.
    """
    from agents.statistics import add_scores, group_statistics
    from wmr_gym.validation import check_whole

    reps = check_whole("reps", reps, low=1)
    rows = _score_rows(episodes)
    add_scores(rows)
    # An episode where the feed-forward is not worse than ADRC+MPC has no scale (its score is NaN): the lane
    # change, which starts on the reference, under enough pose noise. group_statistics leaves such episodes out of
    # every group (a group of none of the others says so in its row); they are named here.
    unscaled = sorted({(r["scenario"], r["seed"]) for r in rows if r["policy"] == BASELINE and math.isnan(r["score"])})
    groups: dict[str, list[str]] = {
        "robustness suite": sorted({r["scenario"] for r in rows if r["condition"] != "none"})
    }
    for condition in conditions:
        labels = sorted({r["scenario"] for r in rows if r["condition"] == condition.name})
        if labels:
            groups[condition.name] = labels
    groups["nominal"] = sorted({r["scenario"] for r in rows if r["condition"] == "none"})
    table: list[dict[str, Any]] = []
    for group, labels in groups.items():
        if not labels:
            continue
        here = [r for r in rows if r["scenario"] in labels]
        tasks = {(r["scenario"], r["seed"]) for r in here if r["policy"] == BASELINE}
        covered = {}
        for r in here:
            covered.setdefault(r["policy"], set()).add((r["scenario"], r["seed"]))
        complete = {
            f
            for f in {r["family"] for r in here}
            if all(covered[p] >= tasks for p in {r["policy"] for r in here if r["family"] == f})
        }
        part, _ = group_statistics([r for r in here if r["family"] in complete], {group: labels}, reps, seed)
        table += part
    for row in table:
        row["unscaled_episodes"] = "; ".join(f"{task} (seed {seed})" for task, seed in unscaled)
    return table


def write_statistics(out_dir: str | Path, table: Sequence[Mapping[str, Any]]) -> list[Path]:
    """``robustness-statistics.csv`` and ``robustness-statistics.md`` in ``out_dir``."""
    from agents.statistics import statistics_markdown

    out = Path(out_dir)
    write_csv(out / "robustness-statistics.csv", table)
    text = (
        "# Normalized score under the robustness conditions\n\n0 = the feed-forward u_c = u_r, 1 = ADRC+MPC on "
        "the same episode under the same setting; the IQM and its 95 % stratified-bootstrap interval are over "
        "runs (seeds) x episodes (every level but the nominal one, of every condition, and each scenario), "
        "with rliable.\n\n" + statistics_markdown(table)
    )
    unscaled = table[0].get("unscaled_episodes") if table else ""
    if unscaled:
        text += (
            f"\nLeft out (the feed-forward is not worse than ADRC+MPC there, so the score has no scale): {unscaled}.\n"
        )
    (out / "robustness-statistics.md").write_text(text)
    return [out / "robustness-statistics.csv", out / "robustness-statistics.md"]


def aggregate(
    episodes: Sequence[Mapping[str, Any]],
    conditions: Sequence[Condition],
    policies: Sequence[str],
    scenarios: Sequence[str],
) -> list[dict[str, Any]]:
    """Per condition, level, policy and scenario (and ``all`` scenarios): mean cost, its ratio to ADRC+MPC's on
    the same episodes, mean RMSE of each error, failures (terminations), max constraint value, fallbacks."""
    out = []
    for condition in conditions:
        for li, level in enumerate(condition.levels):
            here = [e for e in episodes if e["condition"] == condition.name and e["level_index"] == li]
            base = {(e["scenario"], e["seed"]): e["cost"] for e in here if e["policy"] == BASELINE}
            for policy in policies:
                mine = [e for e in here if e["policy"] == policy]
                if not mine:
                    continue
                for scenario in [*scenarios, "all"]:
                    group = mine if scenario == "all" else [e for e in mine if e["scenario"] == scenario]
                    if not group:
                        continue
                    paired = [
                        (e["cost"], base[(e["scenario"], e["seed"])])
                        for e in group
                        if (e["scenario"], e["seed"]) in base
                    ]
                    base_sum = sum(b for _, b in paired)
                    ratio = sum(c for c, _ in paired) / base_sum if paired and base_sum > 0 else math.nan
                    out.append(
                        {
                            "condition": condition.name,
                            "level": level.label,
                            "level_index": li,
                            "level_value": level.value,
                            "policy": policy,
                            "scenario": scenario,
                            "episodes": len(group),
                            "cost_mean": float(np.mean([e["cost"] for e in group])),
                            "cost_ratio": ratio,
                            "rmse_x_e": float(np.mean([e["rmse_x_e"] for e in group])),
                            "rmse_y_e": float(np.mean([e["rmse_y_e"] for e in group])),
                            "rmse_theta_e": float(np.mean([e["rmse_theta_e"] for e in group])),
                            "failures": int(sum(bool(e["terminated"]) for e in group)),
                            "max_constraint_value": float(np.max([e["max_constraint_value"] for e in group])),
                            "fallbacks": int(sum(int(e["fallbacks"]) for e in group)),
                            "peak_wheel_torque": float(np.max([e["peak_wheel_torque"] for e in group])),
                            "saturated_steps": int(sum(int(e["saturated_steps"]) for e in group)),
                        }
                    )
    return out


# --- outputs --------------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if x == 0:
        return "0"
    return f"{x:.3g}" if 1e-3 <= abs(x) < 1e4 else f"{x:.2e}"


def markdown(rows: Sequence[Mapping[str, Any]], conditions: Sequence[Condition]) -> str:
    """The ``all``-scenario rows as one markdown table per condition."""
    lines = [
        "# Robustness",
        "",
        "Cost: minus the return (the paper's cost (26) over the episode, plus the early-end penalty of a "
        "terminated one), mean over the episodes. Ratio: the policy's summed cost over ADRC+MPC's on the same "
        "episodes at the same level. RMSE: mean over episodes. Failures: terminated episodes. Max constraint: "
        "largest `|v_c|/a + |w_c|/b`. Fallbacks: MPC solves that fell back to law (28).",
        "",
    ]
    for condition in conditions:
        lines += [
            f"## {condition.title} (`{condition.name}`)",
            "",
            "| level | policy | mean cost | ratio to ADRC+MPC | RMSE `x_e` [m] | RMSE `y_e` [m] | "
            "RMSE `theta_e` [rad] | failures | max constraint | fallbacks |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for row in rows:
            if row["condition"] != condition.name or row["scenario"] != "all":
                continue
            lines.append(
                f"| {row['level']} | {row['policy']} | {_fmt(row['cost_mean'])} | {_fmt(row['cost_ratio'])} | "
                f"{_fmt(row['rmse_x_e'])} | {_fmt(row['rmse_y_e'])} | {_fmt(row['rmse_theta_e'])} | "
                f"{row['failures']}/{row['episodes']} | {row['max_constraint_value']:.3f} | {row['fallbacks']} |"
            )
        lines.append("")
    return "\n".join(lines)


def _pyplot() -> Any:
    import os

    import matplotlib

    if "MPLBACKEND" not in os.environ:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_condition(
    rows: Sequence[Mapping[str, Any]],
    condition: Condition,
    policies: Sequence[str],
    scenarios: Sequence[str],
    path: str | Path,
) -> Path:
    """Cost against level, one line per policy, one panel for all episodes and one per scenario."""
    plt = _pyplot()
    panels = ["all", *scenarios]
    cols = 3
    nrows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False)
    labels = [level.label for level in condition.levels]
    for ax, panel in zip(axes.flat, panels):
        for policy in policies:
            pts = sorted(
                (r["level_index"], r["cost_mean"])
                for r in rows
                if r["condition"] == condition.name and r["policy"] == policy and r["scenario"] == panel
            )
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=policy)
        ax.set_yscale("log")
        ax.set_xticks(range(len(labels)), labels, fontsize=8)
        ax.set_title("all episodes (mean)" if panel == "all" else panel, fontsize=10)
        ax.set_ylabel("cost (minus return)", fontsize=8)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{condition.title}: {condition.axis}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_outputs(
    out_dir: str | Path,
    episodes: Sequence[Mapping[str, Any]],
    rows: Sequence[Mapping[str, Any]],
    conditions: Sequence[Condition],
    policies: Sequence[str],
    scenarios: Sequence[str],
    figures: bool = True,
) -> list[Path]:
    """``robustness.csv``, ``robustness-episodes.csv``, ``robustness.md`` and one ``<condition>.png`` each."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "robustness.csv", rows)
    write_csv(out / "robustness-episodes.csv", episodes)
    (out / "robustness.md").write_text(markdown(rows, conditions))
    written = [out / "robustness.csv", out / "robustness-episodes.csv", out / "robustness.md"]
    if figures:
        for condition in conditions:
            written.append(plot_condition(rows, condition, policies, scenarios, out / f"{condition.name}.png"))
    return written


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a ``robustness.csv``, with their numbers as numbers (to redraw the figures and the table)."""
    ints = ("level_index", "episodes", "failures", "fallbacks", "saturated_steps")
    rows = []
    with Path(path).open(newline="") as f:
        for row in csv.DictReader(f):
            out: dict[str, Any] = dict(row)
            for key, value in row.items():
                if key in ints:
                    out[key] = int(value)
                elif key not in ("condition", "level", "policy", "scenario"):
                    out[key] = float(value)
            rows.append(out)
    return rows


def read_episodes(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a ``robustness-episodes.csv``, with the fields the statistics read as numbers."""
    with Path(path).open(newline="") as f:
        rows = [dict(row) for row in csv.DictReader(f)]
    for row in rows:
        row["level_index"], row["seed"], row["cost"] = int(row["level_index"]), int(row["seed"]), float(row["cost"])
    return rows


def redraw(out_dir: str | Path, conditions: Sequence[Condition] | None = None) -> list[Path]:
    """Rewrite ``robustness.md`` and the figures from ``out_dir``'s ``robustness.csv``, without running anything.

    :param conditions: the conditions the run used (default :func:`make_conditions`); those absent from the file
        are skipped.
    """
    out = Path(out_dir)
    rows = read_rows(out / "robustness.csv")
    present = {r["condition"] for r in rows}
    conditions = [c for c in (make_conditions() if conditions is None else conditions) if c.name in present]
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows if r["scenario"] != "all"))
    (out / "robustness.md").write_text(markdown(rows, conditions))
    return [out / "robustness.md"] + [
        plot_condition(rows, c, policies, scenarios, out / f"{c.name}.png") for c in conditions
    ]


# --- command line ---------------------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m agents.robustness", description=__doc__.splitlines()[0])
    p.add_argument(
        "--policy",
        action="append",
        default=None,
        help="a baseline's name, a saved agent's directory or a family's (its seeds); repeat "
        "(default: adrc-mpc, terminal)",
    )
    p.add_argument("--out", default="results/robustness", help="output directory")
    p.add_argument(
        "--conditions",
        nargs="+",
        default=None,
        help="only these conditions (mass, pose_noise, delay, torque_limit, realistic)",
    )
    p.add_argument(
        "--random-seeds", type=int, nargs="*", default=list(RANDOM_SEEDS), help="held-out random references' seeds"
    )
    p.add_argument(
        "--lane-change-duration",
        type=float,
        default=LANE_CHANGE_DURATION,
        help="the lane change's duration [s] (100 for the full one)",
    )
    p.add_argument("--duration", type=float, default=None, help="cut every episode to this many seconds (smoke)")
    p.add_argument("--no-pi-servo", action="store_true", help="leave out the MPC over the PI servo")
    p.add_argument(
        "--no-scores",
        action="store_true",
        help="leave out the feed-forward policy and the normalized score's statistics",
    )
    p.add_argument("--reps", type=int, default=500, help="bootstrap replications of the statistics")
    p.add_argument(
        "--statistics-only",
        action="store_true",
        help="only recompute the statistics from --out's robustness-episodes.csv",
    )
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--address", default=None, help="Ray cluster address ('auto')")
    p.add_argument(
        "--redraw", action="store_true", help="only rewrite robustness.md and the figures from --out's robustness.csv"
    )
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    if args.redraw:
        for path in redraw(args.out):
            print(f"wrote {path}")
        return
    if args.statistics_only:
        episodes = read_episodes(Path(args.out) / "robustness-episodes.csv")
        present = {e["condition"] for e in episodes}
        table = robustness_statistics(episodes, [c for c in make_conditions() if c.name in present], reps=args.reps)
        for path in write_statistics(args.out, table):
            print(f"wrote {path}")
        print((Path(args.out) / "robustness-statistics.md").read_text())
        return
    conditions = make_conditions()
    if args.conditions:
        known = [c.name for c in conditions]
        unknown = sorted(set(args.conditions) - set(known))
        if unknown:
            raise SystemExit(f"--conditions: {unknown} not known; valid choices: {known}")
        conditions = [c for c in conditions if c.name in args.conditions]
    suite = make_suite(args.random_seeds, args.lane_change_duration, args.duration)
    start = time.perf_counter()
    rows = run_robustness(
        args.policy or [BASELINE, "terminal"],
        args.out,
        conditions,
        suite,
        pi_servo=not args.no_pi_servo,
        backend=args.backend,
        workers=args.workers,
        address=args.address,
        scores=not args.no_scores,
        reps=args.reps,
    )
    print(markdown(rows, conditions))
    statistics = Path(args.out) / "robustness-statistics.md"
    if not args.no_scores and statistics.is_file():
        print(statistics.read_text())
    print(
        f"wrote {args.out}/robustness.md, robustness.csv, robustness-episodes.csv and "
        f"{len(conditions)} figures in {time.perf_counter() - start:.0f} s"
    )


if __name__ == "__main__":
    main()
