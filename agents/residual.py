"""Residual mode: the agent learns a correction added to a base policy's command (the residual MDP of Silver et
al. 2018, "Residual Policy Learning", and Johannink et al. 2019, "Residual Reinforcement Learning for Robot
Control").

Every control step the base policy (the paper's ADRC+MPC by default, the terminal controller (28) as the cheap
base) acts on the env's observation ``o``. The agent sees ``[o, a_base]`` and outputs ``a in [-1, 1]^2``; the env
receives ``clip(a_base + scale * a, -1, 1)`` in the env's normalized square, which maps exactly onto the diamond
(25), so no command ever leaves it.

Observation of the wrapped env: the env's observation (``env.observation_layout``) followed by 2 entries, the
base action ``(s1, s2)`` in ``[-1, 1]^2`` (indices ``layout.size`` and ``layout.size + 1``; see
:data:`BASE_ACTION_FIELDS`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from baselines.policies import BASELINES, make_baseline

#: Names of the two entries the residual wrapper appends to the env's observation.
BASE_ACTION_FIELDS = ("base_s1", "base_s2")


#: Base policies by name: the baselines of :mod:`baselines.policies`.
BASES = BASELINES


def make_base(name: str, env: gym.Env, **kwargs: Any) -> Any:
    """Build the base policy ``name`` for ``env`` (see :func:`baselines.policies.make_baseline`).

    :raises ValueError: unknown name.
    """
    if name not in BASES:
        raise ValueError(f"base={name!r} is not known; valid choices: {list(BASES)}")
    return make_baseline(name, env, **kwargs)


def check_residual_scale(scale: Any) -> float:
    """:raises ValueError: unless ``scale`` is a finite number in ``(0, 2]`` (2 spans the whole square)."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)) \
            or not np.isfinite(scale) or not 0.0 < scale <= 2.0:
        raise ValueError(f"residual_scale must be a number in (0, 2], got {scale!r}")
    return float(scale)


def combine_actions(base_action: Any, residual: Any, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The command the env receives: ``clip(base + scale * clip(residual, -1, 1), -1, 1)`` in the normalized square.

    Works on one action ``(2,)`` or a batch ``(n, 2)``.

    :param base_action: the base policy's action(s) in ``[-1, 1]^2``.
    :param residual: the agent's action(s); clipped to ``[-1, 1]`` first, as the agent's action space says.
    :param scale: the residual scale.
    :return: ``(action, clipped)``: float32 action(s) in ``[-1, 1]^2``, and per action whether the sum was clipped.
    """
    base = np.asarray(base_action, dtype=np.float64)
    res = np.clip(np.asarray(residual, dtype=np.float64), -1.0, 1.0)
    total = base + scale * res
    clipped = np.any(np.abs(total) > 1.0, axis=-1)
    # Clip in float64, then cast: float32 of a value in [-1, 1] stays in [-1, 1].
    return np.clip(total, -1.0, 1.0).astype(np.float32), clipped


def augment_observation(observation: Any, base_action: Any) -> np.ndarray:
    """``[observation, base_action]`` on the last axis, float32 (one observation or a batch)."""
    obs = np.asarray(observation, dtype=np.float32)
    base = np.asarray(base_action, dtype=np.float32).reshape(obs.shape[:-1] + (2,))
    return np.concatenate([obs, base], axis=-1)


class ResidualWrapper(gym.Wrapper):
    """A WMRTrack env whose action is a residual over ``base``'s command.

    ``step``'s info gains ``base_action`` (the base's action this step), ``residual`` (the increment
    ``scale * a`` added to it, before the clip), ``applied_action`` (what the env received) and ``residual_clipped``
    (whether the sum left ``[-1, 1]^2`` and was clipped). ``reset``'s info has ``base_action`` for the first
    observation. The base's action for the returned observation is always the observation's last two entries.

    :param env: a WMRTrack env with ``action_mode="normalized"``.
    :param base: a policy with SB3's ``predict`` (and optionally ``reset()``), or a name of :data:`BASES`.
    :param residual_scale: the factor on the agent's action, in ``(0, 2]``.
    :raises ValueError: wrong action mode, or a bad scale or base name.
    """

    def __init__(self, env: gym.Env, base: Any = "adrc-mpc", residual_scale: float = 0.25) -> None:
        super().__init__(env)
        if getattr(env.unwrapped, "action_mode", "normalized") != "normalized":
            raise ValueError("ResidualWrapper needs the env's action_mode='normalized' (the residual is added in the "
                             "normalized square); make the env without action_mode='velocity'")
        self.base = make_base(base, env) if isinstance(base, str) else base
        if not hasattr(self.base, "predict"):
            raise ValueError(f"base must be a policy with SB3's predict or one of {list(BASES)}, got {base!r}")
        self.base_name = base if isinstance(base, str) else type(base).__name__
        self.residual_scale = check_residual_scale(residual_scale)
        inner = env.observation_space
        self.observation_space = spaces.Box(
            np.concatenate([inner.low, -np.ones(2, np.float32)]).astype(np.float32),
            np.concatenate([inner.high, np.ones(2, np.float32)]).astype(np.float32), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._base_action = np.zeros(2, np.float32)

    def _base_act(self, observation: np.ndarray, episode_start: bool) -> np.ndarray:
        action, _ = self.base.predict(observation, episode_start=np.array([episode_start]), deterministic=True)
        self._base_action = np.asarray(action, dtype=np.float32).reshape(2)
        return self._base_action

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        if hasattr(self.base, "reset") and callable(self.base.reset):
            self.base.reset()
        base_action = self._base_act(obs, True)
        info["base_action"] = base_action.copy()
        return augment_observation(obs, base_action), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        residual = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0) * self.residual_scale
        applied, clipped = combine_actions(self._base_action, np.asarray(action).reshape(2), self.residual_scale)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        info["applied_action"] = applied
        info["residual"] = residual
        info["residual_clipped"] = bool(clipped)
        info["base_action"] = self._base_action.copy()
        # The base acts on the final observation too: SB3 bootstraps a truncated episode from it.
        base_action = self._base_act(obs, False)
        return augment_observation(obs, base_action), reward, terminated, truncated, info
