"""The envs an agent trains and is evaluated on: the WMRTrack env, in residual mode wrapped over its base, then
monitored, vectorized and normalized.

By default (``[run] vec_env = "native"``) a run's envs are the native vector env behind SB3's ``VecEnv``
(:mod:`agents.vec_adapter`), its base acting on the whole batch (:class:`agents.residual.VecResidualWrapper`), and
``VecMonitor`` on top; ``vec_env = "dummy"`` builds SB3's ``DummyVecEnv`` of monitored single envs instead.
"""

from __future__ import annotations

import itertools
from typing import Any, Iterable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor, VecNormalize

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from agents.config import MODES
from agents.residual import ResidualWrapper, VecResidualWrapper
from agents.vec_adapter import make_native_vec_env

#: Seeds of the held-out random references the training's EvalCallback uses; the benchmark's are
#: :data:`agents.benchmark.HELD_OUT_SEEDS`. Training episodes come from the streams of seeds ``seed .. seed + n_envs``.
EVAL_SEEDS = tuple(range(10_000, 10_006))


class CycleSeeds(gym.Wrapper):
    """Reset from a fixed cycle of seeds, so every evaluation sees the same episodes.

    :param env: the env.
    :param seeds: the seeds, used in turn by each ``reset()`` without a seed.
    """

    def __init__(self, env: gym.Env, seeds: Iterable[int]) -> None:
        super().__init__(env)
        seeds = list(seeds)
        if not seeds:
            raise ValueError("CycleSeeds needs at least one seed")
        self.seeds = seeds
        self._next = itertools.cycle(seeds)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        # The cycle restarts whenever a caller seeds explicitly (VecEnv.seed): training's SeededEvalCallback seeds
        # before every evaluation, so each sees the same episodes.
        if seed is not None:
            self._next = itertools.cycle(self.seeds)
        return self.env.reset(seed=next(self._next), options=options)


def residual_kwargs(run: dict[str, Any], training: bool = True) -> dict[str, Any]:
    """The residual wrapper's settings of a ``[run]`` table (no penalty outside training)."""
    return {"residual_scale": run["residual_scale"], "residual_gate": run.get("residual_gate", 0.0),
            "residual_penalty": run.get("residual_penalty", 0.0) if training else 0.0}


def make_env(mode: str, env_kwargs: dict[str, Any], base: str = "adrc-mpc", residual_scale: float = 0.25,
             residual_gate: float = 0.0, residual_penalty: float = 0.0) -> gym.Env:
    """One env for an agent in ``mode``.

    :param mode: ``command`` (the env as it is) or ``residual`` (wrapped by :class:`ResidualWrapper`).
    :param env_kwargs: ``gym.make("WMRTrack-v0", **env_kwargs)``.
    :param base: the residual's base policy name.
    :param residual_scale: the residual's scale.
    :param residual_gate: the residual's error gate [m].
    :param residual_penalty: the residual's penalty in the reward.
    :raises ValueError: unknown mode (or a bad env kwarg, from the env).
    """
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not known; valid choices: {list(MODES)}")
    env = gym.make("WMRTrack-v0", **env_kwargs)
    if mode == "residual":
        env = ResidualWrapper(env, base=base, residual_scale=residual_scale, residual_gate=residual_gate,
                              residual_penalty=residual_penalty)
    return env


def make_native_env(config: dict[str, Any], n_envs: int, seed: int, training: bool = True,
                    monitor: bool = True) -> VecEnv:
    """``n_envs`` robots of a run configuration in the native vector env (SB3 ``VecEnv``), wrapped in
    :class:`VecResidualWrapper` in residual mode and in ``VecMonitor``; seeded ``seed + i``.

    :param training: False for evaluation envs (no residual penalty in the reward).
    """
    run = config["run"]
    venv: VecEnv = make_native_vec_env(n_envs, **config["env"])
    if config["mode"] == "residual":
        venv = VecResidualWrapper(venv, base=run["base"], base_kwargs=run.get("base_kwargs") or {},
                                  **residual_kwargs(run, training))
    if monitor:
        venv = VecMonitor(venv)
    venv.seed(seed)
    return venv


def make_vec_env(config: dict[str, Any], n_envs: int, seed: int, eval_seeds: Iterable[int] | None = None,
                 monitor_dir: str | None = None) -> VecEnv:
    """``n_envs`` monitored single envs of a run configuration in a ``DummyVecEnv`` (``[run] vec_env = "dummy"``;
    the default is :func:`make_native_env`).

    :param config: a resolved run configuration (:func:`agents.config.load_config`).
    :param n_envs: number of envs.
    :param seed: the envs are seeded ``seed + i``.
    :param eval_seeds: if given, every env resets from this fixed cycle of seeds (evaluation).
    :param monitor_dir: where Monitor writes its CSV files, or None.
    """
    run = config["run"]
    training = eval_seeds is None

    def factory(i: int):
        def make() -> gym.Env:
            env = make_env(config["mode"], config["env"], run["base"], **residual_kwargs(run, training))
            if eval_seeds is not None:
                env = CycleSeeds(env, eval_seeds)
            return Monitor(env, filename=None if monitor_dir is None else f"{monitor_dir}/{i}")
        return make

    venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    venv.seed(seed)
    return venv


def normalize(venv: VecEnv, config: dict[str, Any], training: bool) -> VecNormalize:
    """Wrap ``venv`` in ``VecNormalize`` as the configuration says; evaluation envs never normalize rewards."""
    run = config["run"]
    return VecNormalize(venv, training=training, norm_obs=bool(run["normalize_obs"]),
                        norm_reward=bool(run["normalize_reward"]) and training, gamma=config["hyperparams"].get(
                            "gamma", 0.99))
