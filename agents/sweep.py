"""``wmr-sweep``: train algorithms x modes x seeds in parallel, then benchmark every run beside the baselines.

Examples::

    wmr-sweep --algos ppo --modes command residual --seeds 0 1 2 --timesteps 200000 --out runs/sweep
    wmr-sweep --backend ray --address auto ...            # an existing Ray cluster (``ray start --head`` first)
    wmr-sweep --backend ray --workers 2 ...               # a local Ray instance with 2 CPUs

Each training run is one job (a process of the local pool by default, or a Ray task); the benchmark's episodes
are jobs too. Results land in ``<out>/<algo>-<mode>-s<seed>/`` (the runs, as ``wmr-train`` writes them) and
``<out>/benchmark/`` (the same tables as ``wmr-benchmark``).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
from pathlib import Path
from typing import Any, Sequence

from agents.benchmark import SUITES
from agents.config import ALGOS, MODES, load_config
from agents.parallel import BACKENDS, run_tasks


def train_job(
    algo: str, mode: str, seed: int, timesteps: int | None, out: str, overrides: dict[str, dict[str, Any]]
) -> str:
    """One training run (a picklable job): the shipped config of ``algo``-``mode`` with ``overrides`` applied
    table by table (``{"run": {...}, "hyperparams": {...}, "env": {...}}``). Imports the trainer in the worker,
    so the driver stays light."""
    from agents.train import train

    config = load_config(algo, mode)
    for table, entries in overrides.items():
        if table not in ("run", "env", "hyperparams", "policy_kwargs"):
            raise ValueError(
                f"overrides table {table!r} is not known; valid choices: ['run', 'env', 'hyperparams', 'policy_kwargs']"
            )
        if table == "run":
            config["run"] = dataclasses.replace(config["run"], **entries)
        else:
            config[table].update(entries)
    if timesteps is not None:
        config["run"] = dataclasses.replace(config["run"], timesteps=timesteps)
    config.update(seed=seed, device="cpu", init_from=None)
    return str(train(config, out, final_eval=False, progress=False))


def sweep(
    algos: Sequence[str],
    modes: Sequence[str],
    seeds: Sequence[int],
    out_dir: str | Path,
    timesteps: int | None = None,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    suite: str = "default",
    duration: float | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Train every (algo, mode, seed), then benchmark the runs and the baselines; return the benchmark's rows.

    :param backend: ``"local"`` (process pool), ``"ray"`` or ``"serial"``.
    :param workers: parallel jobs (local pool size, or a local Ray instance's CPUs).
    :param address: an existing Ray cluster's address (``"auto"``), for ``backend="ray"``.
    :param suite: the benchmark suite (see ``wmr-benchmark --suite``).
    :param duration: cut the benchmark's episodes to this many seconds.
    :param overrides: config entries to replace, per table (e.g. ``{"run": {"n_envs": 1}}``).
    """
    from agents.benchmark import named_suite, run_benchmark

    for algo in algos:
        if algo not in ALGOS:
            raise ValueError(f"algo={algo!r} is not known; valid choices: {list(ALGOS)}")
    for mode in modes:
        if mode not in MODES:
            raise ValueError(f"mode={mode!r} is not known; valid choices: {list(MODES)}")
    # Checked before any training: a typo in the suite would otherwise surface after hours of it.
    suite_items = named_suite(suite, duration)
    out = Path(out_dir)
    jobs = [
        (algo, mode, seed, timesteps, str(out / f"{algo}-{mode}-s{seed}"), dict(overrides or {}))
        for algo, mode, seed in itertools.product(algos, modes, seeds)
    ]
    runs = run_tasks(train_job, jobs, backend=backend, workers=workers, address=address)
    return run_benchmark(
        ["adrc-mpc", "terminal", *runs],
        suite_items,
        out / "benchmark",
        backend=backend,
        workers=workers,
        address=address,
    )


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="wmr-sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", nargs="+", choices=ALGOS, default=["ppo"])
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--timesteps", type=int, help="env steps per run (default: each config's)")
    p.add_argument("--out", default="runs/sweep")
    p.add_argument("--backend", choices=BACKENDS, default="local", help="where jobs run (default: local pool)")
    p.add_argument("--workers", type=int, help="parallel jobs (default: the CPUs)")
    p.add_argument("--address", help="Ray cluster address for --backend ray (default: start a local instance)")
    p.add_argument("--suite", default="default", choices=SUITES, help="benchmark suite (default: default)")
    p.add_argument("--duration", type=float, help="cut benchmark episodes to this many seconds")
    args = p.parse_args(argv)
    if args.timesteps is not None and args.timesteps < 1:
        p.error(f"argument --timesteps: must be >= 1, got {args.timesteps}")
    if args.address is not None and args.backend != "ray":
        p.error("argument --address: only with --backend ray")
    if args.duration is not None and not args.duration > 0:
        p.error(f"argument --duration: must be a positive number of seconds, got {args.duration}")
    sweep(
        args.algos,
        args.modes,
        args.seeds,
        args.out,
        args.timesteps,
        args.backend,
        args.workers,
        args.address,
        args.suite,
        args.duration,
    )
    print((Path(args.out) / "benchmark" / "summary.md").read_text())


if __name__ == "__main__":
    main()
