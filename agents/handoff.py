"""The hand-off from the aware MPC to a learned policy (``<agent>+handoff`` in the benchmark and the robustness
suite, :data:`agents.suite.COMPENSATIONS`).

On development episodes under the realistic mix the aware MPC is ahead of every learned policy on starts farther
off than the random scenario's (1-2 % on moving references, more on stationary ones) and behind the searched
families on random's own (the What did not ship page, "Far starts and stationary references"). The hand-off runs
ADRC+MPC until the robot first comes within :data:`HANDOFF_DISTANCE` of the reference, then the learned policy
for the rest of the episode: one switch an episode, so the two never chatter at the boundary. Both sit inside
adrc-mpc-aware's compensations (:func:`baselines.policies.aware_layers`), which see one command stream and keep
their state across the switch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.terminal_controller import check_episode_start
from wmr_gym.validation import check_positive

#: Distance [m] of the tracking error (x_e, y_e) within which the learned policy takes over; fixed before any
#: episode of it was run, not tuned.
HANDOFF_DISTANCE = 1.0


class HandoffPolicy:
    """``approach``'s command until a robot's tracking error first falls within ``distance``, ``learned``'s after,
    per robot of a batch; an episode's start hands it back to ``approach``.

    :param approach: the policy of the approach (ADRC+MPC), SB3's ``predict`` and ``reset(n_envs)``.
    :param learned: the policy after the hand-off, SB3's ``predict``.
    :param distance: the hand-off distance [m], ``sqrt(x_e^2 + y_e^2)`` of the observation it receives.
    :param layout: the observation's layout (:class:`wmr_gym.observation.ObservationLayout`).
    """

    def __init__(self, approach: Any, learned: Any, distance: float, layout: Any) -> None:
        self.approach, self.learned, self.layout = approach, learned, layout
        self.distance = check_positive("distance", distance, unit="m")
        #: Per robot: whether the learned policy has taken over in its episode (None until the first batch).
        self.handed: np.ndarray | None = None
        # Whether the approach missed the last step (every robot had handed off): its warm starts are stale then.
        self._skipped = False
        self._stats: list[Any] = []

    @property
    def last_stats(self) -> list[Any]:
        """The approach's solve statistics of the last step for the robots it drove, None for the others."""
        return self._stats

    @property
    def clips(self) -> int:
        """The learned policy's count of clipped commands (a saved agent's), else 0."""
        return int(getattr(self.learned, "clips", 0))

    @property
    def history_needed(self) -> int:
        """The ``command_history`` an observation needs for either policy."""
        return max(int(getattr(p, "history_needed", 0)) for p in (self.approach, self.learned))

    def reset(self, n_envs: int | None = None) -> None:
        """Every robot back to the approach; both policies forget their state."""
        self.handed, self._skipped, self._stats = None, False, []
        for policy in (self.approach, self.learned):
            if hasattr(policy, "reset"):
                policy.reset(n_envs) if n_envs is not None else policy.reset()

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
