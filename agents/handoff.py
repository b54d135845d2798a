"""The hand-off from the aware MPC to a learned policy (``<agent>+handoff`` in the benchmark and the robustness
suite, :data:`agents.suite.COMPENSATIONS`).

On development episodes under the realistic mix the aware MPC is ahead of every learned policy on starts farther
off than the random scenario's (1-2 % on moving references, more on stationary ones) and behind the searched
families on random's own (the What did not ship page, "Far starts and stationary references"). The hand-off runs
ADRC+MPC until the robot first comes within :data:`HANDOFF_DISTANCE` of the reference, then the learned policy
for the rest of the episode: one switch an episode, so the two never chatter at the boundary. Both sit inside
adrc-mpc-aware's compensations (:func:`baselines.policies.aware_layers`), which see one command stream and keep
their state across the switch.

The park (``<agent>+park``, :class:`ParkPolicy`) is the other way round: the learned policy drives, and ADRC+MPC
parks the robot at a reference that stands still once the robot is within :data:`PARK_DISTANCE` of it. Episode by
episode under the realistic mix, that is where a searched family loses to the aware MPC (6 % more of ADRC+MPC's
cost from within 1 m of a standing reference, about level from 2-3 m, ahead from 3 m on; the Hard conditions
page).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.terminal_controller import check_episode_start
from wmr_gym.validation import check_positive

#: Distance [m] of the tracking error (x_e, y_e) within which the learned policy takes over; fixed before any
#: episode of it was run, not tuned.
HANDOFF_DISTANCE = 1.0

#: Distance [m] of the tracking error within which ADRC+MPC parks the robot at a reference that stands still; set
#: from the development episodes of the diagnosis above (seeds 920-1039), before any episode of the park was run.
PARK_DISTANCE = 2.0

#: Reference speed [m/s, rad/s] below which a previewed reference velocity counts as standing still.
STANDING_SPEED = 1e-6


class _SwitchedPolicy:
    """What a policy that gives each robot either a learned policy's command or ADRC+MPC's shares: the counts and
    statistics it reports and the resets of both.

    :param learned: the learned policy, SB3's ``predict``.
    :param mpc: ADRC+MPC, SB3's ``predict`` and ``reset(n_envs)``.
    :param distance: the switching distance [m], ``sqrt(x_e^2 + y_e^2)`` of the observation it receives.
    :param layout: the observation's layout (:class:`wmr_gym.observation.ObservationLayout`).
    """

    def __init__(self, learned: Any, mpc: Any, distance: float, layout: Any) -> None:
        self.learned, self.layout = learned, layout
        self.distance = check_positive("distance", distance, unit="m")
        self._policies = (mpc, learned)
        self._stats: list[Any] = []

    @property
    def last_stats(self) -> list[Any]:
        """The MPC's solve statistics of the last step for the robots it commanded, None for the others (a
        fallback of a plan no robot followed is not a robot's)."""
        return self._stats

    @property
    def clips(self) -> int:
        """The learned policy's count of clipped commands (a saved agent's), else 0."""
        return int(getattr(self.learned, "clips", 0))

    @property
    def history_needed(self) -> int:
        """The ``command_history`` an observation needs for either policy."""
        return max(int(getattr(p, "history_needed", 0)) for p in self._policies)

    def _reset_policies(self, n_envs: int | None) -> None:
        self._stats = []
        for policy in self._policies:
            if hasattr(policy, "reset"):
                policy.reset(n_envs) if n_envs is not None else policy.reset()


class HandoffPolicy(_SwitchedPolicy):
    """``approach``'s command until a robot's tracking error first falls within ``distance``, ``learned``'s after,
    per robot of a batch; an episode's start hands it back to ``approach``.

    :param approach: the policy of the approach (ADRC+MPC), SB3's ``predict`` and ``reset(n_envs)``.
    :param learned: the policy after the hand-off, SB3's ``predict``.
    :param distance: the hand-off distance [m], ``sqrt(x_e^2 + y_e^2)`` of the observation it receives.
    :param layout: the observation's layout (:class:`wmr_gym.observation.ObservationLayout`).
    """

    def __init__(self, approach: Any, learned: Any, distance: float, layout: Any) -> None:
        super().__init__(learned, approach, distance, layout)
        self.approach = approach
        #: Per robot: whether the learned policy has taken over in its episode (None until the first batch).
        self.handed: np.ndarray | None = None
        # Whether the approach missed the last step (every robot had handed off): its warm starts are stale then.
        self._skipped = False

    def reset(self, n_envs: int | None = None) -> None:
        """Every robot back to the approach; both policies forget their state."""
        self.handed, self._skipped = None, False
        self._reset_policies(n_envs)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``, one observation or a batch: each robot's command from the approach until it
        first comes within ``distance`` of the reference, from the learned policy after."""
        batch = np.atleast_2d(np.asarray(observation, dtype=np.float64))
        n = len(batch)
        starts = check_episode_start(episode_start, n)
        if self.handed is None or len(self.handed) != n:
            self.handed = np.zeros(n, dtype=bool)
        if starts is not None:
            self.handed &= ~starts
        error = batch[:, self.layout.tracking_error]
        self.handed |= np.hypot(error[:, 0], error[:, 1]) <= self.distance
        action, state = self.learned.predict(observation, state, episode_start, deterministic)
        actions = np.asarray(action, dtype=np.float32)
        if self.handed.all():
            self._skipped, self._stats = True, [None] * n
            return actions, state
        # The MPC runs on every robot while any approaches, so an approaching robot's warm start follows its own
        # steps. After a step it missed, every robot still approaching has just started an episode (only a start
        # gives a robot back), so all of them start afresh.
        mpc_starts = np.ones(n, dtype=bool) if self._skipped else episode_start
        planned = np.asarray(self.approach.predict(observation, None, mpc_starts, deterministic)[0])
        self._skipped = False
        stats = list(getattr(self.approach, "last_stats", None) or [None] * n)
        self._stats = [None if handed else stat for handed, stat in zip(self.handed, stats)]
        chosen = np.where(self.handed[:, None], actions.reshape(n, -1), planned.reshape(n, -1))
        return chosen.astype(np.float32).reshape(np.shape(planned)), state


def handoff_layers(core: Any, env: Any, distance: float = HANDOFF_DISTANCE) -> Any:
    """``core`` (a saved agent's policy) after ADRC+MPC's approach, both inside adrc-mpc-aware's compensations.

    :param core: the learned policy, SB3's ``predict`` on ``env``'s observation.
    :param env: the env (or native vector env) it acts on.
    :param distance: the hand-off distance [m].
    :return: the composed policy, SB3's ``predict``.
    """
    from baselines.mpc import ADRCMPCPolicy
    from baselines.policies import aware_layers
    from baselines.terminal_controller import check_normalized_actions

    layout = check_normalized_actions(env, "the hand-off").observation_layout
    return aware_layers(HandoffPolicy(ADRCMPCPolicy.from_env(env), core, distance, layout), env)


def reference_stands_still(observation: np.ndarray, layout: Any) -> np.ndarray:
    """Per robot of a batch, whether the reference stands still now and over the whole preview (``v_r`` and ``w_r``
    of (1) within :data:`STANDING_SPEED` of zero): a target the robot must be parked at, not a path it follows."""
    velocities = observation[:, layout.reference_velocity.start : layout.preview.stop]
    return np.all(np.abs(velocities) <= STANDING_SPEED, axis=1)


class ParkPolicy(_SwitchedPolicy):
    """``learned``'s command, except for a robot within ``distance`` of a reference that stands still
    (:func:`reference_stands_still`), which ``park`` commands for as long as the reference stands still.

    ``park`` runs on every step for every robot, so its warm starts follow the robots whoever drives them.

    :param learned: the policy that drives, SB3's ``predict``.
    :param park: the policy that parks (ADRC+MPC), SB3's ``predict`` and ``reset(n_envs)``.
    :param distance: the park distance [m], ``sqrt(x_e^2 + y_e^2)`` of the observation it receives.
    :param layout: the observation's layout (:class:`wmr_gym.observation.ObservationLayout`).
    """

    def __init__(self, learned: Any, park: Any, distance: float, layout: Any) -> None:
        super().__init__(learned, park, distance, layout)
        self.park = park
        #: Per robot: whether ``park`` commands it (None until the first batch).
        self.parking: np.ndarray | None = None

    def reset(self, n_envs: int | None = None) -> None:
        """No robot parking; both policies forget their state."""
        self.parking = None
        self._reset_policies(n_envs)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``, one observation or a batch: ``park``'s command for the robots it parks,
        ``learned``'s for the others."""
        batch = np.atleast_2d(np.asarray(observation, dtype=np.float64))
        n = len(batch)
        starts = check_episode_start(episode_start, n)
        if self.parking is None or len(self.parking) != n:
            self.parking = np.zeros(n, dtype=bool)
        if starts is not None:
            self.parking &= ~starts
        standing = reference_stands_still(batch, self.layout)
        error = batch[:, self.layout.tracking_error]
        # Once parking, a robot stays with the MPC while its reference stands still, so a plan that swings out
        # past the distance is not cut short.
        self.parking = standing & (self.parking | (np.hypot(error[:, 0], error[:, 1]) <= self.distance))
        action, state = self.learned.predict(observation, state, episode_start, deterministic)
        actions = np.asarray(action, dtype=np.float32)
        planned = np.asarray(self.park.predict(observation, None, episode_start, deterministic)[0])
        stats = list(getattr(self.park, "last_stats", None) or [None] * n)
        self._stats = [stat if parking else None for parking, stat in zip(self.parking, stats)]
        chosen = np.where(self.parking[:, None], planned.reshape(n, -1), actions.reshape(n, -1))
        return chosen.astype(np.float32).reshape(np.shape(actions)), state


def park_layers(core: Any, env: Any, distance: float = PARK_DISTANCE) -> Any:
    """``core`` (a saved agent's policy) with ADRC+MPC parking at a standing reference, both inside adrc-mpc-aware's
    compensations.

    :param core: the learned policy, SB3's ``predict`` on ``env``'s observation.
    :param env: the env (or native vector env) it acts on.
    :param distance: the park distance [m].
    :return: the composed policy, SB3's ``predict``.
    """
    from baselines.mpc import ADRCMPCPolicy
    from baselines.policies import aware_layers
    from baselines.terminal_controller import check_normalized_actions

    layout = check_normalized_actions(env, "the park").observation_layout
    return aware_layers(ParkPolicy(core, ADRCMPCPolicy.from_env(env), distance, layout), env)
