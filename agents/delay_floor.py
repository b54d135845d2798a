"""What a command delay costs any controller: the part of the delay condition's cost no policy can take back.

With ``action_delay = k`` the env applies the stop command for the first ``k`` control steps of every episode (no
command has arrived yet), whatever the controller does, and those steps come when the robot is farthest from the
reference. :class:`StoppedStartMPC` is ADRC+MPC *without* delay whose first ``k`` commands are replaced by the stop
command: the robot's start under the delay, and from step ``k`` on the controller the benchmark measures against,
acting at once. Its cost over the undelayed MPC's is what the start alone costs; the table sets it beside the
condition's cost to ADRC+MPC, the delay-compensating MPC's, and the cost a policy must reach to recover half of the
condition's cost. A controller that recovers half must beat that line; where the stopped start alone costs more
than half, it must beat ADRC+MPC's own undelayed control from step ``k`` on by the difference.

    python -m agents.delay_floor --out docs/tables/delay-floor.md

The episodes are the robustness suite's (:func:`agents.robustness.make_suite`: the four paper scenarios, the lane
change cut to 40 s, and its held-out random references); costs are summed over them.
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.robustness import make_suite
from agents.suite import SuiteItem
from baselines.policies import make_baseline

DELAYS = (1, 3, 5)


class StoppedStartMPC:
    """ADRC+MPC whose first ``steps`` commands of every episode are the stop command ``(0, 0)`` (the MPC still
    solves them, so its warm start follows the robot). One env, one observation a call.

    :param env: the env (no delay).
    :param steps: control steps of the stop command at each episode's start.
    """

    def __init__(self, env: Any, steps: int) -> None:
        self.mpc = make_baseline("adrc-mpc", env)
        self.steps, self.t = int(steps), 0

    def reset(self) -> None:
        self.mpc.reset()
        self.t = 0

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        if episode_start is not None and bool(np.all(episode_start)):
            self.t = 0
        action, state = self.mpc.predict(observation, state, episode_start, deterministic)
        self.t += 1
        return (np.zeros(2, dtype=np.float32) if self.t <= self.steps else action), state


def episode_cost(policy: Any, item: SuiteItem, seed: int, **env_kwargs: Any) -> float:
    """Minus the return of one episode of ``item`` (seed ``seed``) driven by ``policy``."""
    env = item.make_env(**env_kwargs)
    if hasattr(policy, "reset"):
        policy.reset()
    obs, _ = env.reset(seed=seed)
    cost, start = 0.0, True
    while True:
        action, _ = policy.predict(obs, episode_start=start, deterministic=True)
        start = False
        obs, reward, terminated, truncated, _ = env.step(action)
        cost -= float(reward)
        if terminated or truncated:
            env.close()
            return cost


def summed_cost(make_policy: Any, suite: Sequence[SuiteItem], **env_kwargs: Any) -> float:
    """The suite's summed cost of the policy ``make_policy(env)`` builds (one per scenario)."""
    total = 0.0
    for item in suite:
        env = item.make_env(**env_kwargs)
        policy = make_policy(env.unwrapped)
        env.close()
        total += sum(episode_cost(policy, item, seed, **env_kwargs) for seed in item.seeds)
    return total


def measure(delays: Sequence[int] = DELAYS, suite: Sequence[SuiteItem] | None = None) -> list[dict[str, float]]:
    """One row per delay: the summed costs of ADRC+MPC without and with the delay, of ``adrc-mpc-delay``, of
    :class:`StoppedStartMPC` (no delay), and the half-recovery line."""
    suite = list(make_suite() if suite is None else suite)
    nominal = summed_cost(lambda env: make_baseline("adrc-mpc", env), suite)
    rows = []
    for k in delays:
        delayed = summed_cost(lambda env: make_baseline("adrc-mpc", env), suite, action_delay=k)
        compensated = summed_cost(lambda env: make_baseline("adrc-mpc-delay", env), suite, action_delay=k)
        stopped = summed_cost(lambda env, k=k: StoppedStartMPC(env, k), suite)
        rows.append(
            {
                "delay": k,
                "nominal": nominal,
                "delayed": delayed,
                "compensated": compensated,
                "stopped_start": stopped,
                "half_recovery": delayed - 0.5 * (delayed - nominal),
            }
        )
    return rows


def markdown(rows: Sequence[dict[str, float]], episodes: int) -> str:
    lines = [
        f"Summed cost over the robustness suite's {episodes} episodes. Condition: ADRC+MPC's cost with the delay over "
        "its cost without. Stopped start: ADRC+MPC without delay, its first k commands the stop command, as under "
        "the delay. Half recovery: the cost a policy must reach to take back half of the condition's cost.",
        "",
        "| delay [steps] | ADRC+MPC, no delay | ADRC+MPC | adrc-mpc-delay | stopped start, no delay | half recovery "
        "| share of the condition's cost in the stopped start |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        share = (r["stopped_start"] - r["nominal"]) / max(r["delayed"] - r["nominal"], 1e-12)
        lines.append(
            f"| {r['delay']} | {r['nominal']:.4f} | {r['delayed']:.4f} | {r['compensated']:.4f} | "
            f"{r['stopped_start']:.4f} | {r['half_recovery']:.4f} | {100 * share:.0f} % |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.delay_floor", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("results/delay-floor.md"), help="the markdown table to write")
    p.add_argument("--delays", type=int, nargs="+", default=list(DELAYS), help="action delays [control steps]")
    args = p.parse_args(argv)
    if any(k < 1 for k in args.delays):
        p.error(f"argument --delays: every delay must be a whole number of steps >= 1, got {args.delays}")
    suite = make_suite()
    rows = measure(args.delays, suite)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    stamp = f"Measured at commit `{commit or 'unknown'}` on {datetime.datetime.now(datetime.UTC):%Y-%m-%d}.\n\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(stamp + markdown(rows, sum(len(i.seeds) for i in suite)))
    print(args.out.read_text())


if __name__ == "__main__":
    main()
