"""PPO training throughput (env steps/s, rollout collection and updates included): one env, 16 single envs in
SB3's DummyVecEnv, and 16 robots in the native vector env through agents.vec_adapter.

Usage: ``python benchmarks/training_throughput.py [--steps N] [--repeats R]``. Torch runs on one thread.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import wmr_gym  # noqa: F401
from agents.vec_adapter import make_native_vec_env

KWARGS = dict(scenario="random", disturbance="random")


def ppo_steps_per_second(make: callable, steps: int, repeats: int) -> float:
    rates = []
    for seed in range(repeats):
        venv: VecEnv = make()
        model = PPO("MlpPolicy", venv, n_steps=max(64, 2048 // venv.num_envs), batch_size=256, n_epochs=4,
                    seed=seed, device="cpu")
        start = time.perf_counter()
        model.learn(steps)
        rates.append(model.num_timesteps / (time.perf_counter() - start))
        venv.close()
    return float(np.median(rates))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=16384)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--num-envs", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)
    n = args.num_envs
    rows = {
        "PPO, 1 env (DummyVecEnv)": lambda: DummyVecEnv([lambda: gym.make("WMRTrack-v0", **KWARGS)]),
        f"PPO, {n} single envs (DummyVecEnv)": lambda: DummyVecEnv(
            [lambda: gym.make("WMRTrack-v0", **KWARGS) for _ in range(n)]),
        f"PPO, {n} robots, native vector env": lambda: make_native_vec_env(n, **KWARGS),
    }
    figures = {name: ppo_steps_per_second(make, args.steps, args.repeats) for name, make in rows.items()}
    first = next(iter(figures.values()))
    for name, rate in figures.items():
        print(f"{name:45s} {rate:8,.0f} steps/s  ({rate / first:4.2f}x one env)")


if __name__ == "__main__":
    main()
