"""ADRC+MPC with a pose filter: the stronger model-based reference under ``observation_noise``.

With pose noise the observed tracking error (2)-(3) jumps by the noise every step, and the plain MPC plans from each
jump as though it were the robot's true error. :class:`FilteredMPCPolicy` keeps an estimate of the error and
updates it every step the way a steady-state Kalman filter does on each component:

- **predict**: the last estimate moved one control step by kinematics (1), the robot at its measured velocity and
  the reference at its own (:func:`baselines.delay_compensation.predict_observation`, one step);
- **correct**: ``e <- e + K (z - e)`` with ``z`` the observed error (the heading's gap wrapped to ``(-pi, pi]``)
  and ``K`` the steady-state gain of a random walk with ``process_noise`` per step under measurement noise of the
  env's ``observation_noise`` standard deviations (:func:`steady_state_gain`), as a control engineer would take
  them from the sensor's data sheet.

The MPC plans from the estimate. Without pose noise ``K = 1`` and the policy is the plain MPC, action for action.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from baselines.delay_compensation import predict_observation
from baselines.terminal_controller import check_episode_start, check_normalized_actions
from wmr_gym.model import RobotParams, velocity_to_diamond, wrap_angle
from wmr_gym.observation import ObservationLayout

#: The estimate's prediction error per control step, [m] on ``x_e``, ``y_e`` and [rad] on ``theta_e``: five times
#: what the velocity's change within a 10 ms step moves the robot at the ADRC servo's peak acceleration
#: (about 3.5 m/s^2 on the paper's robot, so 0.2 mm), for the disturbance and the measured velocity's own noise.
PROCESS_NOISE = 1e-3


def steady_state_gain(measurement_std: float, process_std: float) -> float:
    """The steady-state Kalman gain of a scalar random walk ``x' = x + w``, ``z = x + n`` (``w``, ``n`` Gaussian of
    standard deviations ``process_std``, ``measurement_std``): ``K = P / (P + r)``, ``P = (q + sqrt(q^2 + 4 q r))
    / 2`` the predicted variance, ``q``, ``r`` the variances. 1 without measurement noise."""
    if measurement_std <= 0.0:
        return 1.0
    q, r = process_std**2, measurement_std**2
    p = (q + math.sqrt(q * q + 4.0 * q * r)) / 2.0
    return p / (p + r)


def env_pose_noise(env: Any) -> np.ndarray:
    """The standard deviations ``(x, y, theta)`` of an env's ``observation_noise`` (zeros without noise)."""
    noise = getattr(getattr(env, "settings", None), "observation_noise", None)
    return np.zeros(3) if noise is None else np.asarray(noise, dtype=float)[:3]


class FilteredMPCPolicy:
    """ADRC+MPC planning from the filtered tracking error.

    :param mpc: the MPC (:class:`baselines.mpc.ADRCMPCPolicy`).
    :param pose_noise: the measurement's standard deviations ``(x [m], y [m], theta [rad])``; ``x_e`` and ``y_e``
        take the larger of the first two (the heading's noise adds ``|e| sigma_theta`` to them, small near the
        reference).
    :param robot: the nominal robot (the diamond, ``d`` of (1)).
    :param layout: the env's observation layout.
    :param control_dt: the control period ``h`` [s].
    :param process_noise: the prediction's error per step (:data:`PROCESS_NOISE`).
    """

    def __init__(
        self,
        mpc: Any,
        pose_noise: Any,
        robot: RobotParams,
        layout: ObservationLayout,
        control_dt: float,
        process_noise: float = PROCESS_NOISE,
    ) -> None:
        noise = np.asarray(pose_noise, dtype=float).reshape(-1)
        if noise.shape != (3,) or not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise ValueError(f"pose_noise must be 3 standard deviations >= 0 (x, y, theta), got {pose_noise!r}")
        if not (math.isfinite(process_noise) and process_noise > 0):
            raise ValueError(f"process_noise must be a finite number > 0 [m, rad per step], got {process_noise!r}")
        self.mpc, self.robot, self.layout, self.control_dt = mpc, robot, layout, float(control_dt)
        #: The correction's gains on ``(x_e, y_e, theta_e)``; all 1 (no filter) without pose noise.
        self.gain = np.array(
            [
                steady_state_gain(float(max(noise[0], noise[1])), process_noise),
                steady_state_gain(float(max(noise[0], noise[1])), process_noise),
                steady_state_gain(float(noise[2]), process_noise),
            ]
        )
        self._estimate: np.ndarray | None = None  # the last filtered observation per env, (n, dim)

    @classmethod
    def from_env(cls, env: Any, process_noise: float = PROCESS_NOISE, **mpc_kwargs: Any) -> FilteredMPCPolicy:
        """Build for a ``WMRTrack-v0`` env (single or native vector): the MPC of :meth:`ADRCMPCPolicy.from_env`
        (``mpc_kwargs`` its settings) and the env's ``observation_noise`` on the pose."""
        from baselines.mpc import ADRCMPCPolicy

        base = check_normalized_actions(env, "FilteredMPCPolicy")
        return cls(
            ADRCMPCPolicy.from_env(env, **mpc_kwargs),
            env_pose_noise(base),
            base.robot,
            base.observation_layout,
            base.control_dt,
            process_noise,
        )

    @property
    def last_stats(self) -> Any:
        return self.mpc.last_stats

    @property
    def clips(self) -> int:
        """The policy inside's count of clipped commands (a saved agent's, under ``<agent>+aware``), else 0."""
        return int(getattr(self.mpc, "clips", 0))

    @property
    def history_needed(self) -> int:
        """What the policy inside needs of the observation's ``command_history`` (the filter needs none)."""
        return int(getattr(self.mpc, "history_needed", 0))

    def reset(self, n_envs: int | None = None) -> None:
        """Forget the MPC's warm starts and the estimates (the next observation starts them)."""
        self.mpc.reset(n_envs)
        self._estimate = None

    def filtered(self, observation: Any, episode_start: Any = None) -> np.ndarray:
        """The observation with its tracking and heading errors replaced by the filter's estimate (float64, the
        shape of ``observation``); advances the filter by one step."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = np.atleast_2d(obs)
        n = len(batch)
        starts = check_episode_start(episode_start, n)
        new_batch = self._estimate is None or len(self._estimate) != n
        last = batch.copy() if new_batch or self._estimate is None else self._estimate
        fresh = np.full(n, new_batch) if starts is None else starts | new_batch
        layout = self.layout
        e0, h0, v0 = layout.tracking_error.start, layout.heading_error.start, layout.velocity.start
        moving = np.column_stack(velocity_to_diamond(last[:, v0], last[:, v0 + 1], self.robot))
        prior = predict_observation(last, moving[:, None, :], self.robot, layout, self.control_dt)
        x_e = prior[:, e0] + self.gain[0] * (batch[:, e0] - prior[:, e0])
        y_e = prior[:, e0 + 1] + self.gain[1] * (batch[:, e0 + 1] - prior[:, e0 + 1])
        theta_prior = np.arctan2(prior[:, h0], prior[:, h0 + 1])
        gap = wrap_angle(np.arctan2(batch[:, h0], batch[:, h0 + 1]) - theta_prior)
        theta_e = wrap_angle(theta_prior + self.gain[2] * gap)
        out = batch.copy()
        out[:, e0], out[:, e0 + 1] = x_e, y_e
        out[:, h0], out[:, h0 + 1] = np.sin(theta_e), np.cos(theta_e)
        out[fresh] = batch[fresh]
        self._estimate = out.copy()  # the caller's copy may be changed; the filter's state may not
        return out[0] if single else out

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``, one observation or a batch: the MPC's command for the filtered observation."""
        if np.all(self.gain == 1.0):
            plain: tuple[np.ndarray, Any] = self.mpc.predict(observation, state, episode_start, deterministic)
            return plain
        estimate = self.filtered(observation, episode_start)
        action: tuple[np.ndarray, Any] = self.mpc.predict(estimate, state, episode_start, deterministic)
        return action
