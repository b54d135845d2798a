"""Copy trained runs into ``agents/models/``: only what loading, the benchmark and the record need.

``python -m agents.ship runs/ppo-residual ppo-residual-mpc`` ships one run as ``agents/models/ppo-residual-mpc/``;
``python -m agents.ship runs/ppo-residual-mpc ppo-residual-mpc`` ships a directory of seed runs
(``seed0``, ``seed1``, ...) as one family, ``agents/models/ppo-residual-mpc/seed<k>/``, which ``wmr-benchmark``
treats as one policy with the seeds as runs.

Each shipped run gets ``model.zip`` (without the optimizer's state, a third of the size), ``vecnormalize.pkl``,
``config.json`` (seed, resolved config, env steps and wall time), ``eval/evaluations.npz`` (the learning curve),
``eval/baselines.json`` (the baselines' level on the same evaluation episodes), ``tensorboard.json`` (every
TensorBoard scalar: first, last, min, max and 20 points) and ``recorded.json`` (the returns of two short check
episodes at ship time, which the tests reproduce after reloading); a family gets ``README.md``, its model card:
config, training, the command that shipped it, held-out scores (filled by ``python -m agents.report``) and version
history (kept across re-shipping; ``--note`` says why a new version ships). A run is a few hundred kB.

``--seeds 5 --skip-untrained`` ships the first five seeds, in seed order, whose training evaluations beat the
untrained agent's (the evaluation at step 0): a seed that never did is a failed training run, which a user would
restart, and for a zero-initialised residual it ships the base itself. The rule reads only the training's own
evaluation episodes (never the benchmark's), and the family's README names the seeds it skipped.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

import numpy as np

from agents.benchmark import MODELS_DIR
from agents.saved import WHICH, _model_files

#: The check episodes of ``recorded.json``: (label, gym.make kwargs, reset seed).
CHECK_EPISODES: tuple[tuple[str, dict[str, Any], int], ...] = (
    ("circle-2s", {"scenario": "circle", "disturbance": "paper", "duration": 2.0}, 0),
    ("random-2s", {"scenario": "random", "disturbance": "random", "duration": 2.0}, 20_000),
)


def save_without_optimizer_state(source: Path, dest: Path, algo: str) -> Path:
    """Re-save a model with its optimizers' state cleared (Adam's moments are 2/3 of a PPO zip): the weights, and
    so every action, are the same; a fine-tuning run starts its optimizer afresh."""
    from agents.algos import algo_class

    model = algo_class(algo).load(source, device="cpu")
    for name in model._get_torch_save_params()[0]:
        obj = model
        for part in name.split("."):
            obj = getattr(obj, part)
        if hasattr(obj, "state") and hasattr(obj, "param_groups"):
            obj.state.clear()
    model.save(dest)
    return dest


def tensorboard_summary(tb_dir: Path, points: int = 20) -> dict[str, Any]:
    """Every scalar of the TensorBoard logs under ``tb_dir``: steps, first, last, min, max, and ``points`` evenly
    spaced ``(step, value)`` pairs."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, Any] = {}
    for events in sorted(tb_dir.rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events.parent), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            series = acc.Scalars(tag)
            if not series:
                continue
            values = [e.value for e in series]
            stride = max(1, len(series) // points)
            out[tag] = {
                "n": len(series),
                "first": values[0],
                "last": values[-1],
                "min": min(values),
                "max": max(values),
                "first_step": series[0].step,
                "last_step": series[-1].step,
                "points": [[e.step, e.value] for e in series[::stride]],
            }
    return out


def record_checks(directory: Path) -> dict[str, float]:
    """The shipped agent's return on each of :data:`CHECK_EPISODES` (its best model, as loaded)."""
    import gymnasium as gym

    import wmr_gym  # noqa: F401
    from agents.saved import load_agent
    from agents.suite import observation_kwargs
    from baselines.rollout import rollout

    agent = load_agent(directory)
    options = observation_kwargs(agent.config)  # the observation its network takes (e.g. command_history)
    returns = {}
    for label, kwargs, seed in CHECK_EPISODES:
        env = gym.make("WMRTrack-v0", **{**kwargs, **options})
        returns[label] = float(rollout(agent.build(env), env, seed=seed).reward.sum())
        env.close()
    return returns


#: The keys of a run's ``config.json`` that hold paths, which :func:`shipped_config` records repository-neutral.
PATH_KEYS = ("config_file", "init_from")


def neutral_path(path: str) -> str:
    """A path as a shipped file records it, naming no machine: a config file or a shipped agent of the repository
    from ``agents/configs/`` or ``agents/models/`` on; else an absolute path, or one through a ``runs`` directory
    or ``..``, by its last two components (a run's family and seed directory: ``runs/b1/ppo-command/seed0`` and
    ``/home/me/wmrtrack/runs/distill/dagger-mpc/seed0`` give ``ppo-command/seed0`` and ``dagger-mpc/seed0``;
    ``runs/ppo-residual`` gives ``ppo-residual``); anything else (a relative path, a word, a number) as it is."""
    for kept in ("agents/configs/", "agents/models/"):
        if kept in path:
            return kept + path.split(kept, 1)[1]
    parts = PurePosixPath(path).parts
    if not (path.startswith("/") or "runs" in parts or ".." in parts):
        return path
    tail = [p for p in parts if p not in ("/", ".", "..")][-2:]
    if tail and tail[0] == "runs":
        tail = tail[1:]
    return "/".join(tail)


def neutral_argument(argument: str) -> str:
    """A command-line argument with its path, if any (``--out runs/x/seed0``'s value, ``--out=runs/x/seed0``),
    reduced by :func:`neutral_path`."""
    if argument.startswith("-") and "=" in argument:
        option, value = argument.split("=", 1)
        return f"{option}={neutral_path(value)}"
    return neutral_path(argument)


def shipped_config(config: dict[str, Any], run: str | Path, model: str) -> dict[str, Any]:
    """The ``config.json`` a shipped copy of ``run`` holds: ``config`` with ``shipped_from`` (the run as
    ``<family>/<seed dir>`` and the model file it was copied from) and its paths (the command line's arguments and
    :data:`PATH_KEYS`) reduced by :func:`neutral_path`, so that it names no machine's directories."""
    out = dict(config)
    if isinstance(out.get("command_line"), list):
        out["command_line"] = [neutral_argument(a) if isinstance(a, str) else a for a in out["command_line"]]
    for key in PATH_KEYS:
        if isinstance(out.get(key), str):
            out[key] = neutral_path(out[key])
    out["shipped_from"] = {"run": neutral_path(str(Path(run).resolve())), "model": model}
    return out


def ship_run(run_dir: str | Path, name: str, which: str = "best", models_dir: str | Path = MODELS_DIR) -> Path:
    """Copy the ``which`` model of ``run_dir`` (with its statistics, config, learning curve and summaries) to
    ``models_dir/name``.

    :raises ValueError: ``run_dir`` is not a run, or has not finished.
    """
    run = Path(run_dir)
    model, stats = _model_files(run, which)
    if not (run / "config.json").is_file():
        raise ValueError(f"{str(run)!r} has no config.json; ship a directory written by wmr-train")
    dest = Path(models_dir) / name
    (dest / "eval").mkdir(parents=True, exist_ok=True)
    config = json.loads((run / "config.json").read_text())
    if "training" not in config:
        raise ValueError(
            f"{str(run)!r} has not finished (its config.json has no training record yet); ship it "
            "when wmr-train has ended"
        )
    save_without_optimizer_state(model, dest / "model.zip", config["algo"])
    if stats.is_file():
        shutil.copy2(stats, dest / "vecnormalize.pkl")
    config = shipped_config(config, run, model.name)
    (dest / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    for file in ("evaluations.npz", "baselines.json"):
        if (run / "eval" / file).is_file():
            shutil.copy2(run / "eval" / file, dest / "eval" / file)
    if (run / "tb").is_dir():
        (dest / "tensorboard.json").write_text(json.dumps(tensorboard_summary(run / "tb"), indent=1) + "\n")
    (dest / "recorded.json").write_text(json.dumps(record_checks(dest), indent=2) + "\n")
    return dest


def untrained_and_best_later(run: Path) -> tuple[float, float]:
    """A run's mean evaluation return at step 0 (the untrained agent) and the best one after it (``-inf`` if none).

    :raises ValueError: the run has no learning curve, or it does not start with an evaluation at step 0.
    """
    path = Path(run) / "eval" / "evaluations.npz"
    if not path.is_file():
        raise ValueError(f"{str(run)!r} has no eval/evaluations.npz; --skip-untrained needs the training's evaluations")
    with np.load(path) as data:
        timesteps, returns = data["timesteps"], data["results"].mean(axis=1)
    if len(timesteps) == 0 or timesteps[0] != 0:
        raise ValueError(
            f"{str(path)!r} does not start with an evaluation at step 0, so it cannot tell whether the "
            "training beat the untrained agent; ship it without --skip-untrained"
        )
    return float(returns[0]), float(returns[1:].max()) if len(returns) > 1 else float("-inf")


def beat_untrained(run: Path) -> bool:
    """Whether a run's training evaluations ever beat the first one, at step 0 (the untrained agent).

    :raises ValueError: see :func:`untrained_and_best_later`.
    """
    untrained, best_later = untrained_and_best_later(run)
    return best_later > untrained


def choose_runs(
    runs_dir: str | Path, seeds: int | None = None, skip_untrained: bool = False
) -> tuple[list[Path], list[Path]]:
    """The seed runs of ``runs_dir`` to ship, in seed order, and the ones skipped because they never beat the
    untrained agent (see :func:`beat_untrained`; only with ``skip_untrained``).

    :param seeds: ship the first ``seeds`` runs that qualify (``None``: all of them).
    :raises ValueError: no seed runs, an unfinished one, a bad ``seeds``, or fewer qualifying runs than ``seeds``.
    """
    if seeds is not None and seeds < 1:
        raise ValueError(f"seeds must be a positive number of runs or None (all), got {seeds!r}")
    runs = [d for d in Path(runs_dir).iterdir() if (d / "config.json").is_file()] if Path(runs_dir).is_dir() else []
    if not runs:
        raise ValueError(f"{str(runs_dir)!r} has no run directories (with config.json) to ship")
    configs = {d: json.loads((d / "config.json").read_text()) for d in runs}
    unfinished = [d.name for d in runs if "training" not in configs[d]]
    if unfinished:
        raise ValueError(
            f"{str(runs_dir)!r} has runs that have not finished (no training record in config.json): "
            f"{unfinished}; ship the family when wmr-train has ended for each"
        )
    runs.sort(key=lambda d: (configs[d].get("seed", 0), d.name))
    chosen, skipped = [], []
    for run in runs:
        if seeds is not None and len(chosen) == seeds:
            break
        (chosen if not skip_untrained or beat_untrained(run) else skipped).append(run)
    if seeds is not None and len(chosen) < seeds:
        raise ValueError(
            f"{str(runs_dir)!r} has {len(chosen)} runs to ship, fewer than seeds={seeds} "
            f"(skipped, never beat the untrained agent: {[d.name for d in skipped]}); train more seeds"
        )
    return chosen, skipped


#: The model card's sections; ``agents.report`` fills the scores block from the benchmark's files.
SCORES_PLACEHOLDER = "Not benchmarked yet: run `wmr-benchmark` and `python -m agents.report`.\n"
HISTORY_HEADING = "## Version history"


def _selection(distill: dict[str, Any]) -> str:
    """How a distillation run chose its shipped round, in the card's words (``[distill] select``)."""
    return "IQM of the per-episode" if distill.get("select", "mean") == "iqm" else "mean"


def _config_rows(config: dict[str, Any]) -> list[tuple[str, str]]:
    """The settings a reader compares families by, from a seed's resolved ``config.json``."""
    run, env, hyper = config.get("run", {}), config.get("env", {}), config.get("hyperparams", {})
    if config.get("search"):  # the search's episodes: the student's env with the search's [env] on it
        env = {**env, **(config["search"].get("env") or {})}
    rows = [("algorithm, mode", f"{config.get('algo', '?')}, {config.get('mode', '?')}")]
    if config.get("mode") == "residual":
        rows.append(
            (
                "base; residual scale, gate [m], penalty",
                f"{run.get('base')}; {run.get('residual_scale')}, {run.get('residual_gate')}, "
                f"{run.get('residual_penalty')}",
            )
        )
    rows.append(("training env", ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(env.items())) or "defaults"))
    if run.get("eval_conditions"):
        rows.append(
            (
                "best model chosen on",
                f"the mean over {len(run['eval_conditions'])} evaluation conditions "
                f"({json.dumps(run['eval_conditions'])})",
            )
        )
    search = config.get("search")
    if search:  # agents.search: the student's output layer moved by random search
        reference = "ADRC+MPC" if search.get("reference", "adrc-mpc") == "adrc-mpc" else f"`{search['reference']}`"
        rows += [
            ("initialised from", f"`{config.get('init_from')}` (a taught policy; its network but the output layer)"),
            (
                "what moves",
                f"the output layer within the {search['components']} leading whitened directions of the last "
                "hidden layer (agents.search)",
            ),
            (
                "an iteration",
                f"{search['directions']} antithetic pairs of perturbations of size {search['noise']}, each driving "
                f"the same {search['episodes']} episodes; a line search of {list(search['line_steps'])} trust "
                f"radii (the first {search['step_size']}) on {search['episodes']} other episodes",
            ),
            ("iterations", str(search["iterations"])),
            (
                "evaluation",
                f"every {search['eval_every']} iterations on {search['eval_episodes']} episodes (seeds 10000 on, "
                f"never the benchmark's) against {reference}; the lowest {search['select']} cost ratio is "
                "shipped, the starting policy (iteration 0) included",
            ),
        ]
        if search.get("compensation"):
            rows.append(
                (
                    "compensation",
                    f"the command passes through {search['compensation']} (adrc-mpc-aware's layers), as the "
                    f"suite runs `<family>+{search['compensation']}`",
                )
            )
        earlier = config.get("searched_from")
        if earlier:
            rows.append(
                (
                    "searched before",
                    f"from `{earlier.get('init_from')}`, {earlier['search']['iterations']} iterations "
                    f"(`{earlier['search']['base']}`'s output layer, seed {earlier.get('seed')})",
                )
            )
        return rows
    distill = config.get("distill")
    if distill:  # agents.distill: the teacher's labels, not env steps of RL
        rows.append(
            (
                "teacher; rounds",
                f"{distill.get('expert')}; round 0 (behaviour cloning, DART sigma "
                f"{distill.get('dart_sigma')}) + {distill.get('rounds')} DAgger rounds",
            )
        )
        rows.append(
            (
                "robots x steps a round",
                f"{distill.get('first_round_envs')} x {distill.get('round_steps')} "
                f"(round 0), {distill.get('round_envs')} x {distill.get('round_steps')} (DAgger rounds); "
                f"{distill.get('wide_start_share')} of them started up to {distill.get('wide_start')} farther "
                "off",
            )
        )
        if distill.get("mix"):
            parts = [
                f"{part['share']:g}: " + (", ".join(f"{k}={v!r}" for k, v in part.items() if k != "share") or "[env]")
                for part in distill["mix"]
            ]
            rows.append(("robots' envs (share: settings)", "; ".join(parts)))
        rows.append(
            (
                "fit",
                f"{distill.get('first_epochs')} passes after round 0, {distill.get('round_epochs')} after "
                f"each DAgger round; batch {distill.get('batch_size')}, Adam {distill.get('learning_rate')}; "
                f"loss weight {distill.get('loss_weight')} (e_0 {distill.get('loss_weight_scale')} m)",
            )
        )
        if distill.get("hidden_inputs"):
            rows.append(("inputs the student does not see", ", ".join(distill["hidden_inputs"])))
        if distill.get("anchored"):
            rows.append(
                (
                    "student",
                    "anchored (agents.anchor): its residual is f(o) - f(o on the reference), zero on the reference; "
                    "the saved actor holds both branches side by side",
                )
            )
        rows.append(
            (
                "evaluation",
                f"after each round on {distill.get('eval_episodes')} episodes (seeds 10000 on, "
                f"never the benchmark's); the round of the lowest {_selection(distill)} cost ratio to the teacher "
                "is shipped",
            )
        )
        if config.get("policy_kwargs"):
            rows.append(("policy", ", ".join(f"{k}={v}" for k, v in sorted(config["policy_kwargs"].items()))))
        return rows
    if config.get("init_from"):
        rows.append(
            (
                "initialised from",
                f"`{config['init_from']}` (its weights and observation statistics); "
                f"teacher term {run.get('teacher_coef', 0.0)}, fading over {run.get('teacher_decay_steps', 0)} "
                f"steps; actor held for {run.get('critic_warmup_steps', 0)} steps",
            )
        )
    rows.append(("env steps a seed; robots", f"{run.get('timesteps')}; {run.get('n_envs')}"))
    rows.append(
        (
            "evaluation",
            f"every {run.get('eval_freq')} steps on {run.get('eval_episodes')} episodes "
            "(seeds 10000 on, never the benchmark's)",
        )
    )
    if hyper:
        rows.append(("hyperparameters", ", ".join(f"{k}={v}" for k, v in sorted(hyper.items()))))
    if config.get("policy_kwargs"):
        rows.append(("policy", ", ".join(f"{k}={v}" for k, v in sorted(config["policy_kwargs"].items()))))
    return rows


def previous_history(card: Path) -> str:
    """The version-history section of an existing model card (its lines after the heading), or ''."""
    if not card.is_file():
        return ""
    text = card.read_text()
    if HISTORY_HEADING not in text:
        return ""
    return text.split(HISTORY_HEADING, 1)[1].split("\n## ", 1)[0].strip("\n") + "\n"


def family_readme(
    dest: Path,
    skipped: Sequence[Path] = (),
    command: str | None = None,
    history: str = "",
    scores: str = SCORES_PLACEHOLDER,
) -> str:
    """A family's model card: its config, how it was trained and shipped (a table of its seeds: env steps, wall
    time, steps/s, evaluation returns; the seed runs left out because they never beat the untrained agent, and the
    command that shipped them), its held-out scores (a block ``agents.report`` fills) and its version history."""
    runs = sorted((d for d in dest.iterdir() if (d / "config.json").is_file()), key=lambda d: d.name)
    configs = {run: json.loads((run / "config.json").read_text()) for run in runs}
    first = configs[runs[0]] if runs else {}
    source = str(first.get("config_file", "?"))
    if "agents/configs/" in source:  # the repository's path, not the training machine's
        source = "agents/configs/" + source.split("agents/configs/", 1)[1]
    lines = [
        f"# {dest.name}",
        "",
        f"Model card of a shipped family: {len(runs)} seeds, "
        f"each `{dest.name}/<seed>/` a saved agent that `wmr-benchmark`, the robustness suite and "
        "`agents.saved.load_agent` load.",
        "",
        "## Config",
        "",
        f"`{source}`, resolved in each seed's `config.json`:",
        "",
        "| setting | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v} |" for k, v in _config_rows(first)]
    # The baseline the training's evaluations are scored against: a search may name its own.
    reference = (first.get("search") or {}).get("reference", "adrc-mpc")
    lines += [
        "",
        "## Training",
        "",
        "| run | seed | env steps | wall time [s] | steps/s | best eval return | "
        f"{reference} on the same episodes | config |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        c = configs[run]
        t = c.get("training", {})
        levels = {}
        if (run / "eval" / "baselines.json").is_file():
            levels = json.loads((run / "eval" / "baselines.json").read_text())["mean_return"]
        lines.append(
            f"| {run.name} | {c.get('seed')} | {t.get('timesteps')} | {t.get('wall_time_s')} | "
            f"{t.get('steps_per_s')} | {t.get('best_eval_mean_return', float('nan')):.4f} | "
            f"{levels.get(reference, float('nan')):.4f} | {Path(c.get('config_file', '?')).name} |"
        )
    if first.get("distill"):
        lines += [
            "",
            "Env steps are the labelled states. Each seed's rounds (the training's evaluation episodes; the "
            "mean and the largest per-episode cost ratio to the teacher, `relabelled` the labels replaced by a "
            "cold solve of the `checked` ones):",
            "",
            "| run | round | labelled states | relabelled / checked | loss | mean cost ratio | IQM cost ratio | "
            "max cost ratio | shipped |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for run in runs:
            d = configs[run]["distill"]
            for r in d.get("rounds_record", []):
                # Runs recorded before the IQM was kept have no IQM of their rounds.
                iqm = f"{r['eval_iqm_cost_ratio']:.4f}" if "eval_iqm_cost_ratio" in r else "-"
                lines.append(
                    f"| {run.name} | {r['round']} | {r['labelled_states']:,} | {r['relabelled']} / "
                    f"{r['checked']} | {r['loss']:.3g} | {r['eval_mean_cost_ratio']:.4f} | {iqm} | "
                    f"{r['eval_max_cost_ratio']:.4f} | {'yes' if r['round'] == d.get('best_round') else ''} |"
                )
        lines += [
            "",
            "Round 0 is behaviour cloning (the teacher drives, with DART noise); the model shipped is each "
            f"seed's round of the lowest {_selection(first['distill'])} cost ratio on the training's evaluation "
            "episodes.",
        ]
    elif first.get("search"):
        lines += [
            "",
            "Env steps are the search's own; `config.json` has the student's under `student` and the sum as "
            "`total_timesteps`. Each seed's evaluations (the training's evaluation episodes; the "
            f"{first['search']['select']} and the mean of the per-episode cost ratios to "
            f"{first['search'].get('reference', 'adrc-mpc')}):",
            "",
            "| run | iteration | env steps | cost ratio | mean cost ratio | shipped |",
            "|---|---|---|---|---|---|",
        ]
        for run in runs:
            t = configs[run].get("training", {})
            for h in t.get("history", []):
                shipped = "yes" if h["iteration"] == t.get("best_iteration") else ""
                lines.append(
                    f"| {run.name} | {h['iteration']} | {h['env_steps']:,} | {h['score']:.5f} | "
                    f"{h['mean_ratio']:.5f} | {shipped} |"
                )
    else:
        lines += [
            "",
            "Each seed trains with the config above and its seed; the model shipped is its best model on "
            "the training's evaluation episodes (the untrained agent, evaluated at step 0, included).",
        ]
    if command:
        lines += [
            "",
            f"Shipped with `{command}`"
            + (
                ": the first seeds, in seed order, whose training evaluations beat the untrained agent's (the "
                "evaluation at step 0); the rule reads the training's own evaluation episodes only."
                if "--skip-untrained" in command
                else "."
            ),
        ]
    if skipped:
        lines += [
            "",
            "Trained and not shipped (`--skip-untrained`: no training evaluation beat the untrained agent's, "
            "the evaluation at step 0):",
            "",
            "| run | seed | step-0 eval return | best later eval return |",
            "|---|---|---|---|",
        ]
        for run in skipped:
            untrained, best_later = untrained_and_best_later(run)
            seed = json.loads((run / "config.json").read_text()).get("seed")
            lines.append(f"| {run.name} | {seed} | {untrained:.4f} | {best_later:.4f} |")
    lines += [
        "",
        "## Held-out scores",
        "",
        "The benchmark's held-out random references and the paper scenarios "
        "(`wmr-benchmark`; normalized score 0 = feed-forward, 1 = ADRC+MPC on the same episode), written "
        "by `python -m agents.report`:",
        "",
        "<!-- scores:start -->",
        scores.rstrip("\n"),
        "<!-- scores:end -->",
        "",
        HISTORY_HEADING,
        "",
        history.strip("\n") or "- v1: the seeds above.",
        "",
    ]
    return "\n".join(lines)


def ship_family(
    runs_dir: str | Path,
    name: str,
    which: str = "best",
    models_dir: str | Path = MODELS_DIR,
    seeds: int | None = None,
    skip_untrained: bool = False,
    note: str | None = None,
) -> Path:
    """Ship the seed runs (subdirectories with ``config.json``) of ``runs_dir`` that :func:`choose_runs` picks as
    ``models_dir/name/<seed dir>``, replacing what was there, with the family's model card (``README.md``): the
    previous card's version history is kept and a new entry added (``note``: why this version).

    :raises ValueError: see :func:`choose_runs`.
    """
    runs, skipped = choose_runs(runs_dir, seeds, skip_untrained)
    dest = Path(models_dir) / name
    history = previous_history(dest / "README.md")
    if dest.is_dir():
        shutil.rmtree(dest)
    for run in runs:
        ship_run(run, f"{name}/{run.name}", which, models_dir)
    command = (
        f"python -m agents.ship <runs> {name}"
        + (f" --which {which}" if which != "best" else "")
        + (f" --seeds {seeds}" if seeds is not None else "")
        + (" --skip-untrained" if skip_untrained else "")
    )
    version = sum(line.startswith("- v") for line in history.splitlines()) + 1
    seeds_shipped = ", ".join(str(json.loads((r / "config.json").read_text()).get("seed")) for r in runs)
    entry = f"- v{version}: seeds {seeds_shipped} shipped with `{command}`" + (f"; {note}" if note else "") + "."
    (dest / "README.md").write_text(
        family_readme(dest, skipped, command, history.rstrip("\n") + "\n" + entry if history else entry)
    )
    return dest


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.ship", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="a run directory written by wmr-train, or a directory of seed runs")
    p.add_argument("name", help="the model's (or family's) directory name under agents/models")
    p.add_argument("--which", choices=WHICH, default="best", help="best (EvalCallback's) or final model")
    p.add_argument(
        "--seeds",
        type=int,
        help="for a directory of seed runs: ship the first N (in seed order) that qualify; default all",
    )
    p.add_argument(
        "--skip-untrained",
        action="store_true",
        help="for a directory of seed runs: leave out a seed whose training evaluations never beat the "
        "untrained agent's (step 0)",
    )
    p.add_argument("--note", help="for a family: the model card's version-history entry, why this version ships")
    args = p.parse_args(argv)
    try:
        run = Path(args.run_dir)
        if (run / "config.json").is_file():
            if args.seeds is not None or args.skip_untrained:
                p.error(
                    f"--seeds and --skip-untrained choose among the seed runs of a directory; {str(run)!r} is one run"
                )
            print(ship_run(run, args.name, args.which))
        else:
            print(
                ship_family(
                    run, args.name, args.which, seeds=args.seeds, skip_untrained=args.skip_untrained, note=args.note
                )
            )
    except ValueError as exc:
        p.error(str(exc))


if __name__ == "__main__":
    main()
