"""``WMRTrack-v0`` as a native :class:`gymnasium.vector.VectorEnv`: N robots stepped together with numpy.

``gym.make_vec("WMRTrack-v0", num_envs=N, vectorization_mode="vector_entry_point", **kwargs)`` builds it. The
physics is the single env's: :func:`wmr_gym.plant.advance` and the servos of :mod:`wmr_gym.servo` run once per
control step on arrays of shape ``(N,)`` with ``ops=numpy``; this module only batches the bookkeeping around
them (references, observation, reward, info, resets). With numba installed (the ``fast`` extra) and a built-in
servo (``adrc``, ``pi``) and disturbance (``paper``, ``none``, ``random``), :mod:`wmr_gym.kernel` runs that same
loop compiled, calling the same equations (about three times faster at N = 256); ``WMR_GYM_NUMBA=0`` in the
environment forces the numpy path, and ``env.physics_backend`` says which one runs.
"""

from __future__ import annotations

import inspect
from typing import Any, Sequence, cast

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from wmr_gym import rules
from wmr_gym.plant import PlantParams, PlantState, advance, plant_params
from wmr_gym.references import ReferenceTrajectory
from wmr_gym.rendering import RenderFrame
from wmr_gym.servo import SERVOS
from wmr_gym.validation import check_whole


def _only(info: dict[str, Any], lanes: np.ndarray) -> dict[str, Any]:
    """The info of the masked lanes alone, laid out as SyncVectorEnv lays out the infos of some envs: zeros and
    a False mask elsewhere."""
    out = {}
    for key, value in info.items():
        if key.startswith("_"):
            out[key] = lanes.copy()
        else:
            kept = np.zeros_like(value)
            kept[lanes] = value[lanes]
            out[key] = kept
    return out


class WMRTrackVectorEnv(VectorEnv):
    """
    ## Description

    ``num_envs`` independent copies of :class:`~wmr_gym.env.WMRTrackEnv` (``WMRTrack-v0``) stepped together: each
    lane has its own time, reference table, disturbance parameters, servo state and random generator, and for
    the same seeds produces the single env's trajectory to floating-point tolerance (the single env computes
    with ``math`` on floats, this one with numpy on arrays; both through the same
    :func:`wmr_gym.plant.advance`, or here that loop compiled by :mod:`wmr_gym.kernel` on the same equations
    where numba is installed). See :class:`~wmr_gym.env.WMRTrackEnv` for the task, the reward and the
    episode's end.

    ## Action Space

    ``Box(-1, 1, (num_envs, 2), float32)`` (``action_mode="normalized"``) or ``Box([-a, -b], [a, b])`` per row
    (``action_mode="velocity"``), as ``single_action_space`` batched. Out-of-range rows are clipped (or projected
    onto the diamond) and flagged per lane, as in the single env.

    ## Observation Space

    ``Box(-high, high, (num_envs, 8 + 2 N), float32)``: ``single_observation_space`` (the single env's
    observation space) batched; ``observation_layout`` names the columns.

    ## Autoreset

    ``autoreset_mode`` is Gymnasium's :class:`~gymnasium.vector.AutoresetMode` and is also in
    ``metadata["autoreset_mode"]``:

    * ``NEXT_STEP`` (default, Gymnasium's): the step after a lane terminates or truncates resets that lane and
      ignores its action; that step returns the reset observation and info, reward 0 and no termination.
    * ``SAME_STEP`` (what SB3 expects): a lane that ends is reset in the same step; the step returns the reset
      observation and info, and the last observation and info of the ended episode under ``info["final_obs"]``
      (an object array) and ``info["final_info"]``, masked by ``info["_final_obs"]`` and ``info["_final_info"]``.
    * ``DISABLED``: nothing resets by itself; reset ended lanes with ``reset(options={"reset_mask": mask})``
      before stepping them again (stepping an ended lane raises).

    Resets draw from the lane's own generator, in the single env's order, so a lane's episodes after an
    autoreset are those of a single env reset without a seed.

    ## Info

    Gymnasium's vector convention: a dict of arrays with a leading ``num_envs`` axis and a boolean mask
    ``info["_key"]`` per key, holding the single env's keys (``t``, ``pose``, ``reference_pose``,
    ``reference_velocity``, ``tracking_error``, ``command``, ``constraint_value``, ``velocity``,
    ``wheel_torques``, ``disturbance``, ``action_clipped`` or ``command_projected``, and with the ADRC servo
    ``disturbance_estimate``). Every lane has every key; the arrays are new every step.

    ## Arguments

    * ``num_envs``: number of robots (>= 1), as many as fit in :data:`wmr_gym.rules.MAX_VECTOR_BYTES` (1 GiB) of
      state, reference and observation arrays (:func:`wmr_gym.rules.vector_env_bytes`,
      :func:`wmr_gym.rules.max_num_envs`): about 370,000 with the default arguments, fewer with a long preview,
      noise or a random scenario (a table a lane).
    * ``autoreset_mode``: ``"next_step"`` (default), ``"same_step"`` or ``"disabled"`` (Gymnasium's spellings
      ``"NextStep"``, ``"SameStep"``, ``"Disabled"`` too), or an :class:`~gymnasium.vector.AutoresetMode`.
    * every keyword argument of :class:`~wmr_gym.env.WMRTrackEnv`, with the same defaults and the same checks
      (``render_mode`` may only be ``"rgb_array"`` here: ``render()`` returns one frame per lane).

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self, num_envs: int = 1, autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, **kwargs: Any
    ) -> None:
        """:param num_envs: number of robots.
        :param autoreset_mode: Gymnasium's autoreset mode (see the class docstring).
        :param kwargs: the keyword arguments of :class:`~wmr_gym.env.WMRTrackEnv` (:class:`wmr_gym.rules.EnvConfig`).
        :raises ValueError: for a bad ``num_envs``, ``autoreset_mode`` or any argument the single env rejects.
        """
        n = check_whole("num_envs", num_envs, low=1)
        # Gymnasium's own values ("NextStep") and their snake-case spellings ("next_step") both name a mode.
        modes: dict[str | None, AutoresetMode] = {m.value.lower(): m for m in AutoresetMode}
        name = autoreset_mode.replace("_", "").lower() if isinstance(autoreset_mode, str) else None
        mode = autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else modes.get(name)
        if mode is None:
            raise ValueError(
                f"autoreset_mode={autoreset_mode!r} is not known; valid choices: 'next_step', "
                "'same_step', 'disabled' (or Gymnasium's 'NextStep', 'SameStep', 'Disabled') or a "
                "gymnasium.vector.AutoresetMode"
            )
        settings = rules.make_settings(self.metadata["render_modes"], rules.make_config(kwargs))
        # Lanes of a deterministic scenario share one table; a random one's need one each.
        shared = _shares_tables(settings)
        rules.check_table_memory(settings, 1 if shared else n)
        rules.check_vector_memory(settings, n, shared)
        self.settings: rules.EnvSettings = settings
        self.num_envs = n
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.render_mode = settings.render_mode
        self.robot = settings.robot
        self.max_steps = settings.max_steps
        self.observation_layout = settings.observation_layout
        # The single env's public settings, so policies built from_env take either env.
        self.control_dt, self.weights = settings.control_dt, settings.weights
        self.inner_loop, self.action_mode = settings.inner_loop, settings.action_mode
        self.single_observation_space = settings.observation_space()
        self.single_action_space = settings.action_space()
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)

        self.servo = SERVOS[settings.inner_loop](self.robot, ops=np)
        from wmr_gym.kernel import compiled_plant  # numba only where it is used

        #: The compiled plant of :mod:`wmr_gym.kernel` (built-in servo and disturbance, numba installed, and
        #: ``WMR_GYM_NUMBA`` not "0"), or None: then :func:`~wmr_gym.plant.advance` steps numpy arrays.
        self._kernel_plant = compiled_plant(self.servo, settings.disturbance, self.robot)
        #: Which implementation steps the physics: "numba" (:mod:`wmr_gym.kernel`) or "numpy".
        self.physics_backend = "numpy" if self._kernel_plant is None else "numba"
        from wmr_gym.kernel import enabled

        #: Which draws the noise and the noisy observation (where there is noise): "numba"
        #: (:class:`wmr_gym.kernel.LaneNoise`) or "numpy"; fixed here, as the physics' backend is.
        self.noise_backend = "numba" if settings.noisy and enabled() else "numpy"
        self._noisy_head = self._compiled_noisy_head()
        self._has_estimate = self.servo.has_estimate
        self._lanes = np.arange(n)
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._seeds: list[int | None] = [None] * n
        self._ready = False
        self._renderers: list[Any] = []
        self._trails: list[list[tuple[float, float]]] = [[] for _ in range(n)]

        # Reference tables, one slot per distinct reference: lanes of a deterministic scenario share one slot
        # (256 lanes x a long episode would not fit otherwise), a random scenario's lanes get one each.
        self._rows = settings.reference_steps + 1
        self._capacity = 0
        self._slot = np.full(n, -1, dtype=np.intp)
        self._slot_users = np.zeros(0, dtype=np.intp)
        self._slot_key: list[Any] = []
        self._slot_reference: list[ReferenceTrajectory | None] = []
        self._slot_path: list[np.ndarray | None] = []
        self._table: np.ndarray  # (slots, steps, 5): pose and velocity of every slot's reference, by _grow_slots
        self._preview: np.ndarray  # every slot's preview rows (rules.preview_rows), by _grow_slots
        self._grow_slots(1)
        # Every lane's state exists from here on (at rest, no episode yet): reset() starts the episodes.
        self._start_state()
        self._ref = self._table[0, np.zeros(n, dtype=np.intp)]
        self._error = (np.zeros(n), np.zeros(n), np.zeros(n))

    @property
    def reference_slots(self) -> int:
        """How many reference tables the env holds (lanes of a deterministic scenario share one)."""
        return self._capacity

    # --- reference slots -----------------------------------------------------------------------------------

    def _grow_slots(self, capacity: int) -> None:
        old = self._capacity
        table = np.zeros((capacity, self._rows, 5))
        preview = np.zeros(
            (capacity * (self.max_steps + 1), 2 * self.observation_layout.preview_steps), dtype=np.float32
        )
        if old:
            table[:old], preview[: len(self._preview)] = self._table, self._preview
        self._table, self._preview = table, preview
        self._slot_users = np.concatenate([self._slot_users, np.zeros(capacity - old, dtype=np.intp)])
        self._slot_key += [None] * (capacity - old)
        self._slot_reference += [None] * (capacity - old)
        self._slot_path += [None] * (capacity - old)
        self._capacity = capacity

    def _assign_reference(self, lane: int, start: Any) -> None:
        episode = start.episode
        key = rules.reference_key(episode)
        if self._slot[lane] >= 0:
            self._slot_users[self._slot[lane]] -= 1
        if key is not None and key in self._slot_key:
            slot = self._slot_key.index(key)
        else:
            free = np.flatnonzero(self._slot_users == 0)
            if len(free) == 0:
                self._grow_slots(min(self.num_envs, 2 * self._capacity))
                free = np.flatnonzero(self._slot_users == 0)
            slot = int(free[0])
            reference = rules.episode_reference(self.settings, episode)
            self._table[slot, :, :3] = reference.pose
            self._table[slot, :, 3:] = reference.velocity
            n = self.max_steps + 1
            self._preview[slot * n : (slot + 1) * n] = rules.preview_rows(self.settings, reference)
            self._slot_key[slot] = key
            self._slot_reference[slot] = reference
            self._slot_path[slot] = reference.pose[: self.max_steps + 1]  # one view a reference: the renderer's key
        self._slot[lane] = slot
        self._slot_users[slot] += 1

    def reference(self, lane: int) -> ReferenceTrajectory:
        """The reference of lane ``lane``'s current episode (as the single env's ``env.reference``)."""
        reference: ReferenceTrajectory = self._slot_reference[self._slot[lane]]
        return reference

    # --- reset ---------------------------------------------------------------------------------------------

    # One generator per lane, as SyncVectorEnv's: VectorEnv's annotation says one generator for the batch.
    @property  # type: ignore[override]
    def np_random(self) -> tuple[np.random.Generator, ...]:
        """Each lane's generator, as :class:`~gymnasium.vector.SyncVectorEnv` returns its envs'."""
        for i, rng in enumerate(self._rngs):
            if rng is None:
                self._rngs[i], self._seeds[i] = seeding.np_random()
        return tuple(cast(list[np.random.Generator], self._rngs))

    @np_random.setter  # type: ignore[override]
    def np_random(self, value: Sequence[np.random.Generator]) -> None:
        if len(value) != self.num_envs:
            raise ValueError(f"np_random needs one generator per env (num_envs={self.num_envs}), got {len(value)}")
        self._rngs, self._seeds = list(value), [-1] * self.num_envs

    @property
    def np_random_seed(self) -> tuple[int, ...]:  # type: ignore[override]
        self.np_random  # noqa: B018  (creates the unseeded generators)
        return tuple(cast(list[int], self._seeds))

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every lane, or the lanes of ``options["reset_mask"]``, and return the batched observation and info.

        :param seed: ``None`` (continue each lane's generator, or seed it randomly on the first reset), an int
            ``s`` (lane ``i`` seeded with ``s + i``, Gymnasium's convention) or one seed (or ``None``) per lane.
        :param options: ``{"reset_mask": bool array of shape (num_envs,)}`` resets only those lanes; the info then
            holds those lanes only (masks False elsewhere), as in :class:`~gymnasium.vector.SyncVectorEnv`.
        :raises ValueError: for a seed or options of the wrong kind.
        """
        seeds = _lane_seeds(seed, self.num_envs)
        mask = _reset_mask(options, self.num_envs)
        if mask is not None:
            if not self._ready:
                raise RuntimeError("call reset() without a reset_mask first")
            lanes = np.flatnonzero(mask)
        else:
            lanes = self._lanes
        for i in lanes:
            if seeds[i] is not None:
                self._rngs[i], self._seeds[i] = seeding.np_random(seeds[i])
        if not self._ready:
            self._start_state()
        self._reset_lanes(lanes)
        self._ready = True
        self._measure()
        obs, info = self._observe()
        if mask is not None:
            info = _only(info, mask)
        return obs, info

    def _start_state(self) -> None:
        n, settings = self.num_envs, self.settings
        self.state = PlantState.zeros(n)
        self.servo.reset(self.state.v, self.state.w)
        self._step = np.zeros(n, dtype=np.intp)
        self._t = np.zeros(n)
        self._command = (np.zeros(n), np.zeros(n))
        self._action_changed = np.zeros(n, dtype=bool)
        self._done = np.zeros(n, dtype=bool)
        self._params_array = np.zeros((0, n))
        self._params: tuple[np.ndarray, ...] = ()
        # Robustness conditions (None where off): per-lane true plants, noise blocks and commands in flight.
        self._plant = PlantParams(*(np.zeros(n) for _ in PlantParams._fields)) if settings.plant_differs else None
        self._plant_info = np.zeros((n, len(rules.RANDOMIZED_PARAMETERS)))
        self._noise_rngs: list[np.random.Generator | None] = [None] * n
        self._lane_noise = self._compiled_noise()
        self._observation_noise = (
            np.zeros((n, rules.NOISE_BLOCK, 5)) if settings.observation_noise is not None else None
        )
        self._servo_noise = (
            np.zeros((n, rules.NOISE_BLOCK, settings.substeps, 2)) if settings.servo_noise is not None else None
        )
        self._delay = rules.CommandDelay(settings.action_delay, n) if settings.action_delay else None
        # The observation option command_history: per lane the last commands given, oldest first.
        self._history = np.zeros((n, self.observation_layout.command_history, 2))
        # Lanes hold no slot until their reset; the tables stay, so a deterministic reference is not re-tabulated.
        self._slot[:] = -1
        self._slot_users[:] = 0

    def _compiled_noise(self) -> Any:
        """:class:`wmr_gym.kernel.LaneNoise` over the lanes' noise generators (placeholders until a lane's first
        reset), or None where :attr:`noise_backend` is "numpy"."""
        if self.noise_backend != "numba":
            return None
        from wmr_gym.kernel import LaneNoise  # numba only where it is used

        generators = [g if g is not None else np.random.default_rng(0) for g in self._noise_rngs]
        return LaneNoise(generators, self.settings.observation_noise, self.settings.servo_noise, rules.NOISE_SIGMAS)

    def _compiled_noisy_head(self) -> Any:
        """:func:`wmr_gym.kernel.noisy_observation_head` where there is observation noise and :attr:`noise_backend`
        is "numba", else None."""
        if self.noise_backend != "numba" or self.settings.observation_noise is None:
            return None
        from wmr_gym.kernel import noisy_observation_head  # numba only where it is used

        return noisy_observation_head()

    def _draw_noise(self, lanes: Any) -> None:
        """The next block of each lane's noise, from the lane's own noise generator (the single env's blocks)."""
        if self._lane_noise is not None:
            self._lane_noise.draw(lanes, self._observation_noise, self._servo_noise)
            return
        for i in lanes:
            observation, servo = rules.draw_noise_block(self.settings, self._noise_rngs[i])
            # A block is drawn only for the noise that is on, whose array exists.
            if observation is not None:
                assert self._observation_noise is not None
                self._observation_noise[i] = observation
            if servo is not None:
                assert self._servo_noise is not None
                self._servo_noise[i] = servo

    def _reset_lanes(self, lanes: np.ndarray) -> None:
        """Start a new episode in each of ``lanes``: draws one lane at a time from its generator (a reset is rare;
        the step has no loop over lanes), then writes the lanes' state with array operations."""
        rngs = self.np_random
        starts = [rules.draw_episode(self.settings, rngs[i]) for i in lanes]
        for i, start in zip(lanes, starts):
            self._assign_reference(int(i), start)
        count = len(starts[0].disturbance_params) if starts else 0
        if self._params_array.shape[0] != count:
            self._params_array = np.zeros((count, self.num_envs))
        if count:
            self._params_array[:, lanes] = np.stack([s.disturbance_params for s in starts], axis=1)
        # Rows of one array, in a tuple: a disturbance indexes params[i] 10 times a step, and a tuple index is cheap.
        self._params = tuple(self._params_array)
        s = self.state
        pose = np.array([st.pose for st in starts])
        velocity = np.array([st.velocity for st in starts])
        s.x[lanes], s.y[lanes], s.theta[lanes] = pose.T
        s.v[lanes], s.w[lanes] = velocity.T
        for name in ("tau1", "tau2", "varpi1", "varpi2"):
            getattr(s, name)[lanes] = 0.0
        # The lanes' servo state is what a fresh servo's own reset gives: no copy of the reset's equations here.
        fresh = SERVOS[self.settings.inner_loop](self.robot, ops=np)
        fresh.reset(velocity[:, 0].copy(), velocity[:, 1].copy())
        for live, new in zip(self.servo.get_state(), fresh.get_state()):
            live[lanes] = new
        if self._plant is not None:
            for i, start in zip(lanes, starts):
                assert start.plant_robot is not None  # draw_episode draws a plant whenever it may differ
                for field, value in zip(PlantParams._fields, plant_params(start.plant_robot)):
                    getattr(self._plant, field)[i] = value
                self._plant_info[i] = rules.plant_info(start.plant_robot)
        if self.settings.noisy:
            for i, start in zip(lanes, starts):
                self._noise_rngs[i] = start.noise_rng
                if self._lane_noise is not None:
                    self._lane_noise.set_generator(int(i), start.noise_rng)
            self._draw_noise(lanes)
        if self._delay is not None:
            self._delay.clear(lanes)
        self._history[lanes] = 0.0
        s.tau_l[lanes] = s.tau_r[lanes] = 0.0
        s.saturated[lanes] = False
        self._step[lanes] = 0
        self._t[lanes] = 0.0
        self._command[0][lanes] = 0.0
        self._command[1][lanes] = 0.0
        self._action_changed[lanes] = False
        self._done[lanes] = False
        if self.render_mode is not None:
            for i in lanes:
                self._trails[i] = [(float(s.x[i]), float(s.y[i]))]

    # --- step ----------------------------------------------------------------------------------------------

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        any_pending = bool(self._done.any())
        pending = self._done.copy() if any_pending else self._done  # the reset below clears self._done
        if any_pending and self.autoreset_mode == AutoresetMode.DISABLED:
            raise RuntimeError(
                f"envs {np.flatnonzero(pending).tolist()} have ended; with autoreset_mode=DISABLED "
                "reset them with reset(options={'reset_mask': mask}) before stepping"
            )
        settings, s = self.settings, self.state
        a = rules.as_actions(actions, (self.num_envs, 2), name="actions")
        v_c, w_c, changed = rules.action_to_command(a[:, 0], a[:, 1], self.action_mode, self.robot, rules.ARRAY_RULES)
        if self._history.shape[1]:
            rules.push_command_history(self._history, v_c, w_c, self.robot)
        if self._delay is not None:
            v_c, w_c = self._delay.push(v_c, w_c, self._step)
        cost_start = self._cost(v_c, w_c)
        options: dict[str, Any] = dict(plant=self._plant, torque_limit=settings.torque_limit)
        if self._kernel_plant is not None:
            # The kernel reads each lane's row of its noise block in place.
            phase = None if self._servo_noise is None else self._step % rules.NOISE_BLOCK
            self._kernel_plant.advance(
                s,
                self._params_array,
                v_c,
                w_c,
                self._t,
                settings.inner_dt,
                settings.substeps,
                servo_noise=self._servo_noise,
                noise_phase=phase,
                **options,
            )
        else:
            servo_noise = None
            if self._servo_noise is not None:
                servo_noise = self._servo_noise[self._lanes, self._step % rules.NOISE_BLOCK]
            advance(
                s,
                self.servo,
                settings.disturbance,
                self._params,
                v_c,
                w_c,
                self._t,
                settings.inner_dt,
                settings.substeps,
                self.robot,
                np,
                servo_noise=servo_noise,
                **options,
            )
        self._step += 1
        np.multiply(self._step, settings.control_dt, out=self._t)
        if settings.noisy:
            due = np.flatnonzero(self._step % rules.NOISE_BLOCK == 0)
            if len(due):
                self._draw_noise(due)
        self._command, self._action_changed = (v_c, w_c), changed
        if any_pending:  # NEXT_STEP: these lanes were stepped for nothing; their reset overwrites them
            self._reset_lanes(np.flatnonzero(pending))
        x_e, y_e, _ = self._measure()
        reward = rules.step_reward(cost_start, self._cost(v_c, w_c), settings.control_dt)
        terminated = rules.is_terminated(x_e, y_e, s.theta, s.v, s.w, settings, rules.ARRAY_RULES)
        truncated = self._step >= self.max_steps
        if any_pending:
            terminated[pending] = False
            truncated[pending] = False
            reward[pending] = 0.0
        if terminated.any():
            truncated &= ~terminated
            reward[terminated] = rules.early_end_reward(
                reward[terminated], self._step[terminated], settings, rules.ARRAY_RULES
            )
        self._done = terminated | truncated
        if self.render_mode is not None:
            for i in self._lanes:
                self._trails[i].append((float(s.x[i]), float(s.y[i])))
        obs, info = self._observe(terminated)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and self._done.any():
            ended = self._done.copy()
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                final_obs[i] = obs[i]
            final_info = _only(info, ended)
            self._reset_lanes(np.flatnonzero(ended))
            self._measure()
            obs, info = self._observe()
            info["final_obs"], info["_final_obs"] = final_obs, ended.copy()
            info["final_info"], info["_final_info"] = final_info, ended.copy()
        return obs, reward, terminated, truncated, info

    # --- observation and info ------------------------------------------------------------------------------

    def _cost(self, v_c: np.ndarray, w_c: np.ndarray) -> np.ndarray:
        x_e, y_e, th_e = self._error
        ref = self._ref
        cost: np.ndarray = rules.step_cost(
            x_e, y_e, th_e, ref[:, 3], ref[:, 4], v_c, w_c, self.robot, self.settings.weights, rules.ARRAY_RULES
        )
        return cost

    def _measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Look up every lane's reference at its step and compute the tracking error (2)-(3)."""
        ref = self._ref = self._table[self._slot, self._step]
        s = self.state
        self._error = rules.ARRAY_RULES.tracking_error(s.x, s.y, s.theta, ref[:, 0], ref[:, 1], ref[:, 2])
        return self._error

    def _observe(self, terminated: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        n = self.num_envs
        s, ref = self.state, self._ref
        obs = np.empty((n, self.observation_layout.size), dtype=np.float32)
        if self._observation_noise is None:
            head = rules.observation_head(self._error, s.v, s.w, ref[:, 3], ref[:, 4], rules.ARRAY_RULES)
        elif self._noisy_head is not None:  # compiled: the measured pose's error and the head in one call
            self._noisy_head(
                obs, s.x, s.y, s.theta, s.v, s.w, ref, self._observation_noise, self._step % rules.NOISE_BLOCK
            )
            head = None
        else:
            # What the policy sees: the error of the measured pose and the measured velocities.
            noise = self._observation_noise[self._lanes, self._step % rules.NOISE_BLOCK]
            error = rules.ARRAY_RULES.tracking_error(
                s.x + noise[:, 0], s.y + noise[:, 1], s.theta + noise[:, 2], ref[:, 0], ref[:, 1], ref[:, 2]
            )
            head = rules.observation_head(
                error, s.v + noise[:, 3], s.w + noise[:, 4], ref[:, 3], ref[:, 4], rules.ARRAY_RULES
            )
        if head is not None:
            obs[:, :8] = np.array(head).T  # half the time of np.stack(axis=1) into the strided columns
        rows = self._slot * (self.max_steps + 1)
        rows += self._step
        layout = self.observation_layout
        if self._history.shape[1] or layout.torque_limit_entries:
            obs[:, layout.preview] = np.take(self._preview, rows, axis=0)
            obs[:, layout.commands] = self._history.reshape(n, -1)
            obs[:, layout.inverse_torque_limit] = self.settings.inverse_torque_limit
        else:
            np.take(self._preview, rows, axis=0, out=obs[:, 8:])
        if terminated is not None and terminated.any():
            obs[terminated] = rules.clip_terminal_observation(
                obs[terminated], cast(spaces.Box, self.single_observation_space)
            )

        columns = rules.info_columns(self._t, s, ref[:, :3].T, ref[:, 3:].T, self._error, self._command, self.robot)
        if self._has_estimate:
            columns += list(self.servo.disturbance_estimate())
        # One new block per step and views into it: cheap, and nothing a caller keeps is overwritten later. The
        # block is a row per number (np.array copies each contiguous column in one pass: a quarter of the time of
        # np.stack(axis=1)); a field of width k is the (n, k) transposed view of its rows.
        block = np.array(columns)
        # Every lane has every key: one new block of True masks, a row each, so no two masks share memory.
        masks = iter(np.ones((len(rules.INFO_FIELDS) + 4, n), dtype=bool))
        info: dict[str, Any] = {}
        column = 0
        for key, width in rules.INFO_FIELDS:
            info[key] = block[column] if width == 1 else block[column : column + width].T
            info["_" + key] = next(masks)
            column += width
        flag_key = self.settings.flag_key
        info[flag_key], info["_" + flag_key] = self._action_changed.copy(), next(masks)
        info["torque_saturated"], info["_torque_saturated"] = s.saturated.copy(), next(masks)
        if self._has_estimate:
            info["disturbance_estimate"], info["_disturbance_estimate"] = block[column : column + 2].T, next(masks)
        if self._plant is not None:
            info["plant_robot"], info["_plant_robot"] = self._plant_info.copy(), next(masks)
        return obs, info

    # --- rendering -----------------------------------------------------------------------------------------

    def render_frame(self, lane: int) -> RenderFrame:
        """What lane ``lane``'s frame of :meth:`render` shows (the single env's
        :meth:`~wmr_gym.env.WMRTrackEnv.render_frame`)."""
        if not self._ready:
            raise RuntimeError("call reset() before render()")
        s, step = self.state, int(self._step[lane])
        reference = self.reference(lane)
        x_e, y_e, th_e = self._error
        return RenderFrame(
            t=float(self._t[lane]),
            pose=(float(s.x[lane]), float(s.y[lane]), float(s.theta[lane])),
            trail=self._trails[lane],
            reference_path=self._slot_path[self._slot[lane]],
            reference_now=(float(reference.pose[step, 0]), float(reference.pose[step, 1])),
            tracking_error=(float(x_e[lane]), float(y_e[lane]), float(th_e[lane])),
            command=(float(self._command[0][lane]), float(self._command[1][lane])),
            render_fps=self.metadata["render_fps"],
        )

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One ``rgb_array`` frame per lane (the single env's drawing of each)."""
        if self.render_mode is None:
            from gymnasium import logger

            logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make_vec")
            return None
        frames = [self.render_frame(i) for i in range(self.num_envs)]
        from wmr_gym.rendering import Renderer

        if not self._renderers:
            self._renderers = [Renderer(self.render_mode, self.robot) for _ in range(self.num_envs)]
        return tuple(renderer.draw(frame) for renderer, frame in zip(self._renderers, frames))

    def close_extras(self, **kwargs: Any) -> None:
        for renderer in self._renderers:
            renderer.close()
        self._renderers = []

    def __getstate__(self) -> dict[str, Any]:
        # Figures do not pickle into working canvases, and the compiled kernel is rebuilt from the servo.
        state = self.__dict__.copy()
        state["_renderers"] = []
        state["_kernel_plant"] = None
        state["_lane_noise"] = state["_noisy_head"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.physics_backend == "numba":
            from wmr_gym.kernel import compiled_plant  # numba only where it is used

            self._kernel_plant = compiled_plant(self.servo, self.settings.disturbance, self.robot)
        if self.noise_backend == "numba":
            from wmr_gym.kernel import AVAILABLE  # unpickled where numba is not installed: numpy's draws

            self.noise_backend = "numba" if AVAILABLE else "numpy"
        self._lane_noise = self._compiled_noise()
        self._noisy_head = self._compiled_noisy_head()


WMRTrackVectorEnv.__init__.__signature__ = rules.config_signature(  # type: ignore[attr-defined]
    [
        inspect.Parameter("num_envs", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=1, annotation="int"),
        inspect.Parameter(
            "autoreset_mode",
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            default=AutoresetMode.NEXT_STEP,
            annotation="str | AutoresetMode",
        ),
    ]
)


def _shares_tables(settings: rules.EnvSettings) -> bool:
    """Whether the scenario's lanes can share one reference table (a deterministic scenario's can)."""
    episode = settings.scenario.draw(np.random.default_rng(0), settings.robot)
    return rules.reference_key(episode) is not None


def _lane_seeds(seed: Any, n: int) -> list[int | None]:
    """One seed (or None) per lane from ``reset``'s ``seed`` argument.

    :raises ValueError: for a seed of the wrong kind or count.
    """
    if seed is None:
        return [None] * n
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
        return [int(seed) + i for i in range(n)]
    if isinstance(seed, (str, bytes, dict)) or not isinstance(seed, (Sequence, np.ndarray)):
        raise ValueError(f"seed must be None, an int or one seed per env (num_envs={n}), got {seed!r:.80}")
    seeds = list(seed)
    if len(seeds) != n:
        raise ValueError(f"seed must be None, an int or one seed per env (num_envs={n}); got {len(seeds)}")
    for i, value in enumerate(seeds):
        if value is not None:
            seeds[i] = check_whole(f"seed[{i}]", value)
    return seeds


def _reset_mask(options: Any, n: int) -> np.ndarray | None:
    """``options["reset_mask"]`` checked, or None.

    :raises ValueError: for options that are not a dict, unknown keys or a bad mask.
    """
    if options is None:
        return None
    if not isinstance(options, dict):
        raise ValueError(f"options must be None or a dict like {{'reset_mask': mask}}, got {options!r:.80}")
    unknown = sorted(set(options) - {"reset_mask"})
    if unknown:
        raise ValueError(f"options has unknown key(s) {unknown}; valid choices: ['reset_mask']")
    mask = options.get("reset_mask")
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != (n,) or mask.dtype != np.bool_ or not mask.any():
        raise ValueError(
            f"options['reset_mask'] must be a bool array of shape ({n},) with at least one "
            f"True, got {options['reset_mask']!r}"
        )
    return mask
