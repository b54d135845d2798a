"""``wmr-train``: train an SB3 agent on WMRTrack in command or residual mode.

Examples::

    wmr-train --algo ppo --mode residual --base adrc-mpc --timesteps 400000 --seed 0 --out runs/ppo-residual
    wmr-train --algo ppo --mode command --out runs/ppo-command
    wmr-train --algo sac --mode residual --base terminal --timesteps 20000 --out runs/sac-res-terminal

A run directory gets ``config.json`` (the resolved configuration, seed, versions, command line, and at the end
the training's steps and wall time), ``model.zip`` + ``vecnormalize.pkl`` (final), ``best_model.zip`` +
``best_vecnormalize.pkl`` (best on the held-out evaluation seeds), ``checkpoints/`` (model, VecNormalize and, for
off-policy algorithms, replay buffer every ``checkpoint_freq`` steps), ``eval/evaluations.npz`` (learning curve),
``tb/`` (TensorBoard: ``tensorboard --logdir runs``), ``monitor/`` and ``final_eval/`` (the benchmark of the
final agent on the paper scenarios and held-out random references).

Resume an interrupted run from its latest checkpoint (configuration and seed are read from the run directory; the
model continues to ``--timesteps`` steps in total)::

    wmr-train --resume runs/ppo-residual --timesteps 600000
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import re
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

from agents.algos import FrozenRunningMeanStd, TeacherRegularizedPPO, algo_class, make_model, zero_init_actor
from agents.config import ALGOS, DISTILL_ALGOS, MODES, VEC_ENVS, json_default, load_config
from agents.envs import EVAL_SEEDS, evaluation_configs, make_eval_env, make_native_env, make_vec_env, normalize
from baselines.policies import BASELINES
from wmr_gym.disturbances import DISTURBANCES

DISTURBANCE_CHOICES = tuple(DISTURBANCES)


class TqdmCallback(BaseCallback):
    """A plain tqdm progress bar (SB3's own needs ``rich``, which this project does not depend on)."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.total = total
        self.bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, initial=self.model.num_timesteps, unit="step", dynamic_ncols=True)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


class SaveVecNormalizeCallback(BaseCallback):
    """Called by EvalCallback on a new best model: saves the normalization statistics that go with it."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path

    def _on_step(self) -> bool:
        vn = self.model.get_vec_normalize_env()
        if vn is not None:
            vn.save(str(self.path))
        return True


class CriticWarmupCallback(BaseCallback):
    """Keep the actor (PPO's policy head; SAC/TD3/TQC's actor and target actor) at its initial weights for the first
    ``steps`` env steps while the critic learns.

    A zero-initialised residual agent is the base; updating the actor with a critic that knows nothing yet would
    move it away from the base on noise (Silver et al. 2018 burn in the critic for the same reason). Restoring the
    actor before every rollout of the warm-up leaves only the value function trained.
    """

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps
        self._initial: dict[str, torch.Tensor] | None = None

    def _actor_parameters(self) -> dict[str, torch.Tensor]:
        return {
            k: v
            for k, v in self.model.policy.state_dict().items()
            if k.startswith(("action_net", "log_std", "mlp_extractor.policy_net", "actor.", "actor_target."))
        }

    def _on_training_start(self) -> None:
        self._initial = {k: v.clone() for k, v in self._actor_parameters().items()}

    def _on_rollout_start(self) -> None:
        if self._initial is not None and self.model.num_timesteps < self.steps:
            self.model.policy.load_state_dict({**self.model.policy.state_dict(), **self._initial})

    def _on_step(self) -> bool:
        return True


#: Flags that ``--algo bc`` and ``--algo dagger`` cannot honour.
_DISTILL_IGNORES = ("n_envs", "timesteps", "vec_env", "eval_freq", "residual_penalty", "init_from")


def resolve_config(args: argparse.Namespace) -> dict[str, Any]:
    """The shipped (or ``--config``) configuration with the command line's overrides applied.

    :raises ValueError: a bad override.
    """
    if args.algo in DISTILL_ALGOS:
        # A distillation's sizes are its [distill] table's (robots and steps a round, evaluation episodes); these
        # flags would be ignored, so they are refused.
        given = [f"--{name.replace('_', '-')}" for name in _DISTILL_IGNORES if getattr(args, name) is not None]
        if given:
            raise ValueError(
                f"--algo {args.algo} takes its sizes from the config's [distill] table; "
                f"{', '.join(given)} do not apply (edit [distill] in a --config file)"
            )
    config = load_config(args.algo, args.mode, args.config)
    env = config["env"]
    overrides = {
        key: getattr(args, key)
        for key in (
            "base",
            "residual_scale",
            "residual_gate",
            "residual_penalty",
            "n_envs",
            "timesteps",
            "vec_env",
            "eval_freq",
        )
    }
    for key in ("scenario", "disturbance"):
        value = getattr(args, key)
        if value is not None:
            env[key] = value
    if args.control_dt is not None:
        env["control_dt"] = args.control_dt
    # The typed [run] checks every value again, command-line overrides included.
    config["run"] = dataclasses.replace(config["run"], **{k: v for k, v in overrides.items() if v is not None})
    config["seed"] = args.seed
    config["device"] = args.device
    config["init_from"] = args.init_from
    return config


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "numpy": np.__version__,
    }


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=json_default) + "\n")


def _latest_checkpoint(out: Path) -> tuple[Path, int]:
    found = []
    for file in (out / "checkpoints").glob("rl_model_*_steps.zip"):
        match = re.fullmatch(r"rl_model_(\d+)_steps\.zip", file.name)
        if match:
            found.append((int(match.group(1)), file))
    if not found:
        raise ValueError(f"--resume {str(out)!r}: no checkpoints/rl_model_<N>_steps.zip to resume from")
    steps, file = max(found)
    return file, steps


def _initialize_from(model: BaseAlgorithm, env: VecNormalize, source: str | Path) -> None:
    """Fine-tuning: copy a saved agent's network weights and observation statistics into a fresh model."""
    from agents.saved import load_agent

    agent = load_agent(source)
    if not isinstance(model, algo_class(agent.config["algo"])):
        raise ValueError(
            f"--init-from {str(source)!r} is a {agent.config['algo']} agent; this run trains "
            f"{type(model).__name__.lower()}"
        )
    if agent.model.observation_space.shape != env.observation_space.shape:
        raise ValueError(
            f"--init-from {str(source)!r}: its observation has shape "
            f"{agent.model.observation_space.shape}, this run's {env.observation_space.shape}; "
            "initialise from an agent of the same mode"
        )
    model.set_parameters(str(agent.path), exact_match=False, device=model.device)
    if agent.vecnormalize is not None:
        env.obs_rms = agent.vecnormalize.obs_rms.copy()


def build_model(config: dict[str, Any], out: Path, resume: bool) -> tuple[BaseAlgorithm, VecNormalize]:
    """The training env and model: fresh (zero-initialised actor in residual mode, or the weights of
    ``config["init_from"]`` when given) or from the latest checkpoint."""
    run, seed = config["run"], config["seed"]
    (out / "monitor").mkdir(parents=True, exist_ok=True)
    steps = 0
    if resume:
        checkpoint, steps = _latest_checkpoint(out)
    # A resumed run draws new episodes: seeding with the run's seed again would replay its first ones.
    if run.vec_env == "native":
        venv = make_native_env(config, run.n_envs, seed + steps)
    else:
        venv = make_vec_env(config, run.n_envs, seed + steps, monitor_dir=str(out / "monitor"))
    teacher = run.teacher_coef
    if teacher > 0 and (config["algo"] != "ppo" or not config.get("init_from") or resume):
        raise ValueError(
            f"[run] teacher_coef={teacher} pulls PPO toward the policy it starts from: it needs --algo "
            "ppo and --init-from AGENT_DIR, and a run that does not --resume"
        )
    if not resume:
        env = normalize(venv, config, training=True)
        model = make_model(
            config["algo"],
            env,
            config["hyperparams"],
            config["policy_kwargs"],
            seed,
            config["device"],
            str(out / "tb"),
            cls=TeacherRegularizedPPO if teacher > 0 else None,
        )
        if config.get("init_from"):
            _initialize_from(model, env, config["init_from"])
            log_std = config["policy_kwargs"].get("log_std_init")
            if log_std is not None and hasattr(model.policy, "log_std"):
                # The exploration noise is this run's: a student distilled to a few thousandths of the teacher's
                # action is drowned by the noise it was built with.
                with torch.no_grad():
                    model.policy.log_std.fill_(float(log_std))
            if teacher > 0:
                model.set_teacher(teacher, run.teacher_decay_steps)
                env.obs_rms = FrozenRunningMeanStd.of(env.obs_rms)
        elif config["mode"] == "residual" and run.zero_init:
            zero_init_actor(model)
        return model, env
    stats = out / "checkpoints" / f"rl_model_vecnormalize_{steps}_steps.pkl"
    env = VecNormalize.load(str(stats), venv) if stats.is_file() else normalize(venv, config, training=True)
    env.training = True
    model = algo_class(config["algo"]).load(
        checkpoint, env=env, device=config["device"], tensorboard_log=str(out / "tb")
    )
    buffer = out / "checkpoints" / f"rl_model_replay_buffer_{steps}_steps.pkl"
    if isinstance(model, OffPolicyAlgorithm) and buffer.is_file():
        model.load_replay_buffer(buffer)
    print(f"resuming {out} from {checkpoint.name} ({steps} steps)")
    return model, env


class SeededEvalCallback(EvalCallback):
    """EvalCallback that re-seeds its env before every evaluation, so each one runs the same held-out episodes
    whatever the number of resets the previous one made, and evaluates once before training too.

    The evaluation at step 0 makes the untrained agent a candidate for the best model: a zero-initialised residual
    agent *is* its base, so the shipped best model is never worse than the base on the evaluation episodes (the
    training's held-out seeds, not the benchmark's). A resumed run skips it (its curve already has one).
    """

    def __init__(self, *args: Any, initial: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.initial = initial

    def _on_training_start(self) -> None:
        super()._on_training_start()
        if self.initial and not self.evaluations_timesteps:
            self._on_step()  # n_calls is 0 here, a multiple of eval_freq: this evaluates now

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(EVAL_SEEDS[0])
        return super()._on_step()


def _continue_evaluations(evaluation: EvalCallback, log: Path) -> None:
    """On resume, keep the learning curve so far and the best score (EvalCallback starts both afresh)."""
    if not log.is_file():
        return
    data = np.load(log)
    evaluation.evaluations_timesteps = [int(t) for t in data["timesteps"]]
    evaluation.evaluations_results = [list(r) for r in data["results"]]
    evaluation.evaluations_length = [list(n) for n in data["ep_lengths"]]
    if len(data["results"]):
        evaluation.best_mean_reward = float(np.max(np.mean(data["results"], axis=1)))


def eval_seeds(config: dict[str, Any]) -> tuple[int, ...]:
    """The training evaluation's seeds: ``eval_episodes`` seeds from 10000 on (the benchmark's are 20000 on)."""
    return tuple(range(EVAL_SEEDS[0], EVAL_SEEDS[0] + config["run"].eval_episodes))


def baseline_levels(config: dict[str, Any], names: Sequence[str] = ("adrc-mpc", "feedforward")) -> dict[str, float]:
    """The baselines' mean return on the training evaluation's episodes (same seeds, conditions, env and control
    period), the levels a learning curve is drawn against."""
    from stable_baselines3.common.evaluation import evaluate_policy

    from baselines.policies import make_baseline

    seeds = eval_seeds(config)
    levels = {}
    for name in names:
        means = []
        for condition in evaluation_configs(config):
            venv = make_native_env({**condition, "mode": "command"}, len(seeds), seeds[0], training=False)
            policy = make_baseline(name, venv.venv.vector_env)
            mean, _ = evaluate_policy(policy, venv, n_eval_episodes=len(seeds), deterministic=True)
            means.append(float(mean))
            venv.close()
        levels[name] = float(np.mean(means))
    return levels


def callbacks(config: dict[str, Any], out: Path, total: int, resume: bool = False) -> CallbackList:
    """Progress bar, evaluation on the evaluation seeds (best model kept) and checkpoints."""
    run = config["run"]
    n_envs = run.n_envs
    eval_env = normalize(make_eval_env(config, eval_seeds(config)), config, training=False)
    evaluation = SeededEvalCallback(
        eval_env,
        n_eval_episodes=run.eval_episodes * len(evaluation_configs(config)),
        eval_freq=max(1, run.eval_freq // n_envs),
        best_model_save_path=str(out),
        log_path=str(out / "eval"),
        deterministic=True,
        verbose=0,
        callback_on_new_best=SaveVecNormalizeCallback(out / "best_vecnormalize.pkl"),
    )
    if resume:
        evaluation.initial = False
        _continue_evaluations(evaluation, out / "eval" / "evaluations.npz")
    checkpoint = CheckpointCallback(
        save_freq=max(1, run.checkpoint_freq // n_envs),
        save_path=str(out / "checkpoints"),
        save_vecnormalize=True,
        save_replay_buffer=config["algo"] != "ppo",
    )
    extra: list[BaseCallback] = []
    warmup = run.critic_warmup_steps
    if warmup > 0:
        extra.append(CriticWarmupCallback(warmup))
    return CallbackList([TqdmCallback(total), evaluation, checkpoint, *extra])


def train(
    config: dict[str, Any],
    out: str | Path,
    resume: bool = False,
    final_eval: bool = True,
    progress: bool = True,
    final_suite: Sequence[Any] | None = None,
    summary: bool = True,
) -> Path:
    """Train one agent and save everything in ``out``.

    :param config: a resolved configuration (:func:`resolve_config`, or :func:`agents.config.load_config` plus
        ``seed`` and ``device``).
    :param out: the run directory.
    :param resume: continue from the latest checkpoint in ``out``.
    :param final_eval: benchmark the final agent on the default suite into ``out/final_eval``.
    :param progress: show the progress bar.
    :param final_suite: the final benchmark's suite (:class:`agents.benchmark.SuiteItem` list); None: the default.
    :param summary: print a short summary when done (steps, wall time, steps/s, evaluation, where the model is).
    :return: the run directory.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # the machine is shared: one core per training process
    if config["algo"] in DISTILL_ALGOS:
        from agents.distill import train_distilled

        config = {**config, "command_line": sys.argv}
        train_distilled(config, out, progress=progress)
        from agents.saved import read_run_config

        return _finish(read_run_config(out / "config.json"), out, final_eval, final_suite, summary)
    model, env = build_model(config, out, resume)
    total = config["run"].timesteps
    config = {**config, "versions": _versions(), "command_line": sys.argv}
    _write_json(out / "config.json", config)
    (out / "eval").mkdir(parents=True, exist_ok=True)
    if not (out / "eval" / "baselines.json").is_file():
        _write_json(
            out / "eval" / "baselines.json", {"seeds": list(eval_seeds(config)), "mean_return": baseline_levels(config)}
        )
    cbs = callbacks(config, out, total, resume)
    if not progress:
        cbs.callbacks.pop(0)
    start, steps0 = time.perf_counter(), model.num_timesteps
    model.learn(
        total_timesteps=max(0, total - model.num_timesteps),
        callback=cbs,
        reset_num_timesteps=not resume,
        tb_log_name=f"{config['algo']}-{config['mode']}",
    )
    wall = time.perf_counter() - start
    model.save(out / "model.zip")
    env.save(str(out / "vecnormalize.pkl"))
    previous = config.get("training", {})
    config["training"] = {
        "timesteps": int(model.num_timesteps),
        "wall_time_s": round(wall + previous.get("wall_time_s", 0.0), 1),
        "steps_per_s": round((model.num_timesteps - steps0) / max(wall, 1e-9), 1),
        "resumed": resume,
    }
    evaluation = next((c for c in cbs.callbacks if isinstance(c, EvalCallback)), None)
    if evaluation is not None and evaluation.evaluations_results:
        config["training"]["last_eval_mean_return"] = float(np.mean(evaluation.evaluations_results[-1]))
        config["training"]["best_eval_mean_return"] = float(evaluation.best_mean_reward)
    _write_json(out / "config.json", config)
    return _finish(config, out, final_eval, final_suite, summary)


def _finish(
    config: dict[str, Any], out: Path, final_eval: bool, final_suite: Sequence[Any] | None, summary: bool
) -> Path:
    """The final benchmark and the summary of a finished run."""
    if final_eval:
        from agents.benchmark import default_suite, run_benchmark

        run_benchmark(
            [str(out)], final_suite if final_suite is not None else default_suite(), out / "final_eval", figures=False
        )
    if summary:
        print(training_summary(config, out, final_eval), flush=True)
    return out


def training_summary(config: dict[str, Any], out: Path, final_eval: bool) -> str:
    """What ``wmr-train`` prints at the end: steps, wall time, steps/s, the evaluation, the baselines' level on
    the same episodes, and where everything is."""
    t = config["training"]
    lines = [
        f"wmr-train: {config['algo']} {config['mode']}"
        + (f" over {config['run'].base}" if config["mode"] == "residual" else "")
        + f", seed {config.get('seed')}: {t['timesteps']} env steps in {t['wall_time_s']:.1f} s "
        f"({t['steps_per_s']:,.0f} steps/s)"
    ]
    if "last_eval_mean_return" in t:
        levels = ""
        file = out / "eval" / "baselines.json"
        if file.is_file():
            data = json.loads(file.read_text())["mean_return"]
            levels = " (" + ", ".join(f"{k} {v:.4g}" for k, v in data.items()) + " on the same episodes)"
        conditions = len(config["run"].eval_conditions)
        under = f" under each of {conditions} conditions" if conditions else ""
        episodes = config["distill"]["eval_episodes"] if "distill" in config else config["run"].eval_episodes
        lines.append(
            f"  evaluation on {episodes} evaluation seeds{under} (from {EVAL_SEEDS[0]}, "
            f"not the benchmark's held-out ones): last mean return {t['last_eval_mean_return']:.4g}, best "
            f"{t['best_eval_mean_return']:.4g}{levels}"
        )
    lines.append(f"  model: {out / 'model.zip'} (best: {out / 'best_model.zip'}), config: {out / 'config.json'}")
    if final_eval:
        lines.append(f"  final benchmark: {out / 'final_eval' / 'summary.md'}")
    lines.append(f"  TensorBoard: tensorboard --logdir {out / 'tb'}")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr-train",
        description=__doc__.split("\n\n")[0],
        epilog="See agents/train.py's docstring for the run directory and --resume.",
    )
    p.add_argument("--algo", choices=ALGOS, default="ppo", help="the SB3 algorithm (default: ppo)")
    p.add_argument("--mode", choices=MODES, default="residual", help="command or residual (default: residual)")
    p.add_argument(
        "--base",
        help=f"residual mode's base policy: one of {list(BASELINES)} or a saved agent's directory "
        "(default: the config's)",
    )
    p.add_argument("--residual-scale", type=float, help="factor on the agent's residual, in (0, 2]")
    p.add_argument(
        "--residual-gate",
        type=float,
        help="residual mode: the residual is scaled by min(1, (e/GATE)^2), e the position error [m]; 0: off",
    )
    p.add_argument(
        "--residual-penalty", type=float, help="residual mode: weight of |residual|^2 in the training reward"
    )
    p.add_argument(
        "--vec-env",
        choices=VEC_ENVS,
        help="native (the native vector env, default) or dummy (SB3's DummyVecEnv of single envs)",
    )
    p.add_argument("--scenario", help="training scenario (default: the config's, 'random')")
    p.add_argument("--disturbance", choices=DISTURBANCE_CHOICES, help="training disturbance (default: 'random')")
    p.add_argument("--control-dt", type=float, help="the training env's control period [s]")
    p.add_argument("--timesteps", type=int, help="total env steps (default: the config's)")
    p.add_argument("--n-envs", type=int, help="number of training envs")
    p.add_argument("--eval-freq", type=int, help="env steps between evaluations")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--config", help="a TOML config file instead of agents/configs/<algo>-<mode>.toml")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--out", help="the run directory (default: runs/<algo>-<mode>)")
    p.add_argument(
        "--init-from",
        metavar="AGENT_DIR",
        help="fine-tune: start from a saved agent's weights and observation statistics (same mode and "
        "network), with this run's hyperparameters",
    )
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its latest checkpoint")
    p.add_argument("--no-final-eval", action="store_true", help="skip the final benchmark of the agent")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


#: Flags a resumed run cannot honour, with their defaults.
_RESUME_IGNORES = {
    "algo": "ppo",
    "mode": "residual",
    "base": None,
    "residual_scale": None,
    "residual_gate": None,
    "residual_penalty": None,
    "vec_env": None,
    "scenario": None,
    "disturbance": None,
    "control_dt": None,
    "n_envs": None,
    "eval_freq": None,
    "seed": 0,
    "config": None,
    "out": None,
    "init_from": None,
}


def main(argv: Sequence[str] | None = None) -> None:
    p = parser()
    args = p.parse_args(argv)
    try:
        if args.resume:
            out = Path(args.resume)
            if not (out / "config.json").is_file():
                p.error(f"argument --resume: {str(out)!r} is not a run directory (no config.json)")
            # The run's config.json fixes everything but the total steps; a flag that would change it is an error,
            # not something to drop silently.
            ignored = [
                f"--{name.replace('_', '-')}"
                for name, default in _RESUME_IGNORES.items()
                if getattr(args, name) != default
            ]
            if ignored:
                p.error(
                    f"argument --resume: takes only --timesteps (and --no-progress, --no-final-eval, --device); "
                    f"the run's config.json fixes {', '.join(ignored)}"
                )
            from agents.saved import read_run_config

            config = read_run_config(out / "config.json")
            if config.get("algo") in DISTILL_ALGOS:
                p.error(
                    f"argument --resume: {str(out)!r} is a {config['algo']} run, which does not resume; train it again"
                )
        else:
            config = resolve_config(args)
            out = Path(args.out or f"runs/{args.algo}-{args.mode}")
        if args.timesteps is not None and args.timesteps < 1:
            p.error(f"argument --timesteps: must be >= 1, got {args.timesteps}")
        if args.resume and args.timesteps is not None:
            config["run"] = dataclasses.replace(config["run"], timesteps=args.timesteps)
        if args.scenario is not None:
            from wmr_gym.references import SCENARIOS

            if args.scenario not in SCENARIOS:
                p.error(f"argument --scenario: invalid choice {args.scenario!r} (choose from {list(SCENARIOS)})")
        train(config, out, resume=bool(args.resume), final_eval=not args.no_final_eval, progress=not args.no_progress)
    except ValueError as exc:
        p.error(str(exc))


if __name__ == "__main__":
    main()
