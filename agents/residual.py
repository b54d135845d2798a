"""Residual mode: the agent learns a correction added to a base policy's command (the residual MDP of Silver et
al. 2018, "Residual Policy Learning", and Johannink et al. 2019, "Residual Reinforcement Learning for Robot
Control").

Every control step the base policy (the paper's ADRC+MPC by default, the terminal controller (28) as the cheap
base) acts on the env's observation ``o``. The agent sees ``[o, a_base]`` and outputs ``a in [-1, 1]^2``; the env
receives ``clip(a_base + scale * g(e) * a, -1, 1)`` in the env's normalized square, which maps exactly onto the
diamond (25), so no command ever leaves it.

**The gate** ``g(e) = min(1, (e / residual_gate)^2)``, ``e = ||(x_e, y_e)||`` the position error read from the
observation, makes the residual vanish where the base is good: at zero error the command *is* the base's, whatever
the network outputs, and within a few millimetres of the reference the residual is scaled down by ``1e-4`` or
more, so it cannot leave the steady offset a free residual leaves. ``residual_gate = 0`` switches the gate off
(``g = 1``). Quadratic, so the residual's contribution near the reference is of the order of the cost (26) itself.

**The penalty** ``residual_penalty * control_dt * ||scale g(e) a||^2`` is subtracted from the training reward
(not from evaluations), so a residual that does not pay for itself in tracking cost is driven to zero.

Observation of the wrapped env: the env's observation (``env.observation_layout``) followed by 2 entries, the
base action ``(s1, s2)`` in ``[-1, 1]^2`` (indices ``layout.size`` and ``layout.size + 1``; see
:data:`BASE_ACTION_FIELDS`).

Two implementations of the same rules: :class:`ResidualWrapper` (a ``gym.Wrapper`` over one env, its base acting
on one observation) and :class:`VecResidualWrapper` (an SB3 ``VecEnvWrapper`` over
:func:`agents.vec_adapter.make_native_vec_env`, its base acting on the whole batch in one ``predict``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from baselines.policies import BASELINES, make_baseline
from wmr_gym.validation import check_nonnegative, check_positive

#: Names of the two entries the residual wrapper appends to the env's observation.
BASE_ACTION_FIELDS = ("base_s1", "base_s2")


def saved_agent_dir(name: str) -> Path | None:
    """The saved agent directory ``name`` names (as given, or relative to the repository's root), or None."""
    for candidate in (Path(name), Path(__file__).resolve().parent.parent / name):
        if (candidate / "config.json").is_file():
            return candidate
    return None


def make_base(name: str, env: Any, **kwargs: Any) -> Any:
    """Build the base policy ``name`` for ``env`` (a single or a native vector env): a key of
    :data:`baselines.policies.BASELINES` (see :func:`baselines.policies.make_baseline`), or the directory of a
    saved agent (``agents/models/dagger-mpc/seed0``: a residual over a distilled student, a base a tenth of the
    MPC's cost), which acts through :class:`agents.saved.AgentPolicy` on the whole batch.

    :raises ValueError: unknown name.
    """
    if name in BASELINES:
        return make_baseline(name, env, **kwargs)
    directory = saved_agent_dir(name)
    if directory is None:
        raise ValueError(
            f"base={name!r} is not known; valid choices: {list(BASELINES)}, or a saved agent's "
            "directory (with its config.json)"
        )
    from agents.saved import load_agent

    return load_agent(directory).build(env, **kwargs)


def check_residual_scale(scale: Any) -> float:
    """:raises ValueError: unless ``scale`` is a finite number in ``(0, 2]`` (2 spans the whole square)."""
    return check_positive("residual_scale", scale, high=2.0)


def check_residual_gate(gate: Any) -> float:
    """:raises ValueError: unless ``gate`` is a finite number >= 0 (metres; 0 switches the gate off)."""
    return check_nonnegative("residual_gate", gate, high=100.0, unit="m")


def check_residual_penalty(penalty: Any) -> float:
    """:raises ValueError: unless ``penalty`` is a finite number >= 0."""
    return check_nonnegative("residual_penalty", penalty, high=1e6)


def residual_gate(observation: Any, layout: Any, gate: float) -> np.ndarray:
    """``g(e) = min(1, (e / gate)^2)`` per observation, ``e`` the position error ``||(x_e, y_e)||``; 1 everywhere
    when ``gate == 0``. Shape: the observation's leading shape (``()`` for one observation)."""
    obs = np.asarray(observation, dtype=np.float64)
    if gate <= 0.0:
        return np.ones(obs.shape[:-1])
    err = obs[..., layout.tracking_error]
    e2 = np.sum(err * err, axis=-1)
    return np.minimum(1.0, e2 / (gate * gate))


def combine_actions(base_action: Any, residual: Any, scale: float, gate: Any = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The command the env receives: ``clip(base + scale * gate * clip(residual, -1, 1), -1, 1)`` in the
    normalized square.

    Works on one action ``(2,)`` or a batch ``(n, 2)`` (``gate`` a number or one per action).

    :param base_action: the base policy's action(s) in ``[-1, 1]^2``.
    :param residual: the agent's action(s); clipped to ``[-1, 1]`` first, as the agent's action space says.
    :param scale: the residual scale.
    :param gate: the gate ``g(e)`` (:func:`residual_gate`).
    :return: ``(action, clipped)``: float32 action(s) in ``[-1, 1]^2``, and per action whether the sum was clipped.
    """
    base = np.asarray(base_action, dtype=np.float64)
    res = np.clip(np.asarray(residual, dtype=np.float64), -1.0, 1.0)
    g = np.asarray(gate, dtype=np.float64)[..., None]
    total = base + (scale * g) * res
    clipped = np.any(np.abs(total) > 1.0, axis=-1)
    # Clip in float64, then cast: float32 of a value in [-1, 1] stays in [-1, 1].
    return np.clip(total, -1.0, 1.0).astype(np.float32), clipped


def augment_observation(observation: Any, base_action: Any) -> np.ndarray:
    """``[observation, base_action]`` on the last axis, float32 (one observation or a batch)."""
    obs = np.asarray(observation, dtype=np.float32)
    base = np.asarray(base_action, dtype=np.float32).reshape(obs.shape[:-1] + (2,))
    return np.concatenate([obs, base], axis=-1)


def augmented_space(inner: spaces.Box) -> spaces.Box:
    """The residual agent's observation space: the env's, plus the base action in ``[-1, 1]^2``."""
    return spaces.Box(
        np.concatenate([inner.low, -np.ones(2, np.float32)]).astype(np.float32),
        np.concatenate([inner.high, np.ones(2, np.float32)]).astype(np.float32),
        dtype=np.float32,
    )


class ResidualWrapper(gym.Wrapper):
    """A WMRTrack env whose action is a residual over ``base``'s command.

    ``step``'s info gains ``base_action`` (the base's action this step), ``residual`` (the increment
    ``scale * g(e) * a`` added to it, before the clip), ``applied_action`` (what the env received),
    ``residual_clipped`` (whether the sum left ``[-1, 1]^2`` and was clipped) and ``env_reward`` (the env's reward
    before the residual penalty). ``reset``'s info has ``base_action`` for the first observation. The base's action
    for the returned observation is always the observation's last two entries.

    :param env: a WMRTrack env with ``action_mode="normalized"``.
    :param base: a policy with SB3's ``predict`` (and optionally ``reset()``), or a name of
        :data:`baselines.policies.BASELINES`.
    :param residual_scale: the factor on the agent's action, in ``(0, 2]``.
    :param residual_gate: the gate's error scale [m] (module docstring); 0: no gate.
    :param residual_penalty: the weight of the residual's size in the reward (module docstring); 0: none.
    :raises ValueError: wrong action mode, or a bad scale, gate, penalty or base name.
    """

    def __init__(
        self,
        env: gym.Env,
        base: Any = "adrc-mpc",
        residual_scale: float = 0.25,
        residual_gate: float = 0.0,
        residual_penalty: float = 0.0,
    ) -> None:
        super().__init__(env)
        if getattr(env.unwrapped, "action_mode", "normalized") != "normalized":
            raise ValueError(
                "ResidualWrapper needs the env's action_mode='normalized' (the residual is added in the "
                "normalized square); make the env without action_mode='velocity'"
            )
        self.base = make_base(base, env) if isinstance(base, str) else base
        if not hasattr(self.base, "predict"):
            raise ValueError(f"base must be a policy with SB3's predict or one of {list(BASELINES)}, got {base!r}")
        self.base_name = base if isinstance(base, str) else type(base).__name__
        self.residual_scale = check_residual_scale(residual_scale)
        self.residual_gate = check_residual_gate(residual_gate)
        self.residual_penalty = check_residual_penalty(residual_penalty)
        self.layout = env.unwrapped.observation_layout
        self.control_dt = float(env.unwrapped.control_dt)
        self.observation_space = augmented_space(env.observation_space)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._base_action = np.zeros(2, np.float32)
        self._gate = 1.0

    def _base_act(self, observation: np.ndarray, episode_start: bool) -> np.ndarray:
        action, _ = self.base.predict(observation, episode_start=np.array([episode_start]), deterministic=True)
        self._base_action = np.asarray(action, dtype=np.float32).reshape(2)
        self._gate = float(residual_gate(observation, self.layout, self.residual_gate))
        return self._base_action

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        if hasattr(self.base, "reset") and callable(self.base.reset):
            self.base.reset()
        base_action = self._base_act(obs, True)
        info["base_action"] = base_action.copy()
        return augment_observation(obs, base_action), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(action, dtype=np.float64).reshape(2)
        residual = np.clip(a, -1.0, 1.0) * (self.residual_scale * self._gate)
        applied, clipped = combine_actions(self._base_action, a, self.residual_scale, self._gate)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        info["env_reward"] = float(reward)
        if self.residual_penalty:
            reward = float(reward) - self.residual_penalty * self.control_dt * float(residual @ residual)
        info["applied_action"] = applied
        info["residual"] = residual
        info["residual_clipped"] = bool(clipped)
        info["base_action"] = self._base_action.copy()
        # The base acts on the final observation too: SB3 bootstraps a truncated episode from it.
        base_action = self._base_act(obs, False)
        return augment_observation(obs, base_action), reward, terminated, truncated, info


try:  # SB3 is the agents extra; the gym.Wrapper above works without it.
    from stable_baselines3.common.vec_env import VecEnvWrapper as _VecEnvWrapper
except ImportError:  # pragma: no cover - core install
    _VecEnvWrapper = object  # type: ignore[assignment,misc]


class VecResidualWrapper(_VecEnvWrapper):  # type: ignore[misc,valid-type]
    """Residual mode over a whole batch: an SB3 ``VecEnvWrapper`` over the native vector env's adapter
    (:func:`agents.vec_adapter.make_native_vec_env`), the same rules as :class:`ResidualWrapper`.

    The base acts on all ``num_envs`` observations in one ``predict`` call (the terminal controller in numpy,
    ADRC+MPC through its batch path), with ``episode_start`` set for the envs that were just reset, so an MPC base
    keeps one warm start per env. The final observation of an ended episode (``infos[i]["terminal_observation"]``,
    which SB3 bootstraps a truncated episode from) is augmented with a second base instance's action, so it does not
    disturb the batch's warm starts (for ADRC+MPC: one cold solve per ended episode).

    :param venv: an SB3 ``VecEnv`` of WMRTrack envs (``GymnasiumVecEnvAdapter``) with the normalized action.
    :param base: a base name of :data:`baselines.policies.BASELINES`, or a policy with a batch ``predict``.
    :param residual_scale: as :class:`ResidualWrapper`.
    :param residual_gate: as :class:`ResidualWrapper`.
    :param residual_penalty: as :class:`ResidualWrapper`.
    :param base_kwargs: passed to the base's ``from_env`` (e.g. ``{"batch": "map"}`` for ADRC+MPC).
    :raises ValueError: wrong action mode, or a bad scale, gate, penalty or base name.
    """

    def __init__(
        self,
        venv: Any,
        base: Any = "adrc-mpc",
        residual_scale: float = 0.25,
        residual_gate: float = 0.0,
        residual_penalty: float = 0.0,
        base_kwargs: dict[str, Any] | None = None,
    ) -> None:
        env = getattr(venv, "vector_env", None)
        if env is None:
            raise ValueError(
                "VecResidualWrapper wraps agents.vec_adapter.GymnasiumVecEnvAdapter (the native vector "
                f"env behind SB3's VecEnv), got {type(venv).__name__}"
            )
        if getattr(env, "action_mode", "normalized") != "normalized":
            raise ValueError("VecResidualWrapper needs the env's action_mode='normalized'")
        self.residual_scale = check_residual_scale(residual_scale)
        self.residual_gate = check_residual_gate(residual_gate)
        self.residual_penalty = check_residual_penalty(residual_penalty)
        kwargs = dict(base_kwargs or {})
        if isinstance(base, str):
            self.base = make_base(base, env, **kwargs)
            self._final_base = make_base(base, env) if base == "adrc-mpc" else self.base
            self.base_name = base
        else:
            if not hasattr(base, "predict"):
                raise ValueError(f"base must be a policy with SB3's predict or one of {list(BASELINES)}, got {base!r}")
            self.base, self._final_base, self.base_name = base, base, type(base).__name__
        self.layout = env.observation_layout
        self.control_dt = float(env.control_dt)
        super().__init__(
            venv,
            observation_space=augmented_space(venv.observation_space),
            action_space=spaces.Box(-1.0, 1.0, (2,), np.float32),
        )
        n = self.num_envs
        self._base_action = np.zeros((n, 2), np.float32)
        self._gate = np.ones(n)
        self._increment = np.zeros((n, 2))

    def _base_act(self, obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
        action, _ = self.base.predict(obs, episode_start=starts, deterministic=True)
        self._base_action = np.asarray(action, dtype=np.float32).reshape(self.num_envs, 2)
        self._gate = residual_gate(obs, self.layout, self.residual_gate)
        return augment_observation(obs, self._base_action)

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self.reset_infos = list(getattr(self.venv, "reset_infos", [{} for _ in range(self.num_envs)]))
        if hasattr(self.base, "reset") and callable(self.base.reset):
            self.base.reset()
        return self._base_act(obs, np.ones(self.num_envs, dtype=bool))

    def step_async(self, actions: np.ndarray) -> None:
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2), -1.0, 1.0)
        self._increment = a * (self.residual_scale * self._gate)[:, None]
        applied, _ = combine_actions(self._base_action, a, self.residual_scale, self._gate)
        self.venv.step_async(applied)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        if self.residual_penalty:
            penalty = self.residual_penalty * self.control_dt * np.sum(self._increment**2, axis=1)
            rewards = (rewards - penalty).astype(np.float32)
        for i in np.flatnonzero(dones):
            final = infos[i]["terminal_observation"]
            action, _ = self._final_base.predict(final[None, :], episode_start=np.array([True]), deterministic=True)
            infos[i]["terminal_observation"] = augment_observation(final, np.asarray(action).reshape(2))
        return self._base_act(obs, np.asarray(dones, dtype=bool)), rewards, dones, infos
