"""Reference trajectories ``q_r(t)``, ``u_r(t) = (v_r, w_r)`` of the virtual robot, and the test scenarios.

Every reference is defined by its velocities ``u_r(t)`` (from the paper's formulas where it gives them) and a
start pose; the poses are integrated from them through kinematics (1) (:func:`integrate_reference`), so
``q_r' = S(q_r) u_r`` holds up to the integration error (about 1e-9 m on the default 1 ms grid).

With ``d != 0`` a path given by formulas is the path of the axle centre ``p``, not of the mass centre ``o``
(``p' = v (cos theta, sin theta)`` by (1)). Since ``theta_r' = w_r``, the offset term of (1) integrates in closed
form, ``int d w_r (-sin, cos)(theta_r) dt = d (cos theta_r - cos theta_r(0), sin theta_r - sin theta_r(0))``: the
reference's ``o`` starts at the formula's start and runs that far from the formula's path: at most 7.45 cm in
the double lane change, and up to 19 cm in the parallel parking, zero at its end (it starts and ends at
``theta_r = pi``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from wmr_gym.model import RobotParams, pose_step

VelocityProfile = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class ReferenceTrajectory:
    """A reference tabulated on a uniform time grid.

    :param dt: grid step [s]; ``times[k] = k dt``.
    :param pose: ``(n, 3)`` reference poses ``q_r = (x_r, y_r, theta_r)`` (``theta_r`` continuous, not wrapped).
    :param velocity: ``(n, 2)`` reference velocities ``u_r = (v_r, w_r)``.
    """

    dt: float
    pose: np.ndarray
    velocity: np.ndarray

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self.pose)) * self.dt


def integrate_reference(
    profile: VelocityProfile,
    initial_pose: tuple[float, float, float],
    t_end: float,
    dt: float,
    d: float,
    refine: int = 10,
) -> ReferenceTrajectory:
    """Tabulate ``q_r`` and ``u_r`` on ``[0, t_end]`` (rounded up to whole steps ``dt``) through kinematics (1).

    On a grid ``refine`` times finer than ``dt``, ``u_r`` is sampled at each interval's middle and held, and the
    pose moves by the exact constant-velocity step of (1) (:func:`~wmr_gym.model.pose_step`'s arc, here
    vectorized over the intervals: the heading is a cumulative sum, so each arc is known up front). Smooth
    profiles come out second-order accurate (about 1e-9 m at 1 ms); a jump of ``u_r`` on a fine grid point
    is exact.
    """
    n = int(math.ceil(t_end / dt - 1e-9)) + 1
    h = dt / refine
    mid_t = (np.arange((n - 1) * refine) + 0.5) * h
    v_mid, w_mid = (np.broadcast_to(np.asarray(c, dtype=float), mid_t.shape) for c in profile(mid_t))
    x0, y0, th0 = initial_pose
    theta = th0 + np.concatenate(([0.0], np.cumsum(h * w_mid)))
    # Each interval's displacement is pose_step's from the origin; the headings are already known.
    dx, dy, _ = pose_step(0.0, 0.0, theta[:-1], v_mid, w_mid, h, d, np)
    x = x0 + np.concatenate(([0.0], np.cumsum(dx)))
    y = y0 + np.concatenate(([0.0], np.cumsum(dy)))
    pose = np.stack([x, y, theta], axis=1)[::refine]
    grid_t = np.arange(n) * dt
    velocity = np.stack([np.broadcast_to(np.asarray(c, dtype=float), grid_t.shape) for c in profile(grid_t)], axis=1)
    return ReferenceTrajectory(dt=dt, pose=np.ascontiguousarray(pose), velocity=np.ascontiguousarray(velocity))


# --- velocity profiles of the scenarios -----------------------------------------------------------------------


def circle_velocity(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Section 5.1: ``v_r = 1``, ``w_r = 0.75`` before 17 s, ``0.75 (18 - t)`` on [17, 18] s, 0 after."""
    return np.ones_like(t), 0.75 * np.clip(18.0 - t, 0.0, 1.0)


#: Speed along ``x`` of the double lane change; the paper gives none (a choice the README documents).
LANE_CHANGE_SPEED = 1.0


def lane_change_path(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section 5.2: ``y_r(x)`` and its first two derivatives in ``x`` (``theta_r(x) = arctan y_r'(x)``)."""
    k1, k2 = 2.4 / 25.0, 2.4 / 21.95
    z1 = k1 * (x - 27.19) - 1.2
    z2 = k2 * (x - 56.46) - 1.2
    t1, t2 = np.tanh(z1), np.tanh(z2)
    s1, s2 = 1.0 - t1**2, 1.0 - t2**2  # sech^2
    y = 4.05 / 2 * (1 + t1) - 5.7 / 2 * (1 + t2)
    dy = 4.05 / 2 * k1 * s1 - 5.7 / 2 * k2 * s2
    ddy = -4.05 * k1**2 * s1 * t1 + 5.7 * k2**2 * s2 * t2
    return y, dy, ddy


def lane_change_velocity(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocities that move along the double lane change at ``x' = LANE_CHANGE_SPEED`` from ``x = 0``."""
    _, dy, ddy = lane_change_path(LANE_CHANGE_SPEED * t)
    return LANE_CHANGE_SPEED * np.sqrt(1 + dy**2), LANE_CHANGE_SPEED * ddy / (1 + dy**2)


PARKING_A0, PARKING_B0, PARKING_C0 = 2.0, 2.0, 0.1
PARKING_END = math.pi / (2 * PARKING_C0)


def parking_path(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section 5.3: ``x_r(t), y_r(t), theta_r(t)`` during the manoeuvre (``0 <= t <= pi / (2 c0)``)."""
    a0, b0, c0 = PARKING_A0, PARKING_B0, PARKING_C0
    phi = c0 * t + math.pi / 4
    x = 2 * a0 * np.cos(phi) + a0 * math.sqrt(2)
    y = b0 * np.sin(2 * phi) + b0
    theta = math.pi - np.arctan(b0 * np.cos(2 * phi) / (a0 * np.sin(phi)))
    return x, y, theta


def parking_velocity(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Section 5.3's ``v_r``, ``w_r`` with two misprints mended (see the README): 0 (not ``pi``) after the end, and
    ``b0 cos(2 c0 (t + pi/(4 c0)))`` in ``w_r``'s denominator, as differentiating ``theta_r`` gives."""
    a0, b0, c0 = PARKING_A0, PARKING_B0, PARKING_C0
    phi = c0 * t + math.pi / 4
    moving = t <= PARKING_END
    v = 2 * c0 * np.sqrt(a0**2 * np.sin(phi) ** 2 + b0**2 * np.cos(2 * phi) ** 2)
    w = (
        a0
        * b0
        * c0
        * (np.cos(phi) * np.cos(2 * phi) + 2 * np.sin(phi) * np.sin(2 * phi))
        / ((a0 * np.sin(phi)) ** 2 + (b0 * np.cos(2 * phi)) ** 2)
    )
    return np.where(moving, v, 0.0), np.where(moving, w, 0.0)


FIGURE_EIGHT_SIZE, FIGURE_EIGHT_PERIOD = 3.0, 30.0


def figure_eight_path(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lemniscate of Gerono ``(A sin wt, A sin wt cos wt)`` and its derivatives ``x', y', x'', y''``."""
    a, om = FIGURE_EIGHT_SIZE, 2 * math.pi / FIGURE_EIGHT_PERIOD
    ph = om * t
    x = a * np.sin(ph)
    dx, dy = a * om * np.cos(ph), a * om * np.cos(2 * ph)
    ddx, ddy = -a * om**2 * np.sin(ph), -2 * a * om**2 * np.sin(2 * ph)
    return x, dx, dy, ddx, ddy


def figure_eight_velocity(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed and turn rate along the figure eight (its speed never vanishes: ``cos`` and ``cos 2`` share no zero)."""
    _, dx, dy, ddx, ddy = figure_eight_path(t)
    speed2 = dx**2 + dy**2
    return np.sqrt(speed2), (dx * ddy - dy * ddx) / speed2


@dataclass(frozen=True)
class RandomProfile:
    """A smooth random ``u_r``: ``v_r = v0 + sum A_k sin(omega_k t + phi_k)``, ``w_r = sum B_k sin(nu_k t + psi_k)``.

    Drawn by :func:`sample_random_profile` so that ``0 <= v_r <= a/2 < a / sqrt(2)`` and ``|w_r| <= b/10``:
    ``|v_r|/a + |w_r|/b <= 0.6``, well inside the diamond (1.5 m/s and 1.2 rad/s for the paper's robot).
    """

    v0: float
    v_amp: np.ndarray
    v_freq: np.ndarray
    v_phase: np.ndarray
    w_amp: np.ndarray
    w_freq: np.ndarray
    w_phase: np.ndarray

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t)[..., None]
        v = self.v0 + np.sum(self.v_amp * np.sin(self.v_freq * t + self.v_phase), axis=-1)
        w = np.sum(self.w_amp * np.sin(self.w_freq * t + self.w_phase), axis=-1)
        return v, w


def sample_random_profile(
    np_random: np.random.Generator,
    robot: RobotParams | None = None,
    components: int = 3,
    mean_speed: tuple[float, float] = (0.3, 1.2),
) -> RandomProfile:
    """Draw a :class:`RandomProfile` for ``robot`` (default: the paper's). For the paper's robot: ``v0`` in
    ``mean_speed`` ([0.3, 1.2] m/s), ``sum |A_k| <= min(v0, 1.5 - v0)``, ``sum |B_k|`` in [0, 1.2] rad/s,
    frequencies in [0.1, 0.8] rad/s. Speeds scale with ``a / 3`` and turn rates with ``b / 12`` for another robot,
    so ``0 <= v_r <= a/2`` and ``|w_r| <= b/10``: always ``|v_r|/a + |w_r|/b <= 0.6`` and ``v_r < a/sqrt(2)``
    (``mean_speed`` within [0, 1.5])."""
    low, high = (float(v) for v in mean_speed)
    if not 0.0 <= low <= high <= 1.5:
        raise ValueError(f"mean_speed must be (low, high) with 0 <= low <= high <= 1.5, got {mean_speed!r}")
    robot = robot if robot is not None else RobotParams()
    v_unit, w_unit = robot.a / 3.0, robot.b / 12.0
    v0 = np_random.uniform(low, high)
    v_share = np_random.dirichlet(np.ones(components)) * np_random.uniform(0.0, min(v0, 1.5 - v0))
    w_share = np_random.dirichlet(np.ones(components)) * np_random.uniform(0.0, 1.2)
    return RandomProfile(
        v0=v0 * v_unit,
        v_amp=v_share * v_unit,
        v_freq=np_random.uniform(0.1, 0.8, components),
        v_phase=np_random.uniform(0.0, 2 * np.pi, components),
        w_amp=w_share * w_unit * np_random.choice([-1.0, 1.0], components),
        w_freq=np_random.uniform(0.1, 0.8, components),
        w_phase=np_random.uniform(0.0, 2 * np.pi, components),
    )


# --- scenarios ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Episode:
    """What a scenario draws at reset: the reference's velocity profile and start, and the robot's start."""

    profile: VelocityProfile
    reference_start: tuple[float, float, float]
    robot_pose: tuple[float, float, float]
    robot_velocity: tuple[float, float]


@dataclass(frozen=True)
class Scenario:
    """A test case: a reference, a default duration and a default start of the robot.

    :param name: the ``scenario=`` name.
    :param duration: default episode length [s].
    :param draw: ``draw(np_random, robot) -> Episode``; deterministic scenarios ignore both arguments, ``random``
        scales its speeds to the robot.
    :param description: one line for docs and tables.
    """

    name: str
    duration: float
    draw: Callable[[np.random.Generator, RobotParams], Episode]
    description: str


@dataclass(frozen=True)
class FixedDraw:
    """The draw of a deterministic scenario: the same reference and start every episode (it ignores its
    arguments). A module-level class rather than a closure, so a scenario, and an env holding it, pickles.

    :param profile: the reference's velocity profile ``u_r(t)``.
    :param reference_start: the reference's start pose.
    :param robot_pose: the robot's start pose.
    :param start_moving: whether the robot starts at the reference's velocity (else at rest).
    """

    profile: VelocityProfile
    reference_start: tuple[float, float, float]
    robot_pose: tuple[float, float, float]
    start_moving: bool

    def __call__(self, np_random: np.random.Generator, robot: RobotParams | None = None) -> Episode:
        v0, w0 = (float(np.asarray(c).reshape(-1)[0]) for c in self.profile(np.zeros(1)))
        velocity = (v0, w0) if self.start_moving else (0.0, 0.0)
        return Episode(self.profile, _triple(self.reference_start), _triple(self.robot_pose), velocity)


def _triple(values: Sequence[float]) -> tuple[float, float, float]:
    a, b, c = values
    return a, b, c


def _fixed(
    profile: VelocityProfile, reference_start: Sequence[float], robot_pose: Sequence[float], start_moving: bool
) -> FixedDraw:
    return FixedDraw(profile, _triple(reference_start), _triple(robot_pose), start_moving)


def _zero_velocity(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros_like(t), np.zeros_like(t)


def _random_start(np_random: np.random.Generator, profile: VelocityProfile) -> Episode:
    """The random scenarios' start: the reference at the origin with a random heading, the robot at rest up to
    2 m and pi/2 off it."""
    start = (0.0, 0.0, float(np_random.uniform(-np.pi, np.pi)))
    offset = np_random.uniform([-2.0, -2.0, -np.pi / 2], [2.0, 2.0, np.pi / 2])
    pose = _triple([float(s + o) for s, o in zip(start, offset)])
    return Episode(profile, start, pose, (0.0, 0.0))


def _draw_random(np_random: np.random.Generator, robot: RobotParams | None = None) -> Episode:
    return _random_start(np_random, sample_random_profile(np_random, robot))


def _draw_random_slow(np_random: np.random.Generator, robot: RobotParams | None = None) -> Episode:
    return _random_start(np_random, sample_random_profile(np_random, robot, mean_speed=(0.0, 0.3)))


def _draw_random_stop(np_random: np.random.Generator, robot: RobotParams | None = None) -> Episode:
    # A RandomProfile at rest rather than _zero_velocity: a new object each episode, so the vector env gives every
    # lane a table of its own (its start differs) instead of taking the scenario for a deterministic one.
    return _random_start(np_random, RandomProfile(0.0, *(np.zeros(3) for _ in range(6))))


#: The share of ``random_mixed``'s episodes on a stationary reference (``random_stop``'s), the rest ``random``'s.
MIXED_STOP_SHARE = 0.25


def _draw_random_mixed(np_random: np.random.Generator, robot: RobotParams | None = None) -> Episode:
    # One draw picks the kind, so a single env (or one lane) sees both and a seed still gives one episode.
    if np_random.uniform() < MIXED_STOP_SHARE:
        return _draw_random_stop(np_random, robot)
    return _draw_random(np_random, robot)


_parking_start = tuple(float(c[0]) for c in parking_path(np.zeros(1)))

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "circle",
            30.0,
            _fixed(circle_velocity, (0.0, 0.0, math.pi / 4), (3.0, -2.0, math.pi), False),
            "5.1: v_r = 1, w_r = 0.75 then ramped to 0 at 18 s; start (3, -2, pi) against (0, 0, pi/4)",
        ),
        Scenario(
            "double_lane_change",
            100.0,
            _fixed(
                lane_change_velocity,
                (
                    0.0,
                    float(lane_change_path(np.zeros(1))[0][0]),
                    float(np.arctan(lane_change_path(np.zeros(1))[1][0])),
                ),
                (
                    0.0,
                    float(lane_change_path(np.zeros(1))[0][0]),
                    float(np.arctan(lane_change_path(np.zeros(1))[1][0])),
                ),
                True,
            ),
            "5.2: y_r(x), theta_r(x) at x' = 1 m/s for x in [0, 100] m; starts on the reference, moving",
        ),
        Scenario(
            "parallel_parking",
            25.0,
            _fixed(parking_velocity, _parking_start, (5.0, 3.0, 3 * math.pi / 4), False),
            "5.3: a0 = b0 = 2, c0 = 0.1, ends at 15.7 s at (0, 0, pi); start (5, 3, 3pi/4)",
        ),
        Scenario(
            "regulation",
            20.0,
            _fixed(_zero_velocity, (0.0, 0.0, 0.0), (0.0, 3.0, 3 * math.pi / 4), False),
            "5.3: constant reference (0, 0, 0); start (0, 3, 3pi/4)",
        ),
        Scenario(
            "figure_eight",
            FIGURE_EIGHT_PERIOD,
            _fixed(figure_eight_velocity, (0.0, 0.0, math.pi / 4), (0.0, 0.0, math.pi / 4), True),
            "lemniscate of Gerono, 3 m, one lap in 30 s; starts on the reference, moving",
        ),
        Scenario(
            "random",
            20.0,
            _draw_random,
            "a new smooth reference each reset (|v_r| <= 1.5, |w_r| <= 1.2); start up to 2 m, pi/2 off",
        ),
        Scenario(
            "random_slow",
            20.0,
            _draw_random_slow,
            "as random, at a mean speed of 0-0.3 m/s (|v_r| <= 0.6): a training scenario for slow references",
        ),
        Scenario(
            "random_stop",
            20.0,
            _draw_random_stop,
            "a stationary reference, random's start (up to 2 m, pi/2 off): a training scenario for regulation",
        ),
        Scenario(
            "random_mixed",
            20.0,
            _draw_random_mixed,
            "random's references, a quarter of them stationary (random_stop's): one training scenario for both",
        ),
    )
}

#: The four scenarios of the paper's section 5.
PAPER_SCENARIOS = ("circle", "double_lane_change", "parallel_parking", "regulation")
