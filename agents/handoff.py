"""The hand-off from the aware MPC to a learned policy (``<agent>+handoff`` in the benchmark and the robustness
suite, :data:`agents.suite.COMPENSATIONS`).

On development episodes under the realistic mix the aware MPC is ahead of every learned policy far from the
reference (starts 3 m and more off: 1-2 % on moving references, more on stationary ones) and behind the searched
families near it (the Robustness page, "Far starts and stationary references"). The hand-off runs ADRC+MPC until
the robot first comes within :data:`HANDOFF_DISTANCE` of the reference, then the learned policy for the rest of
the episode: one switch an episode, so the two never chatter at the boundary. Both sit inside adrc-mpc-aware's
compensations (:func:`baselines.policies.aware_layers`), which see one command stream and keep their state
across the switch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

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
        if not distance > 0:
            raise ValueError(f"distance must be a positive number of metres, got {distance!r}")
        self.approach, self.learned, self.distance, self.layout = approach, learned, float(distance), layout
        #: Per robot: whether the learned policy has taken over in its episode (None until the first batch).
        self.handed: np.ndarray | None = None

    def reset(self, n_envs: int | None = None) -> None:
        self.handed = None
        for policy in (self.approach, self.learned):
            if hasattr(policy, "reset"):
                policy.reset(n_envs) if n_envs is not None else policy.reset()

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        obs = np.asarray(observation, dtype=np.float64)
        batch = np.atleast_2d(obs)
        n = len(batch)
        if self.handed is None or len(self.handed) != n:
            self.handed = np.zeros(n, dtype=bool)
        if episode_start is not None:
            self.handed &= ~np.broadcast_to(np.asarray(episode_start, dtype=bool), (n,))
        error = batch[:, self.layout.tracking_error]
        self.handed |= np.hypot(error[:, 0], error[:, 1]) <= self.distance
        actions = np.array(self.learned.predict(observation, state, episode_start, deterministic)[0], dtype=np.float32)
        # The MPC runs while any robot still approaches, on every robot, so each approaching robot's warm start
        # follows its own steps; once all have handed off it is not called until an episode starts again.
        if not self.handed.all():
            mpc = np.asarray(self.approach.predict(observation, state, episode_start, deterministic)[0])
            actions = np.where(self.handed[:, None], actions.reshape(n, -1), mpc.reshape(n, -1)).astype(np.float32)
            actions = actions.reshape(np.shape(mpc))
        return actions, state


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
