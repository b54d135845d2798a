"""``WMRTrack-v0``: the paper's wheeled mobile robot, its disturbances and test trajectories, as a Gymnasium env.

The env is a thin shell: it holds one robot's state and calls the episode rules of :mod:`wmr_gym.rules` (the
same functions the vector env calls on arrays) and the plant of :mod:`wmr_gym.plant`.
"""

from __future__ import annotations

import math
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wmr_gym.plant import PlantState, advance, plant_params
from wmr_gym.references import ReferenceTrajectory
from wmr_gym.rendering import RenderFrame
from wmr_gym.rules import (
    INFO_FIELDS,
    NOISE_BLOCK,
    SCALAR_RULES,
    CommandDelay,
    EnvSettings,
    action_to_command,
    as_action_pair,
    clip_terminal_observation,
    config_signature,
    draw_episode,
    draw_noise_block,
    early_end_reward,
    episode_reference,
    info_columns,
    is_terminated,
    make_config,
    make_settings,
    observation_head,
    plant_info,
    preview_rows,
    push_command_history,
    reference_key,
    step_cost,
    step_reward,
)
from wmr_gym.servo import SERVOS

#: ``(key, first column, width)`` of each field of :data:`~wmr_gym.rules.INFO_FIELDS` in :func:`info_columns`' list.
_INFO_LAYOUT = tuple((key, sum(w for _, w in INFO_FIELDS[:i]), width) for i, (key, width) in enumerate(INFO_FIELDS))


class WMRTrackEnv(gym.Env[np.ndarray, np.ndarray]):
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

    | index      | field                     | min               | max              | unit       |
    |------------|---------------------------|-------------------|------------------|------------|
    | 0, 1       | ``x_e``, ``y_e`` (2)      | ``-e_max - 22 a h`` | ``e_max + 22 a h`` | m          |
    | 2, 3       | ``sin``, ``cos theta_e``  | -1                | 1                |            |
    | 4, 5       | measured ``v``, ``w``     | ``-10 (a, b)``    | ``10 (a, b)``    | m/s, rad/s |
    | 6, 7       | ``v_r``, ``w_r`` now      | ``-(a, b)``       | ``(a, b)``       | m/s, rad/s |
    | 8 + 2(k-1) | ``v_r(t + k preview_dt)`` | ``-a``            | ``a``            | m/s        |
    | 9 + 2(k-1) | ``w_r(t + k preview_dt)`` | ``-b``            | ``b``            | rad/s      |

    (``e_max = max_tracking_error``, ``h = control_dt``; with ``observation_noise`` the error and velocity
    bounds widen by 6 standard deviations.) With ``command_history = K > 0`` (off by default) ``2 K`` entries
    follow, ``env.observation_layout.commands``: the last ``K`` commands given, oldest first, each as its
    normalized action ``(s1, s2)`` in ``[-1, 1]`` (after clipping, or of the projected command in
    ``action_mode="velocity"``; the command given, before any ``action_delay``), zero at reset. With
    ``observe_torque_limit=True`` (off by default) one entry ends it, ``env.observation_layout.inverse_torque_limit``:
    ``1 / tau_max`` [1/(N m)] of the smaller wheel's ``torque_limit``, 0 without a limit, in ``[0, max(1, 1 /
    tau_max)]``: the motors' data sheet, which the policy may know as a model-based one does.

    >>> import gymnasium as gym, wmr_gym
    >>> env = gym.make("WMRTrack-v0", scenario="circle")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.unwrapped.observation_layout.unpack(obs)["tracking_error"].round(2).tolist()
    ((68,), [3.0, -2.0])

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
    | ``scenario`` | ``"circle"`` | ``circle``, ``double_lane_change``, ``parallel_parking``, ``regulation`` (section 5), ``figure_eight``, ``random``, ``random_slow``, ``random_stop``, ``random_mixed`` (training distributions for slow and stationary references, and random's with a quarter stationary), or a :class:`~wmr_gym.references.Scenario` |
    | ``disturbance`` | ``"paper"`` | ``paper`` (section 5), ``none``, ``random``, or an object (see :mod:`wmr_gym.disturbances`) |
    | ``inner_loop`` | ``"adrc"`` | ``adrc`` (ESO (12)-(13) + NLSEF (20)), ``pi``, ``ideal`` (``eta = u_c``) |
    | ``control_dt`` | 0.01 | outer-loop period ``h`` [s] |
    | ``inner_dt`` | 0.001 | servo and integration step [s]; must divide ``control_dt`` |
    | ``preview_steps``, ``preview_dt`` | 30, 0.1 | reference preview; ``preview_dt`` a multiple of ``control_dt`` |
    | ``duration`` | scenario's | episode length [s] |
    | ``initial_pose`` | scenario's | robot start ``(x, y, theta)`` |
    | ``initial_pose_noise`` | 0 | half-widths of uniform start noise, one number or ``(x, y, theta)`` |
    | ``initial_velocity`` | scenario's | robot start ``(v, w)``, within ``abs(v) <= 10 a``, ``abs(w) <= 10 b`` (the observation space's and the termination's bounds) |
    | ``robot`` | ``RobotParams()`` | the robot's parameters |
    | ``reward_weights`` | ``CostWeights()`` | ``P`` and ``R`` of (26) |
    | ``max_tracking_error`` | 10 | termination bound on ``||xi_e||`` [m] |
    | ``action_mode`` | ``"normalized"`` | ``normalized`` or ``velocity`` |
    | ``command_history`` | 0 | the last ``K`` commands given appended to the observation (see Observation Space); 0: off, the paper's observation |
    | ``observe_torque_limit`` | False | the inverse wheel torque limit appended to the observation (see Observation Space); False: the paper's observation |
    | ``render_mode`` | None | ``human`` or ``rgb_array`` (``human`` without a display warns and draws nothing) |

    Robustness conditions, each off by default (and then the paper's plant, bit for bit). ``robot`` stays the
    nominal model that the action map (the diamond (25) with the nominal ``a``, ``b``), the observation bounds,
    the reward and the servo's gains use; the plant integrates the true parameters.

    | argument | default | meaning |
    |---|---|---|
    | ``plant_robot`` | None | the true plant's ``RobotParams``, or a mapping of its fields (``{"m": 4.6}``; the others nominal) (None: the nominal ``robot``) |
    | ``robot_randomization`` | 0 | relative spread ``s`` of a per-episode uniform draw ``p (1 + U(-s, s))`` of the true ``m``, ``I0``, ``r``, ``d``, ``L`` around ``plant_robot`` (or ``robot``): one number for all, or a mapping per parameter; ``s < 0.9`` and ``I0 > m d^2`` for every draw |
    | ``observation_noise`` | 0 | standard deviations of zero-mean Gaussian noise (truncated at 6 sigma) on the measured ``x`` [m], ``y`` [m], ``theta`` [rad], ``v`` [m/s], ``w`` [rad/s] the policy sees: one number or five. The observation's errors come from the noisy pose; reward, termination and ``info`` use the true state |
    | ``servo_noise`` | 0 | standard deviations of Gaussian encoder noise on the ``v`` [m/s], ``w`` [rad/s] the servo measures at each inner step (the ESO filters it): one number or two |
    | ``action_delay`` | 0 | whole control steps ``k``: the command applied during step ``t`` is the action given at step ``t - k``; the first ``k`` steps of an episode apply the stop command ``(0, 0)``. The observation shows the commands in flight only with ``command_history >= k`` |
    | ``torque_limit`` | None | wheel torque saturation [N m], one number or ``(left, right)``: the servo's torques are clipped before they act, and ADRC's observer is fed the applied torque (no wind-up) |

    All their draws come from the env's ``np_random``: the plant's parameters at reset, and a generator for the
    episode's noise seeded from it (drawn in blocks of 128 steps), so a seed repeats an episode bit for bit and
    the vector env's lanes draw what single envs draw.

    The inner loop runs compiled (:mod:`wmr_gym.kernel`, ``env.physics_backend == "numba"``) where numba is
    installed (the ``fast`` extra) and the servo and disturbance are built-in ones, else on Python floats
    (``"python"``; also with the environment variable ``WMR_GYM_NUMBA=0``); the two agree to rounding (tested).

    ## Info

    After ``reset`` and every ``step`` (the true state, not the measured one):

    | key | meaning |
    |---|---|
    | ``t`` | time [s] |
    | ``pose`` | the robot's pose ``(x, y, theta)`` |
    | ``reference_pose`` | the reference pose ``(x_r, y_r, theta_r)`` |
    | ``reference_velocity`` | the reference velocities ``(v_r, w_r)`` |
    | ``tracking_error`` | ``(x_e, y_e, theta_e)`` of (2)-(3), ``theta_e`` wrapped to ``(-pi, pi]`` |
    | ``command`` | the command ``(v_c, w_c)`` applied, after any delay |
    | ``constraint_value`` | ``abs(v_c)/a + abs(w_c)/b`` of the applied command (the diamond (25) is ``<= 1``) |
    | ``velocity`` | the robot's velocities ``(v, w)`` |
    | ``wheel_torques`` | the applied wheel torques ``(tau_l, tau_r)`` [N m] |
    | ``torque_saturated`` | whether ``torque_limit`` clipped a torque during the step |
    | ``disturbance`` | the true disturbance ``varpi`` |
    | ``action_clipped`` | ``action_mode="normalized"``: whether the action was clipped to ``[-1, 1]`` |
    | ``command_projected`` | ``action_mode="velocity"``: whether the command was projected onto the diamond |
    | ``disturbance_estimate`` | ADRC servo only: the ESO's estimate ``z2`` of ``varpi`` |
    | ``plant_robot`` | with ``plant_robot`` or ``robot_randomization`` set: the true ``(m, I0, r, d, L)`` |

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, **kwargs: Any) -> None:
        # The keyword arguments and their defaults are wmr_gym.rules.EnvConfig's; __signature__ below shows them.
        settings = make_settings(self.metadata["render_modes"], make_config(kwargs))
        self.settings: EnvSettings = settings
        # Flat attributes as well: the baselines and users read them off the env.
        self.scenario, self.disturbance, self.inner_loop = settings.scenario, settings.disturbance, settings.inner_loop
        self.robot, self.weights = settings.robot, settings.weights
        self.control_dt, self.inner_dt, self.substeps = settings.control_dt, settings.inner_dt, settings.substeps
        self.preview_stride, self.duration, self.max_steps = (
            settings.preview_stride,
            settings.duration,
            settings.max_steps,
        )
        self.initial_pose, self.initial_pose_noise = settings.initial_pose, settings.initial_pose_noise
        self.initial_velocity = settings.initial_velocity
        self.max_tracking_error, self.action_mode = settings.max_tracking_error, settings.action_mode
        self.render_mode = settings.render_mode
        self.observation_layout = settings.observation_layout
        self.observation_space = settings.observation_space()
        self.action_space = settings.action_space()
        # One frame per control step in human mode plays in real time.
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.control_dt)}

        self.servo = SERVOS[settings.inner_loop](self.robot)
        self.state = PlantState()
        from wmr_gym.kernel import compiled_plant

        # The inner loop compiled (wmr_gym.kernel, with numba) where it applies, else plant.advance on floats.
        self._compiled = compiled_plant(self.servo, settings.disturbance, self.robot, one_robot=True)
        #: Which implementation steps the physics: "numba" (:mod:`wmr_gym.kernel`) or "python" (floats).
        self.physics_backend = "python" if self._compiled is None else "numba"
        self._kernel_params: Any = None
        #: The current episode's reference (None before the first reset).
        self.reference: ReferenceTrajectory | None = None
        self._reference_key: Any = None
        self._ref_pose: list[list[float]] = []
        self._ref_velocity: list[list[float]] = []
        self._preview = np.zeros((0, 2 * self.observation_layout.preview_steps), np.float32)
        self._reference_path = np.zeros((0, 3))
        self._disturbance_params: tuple[float, ...] = ()
        self._step = 0
        self._t = 0.0
        self._error = (0.0, 0.0, 0.0)
        self._command = (0.0, 0.0)
        self._action_changed = False
        self._episode_ready = False
        self._trail: list[tuple[float, float]] = []
        self._renderer: Any = None
        # Robustness conditions (None where off): the true plant, the episode's noise, the commands in flight.
        self._plant: Any = None
        self._plant_info: list[float] = []
        self._noise_rng: np.random.Generator | None = None
        self._observation_noise: np.ndarray | None = None
        self._servo_noise: np.ndarray | None = None
        self._delay = CommandDelay(settings.action_delay) if settings.action_delay else None
        # The observation option command_history: the last commands given, oldest first (empty when off).
        self._history = np.zeros((self.observation_layout.command_history, 2))
        self._flag_key = settings.flag_key

    # --- reset ---------------------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        start = draw_episode(self.settings, self.np_random)
        self._disturbance_params = tuple(float(p) for p in start.disturbance_params)
        if self._compiled is not None:
            self._kernel_params = self._compiled.disturbance_array(self._disturbance_params)
        key = reference_key(start.episode)
        if key is None or key != self._reference_key:
            reference = self.reference = episode_reference(self.settings, start.episode)
            # Lists of floats: indexing them per step is several times cheaper than indexing numpy rows.
            self._ref_pose = reference.pose.tolist()
            self._ref_velocity = reference.velocity.tolist()
            self._preview = preview_rows(self.settings, reference)
            self._reference_path = reference.pose[: self.max_steps + 1]  # one view a reference: the renderer's key
            self._reference_key = key
        (x, y, theta), (v, w) = start.pose, start.velocity
        self.state = PlantState(x=x, y=y, theta=theta, v=v, w=w)
        self.servo.reset(v, w)
        if self.settings.plant_differs:
            assert start.plant_robot is not None  # draw_episode draws a plant whenever it may differ
            self._plant = plant_params(start.plant_robot)
            self._plant_info = plant_info(start.plant_robot)
        self._noise_rng = start.noise_rng
        if self._noise_rng is not None:
            self._observation_noise, self._servo_noise = draw_noise_block(self.settings, self._noise_rng)
        if self._delay is not None:
            self._delay.clear()
        self._history[...] = 0.0
        self._step = 0
        self._t = 0.0
        self._command = (0.0, 0.0)
        self._action_changed = False
        self._trail = [(x, y)] if self.render_mode is not None else []
        self._episode_ready = True
        self._error = self._tracking_error(0)
        return self._observation(), self._info()

    # --- step ----------------------------------------------------------------------------------------------

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._episode_ready:
            raise RuntimeError("call reset() before step(), and again after an episode ends")
        settings, s = self.settings, self.state
        s1, s2 = as_action_pair(action)
        v_c, w_c, self._action_changed = action_to_command(s1, s2, self.action_mode, self.robot, SCALAR_RULES)
        if len(self._history):
            push_command_history(self._history, v_c, w_c, self.robot)
        if self._delay is not None:
            v_c, w_c = self._delay.push(v_c, w_c, self._step)
        self._command = (v_c, w_c)
        cost_start = self._cost(self._step, v_c, w_c)
        servo_noise = None if self._servo_noise is None else self._servo_noise[self._step % NOISE_BLOCK]
        try:
            if self._compiled is not None:
                self._compiled.advance(
                    s,
                    self._kernel_params,
                    v_c,
                    w_c,
                    self._t,
                    self.inner_dt,
                    self.substeps,
                    plant=self._plant,
                    torque_limit=settings.torque_limit,
                    servo_noise=servo_noise,
                )
            else:
                advance(
                    s,
                    self.servo,
                    self.disturbance,
                    self._disturbance_params,
                    v_c,
                    w_c,
                    self._t,
                    self.inner_dt,
                    self.substeps,
                    self.robot,
                    SCALAR_RULES,
                    plant=self._plant,
                    torque_limit=settings.torque_limit,
                    servo_noise=servo_noise,
                )
        except (ValueError, OverflowError):
            # math's sin and cos raise on an infinite angle: the state has diverged, so the episode ends below
            # as a non-finite one, as the vector env's numpy would have it.
            s.x = s.y = s.theta = s.v = s.w = math.nan
        self._step += 1
        self._t = self._step * self.control_dt
        if self._noise_rng is not None and self._step % NOISE_BLOCK == 0:
            self._observation_noise, self._servo_noise = draw_noise_block(settings, self._noise_rng)
        self._error = self._tracking_error(self._step)
        reward = step_reward(cost_start, self._cost(self._step, v_c, w_c), self.control_dt)
        terminated = is_terminated(self._error[0], self._error[1], s.theta, s.v, s.w, settings, SCALAR_RULES)
        truncated = not terminated and self._step >= self.max_steps
        observation = self._observation()
        if terminated:
            reward = early_end_reward(reward, self._step, settings, SCALAR_RULES)
            observation = clip_terminal_observation(observation, cast(spaces.Box, self.observation_space))
        if terminated or truncated:
            self._episode_ready = False
        if self.render_mode is not None:
            self._trail.append((s.x, s.y))
            if self.render_mode == "human":
                self.render()
        return observation, float(reward), bool(terminated), truncated, self._info()

    # --- pieces --------------------------------------------------------------------------------------------

    def _tracking_error(self, k: int) -> tuple[float, float, float]:
        s = self.state
        x_r, y_r, th_r = self._ref_pose[k]
        error: tuple[float, float, float] = SCALAR_RULES.tracking_error(s.x, s.y, s.theta, x_r, y_r, th_r)
        return error

    def _cost(self, k: int, v_c: float, w_c: float) -> float:
        x_e, y_e, th_e = self._error
        v_r, w_r = self._ref_velocity[k]
        cost: float = step_cost(x_e, y_e, th_e, v_r, w_r, v_c, w_c, self.robot, self.weights, SCALAR_RULES)
        return cost

    def _observation(self) -> np.ndarray:
        obs = np.empty(self.observation_layout.size, dtype=np.float32)
        s = self.state
        v_r, w_r = self._ref_velocity[self._step]
        if self._observation_noise is None:
            obs[:8] = observation_head(self._error, s.v, s.w, v_r, w_r, SCALAR_RULES)
        else:
            # What the policy sees: the error of the measured pose and the measured velocities.
            x_r, y_r, th_r = self._ref_pose[self._step]
            nx, ny, nth, nv, nw = self._observation_noise[self._step % NOISE_BLOCK].tolist()
            error = SCALAR_RULES.tracking_error(s.x + nx, s.y + ny, s.theta + nth, x_r, y_r, th_r)
            obs[:8] = observation_head(error, s.v + nv, s.w + nw, v_r, w_r, SCALAR_RULES)
        layout = self.observation_layout
        if len(self._history) or layout.torque_limit_entries:
            obs[layout.preview] = self._preview[self._step]
            obs[layout.commands] = self._history.ravel()
            obs[layout.inverse_torque_limit] = self.settings.inverse_torque_limit
        else:
            obs[8:] = self._preview[self._step]
        return obs

    def _info(self) -> dict[str, Any]:
        values = info_columns(
            self._t,
            self.state,
            self._ref_pose[self._step],
            self._ref_velocity[self._step],
            self._error,
            self._command,
            self.robot,
        )
        # One new array per step and views into it (one numpy call instead of eight; the fields do not overlap).
        block = np.array(values)
        info: dict[str, Any] = {
            key: values[start] if width == 1 else block[start : start + width] for key, start, width in _INFO_LAYOUT
        }
        info[self._flag_key] = bool(self._action_changed)
        info["torque_saturated"] = bool(self.state.saturated)
        if self._plant is not None:
            info["plant_robot"] = np.array(self._plant_info)
        if self.servo.has_estimate:
            info["disturbance_estimate"] = np.array(self.servo.disturbance_estimate())
        return info

    # --- rendering -----------------------------------------------------------------------------------------

    def render_frame(self) -> RenderFrame:
        """What :meth:`render` draws now, as an explicit :class:`~wmr_gym.rendering.RenderFrame`."""
        if self.reference is None:
            raise RuntimeError("call reset() before render()")
        s = self.state
        x_r, y_r, _ = self._ref_pose[self._step]
        return RenderFrame(
            t=self._t,
            pose=(s.x, s.y, s.theta),
            trail=self._trail,
            reference_path=self._reference_path,
            reference_now=(x_r, y_r),
            tracking_error=self._error,
            command=self._command,
            render_fps=self.metadata["render_fps"],
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human' to gym.make"
            )
            return None
        frame = self.render_frame()
        from wmr_gym.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.render_mode, self.robot)
        image: np.ndarray | None = self._renderer.draw(frame)
        return image

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- pickling and copying --------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        # A matplotlib figure neither pickles nor deep-copies into a working canvas: the copy draws its own.
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state


WMRTrackEnv.__init__.__signature__ = config_signature()  # type: ignore[attr-defined]
