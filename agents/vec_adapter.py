"""SB3 on the native vector env: an adapter from a Gymnasium ``VectorEnv`` to SB3's ``VecEnv``.

SB3 resets an ended env inside ``step`` and reports the ended episode's last observation as
``infos[i]["terminal_observation"]`` (and truncation as ``infos[i]["TimeLimit.truncated"]``), which is
Gymnasium's ``SAME_STEP`` autoreset: the adapter builds the vector env in that mode and translates its info
dict of arrays into SB3's list of per-env dicts.

It follows SB3's ``VecEnv`` contract as ``DummyVecEnv`` does (tested against it): ``seed(s)`` sets the seeds
``s + i`` of the next ``reset()`` and ``seed(None)`` draws ``s`` from numpy's global generator, as SB3 does;
``set_options`` takes one dict or one per env for the next ``reset()`` (the vector env resets every env with one
dict, so per-env dicts must be equal); ``reset_infos`` holds each env's reset info after ``reset()`` and after an
autoreset inside ``step``.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn

#: Keys of the env's info copied into SB3's per-env infos by default (SB3 itself needs none of them; the
#: episode statistics come from VecMonitor).
DEFAULT_INFO_KEYS: tuple[str, ...] = ()


class GymnasiumVecEnvAdapter(VecEnv):
    """A Gymnasium ``VectorEnv`` (``SAME_STEP`` autoreset) behind SB3's ``VecEnv`` interface.

    :param vector_env: the vector env; must be in ``SAME_STEP`` autoreset mode (:func:`make_native_vec_env`
        builds one).
    :param info_keys: env info keys to copy into each step's per-env info dicts (default none: translating them
        costs time on every step, and training does not read them).
    """

    def __init__(self, vector_env: gym.vector.VectorEnv, info_keys: Iterable[str] = DEFAULT_INFO_KEYS) -> None:
        mode = vector_env.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"vector_env must use autoreset_mode=SAME_STEP (SB3 resets within step), got {mode!r}; "
                "build it with agents.vec_adapter.make_native_vec_env"
            )
        self.vector_env = vector_env
        self.info_keys = tuple(info_keys)
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, vector_env.single_action_space)
        self._actions: np.ndarray | None = None

    def _shared_options(self) -> dict[str, Any] | None:
        options = self._options
        if all(o == options[0] for o in options[1:]):
            return dict(options[0]) or None
        raise ValueError(
            "set_options: the native vector env resets all its envs with one options dict; got "
            f"different dicts per env ({options!r:.200})"
        )

    def _per_env_info(self, info: dict[str, Any], i: int) -> dict[str, Any]:
        out = {}
        for key, values in info.items():
            if key.startswith("_") or key in ("final_obs", "final_info"):
                continue
            mask = info.get(f"_{key}")
            if mask is None or mask[i]:
                out[key] = values[i]
        return out

    def reset(self) -> VecEnvObs:
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        obs, info = self.vector_env.reset(seed=seeds, options=self._shared_options())
        self.reset_infos = [self._per_env_info(info, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        obs, rewards, terminated, truncated, info = self.vector_env.step(self._actions)
        self._actions = None
        dones = np.logical_or(terminated, truncated)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key in self.info_keys:
            values, mask = info.get(key), info.get(f"_{key}")
            if values is None:
                continue
            for i in range(self.num_envs):
                if mask is None or mask[i]:
                    infos[i][key] = values[i]
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            # SAME_STEP: the step's info of an ended env is its reset's.
            self.reset_infos[i] = self._per_env_info(info, i)
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.vector_env.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = getattr(self.vector_env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(
            f"the native vector env steps its {self.num_envs} envs as one; attributes are shared "
            f"and read-only here (tried to set {attr_name!r})"
        )

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        result = getattr(self.vector_env, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.vector_env.render()
        return list(frames) if frames is not None else [None] * self.num_envs


def make_native_vec_env(num_envs: int, info_keys: Iterable[str] = DEFAULT_INFO_KEYS, **env_kwargs: Any) -> VecEnv:
    """``WMRTrack-v0`` as ``num_envs`` robots in one native vector env, wrapped for SB3.

    :param num_envs: number of robots.
    :param info_keys: env info keys to pass through to SB3's infos.
    :param env_kwargs: the single env's keyword arguments.
    """
    import wmr_gym  # noqa: F401  (registers WMRTrack-v0)

    vector_env = gym.make_vec(
        "WMRTrack-v0",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.SAME_STEP,
        **env_kwargs,
    )
    return GymnasiumVecEnvAdapter(vector_env, info_keys)
