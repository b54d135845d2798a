"""The teacher's rollouts of a distillation run (:mod:`agents.distill`) as a Minari dataset, for offline RL and
imitation learning in the format those users already load (the optional ``minari`` extra)::

    python -m agents.dataset runs/dagger-mpc/seed0 --rounds 0 --name wmrtrack/adrc-mpc-dart-v0
    # then: minari.load_dataset("wmrtrack/adrc-mpc-dart-v0"); dataset.recover_environment()

An episode is one robot's episode of a round: ``observations`` (``T + 1`` env observations, the last the one after
the final step), ``actions`` (the ``T`` actions executed: round 0's are ADRC+MPC's own with DART noise, a DAgger
round's the student's), ``rewards``, ``terminations``, ``truncations``, and ``infos["expert_action"]``: ADRC+MPC's
label of each observation (``T + 1`` rows, the last NaN: the state after the final step is not labelled). An
episode a round cut short (its robot ran out of steps) ends one step early, truncated, so that every transition
has its next observation. The reference scores are the feed-forward's mean return (minimum) and ADRC+MPC's (maximum)
on the run's evaluation episodes (seeds 10000 on): ``minari.get_normalized_score`` of a mean return is then 0 at
the feed-forward's level and 1 at ADRC+MPC's on those episodes (the benchmark's normalized score is per episode,
on its own held-out ones).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from agents.distill import Rollouts, load_rollouts


def episodes(rollouts: Rollouts) -> Iterator[dict[str, np.ndarray]]:
    """One robot's episodes of a round, in robot order, each as Minari's fields (see the module docstring)."""
    done = rollouts.terminated | rollouts.truncated
    # final_obs follows the rows that ended an episode, in row order.
    final_of_row = np.full(len(done), -1)
    final_of_row[np.flatnonzero(done)] = np.arange(int(done.sum()))
    for robot in np.unique(rollouts.robot):
        rows = np.flatnonzero(rollouts.robot == robot)
        start = 0
        for end in list(np.flatnonzero(done[rows])) + [len(rows) - 1]:
            segment = rows[start : end + 1]
            start = end + 1
            if not len(segment):
                continue
            last = segment[-1]
            if done[last]:
                next_obs = rollouts.final_obs[final_of_row[last]]
                steps = segment
                terminated, truncated = bool(rollouts.terminated[last]), bool(rollouts.truncated[last])
            else:  # cut short by the round's end: the last row's next observation was never seen
                if len(segment) < 2:
                    continue
                next_obs, steps = rollouts.obs[last], segment[:-1]
                terminated, truncated = False, True
            n = len(steps)
            labels = np.concatenate([rollouts.label[steps], np.full((1, 2), np.nan, np.float32)])
            yield {
                "observations": np.concatenate([rollouts.obs[steps], next_obs[None, :]]).astype(np.float32),
                "actions": rollouts.action[steps].astype(np.float32),
                "rewards": rollouts.reward[steps].astype(np.float64),
                "terminations": np.array([False] * (n - 1) + [terminated]),
                "truncations": np.array([False] * (n - 1) + [truncated]),
                "expert_action": labels,
            }
            if start >= len(rows):
                break


def export_minari(
    run_dir: str | Path, dataset_id: str, rounds: Sequence[int] | None = None, description: str | None = None
) -> Any:
    """Write the rollouts of ``run_dir`` (``data/round<k>.npz``) as the local Minari dataset ``dataset_id``.

    :param run_dir: a ``wmr-train --algo bc|dagger`` run directory.
    :param dataset_id: Minari's ``namespace/name-v<k>``.
    :param rounds: which rounds (default all; ``[0]``: the teacher's own rollouts).
    :raises ValueError: a run without rollouts, or an unknown round, naming it.
    :raises ImportError: minari is not installed (``pip install "wmrtrack[dataset]"``).
    """
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
    except ImportError as exc:
        raise ImportError('the Minari export needs the optional extra: pip install "wmrtrack[dataset]"') from exc
    import gymnasium as gym

    import wmr_gym  # noqa: F401

    run = Path(run_dir)
    files = sorted((run / "data").glob("round*.npz"), key=lambda p: int(p.stem[5:]))
    if not files:
        raise ValueError(
            f"{str(run)!r} has no data/round<k>.npz; pass a run of wmr-train --algo bc or dagger "
            "trained with [distill] save_data = true"
        )
    available = [int(p.stem[5:]) for p in files]
    wanted = available if rounds is None else list(rounds)
    missing = sorted(set(wanted) - set(available))
    if missing:
        raise ValueError(f"rounds {missing} are not in {str(run)!r}; it has rounds {available}")
    config = json.loads((run / "config.json").read_text())
    levels = json.loads((run / "eval" / "baselines.json").read_text())["mean_return"]
    expert = config["distill"]["expert"]
    buffers = []
    for k in wanted:
        for episode in episodes(load_rollouts(run / "data" / f"round{k}.npz")):
            labels = episode.pop("expert_action")
            buffers.append(EpisodeBuffer(id=len(buffers), infos={"expert_action": labels}, **episode))
    env = gym.make("WMRTrack-v0", **config["env"])
    text = description or (
        f"{expert} on WMRTrack-v0 ({config['env']}): rounds {wanted} of a {config['algo']} run (round 0: {expert} "
        f"drives with DART noise of sigma {config['distill']['dart_sigma']}; later rounds: the student drives). "
        f"infos['expert_action'] is {expert}'s label of each observation."
    )
    return minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        env=env,
        eval_env=env,
        algorithm_name=f"{expert} ({config['algo']} collection)",
        ref_min_score=float(levels["feedforward"]),
        ref_max_score=float(levels[expert]),
        description=text,
    )


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.dataset", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="a wmr-train --algo bc|dagger run directory")
    p.add_argument("--name", required=True, help="the Minari dataset id, namespace/name-v<k>")
    p.add_argument("--rounds", type=int, nargs="*", help="the rounds to export (default all; 0: the teacher's own)")
    args = p.parse_args(argv)
    try:
        dataset = export_minari(args.run_dir, args.name, args.rounds)
    except (ValueError, ImportError) as exc:
        p.error(str(exc))
    print(f"{args.name}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")


if __name__ == "__main__":
    main()
