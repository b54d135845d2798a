"""The envs an agent trains and is evaluated on: the WMRTrack env, in residual mode wrapped over its base, then
monitored, vectorized and normalized.

By default (``[run] vec_env = "native"``) a run's envs are the native vector env behind SB3's ``VecEnv``
(:mod:`agents.vec_adapter`), its base acting on the whole batch (:class:`agents.residual.VecResidualWrapper`), and
``VecMonitor`` on top; ``vec_env = "dummy"`` builds SB3's ``DummyVecEnv`` of monitored single envs instead.
"""

from __future__ import annotations

import inspect
import itertools
from typing import Any, Iterable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecMonitor, VecNormalize

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from agents.config import MODES, RunConfig
from agents.residual import ResidualWrapper, VecResidualWrapper
from agents.vec_adapter import make_native_vec_env
from wmr_gym.rules import ROBUSTNESS_FIELDS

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


def residual_kwargs(run: RunConfig, training: bool = True) -> dict[str, Any]:
    """The residual wrapper's settings of a ``[run]`` table (no penalty outside training)."""
    return {
        "residual_scale": run.residual_scale,
        "residual_gate": run.residual_gate,
        "residual_penalty": run.residual_penalty if training else 0.0,
    }


def make_env(
    mode: str,
    env_kwargs: dict[str, Any],
    base: str = "adrc-mpc",
    residual_scale: float = 0.25,
    residual_gate: float = 0.0,
    residual_penalty: float = 0.0,
) -> gym.Env:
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
        env = ResidualWrapper(
            env,
            base=base,
            residual_scale=residual_scale,
            residual_gate=residual_gate,
            residual_penalty=residual_penalty,
        )
    return env


def make_native_env(
    config: dict[str, Any], n_envs: int, seed: int, training: bool = True, monitor: bool = True
) -> VecEnv:
    """``n_envs`` robots of a run configuration in the native vector env (SB3 ``VecEnv``), wrapped in
    :class:`VecResidualWrapper` in residual mode and in ``VecMonitor``; seeded ``seed + i``.

    :param training: False for evaluation envs (no residual penalty in the reward).
    :param monitor: wrap in ``VecMonitor``.
    """
    run = config["run"]
    venv: VecEnv = make_native_vec_env(n_envs, **config["env"])
    if config["mode"] == "residual":
        venv = VecResidualWrapper(venv, base=run.base, base_kwargs=run.base_kwargs, **residual_kwargs(run, training))
    if monitor:
        venv = VecMonitor(venv)
    venv.seed(seed)
    return venv


class ConcatVecEnv(VecEnvWrapper):
    """Several VecEnvs of the same spaces side by side as one: env ``i`` of the whole is env ``i - offset`` of the
    part it falls in. The training's evaluation runs one part per evaluation condition (``[run]
    eval_conditions``), so the best model is chosen on all of them at once.

    It is a ``VecEnvWrapper`` of its first part, so that SB3's ``sync_envs_normalization``, which walks the training
    and evaluation envs' wrappers side by side, passes through it as through the training env's residual wrapper;
    every ``VecEnv`` method is its own, over all parts.

    :param parts: the VecEnvs, with observations and actions of the same shapes and dtypes; the whole has the first
        part's spaces (the bounds of the observation may differ with the condition: the velocity bounds follow the
        robot).
    :raises ValueError: no parts, or parts whose shapes or dtypes differ.
    """

    def __init__(self, parts: list[VecEnv]) -> None:
        if not parts:
            raise ValueError("ConcatVecEnv needs at least one VecEnv")
        first = parts[0]
        for part in parts[1:]:
            for name in ("observation_space", "action_space"):
                a, b = getattr(part, name), getattr(first, name)
                if a.shape != b.shape or a.dtype != b.dtype:
                    raise ValueError(
                        f"ConcatVecEnv's parts must have {name}s of the same shape and dtype, got "
                        f"{a.shape} {a.dtype} beside {b.shape} {b.dtype}"
                    )
        self.parts = parts
        self._bounds = np.cumsum([0] + [p.num_envs for p in parts])
        self.venv = first
        VecEnv.__init__(self, int(self._bounds[-1]), first.observation_space, first.action_space)
        self.class_attributes = dict(inspect.getmembers(self.__class__))

    def _wanted(self, indices: Any) -> list[int]:
        """``indices`` as a list of env indices in ``[0, num_envs)``, negatives counted from the end.

        :raises IndexError: an index outside ``[-num_envs, num_envs)``, naming it.
        """
        wanted = []
        for i in self._get_indices(indices):
            i = int(i)
            if not -self.num_envs <= i < self.num_envs:
                raise IndexError(f"indices: env index {i} is out of range for {self.num_envs} envs")
            wanted.append(i % self.num_envs)
        return wanted

    def _split(self, indices: Any) -> list[tuple[VecEnv, list[int], list[int]]]:
        """(part, its env indices, the positions in ``indices`` they came from) for each part touched."""
        out = []
        wanted = self._wanted(indices)
        for k, part in enumerate(self.parts):
            lo, hi = int(self._bounds[k]), int(self._bounds[k + 1])
            positions = [j for j, i in enumerate(wanted) if lo <= i < hi]
            if positions:
                out.append((part, [wanted[j] - lo for j in positions], positions))
        return out

    def _gather(self, indices: Any, call: Any) -> list[Any]:
        wanted = self._wanted(indices)
        result: list[Any] = [None] * len(wanted)
        for part, local, positions in self._split(indices):
            for j, value in zip(positions, call(part, local)):
                result[j] = value
        return result

    def reset(self) -> np.ndarray:
        obs = np.concatenate([p.reset() for p in self.parts])
        self.reset_infos = [info for p in self.parts for info in p.reset_infos]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        for k, part in enumerate(self.parts):
            part.step_async(actions[self._bounds[k] : self._bounds[k + 1]])

    def step_wait(self) -> Any:
        results = [p.step_wait() for p in self.parts]
        obs, rewards, dones, infos = zip(*results)
        self.reset_infos = [info for p in self.parts for info in p.reset_infos]
        return (
            np.concatenate(obs),
            np.concatenate(rewards),
            np.concatenate(dones),
            [info for part in infos for info in part],
        )

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        # A dict is every env's; a list is per env, sliced by part.
        for k, part in enumerate(self.parts):
            part.set_options(options[self._bounds[k] : self._bounds[k + 1]] if isinstance(options, list) else options)

    render = VecEnv.render  # tiles get_images() of every part

    def has_attr(self, attr_name: str) -> bool:
        return all(part.has_attr(attr_name) for part in self.parts)

    def seed(self, seed: int | None = None) -> list[int | None]:
        # Every part from the same seed (drawn once, as SB3 draws it, if None): each condition runs the same
        # references, a paired comparison.
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        return [s for p in self.parts for s in (p.seed(seed) or [seed] * p.num_envs)]

    def close(self) -> None:
        for part in self.parts:
            part.close()

    def get_images(self) -> Any:
        return [image for part in self.parts for image in part.get_images()]

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return self._gather(indices, lambda part, local: part.get_attr(attr_name, local))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for part, local, _ in self._split(indices):
            part.set_attr(attr_name, value, local)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return self._gather(
            indices, lambda part, local: part.env_method(method_name, *method_args, indices=local, **method_kwargs)
        )

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return self._gather(indices, lambda part, local: part.env_is_wrapped(wrapper_class, local))


def make_vec_env(
    config: dict[str, Any],
    n_envs: int,
    seed: int,
    eval_seeds: Iterable[int] | None = None,
    monitor_dir: str | None = None,
) -> VecEnv:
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
            env = make_env(config["mode"], config["env"], run.base, **residual_kwargs(run, training))
            if eval_seeds is not None:
                env = CycleSeeds(env, eval_seeds)
            return Monitor(env, filename=None if monitor_dir is None else f"{monitor_dir}/{i}")

        return make

    venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    venv.seed(seed)
    return venv


def evaluation_configs(config: dict[str, Any]) -> list[dict[str, Any]]:
    """The run configuration of each evaluation condition of ``[run] eval_conditions``: ``[env]`` without its
    robustness conditions, then the condition's; the configuration as it is where there are none."""
    conditions = config["run"].eval_conditions
    if not conditions:
        return [config]
    env = {k: v for k, v in config["env"].items() if k not in ROBUSTNESS_FIELDS}
    return [{**config, "env": {**env, **condition}} for condition in conditions]


def make_eval_env(config: dict[str, Any], seeds: Iterable[int]) -> VecEnv:
    """The training's evaluation env, no residual penalty, for each evaluation condition (:func:`evaluation_configs`)
    on the same ``seeds``, the conditions side by side in a :class:`ConcatVecEnv`, in ``VecMonitor``.

    On the native path (``[run] vec_env = "native"``) one robot per seed and condition, so an evaluation of
    ``len(seeds)`` episodes a condition runs one episode on each robot; on the ``dummy`` path one env per condition
    cycling through the seeds.
    """
    seeds = list(seeds)
    if config["run"].vec_env == "native":
        parts = [
            make_native_env(c, len(seeds), seeds[0], training=False, monitor=False) for c in evaluation_configs(config)
        ]
        venv: VecEnv = VecMonitor(parts[0] if len(parts) == 1 else ConcatVecEnv(parts))
    else:  # each part's envs are Monitor-wrapped already
        parts = [make_vec_env(c, 1, seeds[0], eval_seeds=seeds) for c in evaluation_configs(config)]
        venv = parts[0] if len(parts) == 1 else ConcatVecEnv(parts)
    venv.seed(seeds[0])
    return venv


def normalize(venv: VecEnv, config: dict[str, Any], training: bool) -> VecNormalize:
    """Wrap ``venv`` in ``VecNormalize`` as the configuration says; evaluation envs never normalize rewards."""
    run = config["run"]
    return VecNormalize(
        venv,
        training=training,
        norm_obs=run.normalize_obs,
        norm_reward=run.normalize_reward and training,
        gamma=config["hyperparams"].get("gamma", 0.99),
    )
