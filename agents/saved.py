"""Saved agents: load a run or model directory and act on a plain WMRTrack env like a baseline.

A directory holds ``config.json`` (the resolved run configuration: mode, base, residual scale, env kwargs, seed),
the model (``model.zip``; a training run also has ``best_model.zip``) and, when the observation was normalized,
the ``VecNormalize`` statistics beside it (``vecnormalize.pkl``, ``best_vecnormalize.pkl``).

:class:`AgentPolicy` composes everything a step needs (base policy, observation augmentation, normalization,
the model, the residual sum) behind SB3's ``predict``, so :func:`baselines.rollout.rollout` runs it on the same
plain env as the baselines and times the whole control step, base solve included.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

from agents.algos import algo_class
from agents.config import run_from_saved
from agents.residual import augment_observation, combine_actions, make_base, residual_gate
from baselines.terminal_controller import FeedForwardPolicy

WHICH = ("best", "final")
#: How :class:`AgentPolicy` runs the model: its numpy forward pass, or SB3's ``predict``.
BACKENDS = ("numpy", "sb3")


@dataclass
class SavedAgent:
    """A loaded agent.

    :param name: a display name (the directory's name).
    :param model: the SB3 model.
    :param config: the resolved run configuration.
    :param vecnormalize: the observation statistics, or None when the run did not normalize observations.
    :param path: the model file.
    """

    name: str
    model: BaseAlgorithm
    config: dict[str, Any]
    vecnormalize: VecNormalize | None
    path: Path

    @property
    def mode(self) -> str:
        return self.config["mode"]

    def build(self, env: gym.Env, backend: str = "numpy") -> AgentPolicy:
        """A policy acting on ``env`` (in residual mode with its own base policy built for ``env``); ``backend``
        as :class:`AgentPolicy`'s."""
        return AgentPolicy(self, env, backend)


def _model_files(directory: Path, which: str) -> tuple[Path, Path]:
    if which not in WHICH:
        raise ValueError(f"which={which!r} is not known; valid choices: {list(WHICH)}")
    order = [("best_model.zip", "best_vecnormalize.pkl"), ("model.zip", "vecnormalize.pkl")]
    if which == "final":
        order.reverse()
    for model, stats in order:
        if (directory / model).is_file():
            return directory / model, directory / stats
    raise ValueError(
        f"{str(directory)!r} has no model.zip or best_model.zip; pass a run directory written by "
        "wmr-train or a model directory under agents/models/"
    )


def load_agent(path: str | Path, which: str = "best", device: str = "cpu") -> SavedAgent:
    """Load a saved agent.

    :param path: a run directory (``wmr-train --out``), a shipped model directory, or a model ``.zip`` inside one.
    :param which: ``best`` (the EvalCallback's best model, where there is one) or ``final``.
    :param device: torch device.
    :raises ValueError: the path is not a saved agent, lacks its ``config.json`` or normalization statistics, or
        one of its files is unreadable (naming the file).
    """
    # These networks are small: one thread is faster than several, and the machine is shared.
    torch.set_num_threads(1)
    path = Path(path)
    if path.is_file() and path.suffix == ".zip":
        directory, model_file = path.parent, path
        stats = directory / ("best_vecnormalize.pkl" if path.name.startswith("best") else "vecnormalize.pkl")
    elif path.is_dir():
        directory = path
        model_file, stats = _model_files(directory, which)
    else:
        raise ValueError(f"agent path {str(path)!r} does not exist; give a run or model directory, or a model .zip")
    config_file = directory / "config.json"
    if not config_file.is_file():
        raise ValueError(
            f"{str(directory)!r} has no config.json; it is needed to rebuild the agent's env "
            "(mode, base, residual scale, env kwargs)"
        )
    config = read_run_config(config_file)
    cls = algo_class(config["algo"])
    try:
        model = cls.load(model_file, device=device)
    except Exception as exc:  # noqa: BLE001  (a damaged zip fails in zipfile, torch or pickle alike: name the file)
        raise ValueError(
            f"{str(model_file)!r} cannot be loaded as a {cls.__name__} model "
            f"({type(exc).__name__}: {_one_line(exc)}); copy it again from the run"
        ) from None
    vecnormalize = None
    if config["run"].normalize_obs:
        if not stats.is_file():
            raise ValueError(
                f"{str(directory)!r} trained with normalized observations but has no {stats.name}; "
                "copy the VecNormalize statistics saved beside the model"
            )
        try:
            with open(stats, "rb") as f:
                vecnormalize = pickle.load(f)
        except Exception as exc:  # noqa: BLE001  (truncated or foreign pickles raise anything)
            raise ValueError(
                f"{str(stats)!r} is not readable VecNormalize statistics ({type(exc).__name__}: "
                f"{_one_line(exc)}); copy them again from the run"
            ) from None
        if not isinstance(vecnormalize, VecNormalize):
            raise ValueError(f"{str(stats)!r} holds a {type(vecnormalize).__name__}, not VecNormalize statistics")
        vecnormalize.training = False
        # VecNormalize.load sets these through set_venv; statistics read without an env lack them, and pickling
        # them again (a policy sent to a worker process, vecnormalize.save) deletes all three.
        for name, value in (("venv", None), ("class_attributes", {}), ("returns", np.zeros(1))):
            if name not in vars(vecnormalize):
                setattr(vecnormalize, name, value)
    return SavedAgent(name=directory.name, model=model, config=config, vecnormalize=vecnormalize, path=model_file)


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())[:300] or "no message"


def read_run_config(config_file: Path) -> dict[str, Any]:
    """A saved agent's ``config.json``: a JSON object with ``algo`` (a known algorithm), ``mode`` and a ``run``
    table.

    :raises ValueError: naming the file, where it is unreadable, not JSON or lacks what rebuilding the agent needs.
    """
    try:
        config = json.loads(config_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"{str(config_file)!r} is not a readable run configuration ({type(exc).__name__}: "
            f"{_one_line(exc)}); it is the config.json wmr-train wrote beside the model"
        ) from None
    if not isinstance(config, dict):
        raise ValueError(
            f"{str(config_file)!r} holds a JSON {type(config).__name__}, not a run configuration "
            "(an object with algo, mode and run)"
        )
    missing = [key for key in ("algo", "mode", "run") if key not in config]
    if missing:
        raise ValueError(
            f"{str(config_file)!r} lacks {', '.join(missing)}: not a run configuration written by wmr-train"
        )
    if not isinstance(config["run"], dict):
        raise ValueError(f"{str(config_file)!r}: run must be an object, got {config['run']!r}")
    try:
        algo_class(config["algo"])
        config["run"] = run_from_saved(config["run"])
    except ValueError as exc:
        raise ValueError(f"{str(config_file)!r}: {exc}") from None
    return config


class AgentPolicy:
    """A saved agent acting on a plain WMRTrack env, behind SB3's ``predict`` (single observations or batches).

    In residual mode each call runs the base on the observation, appends its action, normalizes, asks the model
    for the residual and returns ``clip(base + scale * residual, -1, 1)``. ``clips`` counts the steps since
    :meth:`reset` whose sum was clipped; ``last_stats`` is the base's (so MPC fallbacks are counted).

    The model's deterministic action comes from its numpy forward pass (:class:`agents.export.NumpyActor`, equal
    to SB3's ``predict`` to float32 rounding and a tenth of its time or less; a single observation's is one
    compiled call where numba is installed, :mod:`agents.fused`); ``backend="sb3"``, a stochastic
    ``predict`` (``deterministic=False``) or a policy the export does not know go through SB3's ``predict``.

    :param agent: the loaded agent.
    :param env: the env it will act on (the base is built from it).
    :param backend: ``"numpy"`` (default) or ``"sb3"``.
    :raises ValueError: an unknown backend.
    """

    def __init__(self, agent: SavedAgent, env: gym.Env, backend: str = "numpy") -> None:
        from agents.export import NumpyActor

        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r} is not known; valid choices: {list(BACKENDS)}")
        self.agent = agent
        self.actor: NumpyActor | None = None
        if backend == "numpy":
            try:
                self.actor = NumpyActor.from_agent(agent)
            except ValueError:
                self.actor = None  # a policy of another shape: SB3's predict serves it
        run = agent.config["run"]
        self.residual = agent.mode == "residual"
        self.base = make_base(run.base, env) if self.residual else None
        self.residual_scale = run.residual_scale
        self.residual_gate = run.residual_gate
        self.layout = env.unwrapped.observation_layout
        self.clips = 0
        # The reference's feed-forward as a base is a few float operations (FeedForwardPolicy's, for one
        # observation): a distilled student's step is then the network's alone.
        self._feedforward = isinstance(self.base, FeedForwardPolicy)
        self._one_input = np.empty(self.layout.size + 2, np.float32)
        self._size = self.layout.size  # a property: computed on each read, which a control step pays for
        self._v_r = self.layout.reference_velocity.start

    @property
    def last_stats(self) -> Any:
        return getattr(self.base, "last_stats", None)

    def reset(self, n_envs: int | None = None) -> None:
        """Start an episode: forget the base's warm starts (and set its number of envs, if given, as the
        baselines' ``reset`` does), zero the clip count."""
        if self.base is not None and hasattr(self.base, "reset"):
            if n_envs is None:
                self.base.reset()
            else:
                self.base.reset(n_envs)
        self.clips = 0

    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        vn = self.agent.vecnormalize
        return obs if vn is None else vn.normalize_obs(obs).astype(np.float32)

    def _model_action(self, obs: np.ndarray, state: Any, episode_start: Any, deterministic: bool) -> tuple[Any, Any]:
        if self.actor is not None and deterministic:
            return self.actor(obs), state
        return self.agent.model.predict(self._normalize(obs), state, episode_start, deterministic)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict`` on the plain env's observation(s); returns the env's normalized action(s)."""
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim == 1 and self.actor is not None and deterministic and obs.shape[0] == self._size:
            return self._predict_one(obs, episode_start), state
        if not self.residual:
            action, state = self._model_action(obs, state, episode_start, deterministic)
            return np.clip(action, -1.0, 1.0).astype(np.float32), state
        base_action, _ = self.base.predict(obs, episode_start=episode_start, deterministic=True)
        residual, state = self._model_action(augment_observation(obs, base_action), state, episode_start, deterministic)
        gate = residual_gate(obs, self.layout, self.residual_gate)
        action, clipped = combine_actions(base_action, residual, self.residual_scale, gate)
        self.clips += int(np.sum(clipped))
        return action, state

    def _predict_one(self, obs: np.ndarray, episode_start: Any) -> np.ndarray:
        """One observation through the numpy actor, the arithmetic of :meth:`predict` on Python floats (the
        same rules: the feed-forward projected onto the diamond, the gate, the residual clipped, then the sum)."""
        assert self.actor is not None
        if not self.residual:
            return self.actor.one(obs)
        x = self._one_input  # the residual's observation: the env's, then the base's action
        n = self._size
        x[:n] = obs
        if self._feedforward:
            x[n], x[n + 1] = self.base.action_floats(float(obs[self._v_r]), float(obs[self._v_r + 1]))
        else:
            x[n:] = self.base.predict(obs, episode_start=episode_start, deterministic=True)[0]
        base = x[n:].tolist()  # the base's action as float32 gives it, as the batched path's
        residual = self.actor.one(x)
        g = 1.0
        if self.residual_gate > 0.0:
            e0 = self.layout.tracking_error.start
            x_e, y_e = float(obs[e0]), float(obs[e0 + 1])
            g = min(1.0, (x_e * x_e + y_e * y_e) / (self.residual_gate * self.residual_gate))
        k = self.residual_scale * g
        r = residual.tolist()
        a1 = base[0] + k * r[0]
        a2 = base[1] + k * r[1]
        if abs(a1) > 1.0 or abs(a2) > 1.0:
            self.clips += 1
        return np.array((min(1.0, max(-1.0, a1)), min(1.0, max(-1.0, a2))), dtype=np.float32)
