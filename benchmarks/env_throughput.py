"""Env steps per second: WMRTrack-v0 (ADRC servo, paper disturbances, full observation, no rendering).

Prints medians over repeats, and Gymnasium's Pendulum-v1 measured in the same run for a machine-independent
ratio; then the native vector env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``) with
``--num-envs`` robots (256 by default), in total env-steps/s, beside the single env's figure, naming the physics
backend that ran (``numba``: :mod:`wmr_gym.kernel`, with the ``fast`` extra; ``numpy``: without numba or with
``WMR_GYM_NUMBA=0``).
Then the same two envs with every robustness option on (:data:`ALL_OPTIONS`: a heavier true plant randomized per
episode, observation and servo noise, one step of action delay, a torque limit), against the same envs with
every option off, measured in the same rounds (``--no-options`` skips it).
Usage: ``python benchmarks/env_throughput.py [--steps N] [--repeats R] [--num-envs N ...] [--no-options]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)

#: Every robustness option on, at moderate levels (the "all options on" figure of the README's speed table).
ALL_OPTIONS: dict[str, Any] = {
    "plant_robot": wmr_gym.RobotParams(m=4.6, I0=2.875),
    "robot_randomization": 0.05,
    "observation_noise": (0.01, 0.01, 0.01, 0.02, 0.02),
    "servo_noise": (0.005, 0.005),
    "action_delay": 1,
    "torque_limit": 8.0,
}


def timed_run(env: gym.Env | gym.vector.VectorEnv, actions: np.ndarray, seed: int = 0) -> float:
    """Env-steps/s of one run of ``actions`` from ``reset(seed)`` (a vector env counts ``num_envs`` per step and
    autoresets its lanes; a single env is reset where an episode ends)."""
    lanes = getattr(env, "num_envs", 1)
    single = not isinstance(env, gym.vector.VectorEnv)
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if single and (terminated or truncated):
            env.reset()
    return len(actions) * lanes / (time.perf_counter() - start)


def interleaved_medians(envs: dict[str, Any], steps: int, repeats: int, seed: int = 0) -> dict[str, float]:
    """Median env-steps/s of each env over ``repeats`` rounds, the envs taking turns within each round (so a
    drift in the shared machine's speed falls on all of them alike), after one warm-up round."""
    rng = np.random.default_rng(seed)
    actions = {
        name: rng.uniform(-0.3, 0.3, (steps,) + env.action_space.shape).astype(np.float32) for name, env in envs.items()
    }
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for round_ in range(repeats + 1):
        for name, env in envs.items():
            rate = timed_run(env, actions[name], seed)
            if round_ > 0:
                rates[name].append(rate)
    return {name: float(np.median(r)) for name, r in rates.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[256], help="vector env sizes to measure")
    parser.add_argument("--vector-steps", type=int, default=400, help="vector steps per repeat")
    parser.add_argument("--no-options", action="store_true", help="skip the every-option-on measurement")
    args = parser.parse_args()
    # A long episode so that the figure is the step's cost, not the reset's.
    kwargs = dict(scenario="circle", disturbance="paper", inner_loop="adrc", duration=900.0, max_tracking_error=1e6)
    rows = [
        ("WMRTrack-v0 via gym.make (checker + order wrappers)", gym.make("WMRTrack-v0", **kwargs)),
        ("WMRTrack-v0 unwrapped", wmr_gym.WMRTrackEnv(**kwargs)),
        ("Pendulum-v1 via gym.make (no inner loop)", gym.make("Pendulum-v1", max_episode_steps=10**9)),
    ]
    figures = interleaved_medians(dict(rows), args.steps, args.repeats)
    pendulum = figures[rows[2][0]]
    for name, rate in figures.items():
        print(f"{name:55s} {rate:10,.0f} steps/s  ({1e6 / rate:6.1f} us/step, {rate / pendulum:4.2f}x Pendulum)")
    single = figures[rows[1][0]]
    for n in args.num_envs:
        env = gym.make_vec("WMRTrack-v0", num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
        rate = interleaved_medians({"vector": env}, args.vector_steps, args.repeats)["vector"]
        backend = getattr(env, "physics_backend", "numpy")
        name = f"WMRTrack-v0 native vector env, {n} robots, {backend} (total)"
        print(
            f"{name:55s} {rate:10,.0f} steps/s  ({1e6 * n / rate:6.1f} us/vector step, "
            f"{rate / single:4.1f}x unwrapped single env)"
        )
    if not args.no_options:
        options_on_and_off(kwargs, args)


def options_on_and_off(kwargs: dict[str, Any], args: argparse.Namespace) -> None:
    """The single env and each vector env with :data:`ALL_OPTIONS` against the same with every option off."""
    try:
        single = {"off": wmr_gym.WMRTrackEnv(**kwargs), "on": wmr_gym.WMRTrackEnv(**kwargs, **ALL_OPTIONS)}
    except (TypeError, ValueError) as exc:  # an env without the options
        print(f"all options on: not measured ({exc})")
        return
    figures = interleaved_medians(single, args.steps, args.repeats)
    for name, rate in figures.items():
        label = f"WMRTrack-v0 unwrapped, every option {name}"
        print(f"{label:55s} {rate:10,.0f} steps/s  ({1e6 / rate:6.1f} us/step)")
    print(f"{'  on / off':55s} {figures['on'] / figures['off']:10.2f}")
    for n in args.num_envs:
        envs = {
            state: gym.make_vec(
                "WMRTrack-v0",
                num_envs=n,
                vectorization_mode="vector_entry_point",
                **kwargs,
                **(ALL_OPTIONS if state == "on" else {}),
            )
            for state in ("off", "on")
        }
        rates = interleaved_medians(envs, args.vector_steps, args.repeats)
        for state, rate in rates.items():
            backend = getattr(envs[state], "physics_backend", "numpy")
            label = f"native vector env, {n} robots, {backend}, every option {state}"
            print(f"{label:55s} {rate:10,.0f} steps/s  ({1e6 * n / rate:6.1f} us/vector step)")
        print(f"{'  on / off':55s} {rates['on'] / rates['off']:10.2f}")


if __name__ == "__main__":
    main()
