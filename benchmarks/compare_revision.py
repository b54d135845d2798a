"""Env speed of the working tree against an earlier git revision, measured side by side in one process.

A shared machine's speed drifts by tens of per cent within minutes, so two separate runs cannot show a change of a
few per cent. This script checks the revision out (``git worktree``), renames its package to ``wmr_gym_old`` (and
its env id to ``WMRTrackOld-v0``), imports both, and times them in alternation, round after round: each round's
ratio sees the same machine. It prints the median and quartiles of ``new speed / old speed`` for the single env and
the native vector env (ADRC servo, paper disturbance, the default scenario).

Usage: ``python benchmarks/compare_revision.py --base REV [--rounds 15] [--num-envs 256]``.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def old_package(base: str, where: Path) -> Path:
    """``wmr_gym`` of revision ``base`` as the package ``wmr_gym_old`` under ``where``; returns ``where``."""
    repo = Path(__file__).resolve().parents[1]
    tree = where / "tree"
    subprocess.run(
        ["git", "-C", str(repo), "worktree", "add", "--detach", "-f", str(tree), base], check=True, capture_output=True
    )
    try:
        target = where / "wmr_gym_old"
        shutil.copytree(tree / "wmr_gym", target, ignore=shutil.ignore_patterns("__pycache__"))
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)], capture_output=True)
    for path in target.glob("*.py"):
        text = re.sub(r"\bwmr_gym\b", "wmr_gym_old", path.read_text())
        path.write_text(text.replace('"WMRTrack-v0"', '"WMRTrackOld-v0"'))
    return where


def timed(env, actions: np.ndarray, single: bool) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if single and (terminated or truncated):
            env.reset()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the git revision to compare with (e.g. a commit hash)")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--num-envs", type=int, default=256)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, str(old_package(args.base, Path(tmp))))
        import gymnasium as gym
        import wmr_gym_old

        import wmr_gym

        rng = np.random.default_rng(0)
        single_actions = rng.uniform(-0.3, 0.3, (2000, 2)).astype(np.float32)
        vector_actions = rng.uniform(-0.3, 0.3, (150, args.num_envs, 2)).astype(np.float32)

        def vector(env_id: str):
            return gym.make_vec(env_id, num_envs=args.num_envs, vectorization_mode="vector_entry_point").unwrapped

        envs = {
            "single": (wmr_gym.WMRTrackEnv(), wmr_gym_old.WMRTrackEnv(), single_actions, True),
            "vector": (vector("WMRTrack-v0"), vector("WMRTrackOld-v0"), vector_actions, False),
        }
        ratios: dict[str, list[float]] = {name: [] for name in envs}
        for new, old, actions, single in envs.values():  # warm-up (and numba's compilation)
            timed(new, actions[:50], single), timed(old, actions[:50], single)
        for _ in range(args.rounds):
            for name, (new, old, actions, single) in envs.items():
                ratios[name].append(timed(old, actions, single) / timed(new, actions, single))
        for name, values in ratios.items():
            q1, median, q3 = np.percentile(values, [25, 50, 75])
            print(
                f"{name:7s} new speed / speed at {args.base[:10]}: median {median:.3f} (quartiles {q1:.3f}-{q3:.3f}) "
                f"over {args.rounds} rounds"
            )


if __name__ == "__main__":
    main()
