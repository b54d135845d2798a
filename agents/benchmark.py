"""``wmr-benchmark``: baselines and saved agents on the same scenarios and seeds, measured by the same code
(:func:`baselines.rollout.rollout` and :mod:`baselines.metrics`).

Examples::

    wmr-benchmark                                      # adrc-mpc, terminal and the shipped agents, default suite
    wmr-benchmark --policy adrc-mpc --policy runs/ppo-residual --out results/agents
    wmr-benchmark --policy terminal --policy agents/models/ppo-command --suite paper --duration 5

Writes ``summary.md`` and ``summary.csv`` (mean and std over seeds per policy and scenario), ``episodes.csv``
(one row per episode, with its normalized score and cost ratio), ``statistics.md``/``statistics.csv`` (per scenario
group and policy family: IQM of the normalized score with its 95 % stratified-bootstrap CI, probability of
improvement over ADRC+MPC, ...; :mod:`agents.statistics`), ``scores.md`` (the score per scenario),
``figures/<scenario>.png`` (trajectories of all policies overlaid, position and heading errors; first seed),
``figures/profile-<group>.png`` (performance profiles) and ``figures/learning_curves.png`` (the agents' evaluation
returns during training, with ADRC+MPC's and the feed-forward's level on the same episodes). With ``--video``,
``videos/<scenario>.mp4``: the baselines and the best agent side by side on each paper scenario.

``adrc-mpc`` (score 1, and the cost ratio's denominator) and ``feedforward`` (score 0) are always run, whether
asked for or not. A directory of seeds (``agents/models/ppo-residual-mpc/seed0``, ``seed1``, ...) is one policy
family: each seed is benchmarked, and the statistics treat the seeds as runs.

The default suite is the four paper scenarios (``disturbance="paper"``, deterministic, so one seed) plus held-out
random references (``scenario="random"``, ``disturbance="random"``, seeds :data:`HELD_OUT_SEEDS`, never used in
training), all at the paper's control period ``h = 0.01`` s whatever period an agent trained at.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.parallel import BACKENDS, run_tasks
from agents.statistics import (
    BASELINE,
    NO_SCORE,
    TRIVIAL,
    add_scores,
    group_statistics,
    has_score,
    per_scenario_scores,
    summarize_scores,
)
from agents.suite import PolicySpec, SuiteItem, expand_sources, rollouts, split_compensation, write_csv
from baselines.metrics import episode_metrics, summarize
from baselines.plots import plot_comparison
from baselines.policies import BASELINES, CONDITION_BASELINES
from baselines.rollout import Trajectory
from wmr_gym.references import PAPER_SCENARIOS

#: Seeds of the benchmark's held-out random references (training uses seeds < 100, its evaluation 10000-10005).
HELD_OUT_SEEDS = tuple(range(20_000, 20_010))
SUITES = ("default", "paper", "random", "tiny", "robustness")
MODELS_DIR = Path(__file__).parent / "models"


def default_suite(
    duration: float | None = None, random_seeds: Sequence[int] = HELD_OUT_SEEDS, paper: bool = True, random: bool = True
) -> list[SuiteItem]:
    """The paper scenarios and the held-out random references.

    :param duration: cut every episode to this many seconds (smoke runs); None: each scenario's own.
    :param random_seeds: the held-out random references' seeds.
    :param paper: include the four paper scenarios.
    :param random: include the random references.
    """
    extra = {} if duration is None else {"duration": float(duration)}
    items = []
    if paper:
        items += [SuiteItem(name, name, "paper", (0,), dict(extra)) for name in PAPER_SCENARIOS]
    if random:
        items.append(SuiteItem("random (held out)", "random", "random", tuple(random_seeds), dict(extra)))
    return items


def named_suite(name: str, duration: float | None = None, seeds: Sequence[int] | None = None) -> list[SuiteItem]:
    """``default``, ``paper``, ``random`` or ``tiny`` (two short scenarios, for tests).

    :raises ValueError: unknown name.
    """
    random_seeds = tuple(seeds) if seeds else HELD_OUT_SEEDS
    if name == "default":
        return default_suite(duration, random_seeds)
    if name == "paper":
        return default_suite(duration, random=False)
    if name == "random":
        return default_suite(duration, random_seeds, paper=False)
    if name == "tiny":
        d = 1.0 if duration is None else duration
        return [
            SuiteItem("circle", "circle", "paper", (0,), {"duration": d}),
            SuiteItem("random (held out)", "random", "random", random_seeds[:2], {"duration": d}),
        ]
    raise ValueError(f"suite={name!r} is not known; valid choices: {list(SUITES)}")


def evaluate(spec: PolicySpec, item: SuiteItem) -> tuple[list[dict[str, Any]], list[Trajectory]]:
    """Run ``spec`` on every seed of ``item``: one metrics row and one trajectory per episode."""
    env = item.make_env(**spec.env_kwargs)
    policy = spec.build(env)
    rows, trajectories = [], []
    for _, traj, _ in rollouts(policy, env, item.seeds, spec.name):
        row = episode_metrics(traj)
        row["scenario"] = item.label
        row["clips"] = int(getattr(policy, "clips", 0))
        row["terminations"] = int(traj.terminated)
        rows.append(row)
        trajectories.append(traj)
    env.close()
    return rows, trajectories


def evaluate_job(
    source: str, item: SuiteItem, family: str | None = None, run: str | None = None, keep: str = "first"
) -> tuple[list[dict[str, Any]], list[Trajectory]]:
    """:func:`evaluate` as a picklable job for :func:`agents.parallel.run_tasks`: the policy is rebuilt from its
    source in the worker, and only the first seed's trajectory (for the figures; ``keep="all"``: every one)
    travels back."""
    spec = PolicySpec(source, family, run)
    rows, trajectories = evaluate(spec, item)
    for row in rows:
        row["family"], row["run"] = spec.family, spec.run
    return rows, (trajectories if keep == "all" else trajectories[:1])


def expand_policies(policies: Sequence[str | Path | PolicySpec]) -> list[PolicySpec]:
    """Specs of every policy: a directory of seed directories (``<family>/seed<k>/config.json``) becomes one spec
    per seed, of family ``<family>``; ``adrc-mpc`` and ``feedforward`` are added when missing (the normalized
    score needs them)."""
    specs = [
        p if isinstance(p, PolicySpec) else PolicySpec(p, family, run) for p, family, run in expand_sources(policies)
    ]
    names = {s.name for s in specs}
    for required in (TRIVIAL, BASELINE):
        if required not in names:
            specs.insert(0, PolicySpec(required))
    return specs


#: The table's columns: (metric, header, format).
TABLE_COLUMNS = (
    ("score", "normalized score", ".6f"),
    ("return", "return", ".5g"),
    ("mean_cost_ratio", "mean cost / adrc-mpc's", ".3f"),
    ("sse_x_e", "SSE x_e", ".4g"),
    ("sse_y_e", "SSE y_e", ".4g"),
    ("sse_theta_e", "SSE θ_e", ".4g"),
    ("rmse_x_e", "RMSE x_e", ".4f"),
    ("rmse_y_e", "RMSE y_e", ".4f"),
    ("rmse_theta_e", "RMSE θ_e", ".4f"),
    ("max_position_error_after", "max ‖ξ_e‖ after 10 s", ".4f"),
    ("max_constraint_value", "max |v|/a+|ω|/b", ".3f"),
    ("fallbacks", "fallbacks", ".1f"),
    ("clips", "clips", ".1f"),
    ("terminations", "terminated", ".1f"),
    ("compute_ms_median", "ms/step (median)", ".3f"),
    ("compute_ms_p95", "ms/step (p95)", ".3f"),
)


def add_cost_ratio(rows: list[dict[str, Any]], reference: str = "adrc-mpc") -> None:
    """Each episode's cost (minus its return) over the reference policy's on the same scenario and seed."""
    ref = {(r["scenario"], r["seed"]): -r["return"] for r in rows if r["policy"] == reference}
    for row in rows:
        cost = ref.get((row["scenario"], row["seed"]))
        row["cost_ratio"] = (-row["return"] / cost) if cost else math.nan


def add_mean_cost_ratio(summary: list[dict[str, Any]], reference: str = "adrc-mpc") -> None:
    """Per policy and scenario, the mean cost over the reference's mean cost (``cost_ratio_mean`` is the mean of the
    per-episode ratios, which one near-zero reference episode can dominate)."""
    ref = {s["scenario"]: -s["return_mean"] for s in summary if s["policy"] == reference}
    for s in summary:
        cost = ref.get(s["scenario"])
        s["mean_cost_ratio"] = (-s["return_mean"] / cost) if cost else math.nan


def markdown_table(summary: list[dict[str, Any]]) -> str:
    """The summary as a markdown table, ``mean ± std`` over seeds (the score's over the episodes that have one;
    :data:`agents.statistics.NO_SCORE` where none has)."""
    head = ["policy", "scenario", "episodes"] + [h for _, h, _ in TABLE_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary:
        cells = [str(s["policy"]), str(s["scenario"]), str(s["episodes"])]
        for key, _, fmt in TABLE_COLUMNS:
            if key in s:  # a summary-level figure, no spread
                mean, std = s[key], math.nan
            else:
                mean, std = s.get(f"{key}_mean", math.nan), s.get(f"{key}_std", math.nan)
            if not has_score(mean):
                # Never a bare nan: no score where the feed-forward is not worse, no figure after the settling
                # time in an episode that ends before it.
                cells.append(
                    NO_SCORE
                    if key == "score"
                    else "n/a: ends before 10 s"
                    if key == "max_position_error_after"
                    else "n/a"
                )
                continue
            cell = f"{mean:{fmt}}" if s["episodes"] == 1 or not math.isfinite(std) else f"{mean:{fmt}} ± {std:{fmt}}"
            scored = s.get("score_episodes", s["episodes"]) if key == "score" else s["episodes"]
            # The mean is over the episodes that have a score: say so where some have none.
            cells.append(
                cell
                if scored in ("", None) or int(scored) == int(s["episodes"])
                else f"{cell} ({scored} of {s['episodes']} with a score)"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def baseline_levels(spec: PolicySpec) -> dict[str, float]:
    """The baselines' mean return on the agent's training evaluation episodes (``eval/baselines.json``, written by
    ``wmr-train``), or {} for an older run."""
    if spec.path is None:
        return {}
    directory = spec.path if spec.path.is_dir() else spec.path.parent
    file = directory / "eval" / "baselines.json"
    if not file.is_file():
        return {}
    import json

    return dict(json.loads(file.read_text())["mean_return"])


def plot_learning_curves(specs: Sequence[PolicySpec], path: Path) -> Path | None:
    """Evaluation return against training steps of every agent that logged one, one panel per family (its seeds
    as thin lines, their mean thick), with ADRC+MPC's level on the same evaluation episodes as a dashed line; None
    if no agent logged a curve."""
    families: dict[str, list[tuple[PolicySpec, Any]]] = {}
    for s in specs:
        c = s.learning_curve()
        if c is not None:
            families.setdefault(s.family, []).append((s, c))
    if not families:
        return None
    from baselines.plots import _pyplot

    plt = _pyplot()
    n = len(families)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.2), constrained_layout=True, squeeze=False)
    for ax, (family, curves) in zip(axes[0], families.items()):
        for spec, (steps, mean, _) in curves:
            ax.plot(steps, mean, lw=0.8, alpha=0.6, label=spec.run if len(curves) > 1 else family)
        if len(curves) > 1 and len({len(c[1][0]) for c in curves}) == 1:
            ax.plot(curves[0][1][0], np.mean([c[1][1] for c in curves], axis=0), color="k", lw=2, label="mean")
        levels = baseline_levels(curves[0][0])
        if BASELINE in levels:
            ax.axhline(levels[BASELINE], color="tab:red", ls="--", lw=1.2, label=f"{BASELINE} (same episodes)")
            low = min(levels[BASELINE], min(float(np.min(c[1][1])) for c in curves))
            ax.set_ylim(
                low - 0.1 * abs(low),
                max(0.0, levels[BASELINE] * 0.5 if levels[BASELINE] < 0 else 0.0) + 0.05 * abs(low),
            )
        ax.set(xlabel="training env steps", ylabel="mean return, training's evaluation episodes", title=family)
        ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_benchmark(
    policies: Sequence[str | Path | PolicySpec],
    suite: Sequence[SuiteItem] | None = None,
    out_dir: str | Path = "results/agents",
    figures: bool = True,
    verbose: bool = False,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    video: bool = False,
    reps: int = 2000,
    cache: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Benchmark ``policies`` on ``suite`` and write the tables (and figures) to ``out_dir``.

    Every (policy, scenario) pair is one job of :func:`agents.parallel.run_tasks`; the rows come back in the
    same order whatever the backend, so the tables are the same.

    :param policies: baseline names (``adrc-mpc``, ``terminal``, ``feedforward``), saved-agent paths (a run or
        model directory, or a directory of seed directories), or :class:`PolicySpec`. ``adrc-mpc`` and
        ``feedforward`` are always run.
    :param suite: the scenarios and seeds; None: :func:`default_suite`.
    :param out_dir: the output directory.
    :param figures: also draw the comparison figures, performance profiles and learning curves.
    :param verbose: print each scenario's progress.
    :param backend: ``"local"`` (a process pool, default), ``"ray"`` or ``"serial"`` (this process).
    :param workers: parallel jobs (default: the CPUs; with Ray and no address, the local instance's CPUs).
    :param address: an existing Ray cluster's address, for ``backend="ray"``.
    :param video: also render ``videos/<scenario>.mp4`` of the baselines and the best agent family's first run on
        each paper scenario of the suite (:mod:`agents.video`).
    :param reps: bootstrap repetitions of the statistics.
    :param cache: a directory of finished (policy, scenario) jobs to reuse and add to (keyed by the policy's
        source, its model file's size and time, and the suite item); None: run everything.
    :return: one metrics row per policy, scenario and seed, with ``score`` (normalized: 0 feed-forward, 1
        ADRC+MPC) and ``cost_ratio`` (cost over ADRC+MPC's on the same episode).
    """

    specs = expand_policies(policies)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"policy names must be distinct, got {names}; rename an agent's directory")
    suite = default_suite() if suite is None else list(suite)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (spec.source, item, *((spec.family, spec.run) if spec.grouped else (None, None)))
        for item in suite
        for spec in specs
    ]
    if verbose:
        print(f"{len(jobs)} jobs ({len(specs)} policies x {len(suite)} scenarios) on backend={backend!r}", flush=True)
    results = iter(cached_tasks(jobs, cache, backend=backend, workers=workers, address=address))
    rows: list[dict[str, Any]] = []
    for item in suite:
        first: list[Trajectory] = []
        for spec in specs:
            item_rows, trajectories = next(results)
            rows += item_rows
            # The figures overlay the baselines and each family's first run.
            if spec.run == "0" or spec.run == min(s.run for s in specs if s.family == spec.family):
                first.append(trajectories[0])
        if figures:
            slug = item.label.split(" ")[0]
            plot_comparison(first, out / "figures" / f"{slug}.png", title=f"{item.label}: seed {item.seeds[0]}")
    add_scores(rows)
    summary = summarize(rows)
    summarize_scores(summary, rows)
    add_mean_cost_ratio(summary)
    groups = scenario_groups(suite)
    stats, matrices = group_statistics(rows, groups, reps=reps)
    write_csv(out / "episodes.csv", rows)
    write_csv(out / "summary.csv", summary)
    write_csv(out / "statistics.csv", stats)
    (out / "summary.md").write_text(markdown_table(summary))
    from agents.statistics import statistics_markdown

    (out / "statistics.md").write_text(statistics_markdown(stats))
    (out / "scores.md").write_text(scores_markdown(per_scenario_scores(rows), [i.label for i in suite]))
    if any(spec.agent is not None for spec in specs):
        (out / "training.md").write_text(training_costs(specs))
    if figures:
        from agents.statistics import plot_performance_profiles

        for group, group_matrices in matrices.items():
            plot_performance_profiles(
                group_matrices,
                out / "figures" / f"profile-{group.split(' ')[0]}.png",
                title=f"performance profiles: {group}",
            )
        plot_learning_curves(specs, out / "figures" / "learning_curves.png")
    if video:
        from agents.video import render_videos

        render_videos(specs, suite, stats, out / "videos", backend=backend, workers=workers)
    return rows


def _job_key(job: tuple) -> str:
    import hashlib

    source, item, family, run = job
    head, compensation = split_compensation(source) if isinstance(source, (str, Path)) else (source, None)
    path = Path(head)
    if not path.exists():  # a baseline, known by its name
        return hashlib.sha256(
            repr(
                (
                    source,
                    family,
                    run,
                    "",
                    item.label,
                    item.scenario,
                    item.disturbance,
                    item.seeds,
                    sorted(item.env_kwargs.items()),
                )
            ).encode()
        ).hexdigest()[:24]
    # An agent is known by its name and the bytes of the model it loads (a run's best model and its shipped copy
    # are the same job) and of its normalization statistics.
    from agents.saved import _model_files

    directory = path if path.is_dir() else path.parent
    model, stats = _model_files(directory, "best") if path.is_dir() else (path, path)
    digest = hashlib.sha256(_policy_weights_bytes(model))
    if stats.is_file() and stats != model:
        digest.update(stats.read_bytes())
    name: tuple[Any, ...] = ((family, run) if family is not None else directory.name, digest.hexdigest())
    if compensation is not None:
        name += (compensation,)
    text = repr((name, item.label, item.scenario, item.disturbance, item.seeds, sorted(item.env_kwargs.items())))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _policy_weights_bytes(model: Path) -> bytes:
    """The policy's weights in a saved SB3 model, as bytes (``policy.pth``'s tensors in key order): the same for a
    run's model and its shipped copy, whose optimizer state is dropped."""
    import io
    import zipfile

    import torch

    with zipfile.ZipFile(model) as z:
        state = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
    return b"".join(k.encode() + v.detach().cpu().numpy().tobytes() for k, v in sorted(state.items()))


def cached_tasks(jobs: Sequence[tuple], cache: str | Path | None, **kwargs: Any) -> list[Any]:
    """:func:`agents.parallel.run_tasks` of :func:`evaluate_job` over ``jobs``, reusing the results stored in
    ``cache`` (a directory; None: no cache) and storing the new ones."""
    import pickle

    if cache is None:
        return run_tasks(evaluate_job, list(jobs), **kwargs)
    folder = Path(cache)
    folder.mkdir(parents=True, exist_ok=True)
    files = [folder / f"{_job_key(job)}.pkl" for job in jobs]
    todo = [i for i, f in enumerate(files) if not f.is_file()]
    fresh = run_tasks(evaluate_job, [jobs[i] for i in todo], **kwargs) if todo else []
    for i, result in zip(todo, fresh):
        files[i].write_bytes(pickle.dumps(result))
    return [pickle.loads(f.read_bytes()) for f in files]


def scenario_groups(suite: Sequence[SuiteItem]) -> dict[str, list[str]]:
    """The statistics' scenario groups: the paper scenarios together (one task each), and every other suite item
    on its own (its seeds are the tasks)."""
    paper = [i.label for i in suite if i.scenario in PAPER_SCENARIOS]
    groups = {"paper": paper} if paper else {}
    for item in suite:
        if item.scenario not in PAPER_SCENARIOS:
            groups[item.label] = [item.label]
    return groups


def scores_markdown(cells: Sequence[dict[str, Any]], scenarios: Sequence[str]) -> str:
    """A table of the normalized score, policies x scenarios: IQM over the runs x episodes that have a score (min
    where there are several; :data:`agents.statistics.NO_SCORE` where none has)."""
    families = list(dict.fromkeys(c["policy"] for c in cells))
    index = {(c["policy"], c["scenario"]): c for c in cells}
    lines = ["| policy | " + " | ".join(scenarios) + " |", "|---|" + "---|" * len(scenarios)]
    for f in families:
        out = []
        for sc in scenarios:
            c = index.get((f, sc))
            unscored = int(c.get("unscored") or 0) if c is not None else 0
            if c is None:
                out.append("-")
            elif not has_score(c["iqm"]):
                out.append(NO_SCORE)
            elif c["n"] > 1:
                out.append(f"{c['iqm']:.6f} (min {c['min']:.6f})")
            else:
                out.append(f"{c['iqm']:.6f}")
            if unscored and has_score(c["iqm"]):
                out[-1] += f" ({c['n']} of {c['n'] + unscored} with a score)"
        lines.append(f"| {f} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def training_costs(specs: Sequence[PolicySpec]) -> str:
    """A markdown table of the agents' training: algorithm, mode, base, env steps and each run's wall time."""
    lines = [
        "| agent | algo | mode | base | residual scale | train control_dt [s] | env steps | wall time [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for spec in specs:
        if spec.agent is None:
            continue
        c = spec.agent.config
        run, training = c["run"], c.get("training", {})
        base = run.base if c["mode"] == "residual" else "-"
        scale = run.residual_scale if c["mode"] == "residual" else "-"
        steps = training.get("total_timesteps", training.get("timesteps", "?"))
        wall = training.get("total_wall_time_s", training.get("wall_time_s", "?"))
        lines.append(
            f"| {spec.name} | {c['algo']} | {c['mode']} | {base} | {scale} | "
            f"{c['env'].get('control_dt', 0.01)} | {steps} | {wall} |"
        )
    return "\n".join(lines) + "\n"


def shipped_models() -> list[Path]:
    """The agents under ``agents/models``: directories with a ``config.json``, or families of seed directories
    (``<family>/seed<k>/config.json``)."""
    singles = {p.parent for p in MODELS_DIR.glob("*/config.json")}
    families = {p.parent.parent for p in MODELS_DIR.glob("*/*/config.json")} - singles
    return sorted(singles | families)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmr-benchmark", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--policy",
        action="append",
        metavar="NAME_OR_PATH",
        help=f"a baseline ({', '.join(BASELINES)}) or a saved agent's directory; repeat for several "
        "(default: both baselines and every agent under agents/models)",
    )
    p.add_argument("--suite", choices=SUITES, default="default", help="the scenario set (default: default)")
    p.add_argument("--seeds", type=int, nargs="+", help="seeds of the random references (default: held-out set)")
    p.add_argument("--duration", type=float, help="cut every episode to this many seconds")
    p.add_argument(
        "--out",
        default="results/agents",
        help="output directory (default: results/agents; results/robustness for --suite robustness)",
    )
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument("--cache", metavar="DIR", help="reuse (and store) finished policy x scenario jobs in DIR")
    p.add_argument(
        "--video",
        action="store_true",
        help="also render videos/<scenario>.mp4: the baselines and the best agent side by side on each paper scenario",
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="where episodes run: local process pool (default), ray, or serial",
    )
    p.add_argument("--workers", type=int, help="parallel jobs (default: the CPUs)")
    p.add_argument("--address", help="Ray cluster address for --backend ray (default: start a local instance)")
    return p


def main(argv: Sequence[str] | None = None) -> None:
    p = parser()
    args = p.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        p.error(f"argument --duration: must be a positive number of seconds, got {args.duration}")
    policies = args.policy or [*(b for b in BASELINES if b not in CONDITION_BASELINES), *map(str, shipped_models())]
    if args.video and args.suite == "random":
        p.error("argument --video: renders the paper scenarios; use --suite default or paper")
    try:
        specs = expand_policies(policies)
    except ValueError as exc:
        p.error(f"argument --policy: {exc}")
    if args.seeds and args.suite == "paper":
        p.error(
            "argument --seeds: the paper suite is deterministic (one episode per scenario); --seeds sets the "
            "random references of --suite default, random or tiny"
        )
    if args.address is not None and args.backend != "ray":
        p.error("argument --address: only with --backend ray")
    if args.workers is not None and args.workers < 1:
        p.error(f"argument --workers: must be >= 1, got {args.workers}")
    if args.suite == "robustness":
        # Its own conditions, levels and scenarios (agents.robustness): every policy under model mismatch, noise,
        # delay and torque limits, ADRC+MPC always among them.
        for flag in ("seeds", "duration", "cache"):
            if getattr(args, flag) is not None:
                p.error(f"argument --{flag}: not with --suite robustness, which sets its own scenarios")
        if args.video:
            p.error("argument --video: not with --suite robustness")
        from agents.robustness import run_robustness

        out = args.out if args.out != "results/agents" else "results/robustness"
        run_robustness(
            policies, out, backend=args.backend, workers=args.workers, address=args.address, figures=not args.no_figures
        )
        print((Path(out) / "robustness.md").read_text())
        return
    suite = named_suite(args.suite, args.duration, args.seeds)
    run_benchmark(
        specs,
        suite,
        args.out,
        figures=not args.no_figures,
        verbose=True,
        backend=args.backend,
        workers=args.workers,
        address=args.address,
        video=args.video,
        cache=args.cache,
    )
    print((Path(args.out) / "summary.md").read_text())
    print((Path(args.out) / "statistics.md").read_text())
    print("normalized score per scenario (0 = feed-forward u_c = u_r, 1 = adrc-mpc on the same episode):")
    print((Path(args.out) / "scores.md").read_text())


if __name__ == "__main__":
    main()
