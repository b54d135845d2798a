"""Training throughput end to end through ``wmr-train``'s own code path (``agents.train.train``: the shipped
config's envs, VecMonitor, VecNormalize, callbacks and updates), in env steps per second.

Rows: PPO in command mode, PPO residual over the terminal controller, PPO residual over ADRC+MPC (the shipped
configs, on the native vector env), and the off-policy algorithms (SAC, TD3, TQC in command mode, their shipped
configs); with ``--dummy``, also PPO command mode on SB3's DummyVecEnv of single envs (``vec_env = "dummy"``). The
evaluation callback is pushed past the run (it is not training), checkpoints off. Medians over ``--repeats``.

Usage: ``python benchmarks/training_throughput.py [--scale 1.0] [--repeats 3] [--only ppo-command ...]``.
Targets on 2 cores: PPO command >= 12,000, PPO residual over (28) >= 8,000, PPO residual over
ADRC+MPC >= 2,500 env steps/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from agents.config import load_config
from agents.train import train

#: name -> (algo, mode, config file or None, env steps at scale 1, target steps/s or None).
ROWS = {
    "ppo-command": ("ppo", "command", None, 131_072, 12_000),
    "ppo-residual-terminal": ("ppo", "residual", "agents/configs/ppo-residual-terminal.toml", 131_072, 8_000),
    "ppo-residual-mpc": ("ppo", "residual", None, 32_768, 2_500),
    "sac-command": ("sac", "command", None, 8_000, None),
    "td3-command": ("td3", "command", None, 8_000, None),
    "tqc-command": ("tqc", "command", None, 8_000, None),
}


def steps_per_second(
    algo: str, mode: str, config_file: str | None, steps: int, seed: int, vec_env: str = "native"
) -> float:
    config = load_config(algo, mode, config_file)
    run = dataclasses.replace(
        config["run"], timesteps=steps, eval_freq=10**9, checkpoint_freq=10**9, critic_warmup_steps=0, vec_env=vec_env
    )
    if vec_env == "dummy":
        run = dataclasses.replace(run, n_envs=min(run.n_envs, 16))
    config["run"] = run
    config.update(seed=seed, device="cpu")
    with tempfile.TemporaryDirectory() as out:
        train(config, Path(out), final_eval=False, progress=False, summary=False)
        return float(json.loads((Path(out) / "config.json").read_text())["training"]["steps_per_s"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every row's env steps")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", nargs="+", choices=list(ROWS), help="rows to run (default: all)")
    parser.add_argument("--dummy", action="store_true", help="also PPO command mode on DummyVecEnv (16 envs)")
    args = parser.parse_args()
    rows = {k: ROWS[k] for k in (args.only or ROWS)}
    results = {}
    for name, (algo, mode, file, steps, target) in rows.items():
        n = max(1024, int(steps * args.scale))
        rates = [steps_per_second(algo, mode, file, n, seed) for seed in range(args.repeats)]
        results[name] = float(np.median(rates))
        goal = f"target >= {target:,}: {'met' if results[name] >= target else 'NOT met'}" if target else ""
        print(
            f"{name:24s} {results[name]:8,.0f} env steps/s (median of {args.repeats}, {n} steps each; "
            f"{', '.join(f'{r:,.0f}' for r in rates)})  {goal}",
            flush=True,
        )
    if args.dummy:
        rates = [
            steps_per_second("ppo", "command", None, max(1024, int(65_536 * args.scale)), seed, "dummy")
            for seed in range(args.repeats)
        ]
        print(f"{'ppo-command (DummyVecEnv)':24s} {np.median(rates):8,.0f} env steps/s", flush=True)


if __name__ == "__main__":
    main()
