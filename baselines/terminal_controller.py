"""The terminal controller (28) of Lemma 1, alone, as an SB3-style policy.

The law makes the kinematic error controller (5) equal ``u_e = (-k1 x_e, -k2 y_e)``, so with ``eta = u_c`` the
position error decays like ``g' = -(k1 x_e^2 + k2 y_e^2)``. Inside the terminal region of Lemma 1 it satisfies the
diamond (25) by itself; outside it may not, so the command is projected onto the diamond. The MPC uses the same
function as its fallback.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wmr_gym.model import RobotParams, kinematic_error_control, project_onto_diamond, velocity_to_diamond
from wmr_gym.observation import ObservationLayout
from wmr_gym.validation import check_instance, check_positive

#: The paper's gains ``k1 = k2 = 1.5`` (section 5).
PAPER_GAINS: tuple[float, float] = (1.5, 1.5)


def terminal_control(
    x_e: Any,
    y_e: Any,
    theta_e: Any,
    v_r: Any,
    w_r: Any,
    d: float,
    k1: float = 1.5,
    k2: float = 1.5,
    ops: Any = np,
) -> tuple[Any, Any]:
    """Terminal controller (28) of Lemma 1 (floats, numpy arrays or CasADi symbols, by ``ops``):

    ``v_c^L = k1 x_e + v_r cos th_e - d w_r sin th_e``,
    ``w_c^L = (k2 y_e + v_r sin th_e + d w_r cos th_e) / d``.

    It is the command that makes the kinematic error controller (5) equal ``(-k1 x_e, -k2 y_e)``: with
    ``(u1, u2) = kinematic_error_control(theta_e, 0, 0, v_r, w_r, d)``, ``v_c = k1 x_e + u1`` and
    ``w_c = (k2 y_e + u2) / d``; so it is built on :func:`wmr_gym.model.kinematic_error_control` rather than
    written out again.

    Not projected: the command may leave the diamond (25) outside Lemma 1's terminal region; see
    :func:`terminal_action`.

    :param x_e: position error ``x_e`` (2) [m], robot frame.
    :param y_e: position error ``y_e`` (2) [m], robot frame.
    :param theta_e: heading error ``theta_e = theta_r - theta`` (3) [rad].
    :param v_r: reference linear velocity ``v_r`` [m/s].
    :param w_r: reference angular velocity ``omega_r`` [rad/s].
    :param d: offset ``d`` of the mass centre [m].
    :param k1: gain ``k_1`` (Lemma 1 asks ``k_1`` in its interval around ``1/r_1``).
    :param k2: gain ``k_2``.
    :param ops: namespace with ``cos`` and ``sin`` (``numpy``, the default; :data:`wmr_gym.model.SCALAR_OPS`;
        ``casadi``).
    :return: ``(v_c^L, w_c^L)`` [m/s, rad/s].
    """
    u1, u2 = kinematic_error_control(theta_e, 0.0, 0.0, v_r, w_r, d, ops)
    return k1 * x_e + u1, (k2 * y_e + u2) / d


def terminal_action(
    x_e: Any,
    y_e: Any,
    theta_e: Any,
    v_r: Any,
    w_r: Any,
    robot: RobotParams,
    k1: float = 1.5,
    k2: float = 1.5,
) -> np.ndarray:
    """Law (28) projected onto the diamond (25) (Euclidean, in ``(v, w)`` units) and mapped to the env's
    normalized action ``s = (v/a + w/b, v/a - w/b)``.

    :return: float64 array of shape ``(..., 2)``, inside ``[-1, 1]^2``.
    """
    v_c, w_c = terminal_control(x_e, y_e, theta_e, v_r, w_r, robot.d, k1, k2)
    v_c, w_c = project_onto_diamond(v_c, w_c, robot)
    s1, s2 = velocity_to_diamond(np.asarray(v_c, dtype=float), np.asarray(w_c, dtype=float), robot)
    # The projection lands on the diamond's edge; rounding may put it 1 ulp outside the square.
    action: np.ndarray = np.clip(np.stack([s1, s2], axis=-1), -1.0, 1.0)
    return action


def check_normalized_actions(env: Any, policy: str) -> Any:
    """The env (unwrapped) a baseline is built for; its actions must be the normalized square the baselines
    return.

    :raises ValueError: the env is in ``action_mode="velocity"``, where a normalized action would be read as m/s
        and rad/s.
    """
    base = getattr(env, "unwrapped", env)
    mode = getattr(base, "action_mode", "normalized")
    if mode != "normalized":
        raise ValueError(
            f"{policy} returns the env's normalized action; the env has action_mode={mode!r}. Make it "
            "with action_mode='normalized' (the default), or map the action with "
            "wmr_gym.diamond_to_velocity yourself"
        )
    return base


def check_observation(observation: Any, layout: ObservationLayout) -> tuple[np.ndarray, bool]:
    """Validate an observation (``(dim,)`` or ``(n, dim)``) against ``layout``.

    :return: the observations as a float64 ``(n, dim)`` array, and whether the input was a single observation.
    :raises ValueError: naming ``observation``: not real numbers (strings, complex numbers, objects, bools), wrong
        rank or size, or non-finite entries.
    """
    raw = observation if isinstance(observation, np.ndarray) else None
    if raw is None:
        if isinstance(observation, (str, bytes, dict)) or not hasattr(observation, "__len__"):
            raise ValueError(
                f"observation must be an array of real numbers of shape ({layout.size},) or "
                f"(n_envs, {layout.size}), got {type(observation).__name__}"
            )
        try:
            raw = np.asarray(observation)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"observation must be an array of real numbers, got {observation!r:.80}: {exc}") from exc
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"observation must be an array of real numbers (integer or float), got dtype {raw.dtype}")
    obs = np.asarray(raw, dtype=np.float64)
    single = obs.ndim == 1
    if single:
        obs = obs[None, :]
    if obs.ndim != 2 or obs.shape[1] != layout.size:
        raise ValueError(
            f"observation must have shape ({layout.size},) or (n_envs, {layout.size}) for this policy's layout "
            f"(8 + 2 x preview_steps={layout.preview_steps}); got shape {np.shape(observation)}"
        )
    if not np.all(np.isfinite(obs)):
        raise ValueError("observation has non-finite entries")
    return obs, single


def check_episode_start(episode_start: Any, n_envs: int) -> np.ndarray | None:
    """``predict``'s ``episode_start`` as a bool array of one entry per observation (None stays None).

    :raises ValueError: naming ``episode_start``: strings, objects, numbers other than 0/1, or the wrong length.
    """
    if episode_start is None:
        return None
    if isinstance(episode_start, np.ndarray) and episode_start.dtype == np.bool_ and episode_start.size == n_envs:
        return episode_start.reshape(-1)  # what SB3 and the rollout pass, every step: the fast path
    try:
        arr = np.asarray(episode_start)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"episode_start must be bools (or 0/1), one per observation, got {episode_start!r:.80}"
        ) from exc
    if arr.dtype.kind == "b":
        starts = arr.reshape(-1)
    elif arr.dtype.kind in "iuf" and np.all((arr == 0) | (arr == 1)):
        starts = arr.reshape(-1).astype(bool)
    else:
        raise ValueError(f"episode_start must be bools (or 0/1), one per observation, got {episode_start!r:.80}")
    if starts.size != n_envs:
        raise ValueError(f"episode_start must have one entry per observation ({n_envs}), got {starts.size}")
    return starts


class TerminalControllerPolicy:
    """Law (28) with the paper's gains, projected onto the diamond (25), behind SB3's ``predict``.

    A cheap baseline and a base for residual learning. It reads ``x_e, y_e, theta_e`` and ``v_r, w_r`` (now) from
    the observation; the preview is not used. ``predict`` takes one observation or a whole batch at once (numpy,
    no loop over envs). The policy is plain data (robot, layout, gains) and pickles.

    :param robot: the robot (``d``, and ``a``, ``b`` of the diamond).
    :param layout: the env's observation layout.
    :param k1: gain ``k_1`` of (28).
    :param k2: gain ``k_2`` of (28).
    :raises ValueError: a robot or layout of the wrong type, or a gain that is not a finite positive number.
    """

    def __init__(self, robot: RobotParams, layout: ObservationLayout, k1: float = 1.5, k2: float = 1.5) -> None:
        self.robot = check_instance("robot", robot, RobotParams, "a wmr_gym.RobotParams")
        self.layout = check_instance("layout", layout, ObservationLayout, "a wmr_gym.ObservationLayout")
        self.k1 = check_positive("k1", k1)
        self.k2 = check_positive("k2", k2)

    @classmethod
    def from_env(cls, env: Any, k1: float = 1.5, k2: float = 1.5) -> TerminalControllerPolicy:
        """Build from a ``WMRTrack-v0`` env (wrapped or not, single or native vector): reads ``robot`` and
        ``observation_layout``."""
        base = check_normalized_actions(env, "TerminalControllerPolicy")
        return cls(base.robot, base.observation_layout, k1, k2)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``: ``(dim,)`` gives ``(2,)``, ``(n, dim)`` gives ``(n, 2)``, float32, in the env's
        normalized action space. ``state``, ``episode_start`` and ``deterministic`` are accepted for SB3
        compatibility; the law is memoryless and deterministic.

        :return: ``(action, state)`` with ``state`` passed through.
        :raises ValueError: a bad observation or ``episode_start`` (naming it).
        """
        obs, single = check_observation(observation, self.layout)
        check_episode_start(episode_start, obs.shape[0])
        lay = self.layout
        x_e, y_e = obs[:, lay.tracking_error].T
        sin_e, cos_e = obs[:, lay.heading_error].T
        theta_e = np.arctan2(sin_e, cos_e)
        v_r, w_r = obs[:, lay.reference_velocity].T
        action = terminal_action(x_e, y_e, theta_e, v_r, w_r, self.robot, self.k1, self.k2).astype(np.float32)
        # float32 rounding of a value at +-1 stays at +-1; the clip is only a guard.
        action = np.clip(action, -1.0, 1.0)
        return (action[0] if single else action), state


class FeedForwardPolicy:
    """The trivial policy of the normalized score: the reference's feed-forward ``u_c = u_r = (v_r, w_r)`` now,
    with no feedback at all (projected onto the diamond, which every reference satisfies). It scores 0 by
    definition (:mod:`agents.statistics`).

    :param robot: the robot (``a``, ``b`` of the diamond).
    :param layout: the env's observation layout.
    """

    def __init__(self, robot: RobotParams, layout: ObservationLayout) -> None:
        self.robot = check_instance("robot", robot, RobotParams, "a wmr_gym.RobotParams")
        self.layout = check_instance("layout", layout, ObservationLayout, "a wmr_gym.ObservationLayout")

    @classmethod
    def from_env(cls, env: Any) -> FeedForwardPolicy:
        """Build from a ``WMRTrack-v0`` env (wrapped or not, single or native vector)."""
        base = check_normalized_actions(env, "FeedForwardPolicy")
        return cls(base.robot, base.observation_layout)

    def action_one(self, v_r: float, w_r: float) -> np.ndarray:
        """:meth:`predict`'s action for one ``(v_r, w_r)`` on Python floats, the unchecked step of a control loop;
        equal to :meth:`predict` (tested)."""
        return np.array(self.action_floats(v_r, w_r), dtype=np.float32)

    def action_floats(self, v_r: float, w_r: float) -> tuple[float, float]:
        """:meth:`action_one` as two Python floats (not yet rounded to float32), for a loop that writes them into an
        array of its own (:class:`agents.saved.AgentPolicy` over this base)."""
        robot = self.robot
        if abs(v_r) / robot.a + abs(w_r) / robot.b > 1.0:  # inside, the projection is the identity
            v_r, w_r = project_onto_diamond(v_r, w_r, robot)
        s1, s2 = velocity_to_diamond(v_r, w_r, robot)
        return min(1.0, max(-1.0, s1)), min(1.0, max(-1.0, s2))

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict`` (one observation or a batch): the normalized action of ``(v_r, w_r)``."""
        obs, single = check_observation(observation, self.layout)
        check_episode_start(episode_start, obs.shape[0])
        v_r, w_r = obs[:, self.layout.reference_velocity].T
        v_c, w_c = project_onto_diamond(v_r, w_r, self.robot)
        s1, s2 = velocity_to_diamond(np.asarray(v_c, dtype=float), np.asarray(w_c, dtype=float), self.robot)
        action = np.clip(np.stack([s1, s2], axis=-1), -1.0, 1.0).astype(np.float32)
        return (action[0] if single else action), state
