"""Milliseconds per ``rgb_array`` frame of WMRTrack-v0 (the renderer blits: the reference and axes are drawn once
per episode, a frame redraws only the robot, its trail, the target and the text).

Prints the median over ``--frames`` frames of one circle episode, one frame per control step.
Usage: ``python benchmarks/render_speed.py [--frames N]``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    args = parser.parse_args()
    env = gym.make("WMRTrack-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    times = []
    for _ in range(args.frames):
        _, _, terminated, truncated, _ = env.step(np.array([0.4, 0.1], np.float32))
        start = time.perf_counter()
        env.render()
        times.append(time.perf_counter() - start)
        if terminated or truncated:
            env.reset()
    median = float(np.median(times)) * 1e3
    print(
        f"rgb_array frame: median {median:.1f} ms ({1e3 / median:.0f} frames/s), p90 "
        f"{np.percentile(times, 90) * 1e3:.1f} ms over {args.frames} frames"
    )


if __name__ == "__main__":
    main()
