"""Run any policy on any WMRTrack env for an episode and record what happened.

Shared by the baselines and the agents, so every policy is measured by the same code. Imports neither SB3 nor
torch: a policy is anything with SB3's ``predict(observation, state=None, episode_start=None,
deterministic=True) -> (action, state)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import gymnasium as gym
import numpy as np


class Policy(Protocol):
    """SB3's ``predict`` signature; ``baselines`` policies and SB3 models both have it."""

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]: ...


@dataclass
class Trajectory:
    """One episode, in physical units. State-like arrays have ``n + 1`` rows (the reset, then every control
    step); step-like arrays have ``n`` rows (what was decided or paid during step ``k``).

    :param t: ``(n+1,)`` time [s].
    :param pose: ``(n+1, 3)`` robot pose ``(x, y, theta)``.
    :param reference_pose: ``(n+1, 3)`` reference pose ``q_r``.
    :param tracking_error: ``(n+1, 3)`` ``q_e = (x_e, y_e, theta_e)`` of (2)-(3), ``theta_e`` wrapped.
    :param velocity: ``(n+1, 2)`` measured ``(v, w)``.
    :param wheel_torques: ``(n+1, 2)`` ``(tau_l, tau_r)`` of the last inner step.
    :param disturbance: ``(n+1, 2)`` true ``varpi``.
    :param disturbance_estimate: ``(n+1, 2)`` the ESO's ``z2`` (NaN without the ADRC servo).
    :param command: ``(n, 2)`` ``u_c = (v_c, w_c)`` applied during each step.
    :param constraint_value: ``(n,)`` ``|v_c|/a + |w_c|/b``.
    :param reward: ``(n,)`` rewards.
    :param compute_time: ``(n,)`` wall time of each ``predict`` call [s].
    :param fallback: ``(n,)`` whether the policy fell back to its safe law (``False`` for policies without one).
    :param solver_iterations: ``(n,)`` solver iterations (-1 where the policy reports none).
    :param terminated: whether the episode ended by termination (not truncation).
    :param predictions: per step, the MPC's plan ``{"times", "states", "commands"}`` (predicted error states and
        commands over the horizon), when recorded (``record_predictions=True``).
    """

    t: np.ndarray
    pose: np.ndarray
    reference_pose: np.ndarray
    tracking_error: np.ndarray
    velocity: np.ndarray
    wheel_torques: np.ndarray
    disturbance: np.ndarray
    disturbance_estimate: np.ndarray
    command: np.ndarray
    constraint_value: np.ndarray
    reward: np.ndarray
    compute_time: np.ndarray
    fallback: np.ndarray
    solver_iterations: np.ndarray
    terminated: bool
    scenario: str = ""
    policy: str = ""
    seed: int | None = None
    control_dt: float = 0.01
    predictions: list[Any] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return len(self.reward)

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.reward))


_STATE_KEYS = ("pose", "reference_pose", "tracking_error", "velocity", "wheel_torques", "disturbance")


def _step_stats(policy: Any, with_prediction: bool) -> tuple[bool, int, Any]:
    """Fallback flag, iterations and (if asked) the predicted plan of the policy's last call, where it reports
    them in ``last_stats`` (one entry per env, as :class:`~baselines.mpc.ADRCMPCPolicy` does)."""
    stats = getattr(policy, "last_stats", None)
    if isinstance(stats, (list, tuple)):
        stats = stats[0] if stats else None
    if stats is None:
        return False, -1, None
    iterations = getattr(stats, "iterations", -1)
    prediction = None
    if with_prediction and hasattr(stats, "states"):
        prediction = {"times": stats.times, "states": stats.states, "commands": stats.commands}
    return bool(getattr(stats, "fallback", False)), int(-1 if iterations is None else iterations), prediction


def rollout(
    policy: Policy,
    env: gym.Env,
    seed: int | None = None,
    deterministic: bool = True,
    record_predictions: bool = False,
    policy_name: str | None = None,
    max_steps: int | None = None,
    on_step: Callable[[], Any] | None = None,
) -> Trajectory:
    """Run ``policy`` on ``env`` for one episode from ``env.reset(seed=seed)``.

    :param policy: any object with SB3's ``predict``; a ``reset()`` method, where it has one, is called first.
    :param env: a WMRTrack env (single, not vectorized), wrapped or not.
    :param seed: the reset's seed.
    :param deterministic: passed to ``predict``.
    :param record_predictions: keep the policy's predicted trajectory of every step (MPC policies).
    :param policy_name: the name recorded in the trajectory (default: the policy's class name).
    :param max_steps: stop after this many steps even if the episode goes on.
    :param on_step: called after every step (a progress bar's ``update``, for example).
    :return: the recorded :class:`Trajectory`.
    """
    if not hasattr(policy, "predict"):
        raise ValueError(
            f"policy must have SB3's predict(observation, state, episode_start, deterministic); "
            f"got {type(policy).__name__}"
        )
    if getattr(env, "num_envs", 1) != 1 or isinstance(env, gym.vector.VectorEnv):
        raise ValueError("rollout takes one env, not a vector env; loop over seeds or use evaluate_policy")
    if hasattr(policy, "reset") and callable(policy.reset):
        policy.reset()
    obs, info = env.reset(seed=seed)
    states = {k: [info[k]] for k in _STATE_KEYS}
    t = [info["t"]]
    estimate = [info.get("disturbance_estimate", np.full(2, np.nan))]
    steps: dict[str, list[Any]] = {
        k: [] for k in ("command", "constraint_value", "reward", "compute_time", "fallback", "solver_iterations")
    }
    predictions: list[Any] = []
    policy_state, episode_start = None, np.ones(1, dtype=bool)
    terminated = truncated = False
    while not (terminated or truncated):
        start = time.perf_counter()
        action, policy_state = policy.predict(
            obs, state=policy_state, episode_start=episode_start, deterministic=deterministic
        )
        steps["compute_time"].append(time.perf_counter() - start)
        episode_start = np.zeros(1, dtype=bool)
        fallback, iterations, prediction = _step_stats(policy, record_predictions)
        obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32).reshape(2))
        steps["fallback"].append(fallback)
        steps["solver_iterations"].append(iterations)
        if record_predictions:
            predictions.append(prediction)
        steps["command"].append(info["command"])
        steps["constraint_value"].append(info["constraint_value"])
        steps["reward"].append(reward)
        for k in _STATE_KEYS:
            states[k].append(info[k])
        t.append(info["t"])
        estimate.append(info.get("disturbance_estimate", np.full(2, np.nan)))
        if on_step is not None:
            on_step()
        if max_steps is not None and len(t) > max_steps:
            break
    base = env.unwrapped
    return Trajectory(
        t=np.asarray(t),
        **{k: np.asarray(v) for k, v in states.items()},
        disturbance_estimate=np.asarray(estimate),
        command=np.asarray(steps["command"]).reshape(-1, 2),
        constraint_value=np.asarray(steps["constraint_value"], dtype=float),
        reward=np.asarray(steps["reward"], dtype=float),
        compute_time=np.asarray(steps["compute_time"]),
        fallback=np.asarray(steps["fallback"], dtype=bool),
        solver_iterations=np.asarray(steps["solver_iterations"], dtype=int),
        terminated=bool(terminated),
        scenario=getattr(getattr(base, "scenario", None), "name", ""),
        policy=policy_name or type(policy).__name__,
        seed=seed,
        control_dt=float(getattr(base, "control_dt", 0.01)),
        predictions=predictions,
    )
