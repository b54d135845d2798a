"""The paper reproduced: section 5's four scenarios run with the ADRC+MPC baseline (``wmr-bench``).

Writes to the results folder: one figure per scenario and policy with the panels of the paper's Figures 3-6,
and a metrics table (``metrics.md``, ``metrics.csv``) with the paper's double-lane-change SSE beside ours.
Run with no arguments for the default; ``wmr-bench --help`` lists the options.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time
from pathlib import Path
from typing import Any, Sequence, cast

import gymnasium as gym

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from baselines.metrics import ERROR_NAMES, PAPER_LANE_CHANGE_SSE, PREDECESSOR_LANE_CHANGE_SSE, episode_metrics
from baselines.mpc import SOLVERS
from baselines.policies import BASELINES, make_baseline
from baselines.rollout import Trajectory, rollout
from wmr_gym.env import WMRTrackEnv
from wmr_gym.references import PAPER_SCENARIOS, SCENARIOS

#: Where each scenario's transient is over, for the "max error after" columns [s].
SETTLING_TIMES = {
    "circle": 10.0,
    "double_lane_change": 5.0,
    "parallel_parking": 10.0,
    "regulation": 10.0,
    "figure_eight": 5.0,
    "random": 10.0,
}


def make_policy(name: str, env: gym.Env, grid: str = "default", solver: str | None = None) -> Any:
    """A baseline policy by name (:data:`baselines.policies.BASELINES`), built for ``env``; ``grid`` and ``solver``
    set the MPC."""
    if name != "adrc-mpc":
        return make_baseline(name, env)
    from baselines.mpc import MPCConfig

    config = MPCConfig.paper() if grid == "paper" else MPCConfig()
    return make_baseline(name, env, config=config, **({} if solver is None else {"solver": solver}))


def env_kwargs(scenario: str, grid: str = "default") -> dict[str, Any]:
    """The env of the reproduction: section 5's disturbance and the ADRC servo; the paper grid's MPC needs a
    preview of 300 points 0.01 s apart."""
    kwargs: dict[str, Any] = {"scenario": scenario, "disturbance": "paper", "inner_loop": "adrc"}
    if grid == "paper":
        kwargs.update(preview_steps=300, preview_dt=0.01)
    return kwargs


def run(
    scenarios: Sequence[str] = PAPER_SCENARIOS,
    policies: Sequence[str] = ("adrc-mpc", "terminal"),
    out_dir: str | Path = "results",
    seed: int = 0,
    grid: str = "default",
    solver: str | None = None,
    progress: bool = True,
    figures: bool = True,
) -> tuple[list[dict[str, Any]], dict[tuple[str, str], Trajectory]]:
    """Run every policy on every scenario once, write figures and tables, return the metric rows.

    :param scenarios: scenario names (default: the paper's four).
    :param policies: baseline names of :data:`baselines.policies.BASELINES`.
    :param out_dir: results folder (created).
    :param seed: the reset's seed (the paper scenarios are deterministic; it matters for ``random``).
    :param grid: ``"default"`` (30 x 0.1 s) or ``"paper"`` (300 x 0.01 s) prediction grid for ``adrc-mpc``.
    :param solver: ``None`` for the MPC's default (``"rti"``), or one of :data:`baselines.mpc.SOLVERS`.
    :param progress: show a progress bar.
    :param figures: write the figures.
    """
    for name in scenarios:
        if name not in SCENARIOS:
            raise ValueError(f"scenario {name!r} is not known; valid choices: {list(SCENARIOS)}")
    for name in policies:
        if name not in BASELINES:
            raise ValueError(f"policy {name!r} is not known; valid choices: {list(BASELINES)}")
    if grid not in ("default", "paper"):
        raise ValueError(f"grid={grid!r} is not known; valid choices: ['default', 'paper']")
    out = Path(out_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    envs = {s: gym.make("WMRTrack-v0", **env_kwargs(s, grid)) for s in scenarios}
    total = sum(cast(WMRTrackEnv, e.unwrapped).max_steps for e in envs.values()) * len(policies)
    bar = _progress(total, progress)
    rows, trajectories = [], {}
    for policy_name in policies:
        for scenario, env in envs.items():
            bar.set_description(f"{policy_name} on {scenario}")
            policy = make_policy(policy_name, env, grid, solver)
            start = time.perf_counter()
            traj = rollout(policy, env, seed=seed, policy_name=policy_name, on_step=bar.update)
            wall = time.perf_counter() - start
            row = episode_metrics(traj, settling_time=SETTLING_TIMES.get(scenario, 10.0))
            row["real_time_factor"] = traj.steps * traj.control_dt / wall
            rows.append(row)
            trajectories[(policy_name, scenario)] = traj
            if figures:
                from baselines.plots import plot_episode

                plot_episode(
                    traj,
                    out / "figures" / f"{scenario}-{policy_name}.png",
                    title=f"{policy_name} on {scenario} (section 5, paper disturbance, ADRC servo)",
                )
    bar.close()
    write_tables(rows, out)
    return rows, trajectories


class _NoBar:
    def update(self, n: int = 1) -> None: ...

    def set_description(self, text: str) -> None: ...

    def close(self) -> None: ...


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="step", smoothing=0.1, mininterval=0.5)


TABLE_COLUMNS = [
    ("policy", "policy", "{}"),
    ("scenario", "scenario", "{}"),
    ("return", "return", "{:.5g}"),
    ("sse_x_e", "SSE x_e", "{:.3g}"),
    ("sse_y_e", "SSE y_e", "{:.3g}"),
    ("sse_theta_e", "SSE theta_e", "{:.3g}"),
    # No bare "|" in a header: markdown tables would split the cell there.
    ("max_position_error_after", "max ‖xi_e‖ after t_s [m]", "{:.2e}"),
    ("max_heading_error_after", "max abs(theta_e) after t_s [rad]", "{:.2e}"),
    ("settling_time", "t_s [s]", "{:g}"),
    ("max_constraint_value", "max constraint", "{:.6f}"),
    ("fallbacks", "fallbacks", "{}"),
    ("compute_ms_median", "compute median [ms]", "{:.2f}"),
    ("compute_ms_p99", "compute p99 [ms]", "{:.2f}"),
    ("real_time_factor", "x real time", "{:.0f}"),
]


def _format(value: Any, fmt: str) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "n/a"
    return fmt.format(value)


def write_tables(rows: list[dict[str, Any]], out: Path) -> None:
    """``metrics.csv`` (every column) and ``metrics.md`` (the main columns, and the paper's SSE beside ours)."""
    with open(out / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| " + " | ".join(h for _, h, _ in TABLE_COLUMNS) + " |", "|" + "---|" * len(TABLE_COLUMNS)]
    for row in rows:
        lines.append("| " + " | ".join(_format(row.get(k, math.nan), f) for k, _, f in TABLE_COLUMNS) + " |")
    lane = [r for r in rows if r["scenario"] == "double_lane_change"]
    if lane:
        lines += [
            "",
            "Double lane change, SSE of each component of q_e (sum over control steps):",
            "",
            "| source | " + " | ".join(ERROR_NAMES) + " |",
            "|---|---|---|---|",
            "| paper (ADRC+MPC) | " + " | ".join(f"{v:.3g}" for v in PAPER_LANE_CHANGE_SSE) + " |",
            "| paper's predecessor (Yang et al.) | "
            + " | ".join(f"{v:.3g}" for v in PREDECESSOR_LANE_CHANGE_SSE)
            + " |",
        ]
        for r in lane:
            ours = [r[f"sse_{n}"] for n in ERROR_NAMES]
            lines.append(f"| ours: {r['policy']} | " + " | ".join(f"{v:.3g}" for v in ours) + " |")
    (out / "metrics.md").write_text("\n".join(lines) + "\n")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="wmr-bench", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results", help="results folder (default: results)")
    parser.add_argument("--scenarios", nargs="+", default=list(PAPER_SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--policies", nargs="+", default=["adrc-mpc", "terminal"], choices=list(BASELINES))
    parser.add_argument(
        "--grid",
        default="default",
        choices=["default", "paper"],
        help="MPC prediction grid: 30 x 0.1 s (default) or the paper's 300 x 0.01 s",
    )
    parser.add_argument(
        "--solver",
        default=None,
        choices=list(SOLVERS),
        help="MPC solver (default: the MPC's, the real-time iteration 'rti')",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-figures", action="store_true", help="tables only")
    args = parser.parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    rows, _ = run(
        args.scenarios,
        args.policies,
        args.out,
        args.seed,
        args.grid,
        args.solver,
        progress=not args.no_progress,
        figures=not args.no_figures,
    )
    print((Path(args.out) / "metrics.md").read_text())
    print(f"figures and tables in {Path(args.out).resolve()}")


if __name__ == "__main__":
    main()
