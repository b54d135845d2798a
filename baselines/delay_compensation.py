"""ADRC+MPC with delay compensation: the stronger model-based reference under ``action_delay``.

With a delay of ``k`` control steps the command chosen now acts from ``t + k h`` on, and the ``k`` commands chosen
before it are still in flight. The plain MPC plans from the error it observes now, as though its command acted at
once. :class:`DelayCompensatedMPCPolicy` knows the commands in flight (it issued them) and the delay (the system's,
as a control engineer would measure it: the env's ``action_delay``), so it predicts the observation at ``t + k h``
(:func:`predict_observation`: the robot and the reference stepped ``k`` times by kinematics (1), the robot with the
commands in flight, the reference with its previewed velocities) and lets the MPC plan from there: a Smith
predictor on the MPC's own model. At ``action_delay = 0`` it is the plain MPC, action for action.

Where the observation carries the commands given (the env's ``command_history >= action_delay``), the commands
in flight are read from it rather than from the policy's memory: they are then the ones the robot was given even
where another controller drove (a DAgger student, whose states this policy labels) or the policy restarted
mid-episode.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from baselines.mpc_problem import interpolation_matrix
from baselines.terminal_controller import check_episode_start, check_normalized_actions
from wmr_gym.model import RobotParams, diamond_to_velocity, pose_step, tracking_error, wrap_angle
from wmr_gym.observation import ObservationLayout


@functools.lru_cache(maxsize=64)
def _preview_maps(preview_steps: int, preview_dt: float, k: int, control_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The linear maps from the observation's reference velocities (now and the preview's ``N`` points) to their
    values at the ``k`` mid-steps ahead and on the preview's grid ``k h`` later (held after its end)."""
    grid = np.arange(preview_steps + 1) * preview_dt
    mid = interpolation_matrix(grid, (np.arange(k) + 0.5) * control_dt)
    ahead = interpolation_matrix(grid, k * control_dt + grid)
    return mid, ahead


def _reference_velocities(obs: np.ndarray, layout: ObservationLayout) -> np.ndarray:
    """``(v_r, w_r)`` now and at the preview's points, ``(n, N + 1, 2)``."""
    return obs[:, layout.reference_velocity.start : layout.preview.stop].reshape(len(obs), -1, 2)


def predict_observation(
    observation: Any, commands: Any, robot: RobotParams, layout: ObservationLayout, control_dt: float
) -> np.ndarray:
    """The observation ``k = len(commands)`` control steps ahead, if the robot follows ``commands`` exactly.

    The robot starts at the origin of its own frame and the reference at the observed error ``(x_e, y_e,
    theta_e)`` (the error is the reference's pose in the robot's frame); each step both move by the exact
    zero-order-hold step of (1) (:func:`wmr_gym.model.pose_step`), the robot with the step's command (normalized,
    mapped onto the diamond), the reference with its previewed velocity at mid-step; the error (2)-(3) is read at
    the end (:func:`wmr_gym.model.tracking_error`). The reference velocities now and in the preview are those
    ``k h`` later (interpolated); the measured velocity is the last command's, as an ideal servo would give.

    :param observation: one observation ``(dim,)`` or a batch ``(n, dim)``.
    :param commands: the commands in flight, oldest first: ``(k, 2)`` or ``(n, k, 2)`` in the normalized square.
    :return: float64 observation(s) of the same shape; the input itself (as float64) when ``k = 0``.
    """
    obs = np.asarray(observation, dtype=np.float64)
    single = obs.ndim == 1
    obs = np.atleast_2d(obs)
    cmd = np.asarray(commands, dtype=np.float64)
    if single or cmd.ndim == 2:
        cmd = cmd.reshape(1, -1, 2) if single else np.broadcast_to(cmd, (len(obs), *cmd.shape))
    k = cmd.shape[1]
    if k == 0:
        return obs[0].copy() if single else obs.copy()
    h0 = layout.heading_error.start
    e0 = layout.tracking_error.start
    xr, yr = obs[:, e0].copy(), obs[:, e0 + 1].copy()
    thr = np.arctan2(obs[:, h0], obs[:, h0 + 1])
    x = np.zeros(len(obs))
    y = np.zeros(len(obs))
    th = np.zeros(len(obs))
    to_mid, to_ahead = _preview_maps(layout.preview_steps, layout.preview_dt, k, control_dt)
    reference = _reference_velocities(obs, layout)
    mid = np.matmul(to_mid, reference)
    for i in range(k):
        v_c, w_c = diamond_to_velocity(cmd[:, i, 0], cmd[:, i, 1], robot)
        x, y, th = pose_step(x, y, th, v_c, w_c, control_dt, robot.d)
        xr, yr, thr = pose_step(xr, yr, thr, mid[:, i, 0], mid[:, i, 1], control_dt, robot.d)
    x_e, y_e, theta_e = tracking_error(x, y, th, xr, yr, thr)
    theta_e = wrap_angle(theta_e)
    out = obs.copy()
    out[:, e0], out[:, e0 + 1] = x_e, y_e
    out[:, h0], out[:, h0 + 1] = np.sin(theta_e), np.cos(theta_e)
    out[:, layout.velocity] = np.column_stack(diamond_to_velocity(cmd[:, -1, 0], cmd[:, -1, 1], robot))
    ahead = np.matmul(to_ahead, reference)
    out[:, layout.reference_velocity] = ahead[:, 0]
    out[:, layout.preview] = ahead[:, 1:].reshape(len(obs), -1)
    return out[0] if single else out


def env_action_delay(env: Any) -> int:
    """An env's ``action_delay`` [control steps] (0 for an env without the option)."""
    return int(getattr(getattr(env, "settings", None), "action_delay", 0) or 0)


class DelayCompensatedMPCPolicy:
    """ADRC+MPC planning from the observation predicted ``delay`` steps ahead through its commands in flight.

    :param mpc: the MPC (:class:`baselines.mpc.ADRCMPCPolicy`), whose warm starts follow the predicted states.
    :param delay: the command delay ``k`` [control steps].
    :param robot: the nominal robot (the diamond, ``d`` of (1)).
    :param layout: the env's observation layout.
    :param control_dt: the control period ``h`` [s].
    """

    def __init__(self, mpc: Any, delay: int, robot: RobotParams, layout: ObservationLayout, control_dt: float) -> None:
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
            raise ValueError(f"delay must be a whole number of control steps >= 0, got {delay!r}")
        self.mpc, self.delay = mpc, int(delay)
        self.robot, self.layout, self.control_dt = robot, layout, float(control_dt)
        #: The commands in flight per env, oldest first: ``(n_envs, delay, 2)``; the stop command at a start.
        self.commands_in_flight = np.zeros((0, self.delay, 2))

    @classmethod
    def from_env(cls, env: Any, **mpc_kwargs: Any) -> DelayCompensatedMPCPolicy:
        """Build for a ``WMRTrack-v0`` env (single or native vector): the MPC of :meth:`ADRCMPCPolicy.from_env`
        (``mpc_kwargs`` its settings) and the env's ``action_delay``."""
        from baselines.mpc import ADRCMPCPolicy

        base = check_normalized_actions(env, "DelayCompensatedMPCPolicy")
        return cls(
            ADRCMPCPolicy.from_env(env, **mpc_kwargs),
            env_action_delay(base),
            base.robot,
            base.observation_layout,
            base.control_dt,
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
        """The ``command_history`` an observation needs for this policy to label states another controller drove
        into (its own memory of the commands in flight is of its own commands)."""
        return max(self.delay, int(getattr(self.mpc, "history_needed", 0)))

    def reset(self, n_envs: int | None = None) -> None:
        """Forget the MPC's warm starts and the commands in flight (a new episode starts with the stop command)."""
        self.mpc.reset(n_envs)
        count = len(self.commands_in_flight) if n_envs is None else n_envs
        self.commands_in_flight = np.zeros((count, self.delay, 2))

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``, one observation or a batch: the MPC's command for the predicted observation."""
        if self.delay == 0:
            plain: tuple[np.ndarray, Any] = self.mpc.predict(observation, state, episode_start, deterministic)
            return plain
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = np.atleast_2d(obs)
        n = len(batch)
        starts = check_episode_start(episode_start, n)
        if self.layout.command_history >= self.delay:
            given = batch[:, self.layout.commands].reshape(n, -1, 2)
            self.commands_in_flight = given[:, given.shape[1] - self.delay :].astype(np.float64)
        else:
            if len(self.commands_in_flight) != n:
                self.commands_in_flight = np.zeros((n, self.delay, 2))
            if starts is not None and starts.any():
                self.commands_in_flight[starts] = 0.0
        ahead = predict_observation(batch, self.commands_in_flight, self.robot, self.layout, self.control_dt)
        action, state = self.mpc.predict(ahead[0] if single else ahead, state, episode_start, deterministic)
        self.commands_in_flight = np.concatenate(
            [self.commands_in_flight[:, 1:], np.asarray(action, dtype=np.float64).reshape(n, 1, 2)], axis=1
        )
        return action, state
