"""The Speed page's table (``make bench``): each workload's rate, median and quartiles over interleaved rounds, and
as a ratio to Gymnasium's Pendulum-v1 steps/s timed in the same rounds, so tables from two machines compare.

Workloads: the single env (``gym.make``, ADRC servo, paper disturbance, full observation), the native vector env of
``--num-envs`` robots, both with every robustness option on, one ``rgb_array`` frame, and ADRC+MPC's ``predict``
on 30 stages (the default real-time iteration) and on the paper's 300-stage grid. Each round times every workload
once, in turn, so a drift in the machine's speed falls on all of them alike; the first round is a warm-up.

The table's header names the machine (CPU model, cores), the commit, the date and the command.
Usage: ``python benchmarks/speed_table.py [--rounds R] [--out docs/tables/speed.md] [--tiny]``.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from env_throughput import ALL_OPTIONS  # noqa: E402

import wmr_gym  # noqa: E402,F401  (registers WMRTrack-v0)

ROOT = Path(__file__).resolve().parent.parent
HEADER = "| workload | unit | median | quartiles | ratio to Pendulum-v1 | ratio to the numpy kernel |"
REFERENCE = "Pendulum-v1 via gym.make"
#: The second reference: pure numpy, no Python-level env code, so two machines' tables compare on both kinds of
#: work (an interpreter-bound loop, and small dense arithmetic).
NUMPY_REFERENCE = "fixed numpy kernel: x = tanh(A x), A 64 x 64"


@dataclass
class Workload:
    """A timed loop: ``run()`` does ``count`` units of work (env steps, frames, predicts) and returns the seconds
    they took (set-up such as a reset or a cold start not counted)."""

    name: str
    unit: str
    count: int
    run: Callable[[], float]


def machine() -> str:
    """The CPU's model name and the number of logical cores."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical cores"


def commit() -> str:
    """``git describe``-like: the short commit id, with ``+changes`` where the work tree differs from it."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + (" +changes" if dirty else "")


def _env_steps(env: gym.Env | gym.vector.VectorEnv, steps: int, seed: int = 0) -> Callable[[], float]:
    lanes = getattr(env, "num_envs", None)
    shape = (lanes, 2) if lanes else env.action_space.shape
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, (steps, *shape)).astype(np.float32)

    def run() -> float:
        env.reset(seed=seed)
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if lanes is None and (terminated or truncated):
                env.reset()
        return time.perf_counter() - start

    return run


def _numpy_kernel(calls: int) -> Callable[[], float]:
    a = np.random.default_rng(0).normal(0.0, 0.125, (64, 64))
    x0 = np.random.default_rng(1).normal(size=64)

    def run() -> float:
        x = x0.copy()
        start = time.perf_counter()
        for _ in range(calls):
            x = np.tanh(a @ x)
        return time.perf_counter() - start

    return run


#: The distilled families whose first seed the table times.
STUDENTS = ("dagger-mpc", "dagger-mpc-small", "dagger-mpc-anchored")
STUDENT_ROW = "a distilled student's `predict`"
MPC_ROW = "ADRC+MPC `predict`, 30 stages (default)"


def _student_predicts(calls: int, family: str = "dagger-mpc", compiled: bool = True) -> Callable[[], float] | None:
    """A distilled student's ``predict`` on one observation (``agents/models/<family>/seed0``: its numpy actor
    over the feed-forward), on the circle's recorded observations; None without the agents extra or the model, or
    without numba for the compiled path.

    :param compiled: the actor's single-observation step as one compiled call (:mod:`agents.fused`, the default
        where numba is installed), or numpy's calls."""
    model = ROOT / "agents" / "models" / family / "seed0"
    try:
        from agents import fused
        from agents.export import NumpyActor
        from agents.saved import load_agent
    except ImportError:
        return None
    if not (model / "config.json").is_file() or (compiled and not fused.available()):
        return None
    env = gym.make("WMRTrack-v0", scenario="circle", disturbance="paper")
    agent = load_agent(model)
    policy = agent.build(env)
    policy.actor = NumpyActor.from_agent(agent, compiled=compiled)
    obs, _ = env.reset(seed=0)
    observations = []
    for _ in range(calls):
        observations.append(obs)
        obs, *_ = env.step(policy.predict(obs)[0])

    def run() -> float:
        start = time.perf_counter()
        for o in observations:
            policy.predict(o)
        return time.perf_counter() - start

    return run


def _frames(frames: int) -> Callable[[], float]:
    env = gym.make("WMRTrack-v0", render_mode="rgb_array", duration=900.0, max_tracking_error=1e6)
    action = np.array([0.4, 0.1], np.float32)

    def run() -> float:
        env.reset(seed=0)
        env.render()  # the episode's background, drawn once
        start = time.perf_counter()
        for _ in range(frames):
            env.step(action)
            env.render()
        return time.perf_counter() - start

    return run


def _predicts(calls: int, paper_grid: bool) -> Callable[[], float]:
    """ADRC+MPC's ``predict`` on ``calls`` recorded observations of the circle (warm starts as in a closed loop)."""
    from baselines.mpc import ADRCMPCPolicy, MPCConfig

    kwargs = {"preview_steps": 300, "preview_dt": 0.01} if paper_grid else {}
    env = gym.make("WMRTrack-v0", scenario="circle", disturbance="paper", **kwargs)
    policy = ADRCMPCPolicy.from_env(env, MPCConfig.paper() if paper_grid else MPCConfig())
    obs, _ = env.reset(seed=0)
    observations = []
    for _ in range(calls + 1):
        observations.append(obs)
        action, _ = policy.predict(obs)
        obs, *_ = env.step(action)

    def run() -> float:
        policy.predict(observations[0], episode_start=np.array([True]))  # the episode's cold start, not timed
        start = time.perf_counter()
        for o in observations[1:]:
            policy.predict(o)
        return time.perf_counter() - start

    return run


def _mpc_in_the_loop(n_envs: int, steps: int) -> Callable[[], float]:
    """ADRC+MPC's batched ``predict`` (one call mapped over 2 threads) in the loop of a native vector env of
    ``n_envs`` random references, ``steps`` steps after the cold solves."""
    from baselines.mpc import ADRCMPCPolicy

    vec = gym.make_vec(
        "WMRTrack-v0", num_envs=n_envs, vectorization_mode="vector_entry_point", scenario="random", disturbance="random"
    )
    policy = ADRCMPCPolicy.from_env(vec)

    def run() -> float:
        obs, _ = vec.reset(seed=0)
        obs = vec.step(policy.predict(obs, episode_start=np.ones(n_envs, bool))[0])[0]  # cold solves, not timed
        start = time.perf_counter()
        for _ in range(steps):
            obs = vec.step(policy.predict(obs)[0])[0]
        return time.perf_counter() - start

    return run


def workloads(tiny: bool = False, num_envs: int = 256) -> list[Workload]:
    """The table's workloads; ``tiny``: a few steps each (for tests)."""
    steps, vector_steps, frames, predicts = (20, 5, 3, 5) if tiny else (3000, 200, 200, 500)
    lanes = 4 if tiny else num_envs
    kwargs = dict(scenario="circle", disturbance="paper", inner_loop="adrc", duration=900.0, max_tracking_error=1e6)
    vec = dict(num_envs=lanes, vectorization_mode="vector_entry_point")
    extra = []
    for compiled in (True, False):
        for family in STUDENTS:
            student = _student_predicts(predicts, family, compiled)
            if student is not None:
                name = f"{STUDENT_ROW} (`{family}/seed0`, one observation{'' if compiled else ', numpy path'})"
                extra.append(Workload(name, "predicts/s", predicts, student))
    return [
        Workload(REFERENCE, "steps/s", steps, _env_steps(gym.make("Pendulum-v1", max_episode_steps=10**9), steps)),
        Workload(NUMPY_REFERENCE, "kernels/s", steps, _numpy_kernel(steps)),
        Workload(
            "WMRTrack-v0 via gym.make, ADRC servo, paper disturbance",
            "steps/s",
            steps,
            _env_steps(gym.make("WMRTrack-v0", **kwargs), steps),
        ),
        Workload(
            "the same, every robustness option on",
            "steps/s",
            steps,
            _env_steps(gym.make("WMRTrack-v0", **kwargs, **ALL_OPTIONS), steps),
        ),
        Workload(
            f"native vector env, {lanes} robots",
            "env-steps/s",
            vector_steps * lanes,
            _env_steps(gym.make_vec("WMRTrack-v0", **vec, **kwargs), vector_steps),
        ),
        Workload(
            f"native vector env, {lanes} robots, every robustness option on",
            "env-steps/s",
            vector_steps * lanes,
            _env_steps(gym.make_vec("WMRTrack-v0", **vec, **kwargs, **ALL_OPTIONS), vector_steps),
        ),
        Workload("`rgb_array` frame (with its env step)", "frames/s", frames, _frames(frames)),
        Workload(MPC_ROW, "predicts/s", predicts, _predicts(predicts, False)),
        Workload(
            "ADRC+MPC `predict`, 300 stages (the paper's grid)",
            "predicts/s",
            predicts // 5 or 1,
            _predicts(predicts // 5 or 1, True),
        ),
        Workload(
            f"ADRC+MPC in the loop of the native vector env, {4 if tiny else 64} robots (batched `predict`)",
            "env-steps/s",
            (4 if tiny else 64) * (2 if tiny else 50),
            _mpc_in_the_loop(4 if tiny else 64, 2 if tiny else 50),
        ),
        *extra,
    ]


def measure(items: list[Workload], rounds: int) -> dict[str, np.ndarray]:
    """Rates of every workload over ``rounds`` interleaved rounds, after one warm-up round."""
    rates: dict[str, list[float]] = {w.name: [] for w in items}
    for round_ in range(rounds + 1):
        for w in items:
            rate = w.count / w.run()
            if round_:
                rates[w.name].append(rate)
    return {k: np.asarray(v) for k, v in rates.items()}


def markdown(items: list[Workload], rates: dict[str, np.ndarray], command: str, rounds: int) -> str:
    """The table, its header naming the machine, commit, date and command."""
    reference = float(np.median(rates[REFERENCE]))
    kernel = float(np.median(rates[NUMPY_REFERENCE])) if NUMPY_REFERENCE in rates else math.nan
    backend = getattr(gym.make("WMRTrack-v0").unwrapped, "physics_backend", "?")
    lines = [
        f"Machine: {machine()}; Python {platform.python_version()}, physics backend `{backend}`. ",
        f"Commit: `{commit()}`; date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC. ",
        f"Command: `{command}` (medians and quartiles over {rounds} interleaved rounds).",
        "",
        HEADER,
        "|---|---|---|---|---|---|",
    ]
    for w in items:
        r = rates[w.name]
        q1, med, q3 = np.percentile(r, [25, 50, 75])
        by_kernel = f"{med / kernel:.3g}" if math.isfinite(kernel) else "n/a: the kernel was not timed"
        lines.append(
            f"| {w.name} | {w.unit} | {med:,.0f} | {q1:,.0f}-{q3:,.0f} | {med / reference:.3g} | {by_kernel} |"
        )
    lines += [
        "",
        "Ratios: the workload's rate over Pendulum-v1's steps/s, and over the numpy kernel's rate, in the same "
        "rounds (a machine twice as fast doubles both). Time per unit is 1/rate: a `predict` at 4,000 predicts/s "
        "takes 0.25 ms; ADRC+MPC's rate (30 stages) over the distilled student's is the student's share of the MPC's "
        "compute per step.",
    ]
    students = [w.name for w in items if w.name.startswith(STUDENT_ROW)]
    if students and MPC_ROW in rates:
        lines += [
            "",
            "| student's `predict` | share of ADRC+MPC's `predict` (30 stages), median | quartiles |",
            "|---|---|---|",
        ]
        for name in students:
            # Per round, so the two were timed side by side: the share moves less than either rate.
            share = rates[MPC_ROW] / rates[name]
            q1, med, q3 = np.percentile(share, [25, 50, 75])
            label = name.removeprefix(STUDENT_ROW + " (").removesuffix(")")
            lines.append(f"| {label} | {med:.3f} | {q1:.3f}-{q3:.3f} |")
        lines += [
            "",
            "The compiled path (one numba call for the whole network, `agents.fused`) is the default where numba "
            "is installed (the `fast` extra); the numpy path is what runs without it, or with `WMR_GYM_NUMBA=0`.",
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=7, help="timed rounds (after one warm-up round)")
    parser.add_argument("--num-envs", type=int, default=256, help="robots of the vector env")
    parser.add_argument("--out", default=str(ROOT / "docs" / "tables" / "speed.md"), help="the table's file")
    parser.add_argument("--tiny", action="store_true", help="a few steps of each workload (tests)")
    args = parser.parse_args(argv)
    items = workloads(args.tiny, args.num_envs)
    rates = measure(items, args.rounds)
    command = "python benchmarks/speed_table.py" + (
        "" if argv is None and len(sys.argv) == 1 else " " + " ".join(sys.argv[1:] if argv is None else argv)
    )
    text = markdown(items, rates, command, args.rounds)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
