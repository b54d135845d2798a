"""Policies over a suite of scenarios, and the tables of what they did: the parts ``wmr-benchmark``
(:mod:`agents.benchmark`) and the robustness suite (:mod:`agents.robustness`) share.

- A suite is a list of :class:`SuiteItem`: a scenario, its disturbance, its reset seeds and env keywords.
- A policy is named by its *source*: a baseline's name (:data:`baselines.policies.BASELINES`) or a saved agent's
  directory. A directory of seed directories (``<family>/seed<k>/config.json``, as shipped in ``agents/models``)
  is a *family*, one run per seed (:func:`expand_sources`); a seed directory given alone is still that family's
  run (:func:`seed_run`). ``<agent>+aware`` (an agent's or a family's directory, then ``+aware``) is that agent's
  command through adrc-mpc-aware's compensations (:data:`COMPENSATIONS`), a family ``<family>+aware``;
  ``<agent>+handoff`` is the same after ADRC+MPC's approach, ``<agent>+park`` with ADRC+MPC parking at a reference
  that stands still (:mod:`agents.handoff`).
- :func:`build_policy` builds a source's policy for an env, in the process that runs it (a worker of
  :func:`agents.parallel.run_tasks` gets the source, not the policy); :func:`rollouts` rolls it out once per seed
  with :func:`baselines.rollout.rollout`, so every tool measures every policy by the same code.
- :func:`write_csv` writes a table of rows.
"""

from __future__ import annotations

import csv
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import gymnasium as gym
import numpy as np

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from agents.handoff import handoff_layers, park_layers
from baselines.policies import BASELINES, aware_layers, make_baseline
from baselines.rollout import Trajectory, rollout


@dataclass(frozen=True)
class SuiteItem:
    """One scenario of a suite, run once per seed.

    :param label: the name in tables and figures.
    :param scenario: the env's scenario.
    :param disturbance: the env's disturbance.
    :param seeds: the reset seeds.
    :param env_kwargs: further ``gym.make`` kwargs (e.g. ``duration``).
    """

    label: str
    scenario: str
    disturbance: str
    seeds: tuple[int, ...]
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def make_env(self, **overrides: Any) -> gym.Env:
        """The item's env; ``overrides`` (a condition's or a policy's keywords) replace its own."""
        kwargs = {"scenario": self.scenario, "disturbance": self.disturbance, **self.env_kwargs, **overrides}
        return gym.make("WMRTrack-v0", **kwargs)


#: Compensation layers a saved agent's command can pass through, by the suffix that names them in a source
#: (``agents/models/dagger-mpc-anchored+aware``): ``aware`` is adrc-mpc-aware's pose filter, delay prediction and
#: rate governor (:func:`baselines.policies.aware_layers`), each the identity where its condition is off;
#: ``handoff`` is the same with ADRC+MPC driving until the robot first comes within 1 m of the reference
#: (:func:`agents.handoff.handoff_layers`); ``park`` the same with ADRC+MPC parking the robot within 2 m of a
#: reference that stands still (:func:`agents.handoff.park_layers`).
COMPENSATIONS = {"aware": aware_layers, "handoff": handoff_layers, "park": park_layers}


def split_compensation(source: str | Path) -> tuple[str, str | None]:
    """``(agent source, compensation)`` of a source: ``("x", "aware")`` for ``"x+aware"``, ``(source, None)``
    without a suffix of :data:`COMPENSATIONS` (or where a file or directory has the whole name).

    :param source: a policy source (:func:`build_policy`).
    :return: the agent's source and the compensation's name, or None.
    :raises ValueError: a compensation on a baseline (``adrc-mpc-aware`` is the MPC in those layers).
    """
    text = str(source)
    if Path(text).exists():  # a directory of that very name
        return text, None
    head, sep, tail = text.rstrip("/").rpartition("+")
    if not sep or tail not in COMPENSATIONS or not head:
        return text, None
    if head in BASELINES:
        raise ValueError(
            f"policy {text!r}: +{tail} composes a saved agent's directory with the compensations; for a baseline "
            f"use its own name (adrc-mpc-aware is ADRC+MPC in them); baselines: {list(BASELINES)}"
        )
    return head, tail


def seed_run(path: str | Path) -> tuple[str, str] | None:
    """``(family, run)`` of a seed directory ``<family>/seed<k>`` (or of a file in one), else None."""
    path = Path(path)
    directory = path if path.is_dir() else path.parent
    if re.fullmatch(r"seed\d+", directory.name) and directory.parent.name:
        return directory.parent.name, directory.name
    return None


def expand_sources(policies: Sequence[Any]) -> list[tuple[Any, str | None, str | None]]:
    """Each policy as ``(policy, family, run)``: a family's directory (seed directories holding ``config.json``)
    becomes one entry per seed directory, ``(seed directory, family, seed directory's name)``, in name order;
    anything else (a baseline's name, a run or model directory, a tool's own policy object) is
    ``(policy, None, None)``.

    :raises ValueError: a directory without ``config.json`` and without seed directories holding one.
    """
    out: list[tuple[Any, str | None, str | None]] = []
    for p in policies:
        if not isinstance(p, (str, Path)) or str(p) in BASELINES:
            out.append((p, None, None))
            continue
        head, compensation = split_compensation(p)
        suffix = "" if compensation is None else f"+{compensation}"
        path = Path(head)
        if path.is_dir() and not (path / "config.json").is_file():
            seeds = sorted((d for d in path.iterdir() if (d / "config.json").is_file()), key=lambda d: d.name)
            if not seeds:
                raise ValueError(
                    f"policy {str(p)!r} is a directory without config.json and without seed directories holding one"
                )
            out += [(f"{d}{suffix}" if suffix else d, f"{path.name}{suffix}", d.name) for d in seeds]
        else:
            out.append((p, None, None))
    return out


#: The env keywords that shape an agent's observation (not its conditions): an agent trained with one runs in
#: every env of a suite with it, since its network takes that observation.
OBSERVATION_OPTIONS = ("command_history", "observe_torque_limit")


def observation_kwargs(agent_config: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`OBSERVATION_OPTIONS` a saved agent's training env set (``config.json``'s ``env`` table)."""
    env = agent_config.get("env", {}) or {}
    return {k: env[k] for k in OBSERVATION_OPTIONS if env.get(k)}


def build_policy(source: str, env: Any) -> Any:
    """The policy ``source`` names, bound to ``env`` (bases and baselines read the robot and layout from it)."""
    if source in BASELINES:
        return make_baseline(source, env)
    from agents.saved import load_agent  # torch and SB3 only when an agent is measured

    head, compensation = split_compensation(source)
    policy = load_agent(head).build(env)
    return policy if compensation is None else COMPENSATIONS[compensation](policy, env)


class PolicySpec:
    """A policy of the benchmark: a name and a way to build the policy for an env.

    :param spec: a baseline's name (:data:`BASELINES`) or the path of a saved agent (run or model directory),
        optionally with a compensation's suffix (``+aware``, :data:`COMPENSATIONS`).
    :raises ValueError: neither a baseline nor a loadable agent.
    """

    def __init__(self, spec: str | Path, family: str | None = None, run: str | None = None) -> None:
        text = str(spec)
        self.agent: Any = None
        #: The compensation the agent's command passes through (:data:`COMPENSATIONS`), or None.
        self.compensation: str | None = None
        if text in BASELINES:
            self.name = text
        else:
            head, self.compensation = split_compensation(text)
            suffix = "" if self.compensation is None else f"+{self.compensation}"
            if not Path(head).exists():
                raise ValueError(
                    f"policy {text!r} is neither a baseline {list(BASELINES)} nor an existing run or model directory"
                    " (optionally with +aware)"
                )
            from agents.saved import load_agent  # torch and SB3 only when an agent is benchmarked

            self.agent = load_agent(head)
            if family is None and (found := seed_run(head)) is not None:
                # One seed of a family, given on its own: named and grouped like the family's expansion.
                family, run = found[0] + suffix, found[1]
            self.name = self.agent.name + suffix if family is None else f"{family}/{run}"
        #: The statistics' grouping: the family (an agent's seeds together) and this spec's run in it.
        self.family = family or self.name
        self.run = run or "0"
        #: Whether this spec is one seed of a family (its name is ``family/run``).
        self.grouped = family is not None
        self.path = None if self.agent is None else Path(split_compensation(text)[0])
        #: The env keywords every env it runs in needs (:func:`observation_kwargs`; none for a baseline).
        self.env_kwargs: dict[str, Any] = {} if self.agent is None else observation_kwargs(self.agent.config)
        #: What rebuilds this spec in another process (a worker of the local pool or a Ray task).
        self.source = text

    def build(self, env: gym.Env) -> Any:
        """The policy, bound to ``env`` (bases and baselines read the robot and layout from it)."""
        if self.agent is not None:
            policy = self.agent.build(env)
            return policy if self.compensation is None else COMPENSATIONS[self.compensation](policy, env)
        return make_baseline(self.name, env)

    def learning_curve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Timesteps, mean and std of the evaluation returns logged while training, if the directory has them."""
        if self.path is None:
            return None
        directory = self.path if self.path.is_dir() else self.path.parent
        file = directory / "eval" / "evaluations.npz"
        if not file.is_file():
            return None
        data = np.load(file)
        results = np.asarray(data["results"], dtype=float)
        return np.asarray(data["timesteps"]), results.mean(axis=1), results.std(axis=1)


def rollouts(policy: Any, env: gym.Env, seeds: Sequence[int], name: str) -> Iterator[tuple[int, Trajectory, float]]:
    """Roll ``policy`` out on ``env`` once per seed: ``(seed, trajectory, wall seconds)`` each."""
    for seed in seeds:
        start = time.perf_counter()
        traj = rollout(policy, env, seed=seed, policy_name=name)
        yield seed, traj, time.perf_counter() - start


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """``rows`` as a CSV file: every key of any row is a column, in order of first appearance (a row without it
    leaves the cell empty); no rows, an empty file."""
    if not rows:
        path.write_text("")
        return
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
