"""ADRC+MPC with a command-rate governor: the stronger model-based reference under ``torque_limit``.

The MPC plans with kinematics (1): its command may change as fast as it likes. Under a wheel torque limit the
wheels cannot follow a command that changes faster than the torque can accelerate the robot, and at a far start
the plain MPC's first commands saturate both motors for a second or more; the robot then moves in another
direction than the plan (the torque one wheel lacks skews the turn), and the plan's next steps start from there.
:class:`RateGovernedMPCPolicy` limits how far its command ``(v_c, w_c)`` moves in a control step to a share
``headroom`` of what the torque limit can accelerate the nominal robot by in that step (dynamics (7), each wheel at
its limit, the other terms zero):

    |v_c(t) - v_c(t - h)| <= headroom * (2 tau_max / (r m)) * h,
    |w_c(t) - w_c(t - h)| <= headroom * (2 L tau_max / (r (I0 - m d^2))) * h,

the rest of the torque left to the ESO's rejection of the disturbance. The torque limit is the env's
``torque_limit`` (the motors' data sheet; the smaller wheel's if they differ); the episode starts from the stop
command. Where the observation carries the commands given (the env's ``command_history``), the last one is read
from it, so the limit holds against the command the robot was given even where another controller drove (a DAgger
student). With ``move_from="velocity"`` the command moves from the measured velocity ``(v, w)`` instead: a function
of the observation alone, with no memory of past commands, which a student without the command history can learn
(its headroom of 1 was the cheapest of 0.5, 1 and 2 at 2 N m on the development references below). Without a
torque limit it is the plain MPC, action for action.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.terminal_controller import check_episode_start, check_normalized_actions
from wmr_gym.model import RobotParams, diamond_to_velocity, generalized_forces, velocity_rate, velocity_to_diamond
from wmr_gym.observation import ObservationLayout

#: The share of the torque limit's acceleration the command may ask for: half, the other half left to the
#: disturbance's rejection. Of 0.3, 0.5, 1 and 2, the cheapest at 2 N m on development references (random seeds
#: 700-702, never the benchmark's or the robustness suite's).
HEADROOM = 0.5
#: What the command moves from: the last command given, or the measured velocity; each with its default headroom
#: (moving from the velocity, 1 was the cheapest of 0.5, 1 and 2 on the same development references).
MOVE_FROM = {"command": HEADROOM, "velocity": 1.0}


def command_rate_limits(torque_limit: float, robot: RobotParams, control_dt: float, headroom: float) -> np.ndarray:
    """The largest change of ``(v_c [m/s], w_c [rad/s])`` in one control step: ``headroom`` times what both wheels
    at ``torque_limit`` accelerate the robot by in ``control_dt``, in pure translation and in pure rotation."""
    force, _ = generalized_forces(torque_limit, torque_limit, robot)
    _, moment = generalized_forces(torque_limit, -torque_limit, robot)
    linear, _ = velocity_rate(force, 0.0, 0.0, 0.0, robot)
    _, angular = velocity_rate(0.0, moment, 0.0, 0.0, robot)
    return headroom * control_dt * np.array([linear, angular], dtype=float)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def env_torque_limit(env: Any) -> float | None:
    """The smaller wheel's torque limit of an env's ``torque_limit`` [N m], or None."""
    limit = getattr(getattr(env, "settings", None), "torque_limit", None)
    return None if limit is None else float(np.min(np.asarray(limit, dtype=float)))


class RateGovernedMPCPolicy:
    """ADRC+MPC whose command changes by at most :func:`command_rate_limits` a control step.

    :param mpc: the MPC (:class:`baselines.mpc.ADRCMPCPolicy`).
    :param torque_limit: the wheels' torque limit [N m], or None (no governor: the plain MPC).
    :param robot: the nominal robot.
    :param control_dt: the control period ``h`` [s].
    :param headroom: the share of the torque's acceleration a step may ask for; None: :data:`MOVE_FROM`'s for
        ``move_from``.
    :param layout: the env's observation layout, to read the last command from (None: the policy's own memory).
    :param move_from: ``command`` or ``velocity`` (:data:`MOVE_FROM`; ``velocity`` needs ``layout``).
    """

    def __init__(
        self,
        mpc: Any,
        torque_limit: float | None,
        robot: RobotParams,
        control_dt: float,
        headroom: float | None = None,
        layout: ObservationLayout | None = None,
        move_from: str = "command",
    ) -> None:
        if torque_limit is not None and not (
            _is_number(torque_limit) and np.isfinite(torque_limit) and torque_limit > 0
        ):
            raise ValueError(f"torque_limit must be None or a finite number > 0 [N m], got {torque_limit!r}")
        if move_from not in MOVE_FROM:
            raise ValueError(f"move_from={move_from!r} is not known; valid choices: {list(MOVE_FROM)}")
        headroom = MOVE_FROM[move_from] if headroom is None else headroom
        if not (_is_number(headroom) and np.isfinite(headroom) and 0 < headroom <= 10):
            raise ValueError(f"headroom must be a number in (0, 10], got {headroom!r}")
        if move_from == "velocity" and layout is None:
            raise ValueError("move_from='velocity' reads the measured velocity from the observation: pass its layout")
        self.mpc, self.robot, self.control_dt, self.layout = mpc, robot, float(control_dt), layout
        self.move_from = move_from
        #: Largest change of ``(v_c, w_c)`` a step; None without a torque limit.
        self.rate_limits = (
            None if torque_limit is None else command_rate_limits(float(torque_limit), robot, control_dt, headroom)
        )
        self.last_command = np.zeros((0, 2))  # (n_envs, 2): (v_c, w_c) given last, per env

    @classmethod
    def from_env(
        cls, env: Any, headroom: float | None = None, move_from: str = "command", **mpc_kwargs: Any
    ) -> RateGovernedMPCPolicy:
        """Build for a ``WMRTrack-v0`` env (single or native vector): the MPC of :meth:`ADRCMPCPolicy.from_env`
        (``mpc_kwargs`` its settings) and the env's ``torque_limit``.

        :param env: the env.
        :param headroom: see the class; None: the default of ``move_from``.
        :param move_from: ``command`` or ``velocity`` (:data:`MOVE_FROM`).
        """
        from baselines.mpc import ADRCMPCPolicy

        base = check_normalized_actions(env, "RateGovernedMPCPolicy")
        return cls(
            ADRCMPCPolicy.from_env(env, **mpc_kwargs),
            env_torque_limit(base),
            base.robot,
            base.control_dt,
            headroom,
            base.observation_layout,
            move_from,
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
        into: the last command given (1), with a torque limit and ``move_from="command"``."""
        return 0 if self.rate_limits is None or self.move_from == "velocity" else 1

    def reset(self, n_envs: int | None = None) -> None:
        """Forget the MPC's warm starts; the next command starts from the stop command."""
        self.mpc.reset(n_envs)
        self.last_command = np.zeros((len(self.last_command) if n_envs is None else n_envs, 2))

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``, one observation or a batch: the MPC's command moved at most the rate limits from
        the last one."""
        action, state = self.mpc.predict(observation, state, episode_start, deterministic)
        if self.rate_limits is None:
            return action, state
        planned = np.atleast_2d(np.asarray(action, dtype=np.float64))
        n = len(planned)
        starts = check_episode_start(episode_start, n)
        if self.move_from == "velocity":
            assert self.layout is not None
            self.last_command = np.atleast_2d(np.asarray(observation, dtype=np.float64))[:, self.layout.velocity]
        elif self.layout is not None and self.layout.command_history > 0:
            given = np.atleast_2d(np.asarray(observation, dtype=np.float64))[:, self.layout.commands][:, -2:]
            self.last_command = np.column_stack(diamond_to_velocity(given[:, 0], given[:, 1], self.robot))
        else:
            if len(self.last_command) != n:
                self.last_command = np.zeros((n, 2))
            if starts is not None and starts.any():
                self.last_command[starts] = 0.0
        v, w = diamond_to_velocity(planned[:, 0], planned[:, 1], self.robot)
        step = np.clip(np.column_stack([v, w]) - self.last_command, -self.rate_limits, self.rate_limits)
        moved = self.last_command + step
        s1, s2 = velocity_to_diamond(moved[:, 0], moved[:, 1], self.robot)
        # Between two commands in the diamond, per component: a corner of that box may lie outside, and the
        # env's square clips it back; the command remembered is the one given.
        governed = np.clip(np.column_stack([s1, s2]), -1.0, 1.0).astype(np.float32)
        self.last_command = np.column_stack(diamond_to_velocity(governed[:, 0], governed[:, 1], self.robot))
        return (governed[0] if np.ndim(action) == 1 else governed), state
