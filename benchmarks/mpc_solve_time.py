"""MPC solve time over a whole circle scenario, and the real-time factor of a 30 s circle episode.

Run: ``.venv/bin/python benchmarks/mpc_solve_time.py [--settings default ipopt paper ...]``. Prints, per setting,
the solve wall time median/p95/p99/max (the solver call with its warm-start shift, measured by the policy), the
fallback count, and the real-time factor ``episode duration / wall time of the episode`` with the policy in the
loop (env steps included); then the batched-predict throughput, one solver call per env (loop) against one mapped
CasADi call (map), for 1, 8 and 32 envs. Targets (issue 3): 30 stages median <= 1 ms and p99 <= 5 ms; 300 stages median <= 10 ms;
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
    "default": (MPCConfig(), {}),  # SQP (1 iteration, RTI-like) + HPIPM
    "qrqp": (MPCConfig(qpsol="qrqp"), {}),
    "sqp-2iter": (MPCConfig(max_iter=2), {}),
    "ipopt": (MPCConfig(solver="ipopt"), {}),
    # The paper's grid, 300 x 0.01 s, from an env whose preview has the same grid (no interpolation).
    "paper": (MPCConfig.paper(), {"preview_steps": 300, "preview_dt": 0.01}),
    "paper-qrqp": (MPCConfig.paper(qpsol="qrqp"), {"preview_steps": 300, "preview_dt": 0.01}),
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


def run_batch(n_envs: int, batch: str, steps: int = 100, setting: str = "default") -> dict:
    """Throughput of one policy on ``n_envs`` circle envs: ``predict`` on the stacked observations (``batch="loop"``:
    one solver call per env from Python; ``"map"``: one mapped CasADi call). Only ``predict`` is timed."""
    config, env_kwargs = SETTINGS[setting]
    envs = [gym.make("WMRTrack-v0", scenario="circle", disturbance="paper", **env_kwargs) for _ in range(n_envs)]
    policy = ADRCMPCPolicy.from_env(envs[0], config, batch=batch)
    obs = np.stack([env.reset(seed=i)[0] for i, env in enumerate(envs)])
    policy.predict(obs)  # the cold solves (and, for "map", building the mapped Function) are not timed
    obs = np.stack([env.step(a)[0] for env, a in zip(envs, policy.predict(obs)[0])])
    wall = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        actions, _ = policy.predict(obs)
        wall += time.perf_counter() - t0
        obs = np.stack([env.step(a)[0] for env, a in zip(envs, actions)])
    for env in envs:
        env.close()
    return {"n_envs": n_envs, "batch": batch, "solves_per_s": n_envs * steps / wall,
            "ms_per_batch": wall / steps * 1e3, "fallbacks": policy.fallbacks}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="*", default=["default", "qrqp", "ipopt", "paper", "paper-qrqp"],
                        choices=list(SETTINGS))
    parser.add_argument("--repeat", type=int, default=1, help="episodes per setting (the median RTF is printed)")
    parser.add_argument("--batch", nargs="*", type=int, default=[1, 8, 32],
                        help="batch sizes of the loop-versus-map throughput table (none: skip it)")
    parser.add_argument("--batch-steps", type=int, default=100, help="timed predict calls per batch run")
    args = parser.parse_args()
    if args.settings:
        print(f"{'setting':<12} {'N':>4} {'solver':<6} {'qp':<6} {'median':>8} {'p95':>8} {'p99':>8} {'max':>8} "
              f"{'max>0':>8} {'fallback':>9} {'max c(u)':>9} {'RTF':>6}   (ms; whole 30 s circle episode, paper "
              "disturbances)")
    for name in args.settings:
        results = [run(name) for _ in range(args.repeat)]
        r = results[int(np.argsort([x["median_ms"] for x in results])[len(results) // 2])]
        rtf = float(np.median([x["rtf"] for x in results]))
        qp = SETTINGS[name][0].resolved_qpsol if r["solver"] == "sqp" else "-"
        print(f"{r['setting']:<12} {r['stages']:>4} {r['solver']:<6} {qp:<6} {r['median_ms']:>8.3f} "
              f"{r['p95_ms']:>8.3f} {r['p99_ms']:>8.3f} {r['max_ms']:>8.2f} {r['steady_max_ms']:>8.2f} "
              f"{r['fallbacks']:>4}/{r['solves']:<4} {r['max_constraint']:>9.6f} {rtf:>6.1f}", flush=True)
    if args.batch:
        print(f"\n{'envs':>5} {'loop solves/s':>14} {'map solves/s':>13} {'speed-up':>9} {'loop ms/batch':>14} "
              f"{'map ms/batch':>13}   (default setting, circle, {args.batch_steps} predict calls; map: 2 threads)")
    for n_envs in args.batch:
        loop = [run_batch(n_envs, "loop", args.batch_steps) for _ in range(args.repeat)]
        mapped = [run_batch(n_envs, "map", args.batch_steps) for _ in range(args.repeat)]
        lo = float(np.median([x["solves_per_s"] for x in loop]))
        ma = float(np.median([x["solves_per_s"] for x in mapped]))
        print(f"{n_envs:>5} {lo:>14.0f} {ma:>13.0f} {ma / lo:>8.2f}x {n_envs / lo * 1e3:>14.2f} "
              f"{n_envs / ma * 1e3:>13.2f}", flush=True)


if __name__ == "__main__":
    main()
