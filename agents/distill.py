"""Policies taught by a baseline: behaviour cloning with DART noise (``wmr-train --algo bc``) and DAgger
(``wmr-train --algo dagger``), ADRC+MPC the teacher by default.

The teacher labels states with its own ``predict`` on the native vector env's batch: one call labels every robot
of a step, and ADRC+MPC keeps one warm start per robot along the trajectory it is asked about.

- **Round 0** (behaviour cloning, DART; Laskey et al. 2017): the teacher drives, Gaussian noise of
  ``dart_sigma`` on the action it executes (never on the label), so the data holds the states just off its own
  trajectory that the student will drift into. A share ``wide_start_share`` of the robots starts up to
  ``wide_start`` further off the reference than the random scenario does (``initial_pose_noise``), so the data
  covers far starts such as the paper's regulation and circle ones (3-3.6 m, 3 pi/4 off). ``mix`` splits every
  round's robots between envs of other settings (a stationary reference, ``random_stop``; slow ones,
  ``random_slow``; a robustness condition), each with a teacher of its own, so the data covers references and
  conditions the training's scenario lacks.
- **Rounds 1..rounds** (DAgger; Ross et al. 2011): the student drives (a share ``expert_share`` of the robots is
  driven by the teacher instead), the teacher labels every state it visits, the rounds' data is aggregated and the
  student trained on all of it, continuing from its weights.

**Labels off the teacher's own trajectory.** A warm-started MPC asked about states its own commands did not lead
to may stay in another local solution than a fresh solve finds (a turn to the other side, for a whole episode).
Where the teacher's label and the student's action differ by more than ``relabel_threshold`` (inf-norm, in the
normalized square), the state is solved again from a cold start by a second teacher; where the two solutions
differ by more than the threshold, the cold one is the label and that robot's teacher restarts cold at the next
step. The counts are in ``config.json`` (``distill.rounds[k].relabelled``) and TensorBoard.

**The student** is an SB3 ``ActorCriticPolicy`` (PPO's, ``[policy_kwargs]``) fitted to the labels by a weighted
mean squared error on the normalized action, its observation normalized by ``VecNormalize`` statistics computed
from the data (their count is the number of states, so PPO fine-tuning barely moves them). In residual mode over
``feedforward`` with ``residual_scale = 2`` and no gate (the shipped configs) the network outputs the correction
to the reference's feed-forward ``u_r``, the MPC's feedback, so it need not learn the identity part of the
command; the target is ``(a_teacher - a_ff) / 2``, within ``[-1, 1]`` by construction. ``loss_weight = "error"``
weighs a state by ``1 / (e + loss_weight_scale)`` (``e`` the position error), normalized to mean 1: near the
reference a small error of the action costs as much, relative to the teacher's cost, as a large one far off.

The run directory has the saved-agent layout of :mod:`agents.train` (``model.zip`` + ``vecnormalize.pkl``, the
last round; ``best_model.zip`` + ``best_vecnormalize.pkl``, the round of the lowest mean cost ratio to the
teacher (or its IQM, ``[distill] select``) on the evaluation seeds, 10000 on, never the benchmark's;
``config.json``; ``eval/evaluations.npz`` with the labelled states as its steps; ``eval/baselines.json``;
``tb/``), so :mod:`agents.saved`, ``wmr-benchmark``, the robustness suite, the videos and ``wmr-train
--init-from`` take it like any PPO agent. ``data/round<k>.npz`` holds each round's rollouts (:func:`load_rollouts`;
:func:`agents.dataset.export_minari` turns them into a Minari dataset).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from agents.algos import actor_parameters, make_model, mean_action
from agents.anchor import AnchoredFeedback, anchored_policy_kwargs, reference_entries
from agents.config import check_bool, json_default
from agents.envs import ConcatVecEnv, make_native_env
from agents.residual import combine_actions
from agents.statistics import iqm
from baselines.policies import BASELINES, make_baseline
from wmr_gym.validation import check_choice, check_nonnegative, check_positive, check_whole

#: Seeds of the distillation's collection envs start here (training runs use seeds below 100, the training
#: evaluation 10000 on, the benchmark 20000 on): run seed ``s``, round ``k``, robot ``i`` is seeded
#: ``COLLECTION_SEED + 10000 s + 1000 k + i``.
COLLECTION_SEED = 100_000
LOSS_WEIGHTS = ("uniform", "error")
#: Statistics of the evaluation's per-episode cost ratios that can choose a run's best round (``[distill] select``).
SELECTIONS = ("mean", "iqm")
#: Observation fields (:class:`wmr_gym.observation.ObservationLayout`'s) a student can be kept from seeing while its
#: env, and so its teacher, still has them (``[distill] hidden_inputs``), each with the env option that adds it.
HIDEABLE_INPUTS = {"commands": "command_history > 0", "inverse_torque_limit": "observe_torque_limit = true"}


@dataclass
class DistillConfig:
    """The ``[distill]`` table of a ``bc`` or ``dagger`` config.

    :param expert: the teacher, a key of :data:`baselines.policies.BASELINES`.
    :param expert_kwargs: passed to the teacher's ``from_env`` (``{batch_threads = 1}`` keeps it on one core).
    :param rounds: DAgger rounds after round 0 (``bc``: 0).
    :param first_round_envs: robots of round 0, driven by the teacher.
    :param round_envs: robots of each DAgger round, driven by the student.
    :param round_steps: control steps each robot runs in a round (episodes restart as they end).
    :param wide_start_share: share of each round's robots that start farther off the reference.
    :param wide_start: their extra start noise, half-widths ``(x, y, theta)`` of ``initial_pose_noise``.
    :param mix: the collection's envs: a list of tables ``{share = s, <WMRTrack-v0 keyword> = value, ...}``, each
        a share of every round's robots on the ``[env]`` settings with those keywords replaced (the shares sum to
        1); empty: every robot on ``[env]``. The evaluation stays on ``[env]``.
    :param dart_sigma: standard deviation of the Gaussian noise on the teacher's executed action (round 0).
    :param student_noise: standard deviation of the noise on the student's executed action (DAgger rounds).
    :param expert_share: share of a DAgger round's robots that the teacher drives (DAgger's beta).
    :param relabel_threshold: inf-norm gap between label and student action above which the state is solved cold
        again; 0 never re-solves.
    :param first_epochs: passes over the data after round 0.
    :param round_epochs: passes over the aggregated data after each DAgger round.
    :param batch_size: minibatch size.
    :param learning_rate: Adam's step size at the start of each fit (cosine-annealed to a tenth).
    :param loss_weight: ``uniform`` or ``error`` (see the module docstring).
    :param loss_weight_scale: ``e_0`` [m] of the ``error`` weight ``1 / (e + e_0)``.
    :param eval_episodes: evaluation episodes after each round (seeds 10000 on), beside the teacher's.
    :param select: the statistic of the per-episode cost ratios that chooses the saved best round: ``mean`` or
        ``iqm`` (the mean of the middle half, the benchmark's headline statistic). A mean is pulled by one episode
        whose teacher's cost is near zero (a ratio far below 1 on a cost of 0.0003); the IQM is not.
    :param hidden_inputs: observation fields the student does not see (a subset of :data:`HIDEABLE_INPUTS`): the
        actor's first-layer weights on them are zero and stay zero, so its action does not depend on them while
        the teacher, reading the same observation, does. ``["commands"]`` with ``[env] command_history`` teaches a
        student that sees no past command from a teacher that needs them, so it cannot learn to copy the last one.
    :param anchored: the student's residual is ``f(o) - f(o on the reference)`` (:mod:`agents.anchor`): zero on the
        reference by construction, as the MPC's feedback is, so no fitting error moves the student's equilibrium off
        it. Residual mode only; the saved actor is twice ``[policy_kwargs]``'s widths (the two branches).
    :param max_labels: refuse a config that would label more states than this.
    :param save_data: write each round's rollouts to ``data/round<k>.npz``.
    """

    expert: str = "adrc-mpc"
    expert_kwargs: dict[str, Any] = field(default_factory=dict)
    rounds: int = 4
    first_round_envs: int = 96
    round_envs: int = 64
    round_steps: int = 2000
    wide_start_share: float = 0.5
    wide_start: list[float] = field(default_factory=lambda: [1.5, 1.5, math.pi / 2])
    mix: list[dict[str, Any]] = field(default_factory=list)
    dart_sigma: float = 0.1
    student_noise: float = 0.0
    expert_share: float = 0.0
    relabel_threshold: float = 0.1
    first_epochs: int = 30
    round_epochs: int = 10
    batch_size: int = 1024
    learning_rate: float = 1e-3
    loss_weight: str = "error"
    loss_weight_scale: float = 0.2
    eval_episodes: int = 12
    select: str = "mean"
    hidden_inputs: list[str] = field(default_factory=list)
    anchored: bool = False
    max_labels: int = 1_000_000
    save_data: bool = True

    def __post_init__(self) -> None:
        self.expert = check_choice("[distill] expert", self.expert, list(BASELINES))
        if not isinstance(self.expert_kwargs, dict):
            raise ValueError(f"[distill] expert_kwargs must be a table, got {self.expert_kwargs!r}")
        # The bounds keep every robot's collection seed its own (COLLECTION_SEED's strides of 1000 and 10000).
        self.rounds = check_whole("[distill] rounds", self.rounds, low=0, high=9)
        for name in ("first_round_envs", "round_envs"):
            setattr(self, name, check_whole(f"[distill] {name}", getattr(self, name), low=1, high=1000))
        self.round_steps = check_whole("[distill] round_steps", self.round_steps, low=1, high=1_000_000)
        for name in ("wide_start_share", "expert_share"):
            setattr(self, name, check_nonnegative(f"[distill] {name}", getattr(self, name), high=1.0))
        if not isinstance(self.wide_start, (list, tuple)) or len(self.wide_start) != 3:
            raise ValueError(
                f"[distill] wide_start must be 3 half-widths (x [m], y [m], theta [rad]), got {self.wide_start!r}"
            )
        self.wide_start = [
            check_nonnegative(f"[distill] wide_start[{i}]", v, high=100.0) for i, v in enumerate(self.wide_start)
        ]
        self.mix = check_mix(self.mix)
        for name in ("dart_sigma", "student_noise", "relabel_threshold"):
            setattr(self, name, check_nonnegative(f"[distill] {name}", getattr(self, name), high=2.0))
        for name in ("first_epochs", "round_epochs"):
            setattr(self, name, check_whole(f"[distill] {name}", getattr(self, name), low=0, high=10_000))
        self.batch_size = check_whole("[distill] batch_size", self.batch_size, low=1, high=1 << 20)
        self.learning_rate = check_positive("[distill] learning_rate", self.learning_rate, high=1.0)
        self.loss_weight = check_choice("[distill] loss_weight", self.loss_weight, LOSS_WEIGHTS)
        self.select = check_choice("[distill] select", self.select, SELECTIONS)
        self.loss_weight_scale = check_positive(
            "[distill] loss_weight_scale", self.loss_weight_scale, high=100.0, unit="m"
        )
        self.eval_episodes = check_whole("[distill] eval_episodes", self.eval_episodes, low=1, high=1000)
        if not isinstance(self.hidden_inputs, (list, tuple)):
            raise ValueError(
                f"[distill] hidden_inputs must be a list of observation fields from {list(HIDEABLE_INPUTS)}, got "
                f"{self.hidden_inputs!r}"
            )
        self.hidden_inputs = [
            check_choice(f"[distill] hidden_inputs[{i}]", name, list(HIDEABLE_INPUTS))
            for i, name in enumerate(self.hidden_inputs)
        ]
        self.anchored = check_bool("[distill] anchored", self.anchored)
        self.max_labels = check_whole("[distill] max_labels", self.max_labels, low=1)
        self.save_data = check_bool("[distill] save_data", self.save_data)
        if self.labels > self.max_labels:
            raise ValueError(
                f"[distill] would label {self.labels:,} states (first_round_envs x round_steps + rounds "
                f"x round_envs x round_steps), more than max_labels={self.max_labels:,}"
            )

    @property
    def labels(self) -> int:
        """States labelled in all rounds."""
        return self.round_steps * (self.first_round_envs + self.rounds * self.round_envs)

    @classmethod
    def from_table(cls, table: dict[str, Any], algo: str) -> DistillConfig:
        """:raises ValueError: an unknown key (naming the valid ones) or a bad value; ``bc`` with DAgger rounds."""
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(table) - set(valid))
        if unknown:
            raise ValueError(f"[distill] has unknown key(s) {unknown}; valid keys: {valid}")
        values = dict(table)
        if algo == "bc":
            if values.get("rounds", 0) != 0:
                raise ValueError(
                    f"[distill] rounds={values['rounds']!r}: bc is round 0 alone; use --algo dagger for DAgger rounds"
                )
            values["rounds"] = 0
        return cls(**values)


#: Env keywords a ``[distill] mix`` part may not change: the student's observation and control period are one.
MIX_FIXED = (
    "command_history",
    "observe_torque_limit",
    "preview_steps",
    "preview_dt",
    "control_dt",
    "action_mode",
    "robot",
)


def check_mix(mix: Any) -> list[dict[str, Any]]:
    """``[distill] mix`` checked: tables with a positive ``share`` (summing to 1) and env keywords.

    :raises ValueError: not a list of tables, a share missing or out of (0, 1], shares that do not sum to 1, or a
        keyword ``WMRTrack-v0`` does not take (naming the valid ones).
    """
    from wmr_gym.rules import CONFIG_FIELDS

    if not isinstance(mix, (list, tuple)) or not all(isinstance(part, dict) for part in mix):
        raise ValueError(f"[distill] mix must be a list of tables {{share = ..., <env keyword> = ...}}, got {mix!r}")
    checked = []
    for i, part in enumerate(mix):
        if "share" not in part:
            raise ValueError(f"[distill] mix[{i}] has no share (the part of every round's robots it gets)")
        share = check_positive(f"[distill] mix[{i}].share", part["share"], high=1.0)
        unknown = sorted(set(part) - {"share"} - set(CONFIG_FIELDS))
        if unknown:
            raise ValueError(
                f"[distill] mix[{i}] has unknown key(s) {unknown}; valid keys: share and {list(CONFIG_FIELDS)}"
            )
        shaping = sorted(set(part) & set(MIX_FIXED))
        if shaping:
            raise ValueError(
                f"[distill] mix[{i}] sets {shaping}: every part must share [env]'s observation and control period "
                f"(set {shaping} in [env]); a part may change {sorted(set(CONFIG_FIELDS) - set(MIX_FIXED))}"
            )
        checked.append({**part, "share": share})
    total = sum(part["share"] for part in checked)
    if checked and abs(total - 1.0) > 1e-6:
        raise ValueError(f"[distill] mix's shares sum to {total:.6g}; they must sum to 1")
    return checked


def split_robots(n: int, shares: Sequence[float]) -> list[int]:
    """``n`` robots split by ``shares`` (summing to 1), rounded by largest remainder so the counts sum to ``n``."""
    exact = np.asarray(shares, dtype=float) * n
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: n - int(counts.sum())]:
        counts[i] += 1
    return [int(c) for c in counts]


# --- the student's action space -------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudentSpace:
    """How the student's output maps to the env's action: the identity in command mode; in residual mode (no gate)
    ``a = clip(base + scale * r, -1, 1)``, the base action being the observation's last two entries."""

    residual: bool
    scale: float
    size: int  # the env's observation size (the residual's observation appends the base action)

    def env_obs(self, obs: np.ndarray) -> np.ndarray:
        return obs[:, : self.size]

    def to_env(self, obs: np.ndarray, output: np.ndarray) -> np.ndarray:
        if not self.residual:
            return np.clip(output, -1.0, 1.0).astype(np.float32)
        return combine_actions(obs[:, self.size : self.size + 2], output, self.scale)[0]

    def from_env(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The student output that gives the env ``action`` (the label's target)."""
        a = np.asarray(action, dtype=np.float64)
        if not self.residual:
            return a.astype(np.float32)
        return np.clip((a - obs[:, self.size : self.size + 2]) / self.scale, -1.0, 1.0).astype(np.float32)


def student_space(config: dict[str, Any], layout_size: int) -> StudentSpace:
    """:raises ValueError: residual mode with a gate (its target is not defined where the gate closes)."""
    run = config["run"]
    if config["mode"] == "residual" and run.residual_gate > 0:
        raise ValueError(
            f"a distilled student in residual mode needs [run] residual_gate = 0, got "
            f"{run.residual_gate}: where the gate closes no output reaches the teacher's action"
        )
    return StudentSpace(config["mode"] == "residual", run.residual_scale, layout_size)


# --- collection --------------------------------------------------------------------------------------------------


@dataclass
class Rollouts:
    """One round's data, one row per control step of one robot, in step order.

    :param obs: the env's observation (float32, ``(n, layout.size)``).
    :param student_obs: what the student sees (the env's, plus the base action in residual mode).
    :param label: the teacher's action for that observation (the normalized square).
    :param action: the action executed.
    :param reward: the env's reward for the step.
    :param terminated: the step ended the episode by termination.
    :param truncated: the step ended it by the time limit.
    :param robot: which robot of the round.
    :param final_obs: the env's observation after each step that ended an episode, in row order.
    :param relabelled: labels replaced by a cold solve.
    :param checked: labels solved cold again to check them.
    """

    obs: np.ndarray
    student_obs: np.ndarray
    label: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    robot: np.ndarray
    final_obs: np.ndarray
    relabelled: int = 0
    checked: int = 0

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **{f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)})


def load_rollouts(path: str | Path) -> Rollouts:
    """Read ``data/round<k>.npz`` of a distillation run.

    :raises ValueError: the file is missing or not a rollouts file, naming it.
    """
    path = Path(path)
    try:
        with np.load(path) as data:
            values = {f.name: data[f.name] for f in dataclasses.fields(Rollouts)}
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{str(path)!r} is not a rollouts file of agents.distill ({exc})") from None
    values["relabelled"], values["checked"] = int(values["relabelled"]), int(values["checked"])
    return Rollouts(**values)


def collection_env(
    config: dict[str, Any],
    n_envs: int,
    seed: int,
    wide_share: float,
    wide_start: Sequence[float],
    mix: Sequence[dict[str, Any]] = (),
) -> VecEnv:
    """``n_envs`` robots of the student's env (no penalty): one part per ``mix`` entry (``[env]`` alone without),
    each split into robots at the env's start and a ``wide_share`` started ``wide_start`` farther off. Robot ``i``
    is seeded ``seed + i``."""
    mix = list(mix) or [{"share": 1.0}]
    counts = split_robots(n_envs, [p["share"] for p in mix])
    if 0 in counts:
        raise ValueError(
            f"[distill] mix[{counts.index(0)}] gets no robot of {n_envs} (share {mix[counts.index(0)]['share']}): "
            "raise its share or the round's robots"
        )
    parts, offset = [], 0
    for part, count in zip(mix, counts):
        env = {**config["env"], **{k: v for k, v in part.items() if k != "share"}}
        wide = int(round(count * wide_share))
        noise = env.get("initial_pose_noise", 0.0)
        wide_env = {**env, "initial_pose_noise": list(np.maximum(noise, np.asarray(wide_start, float)))}
        for settings, robots in ((env, count - wide), (wide_env, wide)):
            if robots:
                parts.append(
                    make_native_env({**config, "env": settings}, robots, seed + offset, training=False, monitor=False)
                )
                offset += robots
    return parts[0] if len(parts) == 1 else ConcatVecEnv(parts)


def _native_parts(venv: VecEnv) -> list[Any]:
    """The native vector envs under SB3 wrappers, one per part of a :class:`ConcatVecEnv` (the robot, layout,
    control period and conditions each part's teacher needs)."""
    found = []
    for part in venv.parts if isinstance(venv, ConcatVecEnv) else [venv]:
        while not hasattr(part, "vector_env"):
            part = part.venv
        found.append(part.vector_env)
    return found


def _vector_env(venv: VecEnv) -> Any:
    """The first native vector env under SB3 wrappers."""
    return _native_parts(venv)[0]


class PartTeachers:
    """One teacher per part of a collection env, behind one batch ``predict``: a part's robots are labelled by a
    teacher built on that part's env (so a teacher that reads the env's conditions, such as ``adrc-mpc-delay``'s
    delay, sees its part's)."""

    def __init__(self, name: str, venv: VecEnv, kwargs: dict[str, Any]) -> None:
        envs = _native_parts(venv)
        self.teachers = [make_baseline(name, env, **kwargs) for env in envs]
        for env, teacher in zip(envs, self.teachers):
            # A teacher that remembers its own commands (in flight, or the last one a governor moves from) labels
            # a student's states right only if the observation shows the commands the robot was given.
            needed = int(getattr(teacher, "history_needed", 0))
            if needed > env.observation_layout.command_history:
                raise ValueError(
                    f"[distill] expert {name!r} on an env with action_delay={env.settings.action_delay}, "
                    f"torque_limit={env.settings.torque_limit} needs command_history >= {needed} in [env] (it has "
                    f"{env.observation_layout.command_history}): the commands the robot was given, not its own"
                )
        self.bounds = np.cumsum([0] + [env.num_envs for env in envs])

    def predict(self, obs: np.ndarray, episode_start: np.ndarray, deterministic: bool = True) -> tuple[Any, None]:
        actions = [
            np.asarray(
                t.predict(obs[a:b], episode_start=episode_start[a:b], deterministic=deterministic)[0], np.float32
            ).reshape(b - a, 2)
            for t, a, b in zip(self.teachers, self.bounds[:-1], self.bounds[1:])
        ]
        return np.concatenate(actions), None

    def predict_robot(self, i: int, obs: np.ndarray) -> np.ndarray:
        """Robot ``i``'s label from a cold start (its part's teacher, ``episode_start=True``)."""
        k = int(np.searchsorted(self.bounds, i, side="right")) - 1
        return np.asarray(self.teachers[k].predict(obs, episode_start=True, deterministic=True)[0], np.float32)


class Student:
    """The student's deterministic action on the student's observation, batched (torch, no gradient)."""

    def __init__(self, policy: Any, vecnormalize: VecNormalize, space: StudentSpace) -> None:
        self.policy, self.vecnormalize, self.space = policy, vecnormalize, space

    def output(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(self.vecnormalize.normalize_obs(obs).astype(np.float32))
            return mean_action(self.policy, x).numpy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.space.to_env(obs, self.output(obs))


def collect(
    venv: VecEnv,
    expert: Any,
    steps: int,
    space: StudentSpace,
    rng: np.random.Generator,
    student: Student | None = None,
    noise: float = 0.0,
    expert_share: float = 0.0,
    cold_expert: Any = None,
    relabel_threshold: float = 0.0,
    progress: Any = None,
) -> Rollouts:
    """Run every robot of ``venv`` for ``steps`` control steps and label every state with ``expert``.

    :param venv: the student's env (:func:`collection_env`), already seeded.
    :param expert: the teacher (:class:`PartTeachers`), with a batch ``predict`` (one warm start per robot).
    :param steps: control steps per robot.
    :param space: the student's action space.
    :param rng: the noise's generator.
    :param student: the driver; None: the teacher drives (round 0).
    :param noise: standard deviation of the Gaussian noise on the executed action.
    :param expert_share: with a student, the share of robots the teacher drives instead.
    :param cold_expert: a second :class:`PartTeachers` that solves a robot's state from a cold start, for the
        labels that differ from the student's action by more than ``relabel_threshold``.
    :param progress: a tqdm bar to advance by the robots' steps.
    """
    n = venv.num_envs
    obs = venv.reset()
    starts = np.ones(n, dtype=bool)
    teacher_drives = np.ones(n, dtype=bool) if student is None else rng.random(n) < expert_share
    columns: dict[str, list[np.ndarray]] = {
        k: [] for k in ("obs", "student_obs", "label", "action", "reward", "terminated", "truncated", "robot")
    }
    finals: list[np.ndarray] = []
    relabelled = checked = 0
    robots = np.arange(n)
    for _ in range(steps):
        env_obs = space.env_obs(obs)
        label, _ = expert.predict(env_obs, episode_start=starts, deterministic=True)
        label = np.asarray(label, dtype=np.float32).reshape(n, 2)
        executed = label.copy()
        restart = np.zeros(n, dtype=bool)
        if student is not None:
            own = student.act(obs)
            executed[~teacher_drives] = own[~teacher_drives]
            if cold_expert is not None and relabel_threshold > 0:
                suspect = np.flatnonzero(np.max(np.abs(label - own), axis=1) > relabel_threshold)
                for i in suspect:
                    cold = cold_expert.predict_robot(int(i), env_obs[i])
                    checked += 1
                    if np.max(np.abs(np.asarray(cold) - label[i])) > relabel_threshold:
                        label[i] = cold
                        restart[i] = True
                        relabelled += 1
        if noise > 0:
            executed = np.clip(executed + rng.normal(0.0, noise, executed.shape), -1.0, 1.0).astype(np.float32)
        columns["obs"].append(env_obs.astype(np.float32))
        columns["student_obs"].append(obs.astype(np.float32))
        columns["label"].append(label)
        columns["action"].append(executed)
        columns["robot"].append(robots)
        obs, rewards, dones, infos = venv.step(space.from_env(obs, executed) if space.residual else executed)
        truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        columns["reward"].append(np.asarray(rewards, dtype=np.float32))
        columns["terminated"].append(np.asarray(dones, dtype=bool) & ~truncated)
        columns["truncated"].append(truncated)
        for i in np.flatnonzero(dones):
            finals.append(space.env_obs(np.asarray(infos[i]["terminal_observation"])[None, :])[0])
        starts = np.asarray(dones, dtype=bool) | restart
        if progress is not None:
            progress.update(n)
    stacked = {k: np.concatenate(v) for k, v in columns.items()}
    dim = stacked["obs"].shape[1]
    final_obs = np.array(finals, dtype=np.float32).reshape(-1, dim)
    return Rollouts(**stacked, final_obs=final_obs, relabelled=relabelled, checked=checked)


# --- fitting ------------------------------------------------------------------------------------------------------


def observation_statistics(obs: np.ndarray) -> RunningMeanStd:
    """``VecNormalize``'s statistics of the data: its mean and variance, with the number of states as the count."""
    rms = RunningMeanStd(shape=obs.shape[1:])
    rms.mean = obs.mean(axis=0).astype(np.float64)
    rms.var = obs.var(axis=0).astype(np.float64)
    rms.count = float(len(obs))
    return rms


def loss_weights(obs: np.ndarray, kind: str, scale: float) -> np.ndarray:
    """Per-state weights of the loss, mean 1 (see the module docstring)."""
    if kind == "uniform":
        return np.ones(len(obs), dtype=np.float32)
    e = np.hypot(obs[:, 0], obs[:, 1])  # x_e, y_e: the observation's first two entries
    w = 1.0 / (e + scale)
    return (w / w.mean()).astype(np.float32)


def hidden_columns(layout: Any, names: Sequence[str]) -> np.ndarray:
    """The observation's entries of the fields ``names`` (``[distill] hidden_inputs``).

    :param layout: the env's :class:`wmr_gym.observation.ObservationLayout`.
    :param names: keys of :data:`HIDEABLE_INPUTS`.
    :raises ValueError: a field the observation does not have (``commands`` with ``command_history = 0``).
    """
    columns: list[int] = []
    for name in names:
        part = getattr(layout, name)
        if part.stop <= part.start:
            raise ValueError(
                f"[distill] hidden_inputs names {name!r}, which this observation does not have: set [env] "
                f"{HIDEABLE_INPUTS[name]} (the teacher reads the field; the student is kept from it)"
            )
        columns += range(part.start, part.stop)
    return np.array(columns, dtype=np.int64)


def hide_inputs(policy: Any, columns: np.ndarray) -> None:
    """Zero the actor's first-layer weights on the input ``columns``: its action no longer depends on them.

    :param policy: an SB3 ``ActorCriticPolicy`` or an anchored student's :class:`agents.anchor.AnchoredFeedback`.
    :param columns: input entries (:func:`hidden_columns`).
    """
    if len(columns) == 0:
        return
    if isinstance(policy, AnchoredFeedback):
        first = policy.first_layer
    else:
        first = next(m for m in [*policy.mlp_extractor.policy_net, policy.action_net] if isinstance(m, torch.nn.Linear))
    with torch.no_grad():
        first.weight[:, torch.as_tensor(columns)] = 0.0


def fit(
    policy: Any,
    inputs: np.ndarray,
    targets: np.ndarray,
    weights: np.ndarray,
    epochs: int,
    batch_size: int,
    learning_rate: float,
    rng: np.random.Generator,
    writer: Any = None,
    step0: int = 0,
    progress: bool = True,
    hidden: np.ndarray | None = None,
    anchor: AnchoredFeedback | None = None,
) -> tuple[float, int]:
    """Fit the policy's mean action to ``targets`` on normalized ``inputs`` (weighted mean squared error, Adam,
    cosine-annealed to a tenth of ``learning_rate``); the input columns ``hidden`` stay unseen (:func:`hide_inputs`
    after every step).

    :param hidden: input columns the actor is kept from (:func:`hide_inputs`); None: none.
    :param anchor: an anchored student's branch: it is fitted instead of the policy's actor, then written into it.
    :return: the last epoch's mean loss and the number of minibatch updates made.
    """
    from tqdm import tqdm

    actor = (lambda x: mean_action(policy, x)) if anchor is None else anchor
    fitted = policy if anchor is None else anchor
    params = actor_parameters(policy) if anchor is None else list(anchor.parameters())
    optimizer = torch.optim.Adam(params, lr=learning_rate)
    n = len(inputs)
    per_epoch = max(1, math.ceil(n / batch_size))
    total = epochs * per_epoch
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, total), eta_min=learning_rate / 10)
    x_all = torch.as_tensor(inputs)
    y_all = torch.as_tensor(targets)
    w_all = torch.as_tensor(weights)
    hidden = np.zeros(0, dtype=np.int64) if hidden is None else hidden
    hide_inputs(fitted, hidden)
    policy.set_training_mode(True)
    last = math.nan
    updates = 0
    bar = tqdm(total=total, unit="batch", dynamic_ncols=True, disable=not progress, desc="fit")
    for epoch in range(epochs):
        order = torch.as_tensor(rng.permutation(n))
        running = 0.0
        for k in range(per_epoch):
            idx = order[k * batch_size : (k + 1) * batch_size]
            err = actor(x_all[idx]) - y_all[idx]
            loss = (w_all[idx] * (err * err).sum(dim=1)).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            hide_inputs(fitted, hidden)
            schedule.step()
            running += loss.item() * len(idx)
            updates += 1
            bar.update(1)
        last = running / n
        if writer is not None:
            writer.add_scalar("distill/loss", last, step0 + epoch)
    bar.close()
    policy.set_training_mode(False)
    if anchor is not None:
        anchor.write(policy)
    return last, updates


# --- evaluation ---------------------------------------------------------------------------------------------------


def episode_returns(venv: VecEnv, act: Any) -> np.ndarray:
    """Each robot's return over its first episode (``act(obs, starts) -> actions``)."""
    n = venv.num_envs
    obs = venv.reset()
    starts = np.ones(n, dtype=bool)
    returns = np.zeros(n)
    running = np.ones(n, dtype=bool)
    while running.any():
        actions = act(obs, starts)
        obs, rewards, dones, _ = venv.step(actions)
        returns[running] += np.asarray(rewards, dtype=np.float64)[running]
        running &= ~np.asarray(dones, dtype=bool)
        starts = np.asarray(dones, dtype=bool)
    return returns


def round_statistic(ratios: np.ndarray, select: str) -> float:
    """A round's evaluation: the mean or the IQM (:func:`agents.statistics.iqm`) of its per-episode cost ratios.

    :param ratios: the student's cost over the teacher's on each evaluation episode.
    :param select: one of :data:`SELECTIONS`.
    """
    select = check_choice("select", select, SELECTIONS)
    return float(np.mean(ratios)) if select == "mean" else iqm(ratios)


def evaluation_seeds(count: int) -> list[int]:
    """The training evaluation's seeds (10000 on; the benchmark's held-out ones are 20000 on)."""
    from agents.envs import EVAL_SEEDS

    return list(range(EVAL_SEEDS[0], EVAL_SEEDS[0] + count))


def evaluate_student(config: dict[str, Any], student: Student, seeds: Sequence[int]) -> np.ndarray:
    """The student's return on each seed (one robot per seed, the training env without penalty)."""
    venv = make_native_env(config, len(seeds), seeds[0], training=False, monitor=False)
    try:
        return episode_returns(
            venv, lambda obs, starts: student.output(obs) if student.space.residual else student.act(obs)
        )
    finally:
        venv.close()


def evaluate_expert(config: dict[str, Any], name: str, kwargs: dict[str, Any], seeds: Sequence[int]) -> np.ndarray:
    """The teacher's return on the same episodes as :func:`evaluate_student`."""
    venv = make_native_env({**config, "mode": "command"}, len(seeds), seeds[0], training=False, monitor=False)
    expert = make_baseline(name, _vector_env(venv), **kwargs)
    try:
        return episode_returns(venv, lambda obs, starts: expert.predict(obs, episode_start=starts)[0])
    finally:
        venv.close()


# --- the run -------------------------------------------------------------------------------------------------------


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=json_default) + "\n")


def train_distilled(config: dict[str, Any], out: str | Path, progress: bool = True) -> Path:
    """Distil ``config["distill"]``'s teacher into a PPO ``ActorCriticPolicy`` and save it in ``out``.

    :param config: a resolved ``bc`` or ``dagger`` configuration (:func:`agents.train.resolve_config`).
    :param out: the run directory.
    :param progress: show progress bars.
    :return: the run directory.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    from agents.envs import normalize
    from agents.train import _versions

    cfg = DistillConfig.from_table(config.get("distill", {}), config["algo"])
    if cfg.anchored and config["mode"] != "residual":
        raise ValueError(
            "[distill] anchored = true needs --mode residual: the anchor makes the residual over the base zero on "
            "the reference, and a command-mode student has no base"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # the machine is shared: one core per training process
    seed = int(config["seed"])
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    start = time.perf_counter()

    probe = make_native_env(config, 1, COLLECTION_SEED, training=False, monitor=False)
    layout = _vector_env(probe).observation_layout
    space = student_space(config, layout.size)
    if cfg.anchored:  # config.json then names the saved network's widths, the two branches side by side
        config = {**config, "policy_kwargs": anchored_policy_kwargs(config["policy_kwargs"])}
    vecnormalize = normalize(probe, config, training=False)
    model = make_model(
        "ppo", vecnormalize, config["hyperparams"], config["policy_kwargs"], seed, config["device"], None
    )
    policy = model.policy
    hidden = hidden_columns(layout, cfg.hidden_inputs)
    hide_inputs(policy, hidden)
    student = Student(policy, vecnormalize, space)
    writer = SummaryWriter(str(out / "tb" / f"{config['algo']}_1"))
    config = {**config, "versions": _versions()}
    _write_json(out / "config.json", config)

    seeds = evaluation_seeds(cfg.eval_episodes)
    (out / "eval").mkdir(parents=True, exist_ok=True)
    expert_returns = evaluate_expert(config, cfg.expert, cfg.expert_kwargs, seeds)
    feedforward_returns = evaluate_expert(config, "feedforward", {}, seeds)
    _write_json(
        out / "eval" / "baselines.json",
        {
            "seeds": seeds,
            "mean_return": {cfg.expert: float(expert_returns.mean()), "feedforward": float(feedforward_returns.mean())},
        },
    )

    anchor: AnchoredFeedback | None = None  # set once round 0's normalization is known
    data: list[Rollouts] = []
    records: list[dict[str, Any]] = []
    steps, results, best = [], [], (math.inf, -1)
    for k in range(cfg.rounds + 1):
        n_envs = cfg.first_round_envs if k == 0 else cfg.round_envs
        venv = collection_env(
            config,
            n_envs,
            COLLECTION_SEED + 10_000 * seed + 1_000 * k,
            cfg.wide_start_share,
            cfg.wide_start,
            cfg.mix,
        )
        expert = PartTeachers(cfg.expert, venv, cfg.expert_kwargs)
        cold_expert = PartTeachers(cfg.expert, venv, cfg.expert_kwargs) if k else None
        t0 = time.perf_counter()
        with tqdm(
            total=n_envs * cfg.round_steps, unit="state", dynamic_ncols=True, disable=not progress, desc=f"round {k}"
        ) as bar:
            rollouts = collect(
                venv,
                expert,
                cfg.round_steps,
                space,
                rng,
                student=student if k else None,
                noise=cfg.dart_sigma if k == 0 else cfg.student_noise,
                expert_share=cfg.expert_share,
                cold_expert=cold_expert,
                relabel_threshold=cfg.relabel_threshold,
                progress=bar,
            )
        venv.close()
        collect_s = time.perf_counter() - t0
        if cfg.save_data:
            rollouts.save(out / "data" / f"round{k}.npz")
        data.append(rollouts)
        inputs = np.concatenate([r.student_obs for r in data])
        labels = np.concatenate([r.label for r in data])
        if k == 0:  # the normalization is the first round's data's, kept after: a student's inputs do not drift
            vecnormalize.obs_rms = observation_statistics(inputs)
            if cfg.anchored:
                columns, values = reference_entries(layout)
                row = inputs[:1].copy()
                row[0, columns] = values
                anchor = AnchoredFeedback.from_policy(
                    policy, columns, vecnormalize.normalize_obs(row).astype(np.float32)[0, columns]
                )
        x = vecnormalize.normalize_obs(inputs).astype(np.float32)
        y = space.from_env(inputs, labels)
        w = loss_weights(np.concatenate([r.obs for r in data]), cfg.loss_weight, cfg.loss_weight_scale)
        t0 = time.perf_counter()
        loss, updates = fit(
            policy,
            x,
            y,
            w,
            cfg.first_epochs if k == 0 else cfg.round_epochs,
            cfg.batch_size,
            cfg.learning_rate,
            rng,
            writer,
            step0=1000 * k,
            progress=progress,
            hidden=hidden,
            anchor=anchor,
        )
        fit_s = time.perf_counter() - t0
        returns = evaluate_student(config, student, seeds)
        ratio = (-returns) / (-expert_returns)
        statistic = {name: round_statistic(ratio, name) for name in SELECTIONS}
        labelled = int(sum(len(r.label) for r in data))
        record = {
            "round": k,
            "labelled_states": labelled,
            "states": len(rollouts.label),
            "relabelled": rollouts.relabelled,
            "checked": rollouts.checked,
            "loss": loss,
            "updates": updates,
            "collect_s": round(collect_s, 1),
            "fit_s": round(fit_s, 1),
            "eval_mean_return": float(returns.mean()),
            "eval_mean_cost_ratio": statistic["mean"],
            "eval_iqm_cost_ratio": statistic["iqm"],
            "eval_max_cost_ratio": float(ratio.max()),
            "driver_mean_return": float(rollouts.reward.sum() / max(1, n_envs)),
        }
        records.append(record)
        for key in ("eval_mean_cost_ratio", "eval_iqm_cost_ratio", "eval_max_cost_ratio", "relabelled", "loss"):
            writer.add_scalar(f"distill/{key}", record[key], labelled)
        writer.add_scalar("eval/mean_reward", record["eval_mean_return"], labelled)
        writer.flush()
        print(
            f"{config['algo']} seed {seed} round {k}: {labelled:,} states, loss {loss:.3g}, evaluation cost ratio "
            f"mean {ratio.mean():.4f} IQM {statistic['iqm']:.4f} max {ratio.max():.4f}, relabelled "
            f"{rollouts.relabelled}/{rollouts.checked}",
            flush=True,
        )
        steps.append(labelled)
        results.append(returns)
        np.savez(
            out / "eval" / "evaluations.npz",
            timesteps=np.array(steps),
            results=np.array(results),
            ep_lengths=np.zeros_like(np.array(results)),
        )
        model.save(out / "model.zip")
        vecnormalize.save(str(out / "vecnormalize.pkl"))
        if statistic[cfg.select] < best[0]:
            best = (statistic[cfg.select], k)
            shutil.copy2(out / "model.zip", out / "best_model.zip")
            shutil.copy2(out / "vecnormalize.pkl", out / "best_vecnormalize.pkl")
    writer.close()
    wall = time.perf_counter() - start
    config["distill"] = dataclasses.asdict(cfg)
    config["distill"]["rounds_record"] = records
    config["distill"]["best_round"] = best[1]
    config["training"] = {
        "timesteps": int(steps[-1]),
        "labelled_states": int(steps[-1]),
        "wall_time_s": round(wall, 1),
        "steps_per_s": round(steps[-1] / max(wall, 1e-9), 1),
        "resumed": False,
        "last_eval_mean_return": float(results[-1].mean()),
        "best_eval_mean_return": float(results[best[1]].mean()),
    }
    _write_json(out / "config.json", config)
    return out
