"""The episode rules of ``WMRTrack-v0``, written once for the single env and the vector env.

Above the physics (:mod:`wmr_gym.plant`, :mod:`wmr_gym.kernel`) an episode has rules: which keyword arguments
an env takes and what they must be (:class:`EnvConfig`, :func:`make_settings`), how an episode is drawn and its
reference tabulated (:func:`draw_episode`, :func:`episode_reference`, :func:`preview_rows`), how an action
becomes a command (:func:`action_to_command`), the reward (:func:`step_cost`, :func:`step_reward`), when an
episode ends (:func:`is_terminated`, :func:`early_end_reward`), what the policy observes
(:func:`observation_head`, :func:`clip_terminal_observation`) and what ``info`` reports (:data:`INFO_FIELDS`,
:func:`info_columns`). Each rule is a plain function of floats or numpy arrays, written against an ``ops``
namespace (:data:`SCALAR_RULES` for one robot on Python floats, :data:`ARRAY_RULES` for many on numpy), the
way :mod:`wmr_gym.model` writes the equations once for floats, numpy and CasADi. The envs
(:class:`wmr_gym.env.WMRTrackEnv`, :class:`wmr_gym.vector.WMRTrackVectorEnv`) are thin shells that hold the
state and call these, the split of Gymnasium's functional envs.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import operator
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wmr_gym.disturbances import make_disturbance
from wmr_gym.model import (
    CostWeights,
    RobotParams,
    clip_scalar,
    constraint_value,
    diamond_to_velocity,
    kinematic_error_control,
    project_onto_diamond,
    stage_cost,
    tracking_error,
    velocity_to_diamond,
    wrap_angle,
    wrap_angle_scalar,
)
from wmr_gym.observation import ObservationLayout
from wmr_gym.references import SCENARIOS, Episode, ReferenceTrajectory, Scenario, integrate_reference
from wmr_gym.servo import SERVOS
from wmr_gym.validation import (
    PARAMETER_RANGE,
    check_ceiling,
    check_choice,
    check_instance,
    check_number,
    check_positive,
    check_real_array,
    check_vector,
    check_whole,
    whole_ratio,
)

ACTION_MODES = ("normalized", "velocity")
#: Measured velocities beyond this many times ``(a, b)`` mean the servo has diverged: the episode terminates.
VELOCITY_BOUND = 10.0

# Ceilings on the size and rate arguments, so that no argument makes ``gym.make`` or ``reset`` of one robot
# allocate more than about 1 GiB or take more than about a second (tabulating a reference costs 4-7 us a row
# here). A vector env of a random scenario tabulates one reference per lane, so its reset takes num_envs times
# as long (about 10 ms a lane at the default 20 s).
#: Rows of one reference table (control steps of the episode plus its preview): 100,000 rows are 1,000 s at
#: the paper's ``h = 0.01`` (10,000 s at 0.1) and take about 0.5 s and 0.14 GiB to tabulate.
MAX_REFERENCE_ROWS = 100_000
#: Preview points of the observation.
MAX_PREVIEW_STEPS = 1_000
#: Inner (servo) steps per control step: 1,000 are about 4 ms a step for one robot.
MAX_SUBSTEPS = 1_000
#: Bytes the reference tables of one env may take (the vector env holds one table per distinct reference).
MAX_TABLE_BYTES = 1 << 30
#: Bytes a vector env may allocate in all (its lanes' state, reference and observation arrays; see
#: :func:`vector_env_bytes`), the same 1 GiB as the reference tables alone.
MAX_VECTOR_BYTES = 1 << 30
#: Largest ``max_tracking_error`` [m] and start noise [m]: far beyond any robot's workspace, and small enough
#: that the early-end penalty ``max(P) e_max^2`` per second stays a finite float.
MAX_DISTANCE = 1e6
#: Longest control step [s].
MAX_CONTROL_DT = 10.0
#: Largest observation or servo noise standard deviation (m, rad, m/s, rad/s alike).
MAX_NOISE = 100.0
#: Longest action delay [control steps].
MAX_ACTION_DELAY = 1_000
#: The most past commands the observation may hold (``command_history``).
MAX_COMMAND_HISTORY = 100
#: Largest wheel torque limit [N m].
MAX_TORQUE = 1e6
#: Largest relative spread of ``robot_randomization`` (a parameter stays positive).
MAX_SPREAD = 0.9
#: The parameters ``robot_randomization`` draws, in the order they are drawn.
RANDOMIZED_PARAMETERS = ("m", "I0", "r", "d", "L")
#: A combined, moderate setting of every robustness condition (``WMRTrack-v0``'s keyword arguments): the true
#: robot 15 % heavier (mass and inertia) than the nominal model and a further +-5 % per episode on every
#: parameter, 1 cm / 0.01 rad pose noise and 0.02 m/s, 0.02 rad/s velocity noise, 5 mm/s encoder noise, one
#: control step of delay and 8 N m motors. The robustness benchmark's "realistic" level and a CI rollout use it.
REALISTIC_CONDITIONS: dict[str, Any] = {
    "plant_robot": RobotParams(m=4.0 * 1.15, I0=2.5 * 1.15),
    "robot_randomization": 0.05,
    "observation_noise": (0.01, 0.01, 0.01, 0.02, 0.02),
    "servo_noise": (0.005, 0.005),
    "action_delay": 1,
    "torque_limit": 8.0,
}
#: The measured values (pose, velocities) are clipped this many standard deviations from the true ones.
NOISE_SIGMAS = 6.0
#: Control steps of noise drawn at once per robot (the vector env draws every lane in the same blocks).
NOISE_BLOCK = 128


@dataclass(frozen=True)
class EnvConfig:
    """The keyword arguments of ``WMRTrack-v0`` and their defaults, declared here and nowhere else.

    :class:`~wmr_gym.env.WMRTrackEnv` and :class:`~wmr_gym.vector.WMRTrackVectorEnv` take exactly these (their
    signatures are generated from this class); :func:`make_settings` checks them. The meaning of each is in
    :class:`~wmr_gym.env.WMRTrackEnv`'s Arguments table.
    """

    scenario: str | Scenario = "circle"
    disturbance: Any = "paper"
    inner_loop: str = "adrc"
    control_dt: float = 0.01
    inner_dt: float = 0.001
    preview_steps: int = 30
    preview_dt: float = 0.1
    duration: float | None = None
    initial_pose: Sequence[float] | None = None
    initial_pose_noise: float | Sequence[float] = 0.0
    initial_velocity: Sequence[float] | None = None
    robot: RobotParams | None = None
    reward_weights: CostWeights | None = None
    max_tracking_error: float = 10.0
    action_mode: str = "normalized"
    render_mode: str | None = None
    # Robustness conditions; each off by default, and off exactly (the paper's plant, bit for bit).
    plant_robot: RobotParams | Mapping[str, float] | None = None
    robot_randomization: float | Mapping[str, float] = 0.0
    observation_noise: float | Sequence[float] = 0.0
    servo_noise: float | Sequence[float] = 0.0
    action_delay: int = 0
    torque_limit: float | Sequence[float] | None = None
    # Observation options, off by default (and then the paper's observation, bit for bit).
    command_history: int = 0
    observe_torque_limit: bool = False


CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))
#: The robustness conditions' keyword arguments (:data:`REALISTIC_CONDITIONS` sets each of them).
ROBUSTNESS_FIELDS = (
    "plant_robot",
    "robot_randomization",
    "observation_noise",
    "servo_noise",
    "action_delay",
    "torque_limit",
)


def config_signature(leading: Sequence[inspect.Parameter] = ()) -> inspect.Signature:
    """A signature ``(self, *leading, *, <the fields of EnvConfig with their defaults>)`` for an env's
    ``__init__``, so ``help()`` and IDEs show the keyword arguments while their defaults stay in one place."""
    params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD), *leading]
    params += [
        inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default, annotation=f.type)
        for f in dataclasses.fields(EnvConfig)
    ]
    return inspect.Signature(params)


def make_config(kwargs: dict[str, Any]) -> EnvConfig:
    """:class:`EnvConfig` from keyword arguments.

    :raises TypeError: for an argument the env does not take, listing the ones it does (as Python does for an
        unknown keyword).
    """
    unknown = sorted(set(kwargs) - set(CONFIG_FIELDS))
    if unknown:
        raise TypeError(f"WMRTrack-v0 got unexpected keyword argument(s) {unknown}; valid ones: {list(CONFIG_FIELDS)}")
    return EnvConfig(**kwargs)


@dataclass(frozen=True)
class EnvSettings:
    """The checked keyword arguments of ``WMRTrack-v0`` plus what follows from them, shared by both envs so
    that they accept and reject exactly the same input (built by :func:`make_settings`).

    ``substeps`` inner steps a control step, ``preview_stride`` control steps between preview points,
    ``max_steps`` control steps an episode.
    """

    config: EnvConfig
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
    plant_robot: RobotParams | None = None
    robot_randomization: tuple[tuple[str, float], ...] = ()
    observation_noise: np.ndarray | None = None
    servo_noise: np.ndarray | None = None
    action_delay: int = 0
    torque_limit: tuple[float, float] | None = None

    @property
    def plant_differs(self) -> bool:
        """Whether the true plant may differ from the nominal ``robot`` (``plant_robot`` or a randomization)."""
        return self.plant_robot is not None or bool(self.robot_randomization)

    @property
    def noisy(self) -> bool:
        """Whether the episode draws noise (on the observation or on the servo's measurement)."""
        return self.observation_noise is not None or self.servo_noise is not None

    @property
    def termination_cost_rate(self) -> float:
        """Reward lost per second left when an episode terminates early: ``max(P) max_tracking_error^2``."""
        return max(self.weights.P) * self.max_tracking_error**2

    @property
    def reference_steps(self) -> int:
        """Control steps the reference table spans: the episode plus the preview beyond its last step."""
        return self.max_steps + self.observation_layout.preview_steps * self.preview_stride

    @property
    def table_bytes(self) -> int:
        """Bytes of one tabulated reference: its poses and velocities and the preview rows of every step."""
        return (self.reference_steps + 1) * 5 * 8 + (self.max_steps + 1) * 2 * self.observation_layout.preview_steps * 4

    @property
    def flag_key(self) -> str:
        """The info key of the action's flag: ``action_clipped`` or ``command_projected``."""
        return "action_clipped" if self.action_mode == "normalized" else "command_projected"

    def observation_bound(self) -> np.ndarray:
        a, b = self.robot.a, self.robot.b
        # The error norm grows at most (|v| + |v_r| + d |w| + d |w_r|) <= 22 a within the velocity bounds, so
        # even the step that ends an episode stays inside the box.
        error = self.max_tracking_error + 22.0 * a * self.control_dt
        speed, turn = VELOCITY_BOUND * a, VELOCITY_BOUND * b
        if self.observation_noise is not None:
            # Measured values lie NOISE_SIGMAS standard deviations beyond the true ones at most (clipped there).
            sx, sy, _, sv, sw = NOISE_SIGMAS * self.observation_noise
            error, speed, turn = error + math.hypot(sx, sy), speed + sv, turn + sw
        head = [error, error, 1.0, 1.0, speed, turn, a, b]
        layout = self.observation_layout
        # The past commands are normalized actions, in [-1, 1] each. The inverse torque limit's bound is 1 for every
        # limit of 1 N m or more, so agents trained under different limits share one observation space.
        tail = [max(1.0, self.inverse_torque_limit)] * layout.torque_limit_entries
        return np.array(
            head + [a, b] * layout.preview_steps + [1.0, 1.0] * layout.command_history + tail, dtype=np.float32
        )

    @property
    def inverse_torque_limit(self) -> float:
        """``1 / tau_max`` [1/(N m)] of the smaller wheel's torque limit, 0 without one (``observe_torque_limit``)."""
        return 0.0 if self.torque_limit is None else 1.0 / min(self.torque_limit)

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


def make_settings(render_modes: Sequence[str], config: EnvConfig | None = None, **kwargs: Any) -> EnvSettings:
    """Check the keyword arguments of ``WMRTrack-v0`` (see :class:`~wmr_gym.env.WMRTrackEnv`) and derive the
    step counts.

    :param render_modes: the render modes the calling env supports.
    :param config: the arguments as an :class:`EnvConfig`; or give them as keywords.
    :raises ValueError: naming the argument and its valid choices, for any bad argument, and for sizes beyond
        the ceilings of this module (naming the limit and what it would have cost).
    """
    c = config if config is not None else make_config(kwargs)
    if isinstance(c.scenario, Scenario):
        scenario = c.scenario
    else:
        scenario = SCENARIOS[check_choice("scenario", c.scenario, SCENARIOS, "or a wmr_gym.references.Scenario")]
    disturbance = make_disturbance(c.disturbance)
    inner_loop = check_choice("inner_loop", c.inner_loop, SERVOS)
    robot = check_instance(
        "robot", c.robot if c.robot is not None else RobotParams(), RobotParams, "a wmr_gym.RobotParams"
    )
    weights = check_instance(
        "reward_weights",
        c.reward_weights if c.reward_weights is not None else CostWeights(),
        CostWeights,
        "a wmr_gym.CostWeights(P=..., R=...)",
    )
    action_mode = check_choice("action_mode", c.action_mode, ACTION_MODES)
    render_mode = check_choice("render_mode", c.render_mode, [*render_modes, None])
    control_dt = check_positive("control_dt", c.control_dt, high=MAX_CONTROL_DT, unit="s")
    inner_dt = check_positive("inner_dt", c.inner_dt, unit="s")
    substeps = whole_ratio("inner_dt", inner_dt, "control_dt", control_dt)
    if substeps > MAX_SUBSTEPS:
        # Either argument may be the one set: the message leads with inner_dt where it is not the default, else
        # with control_dt, and names the other beside it.
        pair = [f"inner_dt={inner_dt:g}", f"control_dt={control_dt:g}"]
        if c.inner_dt == EnvConfig.inner_dt:
            pair.reverse()
        raise ValueError(
            f"{pair[0]} with {pair[1]} would need {substeps:.4g} inner steps per control step, above the limit of "
            f"{MAX_SUBSTEPS:,} (about {4e-6 * substeps:.3g} s of servo integration per step of one robot); choose a "
            "larger inner_dt or a smaller control_dt"
        )
    preview_steps = check_whole("preview_steps", c.preview_steps, low=1, high=MAX_PREVIEW_STEPS)
    preview_dt = check_positive("preview_dt", c.preview_dt, unit="s")
    if preview_dt < control_dt * (1 - 2e-7):
        raise ValueError(
            f"control_dt={control_dt:g} > preview_dt={preview_dt:g}: preview_dt must be at least control_dt (the "
            "preview's points are whole control steps apart)"
        )
    preview_stride = whole_ratio("control_dt", control_dt, "preview_dt", preview_dt)
    duration = check_positive("duration", c.duration, unit="s") if c.duration is not None else scenario.duration
    ratio = duration / control_dt
    # The table holds the episode's rows plus the preview's reach beyond its end: blame whichever part overflows.
    preview_reach = preview_steps * preview_stride
    check_ceiling(
        "duration" if ratio > preview_reach else "preview_dt",
        ratio + preview_reach,
        MAX_REFERENCE_ROWS,
        f"reference table rows at control_dt={control_dt:g} (with the preview)",
        f"about {5e-6 * ratio:.3g} s and {ratio * (80 + 8 * preview_steps) / 2**30:.3g} GiB to tabulate at "
        "each reset; a longer control_dt tabulates fewer rows",
    )
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 2e-7 * max(1.0, ratio):
        raise ValueError(
            f"duration={duration:g} must be a whole number of control steps control_dt={control_dt:g} "
            f"(got {ratio:.6g} steps); e.g. duration={max(1, steps) * control_dt:g}"
        )
    pose = None
    if c.initial_pose is not None:
        pose = tuple(
            check_vector(
                "initial_pose", c.initial_pose, 3, "(x [m], y [m], theta [rad])", low=-MAX_DISTANCE, high=MAX_DISTANCE
            ).tolist()
        )
    noise = check_vector(
        "initial_pose_noise",
        c.initial_pose_noise,
        3,
        "(half-widths x [m], y [m], theta [rad]) >= 0",
        low=0.0,
        high=MAX_DISTANCE,
        broadcast=True,
    )
    velocity = None
    if c.initial_velocity is not None:
        velocity = _check_initial_velocity(c.initial_velocity, robot)
    max_error = check_positive("max_tracking_error", c.max_tracking_error, high=MAX_DISTANCE, unit="m")
    plant_robot = None
    if isinstance(c.plant_robot, Mapping):
        # A mapping of RobotParams' fields (what a TOML, YAML or JSON config can hold); the rest stay nominal.
        valid = [f.name for f in dataclasses.fields(RobotParams)]
        unknown = sorted(set(map(str, c.plant_robot)) - set(valid))
        if unknown:
            raise ValueError(f"plant_robot has unknown key(s) {unknown}; valid keys (RobotParams' fields): {valid}")
        try:
            plant_robot = RobotParams(**c.plant_robot)
        except ValueError as error:
            raise ValueError(f"plant_robot={dict(c.plant_robot)!r}: {error}") from None
    elif c.plant_robot is not None:
        plant_robot = check_instance(
            "plant_robot", c.plant_robot, RobotParams, "None, a wmr_gym.RobotParams or a mapping of its fields"
        )
    spreads = _check_randomization(c.robot_randomization, plant_robot or robot)
    observation_noise = check_vector(
        "observation_noise",
        c.observation_noise,
        5,
        "(standard deviations of x [m], y [m], theta [rad], v [m/s], w [rad/s]) >= 0",
        low=0.0,
        high=MAX_NOISE,
        broadcast=True,
    )
    servo_noise = check_vector(
        "servo_noise",
        c.servo_noise,
        2,
        "(standard deviations of v [m/s], w [rad/s]) >= 0",
        low=0.0,
        high=MAX_NOISE,
        broadcast=True,
    )
    delay = check_whole("action_delay", c.action_delay, low=0, high=MAX_ACTION_DELAY)
    history = check_whole("command_history", c.command_history, low=0, high=MAX_COMMAND_HISTORY)
    if not isinstance(c.observe_torque_limit, (bool, np.bool_)):
        raise ValueError(f"observe_torque_limit must be True or False, got {c.observe_torque_limit!r}")
    torque_limit = None
    if c.torque_limit is not None:
        limits = check_vector(
            "torque_limit",
            c.torque_limit,
            2,
            "(left, right wheel torque limits [N m]) > 0",
            low=0.0,
            high=MAX_TORQUE,
            broadcast=True,
        )
        if np.any(limits <= 0):
            raise ValueError(
                f"torque_limit must be None or positive wheel torque limits [N m] (one number or "
                f"(left, right)), got {c.torque_limit!r}"
            )
        torque_limit = (float(limits[0]), float(limits[1]))
    return EnvSettings(
        config=c,
        scenario=scenario,
        disturbance=disturbance,
        inner_loop=inner_loop,
        robot=robot,
        weights=weights,
        control_dt=control_dt,
        inner_dt=inner_dt,
        substeps=substeps,
        preview_stride=preview_stride,
        duration=duration,
        max_steps=steps,
        initial_pose=pose,
        initial_pose_noise=noise,
        initial_velocity=velocity,
        max_tracking_error=max_error,
        action_mode=action_mode,
        render_mode=render_mode,
        observation_layout=ObservationLayout(preview_steps, preview_dt, history, int(bool(c.observe_torque_limit))),
        plant_robot=plant_robot,
        robot_randomization=spreads,
        observation_noise=observation_noise if np.any(observation_noise > 0) else None,
        servo_noise=servo_noise if np.any(servo_noise > 0) else None,
        action_delay=delay,
        torque_limit=torque_limit,
    )


def _check_initial_velocity(value: Any, robot: RobotParams) -> tuple[float, float]:
    """``initial_velocity`` as ``(v, w)``, within the bounds the observation space and the termination use,
    ``VELOCITY_BOUND (a, b)``: a start beyond them would be observed outside the space and end the first step.

    :raises ValueError: naming ``initial_velocity`` and both bounds.
    """
    v, w = check_vector("initial_velocity", value, 2, "(v [m/s], w [rad/s])").tolist()
    v_max, w_max = VELOCITY_BOUND * robot.a, VELOCITY_BOUND * robot.b
    if abs(v) > v_max or abs(w) > w_max:
        raise ValueError(
            f"initial_velocity must be (v [m/s], w [rad/s]) with |v| <= {v_max:g} and |w| <= {w_max:g} "
            f"({VELOCITY_BOUND:g} (a, b) of the robot, the observation space's and the termination's "
            f"bounds), got {value!r}"
        )
    return float(v), float(w)


def _check_randomization(value: Any, robot: RobotParams) -> tuple[tuple[str, float], ...]:
    """``robot_randomization`` as ``((name, spread), ...)`` in the order of :data:`RANDOMIZED_PARAMETERS`, spreads
    > 0 only.

    :raises ValueError: for spreads outside ``[0, 1)``, unknown names, or spreads that can make the reduced
        inertia ``I0 - m d^2`` non-positive.
    """
    names = RANDOMIZED_PARAMETERS
    if isinstance(value, Mapping):
        unknown = sorted(set(map(str, value)) - set(names))
        if unknown:
            raise ValueError(f"robot_randomization has unknown parameter(s) {unknown}; valid choices: {list(names)}")
        spreads = {
            name: check_number(f"robot_randomization[{name!r}]", value[name], 0.0, MAX_SPREAD, "a relative spread")
            for name in value
        }
    else:
        spread = check_number(
            "robot_randomization",
            value,
            0.0,
            MAX_SPREAD,
            "a relative spread (one number, or a mapping over m, I0, r, d, L)",
        )
        spreads = {name: spread for name in names}
    low = {name: 1.0 - spreads.get(name, 0.0) for name in names}
    high = {name: 1.0 + spreads.get(name, 0.0) for name in names}
    # Every draw is a RobotParams, so it must stay in the parameters' range, as the nominal robot does.
    for name in names:
        drawn = (getattr(robot, name) * low[name], getattr(robot, name) * high[name])
        if drawn[0] < PARAMETER_RANGE[0] or drawn[1] > PARAMETER_RANGE[1]:
            raise ValueError(
                f"robot_randomization={value!r} can draw {name} in [{drawn[0]:g}, {drawn[1]:g}], outside "
                f"RobotParams' range [{PARAMETER_RANGE[0]:g}, {PARAMETER_RANGE[1]:g}]; narrow its spread"
            )
    if robot.I0 * low["I0"] <= robot.m * high["m"] * (robot.d * high["d"]) ** 2:
        raise ValueError(
            f"robot_randomization={value!r} can draw I0 <= m d^2 (no positive reduced inertia) for "
            f"{robot}: narrow the spreads of m, I0 or d"
        )
    return tuple((name, spreads[name]) for name in names if spreads.get(name, 0.0) > 0)


def check_table_memory(settings: EnvSettings, tables: int, name: str = "num_envs") -> None:
    """Refuse an env that would hold ``tables`` reference tables of more than :data:`MAX_TABLE_BYTES` in all.

    :raises ValueError: naming ``name``, the limit and the memory it would have taken.
    """
    total = tables * settings.table_bytes
    if total > MAX_TABLE_BYTES:
        raise ValueError(
            f"{name}={tables} with duration={settings.duration:g} s, control_dt={settings.control_dt:g} "
            f"and preview_steps={settings.observation_layout.preview_steps} would hold "
            f"{total / 2**30:.3g} GiB of reference tables, above the limit of "
            f"{MAX_TABLE_BYTES / 2**30:g} GiB; "
            "use fewer envs, a shorter duration or a coarser control_dt"
        )


def vector_env_bytes(settings: EnvSettings, num_envs: int, shared_table: bool) -> int:
    """An upper estimate of the bytes a vector env of ``num_envs`` lanes allocates at its peak (construction,
    reset and its steps), from its arrays' sizes; from 50 lanes on, ``tracemalloc``'s peak is 60-95 % of it for
    the default arguments, long previews, noise, delays and random references alike.

    Per lane: about 2 kB of state and bookkeeping (Python objects included); 12 bytes per observation entry (the
    float32 observation and the step's copies of it); the commands in flight; with noise, the lane's noise
    generator and three times its float64 noise blocks (``NOISE_BLOCK`` steps of the observation's 5 numbers and
    the servo's 2 per inner step). Per reference table (one in all for a deterministic scenario, else one a lane):
    its rows and the reference it was tabulated from, half again while the tables grow, plus four tables' worth
    once for the tabulation's intermediate arrays.

    :param shared_table: whether the lanes share one reference table (a deterministic scenario).
    """
    table = _table_bytes(settings)
    tables = table if shared_table else num_envs * table * 3 // 2
    return num_envs * _lane_bytes(settings) + tables + 4 * table


def _lane_bytes(settings: EnvSettings) -> int:
    lane = 2048 + 12 * settings.observation_layout.size + 16 * (settings.action_delay + 1)
    if settings.noisy:
        widths = (5 if settings.observation_noise is not None else 0) + (
            2 * settings.substeps if settings.servo_noise is not None else 0
        )
        lane += 4096 + 3 * 8 * NOISE_BLOCK * widths
    return lane


def _table_bytes(settings: EnvSettings) -> int:
    return settings.table_bytes + (settings.reference_steps + 1) * 5 * 8


def max_num_envs(settings: EnvSettings, shared_table: bool) -> int:
    """The most lanes whose :func:`vector_env_bytes` fit in :data:`MAX_VECTOR_BYTES` with these settings (0 where
    not even one does)."""
    lane, table = _lane_bytes(settings), _table_bytes(settings)
    room = MAX_VECTOR_BYTES - (5 if shared_table else 4) * table
    return max(0, room // lane if shared_table else room // (lane + table * 3 // 2))


def check_vector_memory(settings: EnvSettings, num_envs: int, shared_table: bool) -> None:
    """Refuse a vector env that would allocate more than :data:`MAX_VECTOR_BYTES` (:func:`vector_env_bytes`).

    :raises ValueError: naming ``num_envs``, the limit, the memory it would have taken and the most lanes that
        fit with the other arguments as given (:func:`max_num_envs`).
    """
    total = vector_env_bytes(settings, num_envs, shared_table)
    if total > MAX_VECTOR_BYTES:
        fits = max_num_envs(settings, shared_table)
        raise ValueError(
            f"num_envs={num_envs} would allocate about {total / 2**30:.3g} GiB of state, reference and "
            f"observation arrays, above the limit of {MAX_VECTOR_BYTES / 2**30:g} GiB; with these "
            f"arguments at most num_envs={fits:,} fit"
        )


# --- the episode's draw and its reference ------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeStart:
    """One robot's episode as drawn at reset (see :func:`draw_episode`): the scenario's draw, the disturbance's
    parameters, the robot's start pose and velocity, the true plant (None: the nominal robot) and the generator
    of the episode's noise (None: no noise)."""

    episode: Episode
    disturbance_params: np.ndarray
    pose: tuple[float, float, float]
    velocity: tuple[float, float]
    plant_robot: RobotParams | None = None
    noise_rng: np.random.Generator | None = None


def draw_episode(settings: EnvSettings, rng: np.random.Generator) -> EpisodeStart:
    """Draw one robot's episode from its own generator.

    Both envs call this, so the draws come in one order (scenario, disturbance, start noise, then, only where
    the option is on, the plant's parameters and the seed of the episode's noise) and a seed gives the same
    episode in the single env and in any lane of the vector env.
    """
    episode = settings.scenario.draw(rng, settings.robot)
    params = np.asarray(settings.disturbance.sample_parameters(rng), dtype=float)
    pose = np.asarray(settings.initial_pose if settings.initial_pose is not None else episode.robot_pose, dtype=float)
    if np.any(settings.initial_pose_noise > 0):
        pose = pose + rng.uniform(-settings.initial_pose_noise, settings.initial_pose_noise)
    velocity = settings.initial_velocity if settings.initial_velocity is not None else episode.robot_velocity
    plant = settings.plant_robot
    if settings.robot_randomization:
        base = plant or settings.robot
        factors = rng.uniform(-1.0, 1.0, len(settings.robot_randomization))
        plant = dataclasses.replace(
            base,
            **{
                name: getattr(base, name) * (1.0 + spread * factor)
                for (name, spread), factor in zip(settings.robot_randomization, factors)
            },
        )
    # The noise has a generator of its own, seeded from the episode's: its draws, in blocks, never shift the
    # next episode's draws, and a lane of the vector env draws the same noise as the single env.
    noise_rng = np.random.default_rng(int(rng.integers(2**63))) if settings.noisy else None
    return EpisodeStart(
        episode,
        params,
        (float(pose[0]), float(pose[1]), float(pose[2])),
        (float(velocity[0]), float(velocity[1])),
        plant,
        noise_rng,
    )


def draw_noise_block(settings: EnvSettings, rng: np.random.Generator) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The next :data:`NOISE_BLOCK` control steps of an episode's noise: zero-mean Gaussian, truncated at
    :data:`NOISE_SIGMAS` standard deviations.

    :return: ``(observation, servo)``: ``(NOISE_BLOCK, 5)`` noise on the measured ``x, y, theta, v, w`` (or None)
        and ``(NOISE_BLOCK, substeps, 2)`` noise on the servo's measured ``v, w`` at each inner step (or None),
        drawn in that order.
    """
    observation = servo = None
    if settings.observation_noise is not None:
        observation = np.clip(rng.standard_normal((NOISE_BLOCK, 5)), -NOISE_SIGMAS, NOISE_SIGMAS)
        observation *= settings.observation_noise
    if settings.servo_noise is not None:
        servo = np.clip(rng.standard_normal((NOISE_BLOCK, settings.substeps, 2)), -NOISE_SIGMAS, NOISE_SIGMAS)
        servo *= settings.servo_noise
    return observation, servo


def push_command_history(history: np.ndarray, v_c: Any, w_c: Any, robot: RobotParams) -> None:
    """Shift the last commands (``(k, 2)``, or ``(lanes, k, 2)``) by one, oldest out, and put the command given
    ``(v_c, w_c)`` last as its normalized action (the exact inverse of the diamond's map)."""
    if history.shape[-2] == 0:
        return
    history[..., :-1, :] = history[..., 1:, :]
    s1, s2 = velocity_to_diamond(v_c, w_c, robot)
    history[..., -1, 0] = s1
    history[..., -1, 1] = s2


class CommandDelay:
    """The commands in flight when actions act ``delay`` control steps late: the command applied during step
    ``t`` is the one given at step ``t - delay``; the first ``delay`` steps apply the stop command ``(0, 0)``.

    A ring of ``delay`` commands, for one robot (``lanes=None``) or per lane of the vector env.
    """

    def __init__(self, delay: int, lanes: int | None = None) -> None:
        self.delay = delay
        self.queue = np.zeros((delay, 2) if lanes is None else (lanes, delay, 2))
        # Per lane, the flat index of its slot 0 in each of the queue's two columns (read and written by take/put:
        # a third of the time of the (lanes, slot) fancy indexing at 256 lanes).
        self._first = None if lanes is None else np.arange(lanes) * delay * 2

    def clear(self, lanes: Any = None) -> None:
        """Empty the ring (of ``lanes`` only, in the vector env): a new episode starts with nothing in flight."""
        if lanes is None:
            self.queue[...] = 0.0
        else:
            self.queue[lanes] = 0.0

    def push(self, v_c: Any, w_c: Any, step: Any) -> tuple[Any, Any]:
        """Queue the command given at ``step`` (an int, or per-lane steps) and return the one to apply now."""
        if self._first is None:
            slot = step % self.delay
            applied = float(self.queue[slot, 0]), float(self.queue[slot, 1])
            self.queue[slot] = v_c, w_c
            return applied
        flat = self.queue.reshape(-1)
        index = self._first if self.delay == 1 else self._first + 2 * (step % self.delay)
        applied_v, applied_w = flat.take(index), flat.take(index + 1)
        flat.put(index, v_c)
        flat.put(index + 1, w_c)
        return applied_v, applied_w


def reference_key(episode: Episode) -> Any:
    """A key under which an episode's tabulated reference may be kept and shared, or None.

    A plain function of ``t`` from the same start tabulates to the same table (the lane change's takes ~20 ms to
    build), so it is kept across resets and shared between lanes; any other callable (a random scenario's
    :class:`~wmr_gym.references.RandomProfile`) is new each episode.
    """
    if isinstance(episode.profile, types.FunctionType):
        return episode.profile, episode.reference_start
    return None


def episode_reference(settings: EnvSettings, episode: Episode) -> ReferenceTrajectory:
    """Tabulate the episode's reference at ``control_dt`` over the episode and the preview beyond it
    (``settings.reference_steps + 1`` rows), after checking it stays within the robot's velocity limits."""
    reference = integrate_reference(
        episode.profile,
        episode.reference_start,
        settings.reference_steps * settings.control_dt,
        settings.control_dt,
        settings.robot.d,
    )
    robot = settings.robot
    v_r, w_r = reference.velocity[:, 0], reference.velocity[:, 1]
    worst = float(np.max(constraint_value(v_r, w_r, robot)))
    if worst > 1.0:
        raise ValueError(
            f"scenario {settings.scenario.name!r} has reference velocities outside the robot's diamond "
            f"(25): max |v_r|/a + |w_r|/b = {worst:.4g} > 1 with a={robot.a}, b={robot.b}; slow the "
            "reference or pass a faster robot=RobotParams(...)"
        )
    if np.max(np.abs(v_r)) >= robot.a / math.sqrt(2):
        gym.logger.warn(
            f"scenario {settings.scenario.name!r} has |v_r| up to {np.max(np.abs(v_r)):.4g} >= a/sqrt(2) = "
            f"{robot.a / math.sqrt(2):.4g}: Lemma 1's terminal region (and the MPC's guarantee) needs less"
        )
    return reference


def preview_rows(settings: EnvSettings, reference: ReferenceTrajectory) -> np.ndarray:
    """The observation's preview at every control step of the episode, one float32 row a step: row ``k`` holds
    ``v_r, w_r`` at steps ``k + j preview_stride``, ``j = 1..N``, interleaved (one row gather fills a step's
    preview; a strided gather of the 2 N points costs ten times more)."""
    n = settings.max_steps + 1
    steps = np.arange(1, settings.observation_layout.preview_steps + 1)
    index = np.arange(n)[:, None] + settings.preview_stride * steps
    rows: np.ndarray = reference.velocity[index].reshape(n, -1).astype(np.float32)
    return rows


# --- the rules of a step, generic over floats (one robot) and numpy arrays (many) ---------------------------


def _scalar_tracking_error(
    x: float,
    y: float,
    theta: float,
    x_r: float,
    y_r: float,
    th_r: float,
) -> tuple[float, float, float]:
    if not math.isfinite(theta):  # math.cos raises on inf; numpy gives NaN, and the episode ends on it
        return math.nan, math.nan, math.nan
    x_e, y_e, th_e = tracking_error(x, y, theta, x_r, y_r, th_r, SCALAR_RULES)
    return x_e, y_e, wrap_angle_scalar(th_e)


def _array_tracking_error(x: Any, y: Any, theta: Any, x_r: Any, y_r: Any, th_r: Any) -> tuple[Any, Any, Any]:
    x_e, y_e, th_e = tracking_error(x, y, theta, x_r, y_r, th_r, np)
    return x_e, y_e, wrap_angle(th_e)


#: The rules' operations on Python floats (one robot): ``math`` is several times faster than numpy on scalars.
SCALAR_RULES = types.SimpleNamespace(
    cos=math.cos,
    sin=math.sin,
    fmax=max,
    fmin=min,
    isfinite=math.isfinite,
    hypot=math.hypot,
    clip=clip_scalar,
    any=bool,
    logical_not=operator.not_,
    where=lambda condition, yes, no: yes if condition else no,
    tracking_error=_scalar_tracking_error,
)
#: The rules' operations on numpy arrays of shape ``(num_envs,)``.
ARRAY_RULES = types.SimpleNamespace(
    cos=np.cos,
    sin=np.sin,
    fmax=np.fmax,
    fmin=np.fmin,
    isfinite=np.isfinite,
    hypot=np.hypot,
    clip=np.clip,
    any=np.any,
    logical_not=np.logical_not,
    where=np.where,
    tracking_error=_array_tracking_error,
)


def action_to_command(s1: Any, s2: Any, action_mode: str, robot: RobotParams, ops: Any) -> tuple[Any, Any, Any]:
    """The velocity command ``u_c = (v_c, w_c)`` of an action, and whether the action had to be changed.

    ``normalized``: ``(s1, s2)`` clipped to ``[-1, 1]^2`` (flagged when it was outside), then mapped exactly onto
    the diamond (25) by :func:`~wmr_gym.model.diamond_to_velocity`. ``velocity``: ``(s1, s2)`` is ``(v_c, w_c)``;
    a command outside the diamond is replaced by its Euclidean projection onto it (flagged).

    :return: ``(v_c, w_c, flag)``.
    """
    if action_mode == "normalized":
        flag = (abs(s1) > 1.0) | (abs(s2) > 1.0)
        if ops.any(flag):
            s1, s2 = ops.fmin(1.0, ops.fmax(-1.0, s1)), ops.fmin(1.0, ops.fmax(-1.0, s2))
        v_c, w_c = diamond_to_velocity(s1, s2, robot)
        return v_c, w_c, flag
    flag = constraint_value(s1, s2, robot) > 1.0
    if ops.any(flag):
        v_c, w_c = project_onto_diamond(s1, s2, robot)
        return v_c, w_c, flag
    return s1 * 1.0, s2 * 1.0, flag


def step_cost(
    x_e: Any,
    y_e: Any,
    theta_e: Any,
    v_r: Any,
    w_r: Any,
    v_c: Any,
    w_c: Any,
    robot: RobotParams,
    weights: CostWeights,
    ops: Any,
) -> Any:
    """The stage cost ``L`` of (26) at one instant, ``u_e`` of (5) from the command."""
    u1, u2 = kinematic_error_control(theta_e, v_c, w_c, v_r, w_r, robot.d, ops)
    return stage_cost(x_e, y_e, u1, u2, weights.P, weights.R)


def step_reward(cost_start: Any, cost_end: Any, control_dt: float) -> Any:
    """Minus the stage cost integrated over the control step by the trapezoid rule."""
    return -0.5 * control_dt * (cost_start + cost_end)


def is_terminated(x_e: Any, y_e: Any, theta: Any, v: Any, w: Any, settings: EnvSettings, ops: Any) -> Any:
    """Whether the episode ends here: ``||xi_e|| > max_tracking_error``, a state that is no longer finite, or a
    measured velocity beyond ``VELOCITY_BOUND (a, b)`` (the servo has diverged)."""
    robot = settings.robot
    return (
        ops.logical_not(ops.isfinite(x_e + y_e + theta + v + w))
        | (ops.hypot(x_e, y_e) > settings.max_tracking_error)
        | (abs(v) > VELOCITY_BOUND * robot.a)
        | (abs(w) > VELOCITY_BOUND * robot.b)
    )


def early_end_reward(reward: Any, steps_done: Any, settings: EnvSettings, ops: Any) -> Any:
    """The reward of a step that terminates the episode: ``max(P) max_tracking_error^2`` lost for every second
    left, so ending early never pays, plus the step's own reward (or one second's worth of that rate, where the
    step's reward is not finite)."""
    rate = settings.termination_cost_rate
    remaining = (settings.max_steps - steps_done) * settings.control_dt
    return -rate * remaining + ops.where(ops.isfinite(reward), reward, -rate * settings.control_dt)


def observation_head(error: tuple[Any, Any, Any], v: Any, w: Any, v_r: Any, w_r: Any, ops: Any) -> tuple[Any, ...]:
    """The observation's first 8 entries (see :class:`~wmr_gym.observation.ObservationLayout`):
    ``x_e, y_e, sin theta_e, cos theta_e, v, w, v_r, w_r``, from the measured error and velocities."""
    x_e, y_e, th_e = error
    return x_e, y_e, ops.sin(th_e), ops.cos(th_e), v, w, v_r, w_r


def clip_terminal_observation(observation: np.ndarray, space: spaces.Box) -> np.ndarray:
    """The observation of a step that terminates, in ``space``: the step may carry a velocity or error past the
    bound that ended the episode; NaN is read as 0 (documented)."""
    clipped: np.ndarray = np.clip(np.nan_to_num(observation, nan=0.0), space.low, space.high)
    return clipped


#: The info fields that are numbers, in order, with their widths (1 = a scalar); then come the bools (the
#: action's flag, ``action_clipped`` or ``command_projected``, and ``torque_saturated``), with the ADRC servo
#: ``disturbance_estimate``, and where the plant may differ from the nominal robot ``plant_robot``
#: (:data:`RANDOMIZED_PARAMETERS` of the episode's true plant).
INFO_FIELDS: tuple[tuple[str, int], ...] = (
    ("t", 1),
    ("pose", 3),
    ("reference_pose", 3),
    ("reference_velocity", 2),
    ("tracking_error", 3),
    ("command", 2),
    ("constraint_value", 1),
    ("velocity", 2),
    ("wheel_torques", 2),
    ("disturbance", 2),
)


def info_columns(
    t: Any,
    state: Any,
    reference_pose: Sequence[Any],
    reference_velocity: Sequence[Any],
    error: tuple[Any, Any, Any],
    command: tuple[Any, Any],
    robot: RobotParams,
) -> list[Any]:
    """The numbers of :data:`INFO_FIELDS`, flat and in order (floats for one robot, arrays for many).

    :param state: the :class:`~wmr_gym.plant.PlantState`.
    """
    v_c, w_c = command
    return [
        t,
        state.x,
        state.y,
        state.theta,
        *reference_pose,
        *reference_velocity,
        *error,
        v_c,
        w_c,
        constraint_value(v_c, w_c, robot),
        state.v,
        state.w,
        state.tau_l,
        state.tau_r,
        state.varpi1,
        state.varpi2,
    ]


def plant_info(plant: RobotParams) -> list[float]:
    """``info["plant_robot"]``: the true plant's :data:`RANDOMIZED_PARAMETERS` (``m, I0, r, d, L``)."""
    return [float(getattr(plant, name)) for name in RANDOMIZED_PARAMETERS]


# --- strict actions ---------------------------------------------------------------------------------------------


def as_actions(action: Any, shape: tuple[int, ...], name: str = "action") -> np.ndarray:
    """``action`` as a float64 array of ``shape``, if it is an array or (nested) sequence of real numbers.

    :raises ValueError: naming ``name``, for the wrong shape, strings, complex numbers, bools, containers of the
        wrong kind (a dict, a set, a generator) and entries that are not finite.
    """
    if type(action) is np.ndarray and action.dtype.kind == "f":  # the fast path of every vector step
        array = action
    else:
        array = check_real_array(name, action, str(shape))
    if array.shape != shape:
        label = "(num_envs, 2) = " if len(shape) == 2 else ""
        raise ValueError(f"{name} must have shape {label}{shape}, got shape {array.shape}: {action!r:.80}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        if array.ndim == 2:
            bad = np.flatnonzero(~np.isfinite(array).all(axis=1)).tolist()
            raise ValueError(f"{name} must be finite, got non-finite rows for envs {bad}")
        raise ValueError(f"{name} must be finite, got {action!r:.80}")
    return array


def as_action_pair(action: Any) -> tuple[float, float]:
    """One robot's action as two finite floats (:func:`as_actions` with shape ``(2,)``, its fast path for a
    float array written out: this runs every step of the single env).

    :raises ValueError: as :func:`as_actions`.
    """
    if type(action) is np.ndarray and action.dtype.kind == "f" and action.shape == (2,):
        s1, s2 = float(action[0]), float(action[1])
        if math.isfinite(s1) and math.isfinite(s2):
            return s1, s2
    array = as_actions(action, (2,))
    return float(array[0]), float(array[1])
