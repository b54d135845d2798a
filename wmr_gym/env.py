"""``WMRTrack-v0``: the paper's wheeled mobile robot, its disturbances and test trajectories, as a Gymnasium env."""

from __future__ import annotations

import math
import types
from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wmr_gym.disturbances import make_disturbance
from wmr_gym.model import (
    SCALAR_OPS,
    CostWeights,
    RobotParams,
    constraint_value,
    diamond_to_velocity,
    kinematic_error_control,
    project_onto_diamond,
    stage_cost,
    tracking_error,
    wheel_torques,
    wrap_angle_scalar,
)
from wmr_gym.observation import ObservationLayout
from wmr_gym.plant import PlantState, advance
from wmr_gym.references import SCENARIOS, Episode, ReferenceTrajectory, Scenario, integrate_reference
from wmr_gym.servo import SERVOS, ADRCServo

ACTION_MODES = ("normalized", "velocity")
#: Measured velocities beyond this many times ``(a, b)`` mean the servo has diverged: the episode terminates.
VELOCITY_BOUND = 10.0


def _check_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return float(value)


def _steps_per(name: str, outer: float, outer_name: str, inner: float) -> int:
    ratio = outer / inner
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"{name}={inner} must divide {outer_name}={outer} a whole number of times "
                         f"(got {outer_name}/{name} = {ratio:.6g}); e.g. {name}={outer / max(1, n)}")
    return n


def _pose_argument(name: str, value: Any) -> tuple[float, float, float]:
    pose = np.asarray(value, dtype=float)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"{name} must be three finite numbers (x [m], y [m], theta [rad]), got {value!r}")
    return float(pose[0]), float(pose[1]), float(pose[2])


@dataclass(frozen=True)
class EnvSettings:
    """The validated keyword arguments of ``WMRTrack-v0``, shared by :class:`WMRTrackEnv` and
    :class:`~wmr_gym.vector.WMRTrackVectorEnv` so that both accept and reject exactly the same input.

    Built by :func:`make_settings`; the fields are the constructor's arguments after checking, plus what follows
    from them (``substeps`` inner steps a control step, ``preview_stride`` control steps between preview points,
    ``max_steps`` control steps an episode).
    """

    scenario: Scenario
    disturbance: Any
    inner_loop: str
    robot: RobotParams
    weights: CostWeights
    control_dt: float
    inner_dt: float
    substeps: int
    preview_stride: int
    duration: float
    max_steps: int
    initial_pose: tuple[float, float, float] | None
    initial_pose_noise: np.ndarray
    initial_velocity: tuple[float, float] | None
    max_tracking_error: float
    action_mode: str
    render_mode: str | None
    observation_layout: ObservationLayout

    @property
    def termination_cost_rate(self) -> float:
        """Reward lost per second left when an episode terminates early: ``max(P) max_tracking_error^2``."""
        return max(self.weights.P) * self.max_tracking_error**2

    @property
    def reference_steps(self) -> int:
        """Control steps the reference table spans: the episode plus the preview beyond its last step."""
        return self.max_steps + self.observation_layout.preview_steps * self.preview_stride

    def observation_bound(self) -> np.ndarray:
        a, b = self.robot.a, self.robot.b
        # The error norm grows at most (|v| + |v_r| + d |w| + d |w_r|) <= 22 a within the velocity bounds, so
        # even the step that ends an episode stays inside the box.
        error = self.max_tracking_error + 22.0 * a * self.control_dt
        head = [error, error, 1.0, 1.0, VELOCITY_BOUND * a, VELOCITY_BOUND * b, a, b]
        return np.array(head + [a, b] * self.observation_layout.preview_steps, dtype=np.float32)

    def observation_space(self) -> spaces.Box:
        """The observation space of one robot."""
        bound = self.observation_bound()
        return spaces.Box(-bound, bound, dtype=np.float32)

    def action_space(self) -> spaces.Box:
        """The action space of one robot."""
        if self.action_mode == "normalized":
            return spaces.Box(-1.0, 1.0, (2,), np.float32)
        bound = np.array([self.robot.a, self.robot.b], dtype=np.float32)
        return spaces.Box(-bound, bound, (2,), np.float32)


def make_settings(
    render_modes: Sequence[str],
    scenario: str | Scenario = "circle",
    disturbance: Any = "paper",
    inner_loop: str = "adrc",
    control_dt: float = 0.01,
    inner_dt: float = 0.001,
    preview_steps: int = 30,
    preview_dt: float = 0.1,
    duration: float | None = None,
    initial_pose: Sequence[float] | None = None,
    initial_pose_noise: float | Sequence[float] = 0.0,
    initial_velocity: Sequence[float] | None = None,
    robot: RobotParams | None = None,
    reward_weights: CostWeights | None = None,
    max_tracking_error: float = 10.0,
    action_mode: str = "normalized",
    render_mode: str | None = None,
) -> EnvSettings:
    """Check the keyword arguments of ``WMRTrack-v0`` (see :class:`WMRTrackEnv`) and derive the step counts.

    :param render_modes: the render modes the calling env supports.
    :raises ValueError: naming the argument and its valid choices, for any bad argument.
    """
    if isinstance(scenario, Scenario):
        pass
    elif isinstance(scenario, str) and scenario in SCENARIOS:
        scenario = SCENARIOS[scenario]
    else:
        raise ValueError(f"scenario={scenario!r} is not known; valid choices: {list(SCENARIOS)} "
                         "or a wmr_gym.references.Scenario")
    disturbance = make_disturbance(disturbance)
    if inner_loop not in SERVOS:
        raise ValueError(f"inner_loop={inner_loop!r} is not known; valid choices: {list(SERVOS)}")
    robot_params = robot if robot is not None else RobotParams()
    if not isinstance(robot_params, RobotParams):
        raise ValueError(f"robot must be a wmr_gym.RobotParams, got {robot!r}")
    weights = reward_weights if reward_weights is not None else CostWeights()
    if not isinstance(weights, CostWeights):
        raise ValueError(f"reward_weights must be a wmr_gym.CostWeights(P=..., R=...), got {reward_weights!r}")
    if action_mode not in ACTION_MODES:
        raise ValueError(f"action_mode={action_mode!r} is not known; valid choices: {list(ACTION_MODES)}")
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode={render_mode!r} is not known; valid choices: {list(render_modes) + [None]}")
    control_dt = _check_positive("control_dt", control_dt)
    inner_dt = _check_positive("inner_dt", inner_dt)
    substeps = _steps_per("inner_dt", control_dt, "control_dt", inner_dt)
    if isinstance(preview_steps, bool) or not isinstance(preview_steps, (int, np.integer)) or preview_steps < 1:
        raise ValueError(f"preview_steps must be a whole number >= 1, got {preview_steps!r}")
    preview_dt = _check_positive("preview_dt", preview_dt)
    if preview_dt < control_dt - 1e-12:
        raise ValueError(f"preview_dt={preview_dt} must be at least control_dt={control_dt}")
    preview_stride = _steps_per("control_dt", preview_dt, "preview_dt", control_dt)
    duration = _check_positive("duration", duration) if duration is not None else scenario.duration
    steps = round(duration / control_dt)
    if steps < 1 or abs(duration / control_dt - steps) > 1e-9 * max(1.0, steps):
        raise ValueError(f"duration={duration} must be a whole number of control steps control_dt={control_dt} "
                         f"(got {duration / control_dt:.6g} steps); e.g. duration={max(1, steps) * control_dt:g}")
    pose = _pose_argument("initial_pose", initial_pose) if initial_pose is not None else None
    try:
        noise = np.asarray(initial_pose_noise, dtype=float)
    except (TypeError, ValueError):
        noise = np.full(0, np.nan)
    noise = np.full(3, float(noise)) if noise.ndim == 0 else noise
    if noise.shape != (3,) or not np.all(np.isfinite(noise)) or np.any(noise < 0):
        raise ValueError("initial_pose_noise must be one number >= 0 or three (x [m], y [m], theta [rad]), "
                         f"got {initial_pose_noise!r}")
    velocity = None
    if initial_velocity is not None:
        vel = np.asarray(initial_velocity, dtype=float)
        if vel.shape != (2,) or not np.all(np.isfinite(vel)):
            raise ValueError(f"initial_velocity must be two finite numbers (v [m/s], w [rad/s]), got "
                             f"{initial_velocity!r}")
        velocity = (float(vel[0]), float(vel[1]))
    return EnvSettings(
        scenario=scenario, disturbance=disturbance, inner_loop=inner_loop, robot=robot_params, weights=weights,
        control_dt=control_dt, inner_dt=inner_dt, substeps=substeps, preview_stride=preview_stride,
        duration=duration, max_steps=steps, initial_pose=pose,
        initial_pose_noise=noise.copy(), initial_velocity=velocity,
        max_tracking_error=_check_positive("max_tracking_error", max_tracking_error), action_mode=action_mode,
        render_mode=render_mode, observation_layout=ObservationLayout(int(preview_steps), preview_dt),
    )


@dataclass(frozen=True)
class EpisodeStart:
    """One robot's episode as drawn at reset (see :func:`draw_episode`): the scenario's draw, the disturbance's
    parameters and the robot's start pose and velocity."""

    episode: Episode
    disturbance_params: np.ndarray
    pose: tuple[float, float, float]
    velocity: tuple[float, float]


def draw_episode(settings: EnvSettings, rng: np.random.Generator) -> EpisodeStart:
    """Draw one robot's episode from its own generator.

    Both envs call this, so the draws come in one order (scenario, disturbance, start noise) and a seed gives
    the same episode in the single env and in any lane of the vector env.
    """
    episode = settings.scenario.draw(rng, settings.robot)
    params = np.asarray(settings.disturbance.sample_parameters(rng), dtype=float)
    pose = np.asarray(settings.initial_pose if settings.initial_pose is not None else episode.robot_pose, dtype=float)
    if np.any(settings.initial_pose_noise > 0):
        pose = pose + rng.uniform(-settings.initial_pose_noise, settings.initial_pose_noise)
    velocity = settings.initial_velocity if settings.initial_velocity is not None else episode.robot_velocity
    return EpisodeStart(episode, params, (float(pose[0]), float(pose[1]), float(pose[2])),
                        (float(velocity[0]), float(velocity[1])))


def episode_reference(settings: EnvSettings, episode: Episode) -> ReferenceTrajectory:
    """Tabulate the episode's reference at ``control_dt`` over the episode and the preview beyond it
    (``settings.reference_steps + 1`` rows), after checking it stays within the robot's velocity limits."""
    reference = integrate_reference(episode.profile, episode.reference_start,
                                    settings.reference_steps * settings.control_dt, settings.control_dt,
                                    settings.robot.d)
    robot = settings.robot
    v_r, w_r = reference.velocity[:, 0], reference.velocity[:, 1]
    worst = float(np.max(constraint_value(v_r, w_r, robot)))
    if worst > 1.0:
        raise ValueError(f"scenario {settings.scenario.name!r} has reference velocities outside the robot's diamond "
                         f"(25): max |v_r|/a + |w_r|/b = {worst:.4g} > 1 with a={robot.a}, b={robot.b}; slow the "
                         "reference or pass a faster robot=RobotParams(...)")
    if np.max(np.abs(v_r)) >= robot.a / math.sqrt(2):
        gym.logger.warn(f"scenario {settings.scenario.name!r} has |v_r| up to {np.max(np.abs(v_r)):.4g} >= a/sqrt(2) = "
                        f"{robot.a / math.sqrt(2):.4g}: Lemma 1's terminal region (and the MPC's guarantee) needs less")
    return reference


def step_stage_cost(x_e: Any, y_e: Any, theta_e: Any, v_r: Any, w_r: Any, v_c: Any, w_c: Any, robot: RobotParams,
                    weights: CostWeights, ops: Any) -> Any:
    """The stage cost ``L`` of (26) at one instant, ``u_e`` of (5) from the command (floats or arrays)."""
    u1, u2 = kinematic_error_control(theta_e, v_c, w_c, v_r, w_r, robot.d, ops)
    return stage_cost(x_e, y_e, u1, u2, weights.P, weights.R)


class WMRTrackEnv(gym.Env):
    """
    ## Description

    Trajectory tracking with the wheeled mobile robot of "Dual closed-loop tracking control for wheeled mobile
    robots via active disturbance rejection control and model predictive control" (equation numbers are the
    paper's). The env is the plant plus its velocity servo (the paper's inner loop, Figure 2): an action is the
    outer loop's velocity command ``u_c = (v_c, w_c)``, which the servo (ADRC by default) makes the robot's
    reduced dynamics (7) follow under disturbances, every ``inner_dt``, while the pose moves by kinematics (1).
    The goal is to drive the tracking error (2)-(3) to zero.

    ## Action Space

    ``Box(-1, 1, (2,), float32)``: ``s = (s1, s2)`` maps exactly onto the diamond (25)
    ``|v_c|/a + |w_c|/b <= 1`` by ``v_c = a (s1 + s2)/2``, ``w_c = b (s1 - s2)/2``
    (:func:`~wmr_gym.model.diamond_to_velocity`), so no action leaves the diamond. Actions outside ``[-1, 1]``
    are clipped to it, and ``info["action_clipped"]`` says so.

    With ``action_mode="velocity"`` the action is ``(v_c, w_c)`` in m/s and rad/s, in
    ``Box([-a, -b], [a, b])``; a command outside the diamond is replaced by its Euclidean projection onto it
    and ``info["command_projected"]`` says so.

    ## Observation Space

    ``Box(-high, high, (8 + 2 N,), float32)`` with ``N = preview_steps``; ``env.observation_layout``
    (:class:`~wmr_gym.observation.ObservationLayout`) names the slices. ``high`` is ``max_tracking_error``
    plus the most the error can grow in one step for the errors, 1 for ``sin``/``cos``, ``10 (a, b)`` for the
    measured velocities (beyond it the episode terminates) and ``(a, b)`` for the reference velocities.

    | index          | field                     | unit      |
    |----------------|---------------------------|-----------|
    | 0, 1           | ``x_e``, ``y_e`` (2)       | m         |
    | 2, 3           | ``sin``, ``cos theta_e``  |           |
    | 4, 5           | measured ``v``, ``w``     | m/s, rad/s|
    | 6, 7           | ``v_r``, ``w_r`` now      | m/s, rad/s|
    | 8 + 2(k-1)     | ``v_r(t + k preview_dt)`` | m/s       |
    | 9 + 2(k-1)     | ``w_r(t + k preview_dt)`` | rad/s     |

    ## Rewards

    Minus the paper's stage cost ``L = ||xi_e||_P^2 + ||u_e||_R^2`` of (26) (``u_e`` of (5) from the command),
    integrated over the control step by the trapezoid rule: the return an agent maximises is the cost the MPC
    minimises. On termination the reward also holds minus ``max(P) max_tracking_error^2`` for every second
    left, so ending an episode early never pays.

    ## Starting State

    The scenario's robot pose (``initial_pose`` overrides it) plus uniform noise of half-width
    ``initial_pose_noise``; the robot at rest, or at the reference's velocity for scenarios that start on the
    reference. The ADRC observer starts at the measured velocity with a zero disturbance estimate.

    ## Episode End

    Truncated at ``duration``. Terminated when ``||xi_e|| > max_tracking_error``, the state stops being finite,
    or a measured velocity leaves ``10 (a, b)`` (the servo has diverged). The observation of the step that
    terminates is clipped into the observation space (NaN read as 0). A start farther than
    ``max_tracking_error`` from the reference ends the episode at its first step (its reset observation then
    lies outside the box: start closer or raise the bound).

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``scenario`` | ``"circle"`` | ``circle``, ``double_lane_change``, ``parallel_parking``, ``regulation`` (section 5), ``figure_eight``, ``random``, or a :class:`~wmr_gym.references.Scenario` |
    | ``disturbance`` | ``"paper"`` | ``paper`` (section 5), ``none``, ``random``, or an object (see :mod:`wmr_gym.disturbances`) |
    | ``inner_loop`` | ``"adrc"`` | ``adrc`` (ESO (12)-(13) + NLSEF (20)), ``pi``, ``ideal`` (``eta = u_c``) |
    | ``control_dt`` | 0.01 | outer-loop period ``h`` [s] |
    | ``inner_dt`` | 0.001 | servo and integration step [s]; must divide ``control_dt`` |
    | ``preview_steps``, ``preview_dt`` | 30, 0.1 | reference preview; ``preview_dt`` a multiple of ``control_dt`` |
    | ``duration`` | scenario's | episode length [s] |
    | ``initial_pose`` | scenario's | robot start ``(x, y, theta)`` |
    | ``initial_pose_noise`` | 0 | half-widths of uniform start noise, one number or ``(x, y, theta)`` |
    | ``initial_velocity`` | scenario's | robot start ``(v, w)`` |
    | ``robot`` | ``RobotParams()`` | the robot's parameters |
    | ``reward_weights`` | ``CostWeights()`` | ``P`` and ``R`` of (26) |
    | ``max_tracking_error`` | 10 | termination bound on ``||xi_e||`` [m] |
    | ``action_mode`` | ``"normalized"`` | ``normalized`` or ``velocity`` |
    | ``render_mode`` | None | ``human`` or ``rgb_array`` |

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        scenario: str | Scenario = "circle",
        disturbance: Any = "paper",
        inner_loop: str = "adrc",
        control_dt: float = 0.01,
        inner_dt: float = 0.001,
        preview_steps: int = 30,
        preview_dt: float = 0.1,
        duration: float | None = None,
        initial_pose: Sequence[float] | None = None,
        initial_pose_noise: float | Sequence[float] = 0.0,
        initial_velocity: Sequence[float] | None = None,
        robot: RobotParams | None = None,
        reward_weights: CostWeights | None = None,
        max_tracking_error: float = 10.0,
        action_mode: str = "normalized",
        render_mode: str | None = None,
    ) -> None:
        settings = make_settings(
            self.metadata["render_modes"], scenario=scenario, disturbance=disturbance, inner_loop=inner_loop,
            control_dt=control_dt, inner_dt=inner_dt, preview_steps=preview_steps, preview_dt=preview_dt,
            duration=duration, initial_pose=initial_pose, initial_pose_noise=initial_pose_noise,
            initial_velocity=initial_velocity, robot=robot, reward_weights=reward_weights,
            max_tracking_error=max_tracking_error, action_mode=action_mode, render_mode=render_mode,
        )
        self.settings = settings
        # Flat attributes as well: the renderer, the baselines and users read them off the env.
        self.scenario, self.disturbance, self.inner_loop = settings.scenario, settings.disturbance, inner_loop
        self.robot, self.weights = settings.robot, settings.weights
        self.control_dt, self.inner_dt, self.substeps = settings.control_dt, settings.inner_dt, settings.substeps
        self.preview_stride, self.duration, self.max_steps = (settings.preview_stride, settings.duration,
                                                               settings.max_steps)
        self.initial_pose, self.initial_pose_noise = settings.initial_pose, settings.initial_pose_noise
        self.initial_velocity = settings.initial_velocity
        self.max_tracking_error, self.action_mode = settings.max_tracking_error, action_mode
        self.render_mode = render_mode
        self.servo = SERVOS[inner_loop](self.robot, ops=SCALAR_OPS)

        self.observation_layout = settings.observation_layout
        self.observation_space = settings.observation_space()
        self.action_space = settings.action_space()

        self._p, self._r = self.weights.P, self.weights.R
        self._termination_cost_rate = settings.termination_cost_rate
        self.state = PlantState()
        self._renderer: Any = None
        self._trail: list[tuple[float, float]] = []
        self._step = 0
        self._episode_ready = False
        self._reference_key: Any = None
        # One frame per control step in human mode plays in real time.
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.control_dt)}

    # --- reset ---------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        start = draw_episode(self.settings, self.np_random)
        self._disturbance_params = tuple(float(p) for p in start.disturbance_params)
        pose, velocity = start.pose, start.velocity
        # A plain function of t from the same start tabulates to the same table: keep it across resets (the
        # lane change's takes ~20 ms to build, the paper grid's preview ~100 ms). A random profile is new each time.
        key = (start.episode.profile, start.episode.reference_start)
        if not (isinstance(start.episode.profile, types.FunctionType) and key == self._reference_key):
            reference = episode_reference(self.settings, start.episode)
            self.reference = reference
            self._ref_pose = reference.pose.tolist()
            self._ref_velocity = reference.velocity.tolist()
            n = self.max_steps + 1
            index = np.arange(n)[:, None] + self.preview_stride * np.arange(1, self.observation_layout.preview_steps + 1)
            self._preview = reference.velocity[index].reshape(n, -1).astype(np.float32)
            self._reference_key = key if isinstance(start.episode.profile, types.FunctionType) else None

        s = self.state = PlantState(x=float(pose[0]), y=float(pose[1]), theta=float(pose[2]),
                                    v=float(velocity[0]), w=float(velocity[1]))
        self.servo.reset(s.v, s.w)
        self._step = 0
        self._t = 0.0
        self._command = (0.0, 0.0)
        self._flag = False
        self._trail = [(s.x, s.y)] if self.render_mode is not None else []
        self._episode_ready = True
        self._error = self._tracking_error(0)
        return self._observation(), self._info()

    # --- step ----------------------------------------------------------------------------------------------

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if not self._episode_ready:
            raise RuntimeError("call reset() before step(), and again after an episode ends")
        v_c, w_c, self._flag = self._command_from_action(action)
        self._command = (v_c, w_c)
        cost_start = self._stage_cost(self._error, self._step, v_c, w_c)
        try:
            advance(self.state, self.servo, self.disturbance, self._disturbance_params, v_c, w_c, self._t,
                    self.inner_dt, self.substeps, self.robot, SCALAR_OPS)
        except (ValueError, OverflowError):
            # math's sin and cos raise on an infinite angle: the state has diverged, so the episode ends below
            # as a non-finite one, as the vector env's numpy would have it.
            s = self.state
            s.x = s.y = s.theta = s.v = s.w = math.nan
        self._step += 1
        self._t = self._step * self.control_dt
        self._error = self._tracking_error(self._step)
        x_e, y_e, _ = self._error
        cost_end = self._stage_cost(self._error, self._step, v_c, w_c)
        reward = -0.5 * self.control_dt * (cost_start + cost_end)

        s = self.state
        finite = math.isfinite(x_e + y_e + s.theta + s.v + s.w)
        terminated = (not finite or math.hypot(x_e, y_e) > self.max_tracking_error
                      or abs(s.v) > VELOCITY_BOUND * self.robot.a or abs(s.w) > VELOCITY_BOUND * self.robot.b)
        truncated = not terminated and self._step >= self.max_steps
        if terminated:
            remaining = (self.max_steps - self._step) * self.control_dt
            reward = -self._termination_cost_rate * remaining + (reward if math.isfinite(reward) else
                                                                  -self._termination_cost_rate * self.control_dt)
        if terminated or truncated:
            self._episode_ready = False
        observation = self._observation()
        if terminated:
            # The step that ends an episode may carry the velocity (or error) past the box's bound that ended it:
            # the last observation is clipped into observation_space, NaN read as 0 (documented).
            observation = np.clip(np.nan_to_num(observation, nan=0.0), self.observation_space.low,
                                  self.observation_space.high)
        if self.render_mode is not None:
            self._trail.append((s.x, s.y))
            if self.render_mode == "human":
                self.render()
        return observation, float(reward), terminated, truncated, self._info()

    def _command_from_action(self, action: Any) -> tuple[float, float, bool]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got shape {a.shape}: {action!r}")
        s1, s2 = float(a[0]), float(a[1])
        if not (math.isfinite(s1) and math.isfinite(s2)):
            raise ValueError(f"action must be finite, got {action!r}")
        if self.action_mode == "normalized":
            clipped = not (-1.0 <= s1 <= 1.0 and -1.0 <= s2 <= 1.0)
            if clipped:
                s1, s2 = min(1.0, max(-1.0, s1)), min(1.0, max(-1.0, s2))
            v_c, w_c = diamond_to_velocity(s1, s2, self.robot)
            return v_c, w_c, clipped
        if constraint_value(s1, s2, self.robot) <= 1.0:
            return s1, s2, False
        v_c, w_c = project_onto_diamond(s1, s2, self.robot)
        return v_c, w_c, True

    # --- pieces --------------------------------------------------------------------------------------------

    def _tracking_error(self, k: int) -> tuple[float, float, float]:
        s = self.state
        if not math.isfinite(s.theta):
            return math.nan, math.nan, math.nan
        x_r, y_r, th_r = self._ref_pose[k]
        x_e, y_e, th_e = tracking_error(s.x, s.y, s.theta, x_r, y_r, th_r, SCALAR_OPS)
        return x_e, y_e, wrap_angle_scalar(th_e)

    def _stage_cost(self, error: tuple[float, float, float], k: int, v_c: float, w_c: float) -> float:
        v_r, w_r = self._ref_velocity[k]
        return step_stage_cost(error[0], error[1], error[2], v_r, w_r, v_c, w_c, self.robot, self.weights, SCALAR_OPS)

    def _observation(self) -> np.ndarray:
        obs = np.empty(self.observation_layout.size, dtype=np.float32)
        x_e, y_e, th_e = self._error
        s = self.state
        v_r, w_r = self._ref_velocity[self._step]
        obs[:8] = (x_e, y_e, math.sin(th_e), math.cos(th_e), s.v, s.w, v_r, w_r)
        obs[8:] = self._preview[self._step]
        return obs

    def _info(self) -> dict[str, Any]:
        s = self.state
        v_c, w_c = self._command
        info = {
            "t": self._t,
            "pose": np.array((s.x, s.y, s.theta)),
            "reference_pose": np.array(self._ref_pose[self._step]),
            "reference_velocity": np.array(self._ref_velocity[self._step]),
            "tracking_error": np.array(self._error),
            "command": np.array(self._command),
            "constraint_value": constraint_value(v_c, w_c, self.robot),
            "velocity": np.array((s.v, s.w)),
            "wheel_torques": np.array(wheel_torques(s.tau1, s.tau2, self.robot)),
            "disturbance": np.array((s.varpi1, s.varpi2)),
        }
        if self.action_mode == "normalized":
            info["action_clipped"] = self._flag
        else:
            info["command_projected"] = self._flag
        if isinstance(self.servo, ADRCServo):
            info["disturbance_estimate"] = np.array(self.servo.disturbance_estimate())
        return info

    # --- rendering -----------------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human' to "
                            "gym.make")
            return None
        if not hasattr(self, "reference"):
            raise RuntimeError("call reset() before render()")
        from wmr_gym.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.render_mode, self.robot)
        return self._renderer.draw(self)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
