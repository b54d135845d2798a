"""MPC solve time over a whole circle scenario, and the real-time factor of a 30 s circle episode.

Run: ``.venv/bin/python benchmarks/mpc_solve_time.py [--settings default ipopt paper ...]``. Prints, per setting,
the solve wall time median/p95/p99/max (the solver call with its warm-start shift, measured by the policy), the
fallback count, and the real-time factor ``episode duration / wall time of the episode`` with the policy in the
loop (env steps included). Targets (issue 3): 30 stages median <= 1 ms and p99 <= 5 ms; 300 stages median <= 10 ms;
real-time factor >= 10. Timings on a shared machine vary: quote medians.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import gymnasium as gym
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import wmr_gym  # noqa: E402,F401
from baselines.mpc import ADRCMPCPolicy, MPCConfig  # noqa: E402

SETTINGS: dict[str, tuple[MPCConfig, dict]] = {
    # name: (config, env kwargs)
    "default": (MPCConfig(), {}),
    "sqp-2iter": (MPCConfig(max_iter=2), {}),
    "ipopt": (MPCConfig(solver="ipopt"), {}),
    # The paper's grid, 300 x 0.01 s, from an env whose preview has the same grid (no interpolation).
    "paper": (MPCConfig.paper(), {"preview_steps": 300, "preview_dt": 0.01}),
    "paper-ipopt": (MPCConfig.paper(solver="ipopt"), {"preview_steps": 300, "preview_dt": 0.01}),
}


def run(name: str, scenario: str = "circle") -> dict:
    config, env_kwargs = SETTINGS[name]
    env = gym.make("WMRTrack-v0", scenario=scenario, disturbance="paper", **env_kwargs)
    t0 = time.perf_counter()
    policy = ADRCMPCPolicy.from_env(env, config)
    build = time.perf_counter() - t0
    obs, _ = env.reset(seed=0)
    walls, constraint = [], 0.0
    done = False
    t0 = time.perf_counter()
    while not done:
        action, _ = policy.predict(obs)
        walls.append(policy.last_stats[0].wall_time)
        obs, _, terminated, truncated, info = env.step(action)
        constraint = max(constraint, info["constraint_value"])
        done = terminated or truncated
    episode_wall = time.perf_counter() - t0
    ms = np.asarray(walls) * 1e3
    env.close()
    return {
        "setting": name, "stages": config.horizon_steps, "solver": config.solver, "build_s": build,
        "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
        "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
        "steady_max_ms": float(ms[1:].max()),  # without the cold first solve
        "fallbacks": policy.fallbacks, "solves": policy.solves, "max_constraint": constraint,
        "rtf": len(ms) * env.unwrapped.control_dt / episode_wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="+", default=["default", "ipopt", "paper"], choices=list(SETTINGS))
    parser.add_argument("--repeat", type=int, default=1, help="episodes per setting (the median RTF is printed)")
    args = parser.parse_args()
    print(f"{'setting':<12} {'N':>4} {'solver':<6} {'median':>8} {'p95':>8} {'p99':>8} {'max':>8} {'max>0':>8} "
          f"{'fallback':>9} {'max c(u)':>9} {'RTF':>6}   (ms; whole 30 s circle episode, paper disturbances)")
    for name in args.settings:
        results = [run(name) for _ in range(args.repeat)]
        r = results[int(np.argsort([x["median_ms"] for x in results])[len(results) // 2])]
        rtf = float(np.median([x["rtf"] for x in results]))
        print(f"{r['setting']:<12} {r['stages']:>4} {r['solver']:<6} {r['median_ms']:>8.3f} {r['p95_ms']:>8.3f} "
              f"{r['p99_ms']:>8.3f} {r['max_ms']:>8.2f} {r['steady_max_ms']:>8.2f} "
              f"{r['fallbacks']:>4}/{r['solves']:<4} {r['max_constraint']:>9.6f} {rtf:>6.1f}", flush=True)


if __name__ == "__main__":
    main()
