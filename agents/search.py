"""RL from a taught policy by random search over its output layer, on the benchmark's own task (``python -m
agents.search``).

PPO's gradient from a distilled student drifts at the benchmark's ``h = 0.01`` s (the Distillation page): with the
student within a few thousandths of its teacher's action, the advantage of a small Gaussian step is buried in the
return's noise from one reference to the next. Random search over the policy's parameters (Mania, Guy and Recht
2018, "Simple random search provides a competitive approach to reinforcement learning"; the evolution strategies of
Salimans et al. 2017) needs no critic and no action noise. Each iteration here:

1. draws ``N`` random directions of the parameters and runs each ``+`` and ``-`` perturbation of size ``noise``
   on the **same** ``episodes`` episodes (the same references, disturbances and starts: common random numbers),
   so the difference of a pair is the perturbation's effect alone, not the episodes'; the pairs' differences of
   the mean per-episode cost ratio give the gradient's estimate;
2. runs the current policy and steps of ``line_steps`` trust radii along the descent on ``episodes`` other
   episodes, and takes the cheapest (the current policy, where no step is cheaper); the radius halves where no
   step helped and doubles where the longest did.

What moves is the output layer ``C`` of the student (``out = C h``, ``h`` its last hidden layer; for an anchored
student, :mod:`agents.anchor`, ``h`` is the difference of its two branches, so the policy stays zero on the
reference). ``C`` moves within the ``k`` leading directions of ``h`` on the student's own episodes, whitened:

    C = C_0 + P M,    P = V_k diag(lambda_k)^(-1/2),

``V_k, lambda_k`` the leading eigenvectors and eigenvalues of ``E[h h^T]`` over the student's steps, and ``M`` the
``k x 2`` matrix the search moves (each column of ``h P`` has unit second moment, so ``noise`` is the output's
perturbation per unit of ``M``). The result is the student's network with another output layer: a PPO
``ActorCriticPolicy`` that SB3 loads, the benchmark and the robustness suite run, and :mod:`agents.export`
still recognizes as anchored.

The search's episodes are the benchmark's task (its ``[env]``: the random references and disturbances at
``h = 0.01`` s) on seeds of their own (:func:`training_seeds`, from ``1_000_000``), and every ``eval_every``
iterations the policy is scored on the training evaluation's seeds (10000 on) against ``reference`` (ADRC+MPC) on
the same episodes; the best score, the student itself (iteration 0) included, is ``best_model.zip``. Under a
robustness condition (``[env]`` with its keywords) the policy can act through adrc-mpc-aware's compensations
(``compensation = "aware"``), as the robustness suite runs ``<student>+aware``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.config import json_default
from agents.distill import SELECTIONS, round_statistic
from agents.export import NumpyActor, _forward
from agents.residual import augment_observation, combine_actions, residual_gate, saved_agent_dir
from agents.saved import SavedAgent, _model_files, load_agent
from wmr_gym.validation import check_choice, check_positive, check_whole

#: The first training episode's seed: far from the development (700-739), evaluation (10000 on) and held-out
#: (20000 on) seeds.
TRAINING_SEED_START = 1_000_000


@dataclass
class SearchConfig:
    """The ``[search]`` table of a search config (``agents/configs/ars-*.toml``).

    :param base: the taught policy's directory (a saved agent in residual mode over the feed-forward or in
        command mode).
    :param directions: ``N``, random directions an iteration.
    :param episodes: episodes an iteration, each driven by every perturbation.
    :param iterations: search iterations.
    :param step_size: the first trust radius: the length in ``M`` of the line search's unit step.
    :param line_steps: the line search's steps along the estimated descent, in trust radii; the step of the
        lowest cost on the line search's own episodes is taken (none, where none is below the current policy's).
    :param noise: ``nu``, the standard deviation of each entry of a perturbation of ``M`` (its norm is about
        ``nu sqrt(2 k)``).
    :param components: ``k``, leading directions of the last hidden layer that ``C`` moves in.
    :param basis_episodes: the student's episodes that the directions are computed from.
    :param eval_every: iterations between evaluations.
    :param eval_episodes: evaluation episodes (training evaluation seeds, 10000 on).
    :param select: the evaluation statistic of the per-episode cost ratios to ADRC+MPC that picks the best model
        (``"mean"`` or ``"iqm"``).
    :param env: the episodes' env kwargs (the benchmark's task by default; a robustness condition's keywords,
        such as ``action_delay``, train under it).
    :param compensation: the compensation the policy's command passes through (``"aware"``: adrc-mpc-aware's
        pose filter, delay prediction and rate governor; ``"handoff"``: the same after ADRC+MPC's approach;
        :data:`agents.suite.COMPENSATIONS`), or None.
    :param reference: the baseline the evaluation's cost ratios are to (``adrc-mpc``; under a condition, the
        model-based reference to beat, such as ``adrc-mpc-aware``).
    """

    base: str = "agents/models/dagger-mpc-anchored-moving/seed4"
    directions: int = 8
    episodes: int = 8
    iterations: int = 60
    step_size: float = 0.002
    line_steps: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    noise: float = 0.003
    components: int = 32
    basis_episodes: int = 16
    eval_every: int = 5
    eval_episodes: int = 32
    select: str = "iqm"
    env: dict[str, Any] | None = None
    compensation: str | None = None
    reference: str = "adrc-mpc"

    def __post_init__(self) -> None:
        from agents.suite import COMPENSATIONS
        from baselines.policies import BASELINES

        if self.compensation is not None:
            self.compensation = check_choice("compensation", self.compensation, tuple(COMPENSATIONS))
        self.reference = check_choice("reference", self.reference, tuple(BASELINES))
        for name in ("directions", "episodes", "iterations", "components", "basis_episodes", "eval_every"):
            setattr(self, name, check_whole(name, getattr(self, name)))
            check_positive(name, getattr(self, name))
        self.eval_episodes = check_whole("eval_episodes", self.eval_episodes)
        check_positive("eval_episodes", self.eval_episodes)
        steps = tuple(self.line_steps) if isinstance(self.line_steps, (list, tuple)) else ()
        if not steps or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in steps):
            raise ValueError(f"line_steps must be a non-empty list of positive numbers, got {self.line_steps!r}")
        self.line_steps = tuple(float(x) for x in steps)
        for name in ("step_size", "noise"):
            check_positive(name, getattr(self, name))
        # Ascending: the trust radius doubles when the longest step wins.
        self.line_steps = tuple(sorted(self.line_steps))
        self.select = check_choice("select", self.select, SELECTIONS)
        if not isinstance(self.env, (dict, type(None))):
            raise ValueError(f"env must be a table of the env's keyword arguments, got {self.env!r}")
        # The benchmark's task unless [env] says otherwise: a condition's keywords add to it.
        self.env = {"scenario": "random", "disturbance": "random", **(self.env or {})}
        if saved_agent_dir(self.base) is None:
            raise ValueError(f"base={self.base!r} is not a saved agent's directory (with its config.json)")


def load_search_config(path: str | Path) -> SearchConfig:
    """A search config file: a ``[search]`` table of :class:`SearchConfig`'s fields and an optional ``[env]``.

    :raises ValueError: an unreadable file, or a key that is not a field (naming the valid ones).
    """
    try:
        raw = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{str(path)!r} is not a readable search config: {exc}") from None
    known = {f.name for f in fields(SearchConfig)}
    table = dict(raw.get("search", {}))
    unknown = sorted(set(table) - (known - {"env"})) + sorted(set(raw) - {"search", "env"})
    if unknown:
        raise ValueError(f"{str(path)!r}: unknown keys {unknown}; valid: [search] {sorted(known - {'env'})}, [env]")
    if "env" in raw:
        table["env"] = dict(raw["env"])
    return SearchConfig(**table)


def training_seeds(run_seed: int, iteration: int, episodes: int) -> list[int]:
    """The seeds of the ``episodes`` episodes at ``iteration`` of the run of seed ``run_seed``: block
    ``episodes * iteration`` on of the run's own 100,000 seeds, none shared with another run (while a run stays
    within its block) or with the development, evaluation and held-out seeds. The search's basis takes iteration 0
    with ``basis_episodes`` episodes, each iteration ``2 it - 1`` (the gradient) and ``2 it`` (the line search)
    with ``episodes``; so with more basis episodes than ``episodes`` the basis shares some with the first gradient
    (harmless: the basis only picks directions).

    :raises ValueError: a negative ``run_seed``, or a block past the run's 100,000 seeds.
    """
    run_seed = check_whole("seed", run_seed)
    if run_seed < 0:
        raise ValueError(f"seed must be >= 0 (a search run's seeds start at {TRAINING_SEED_START}), got {run_seed}")
    if episodes * (iteration + 1) > 100_000:
        raise ValueError(
            f"iteration {iteration} of {episodes} episodes goes past the run's 100,000 seeds: fewer iterations "
            "or episodes"
        )
    start = TRAINING_SEED_START + 100_000 * run_seed + episodes * iteration
    return list(range(start, start + episodes))


class OutputLayerSearch:
    """A taught policy whose output layer is ``C_0 + P M``, with one ``M`` per robot of a batch.

    :param agent: the loaded taught policy (PPO ``MlpPolicy``, command mode or residual mode over a base that
        :func:`agents.residual.make_base` builds).
    """

    def __init__(self, agent: SavedAgent) -> None:
        self.agent = agent
        self.actor = NumpyActor.from_agent(agent, compiled=False)
        if self.actor.squash != "none":
            raise ValueError("the output-layer search takes a PPO policy (a Gaussian's mean, no squashing)")
        if self.actor.twin is not None:
            self.hidden, self.c0 = self.actor.twin[:-1], self.actor.twin[-1][1].astype(np.float64)
            self.b0 = np.zeros(2)
        else:
            self.hidden, self.c0 = self.actor.layers[:-1], self.actor.layers[-1][1].astype(np.float64)
            self.b0 = self.actor.layers[-1][2].astype(np.float64)
        self.residual = agent.mode == "residual"
        run = agent.config["run"]
        self.scale, self.gate = run.residual_scale, run.residual_gate
        self.basis = np.zeros((self.c0.shape[0], 0))
        #: The last hidden layer's width, the most directions the search can move in.
        self.width = int(self.c0.shape[0])

    def features(self, obs_in: np.ndarray) -> np.ndarray:
        """``h``, the last hidden layer (an anchored student's branch difference), float64 ``(n, H)``."""
        a = self.actor
        x = obs_in if a.mean is None else np.clip((obs_in - a.mean) * a.inv_std, -a.clip_obs, a.clip_obs)
        x = x.astype(np.float32)
        if a.twin is not None:
            h = _forward(a.layers[:1], x)
            h = _forward(self.hidden, h.reshape(h.shape[0], 2, -1))
            return (h[:, 0] - h[:, 1]).astype(np.float64)
        return _forward(self.hidden, x).astype(np.float64)

    def network_input(self, base: Any, obs: np.ndarray, starts: np.ndarray | None = None) -> np.ndarray:
        """The network's input on the env's observations: in residual mode with the base's action appended."""
        if not self.residual:
            return obs
        return augment_observation(obs, base.predict(obs, episode_start=starts, deterministic=True)[0])

    def act(
        self,
        env: Any,
        base: Any,
        obs: np.ndarray,
        m: np.ndarray | None,
        starts: np.ndarray | None = None,
        record: list[np.ndarray] | None = None,
    ) -> np.ndarray:
        """The env actions of the robots on ``obs``, robot ``i`` with output layer ``C_0 + P m[i]`` (``m``
        ``(n, k, 2)``; None: ``C_0``); ``starts`` tells the base which episodes start, and ``record`` collects the
        step's hidden layer ``h``."""
        obs_in = self.network_input(base, obs, starts)
        h = self.features(obs_in)
        if record is not None:
            record.append(h)
        out = h @ self.c0 + self.b0
        if m is not None:
            out += np.einsum("nk,nko->no", h @ self.basis, m)
        out = np.clip(out, -1.0, 1.0)
        if not self.residual:
            return out.astype(np.float32)
        gate = residual_gate(obs, env.observation_layout, self.gate)
        return combine_actions(obs_in[:, -2:], out, self.scale, gate)[0]

    def fit_basis(self, rows: np.ndarray, components: int) -> np.ndarray:
        """The whitened leading directions ``P`` of ``E[h h^T]`` over ``rows`` (``(n, H)``); sets and returns it.

        :raises ValueError: more ``components`` than the layer's width, or a direction the rows do not span (its
            whitening would blow a perturbation up).
        """
        if not 1 <= components <= self.width:
            raise ValueError(
                f"components must be in [1, {self.width}] (the last hidden layer's width), got {components}"
            )
        second = rows.T @ rows / len(rows)
        values, vectors = np.linalg.eigh(second)
        order = np.argsort(values)[::-1][:components]
        if values[order[-1]] <= 1e-10 * max(values[order[0]], 1e-300):
            raise ValueError(
                f"components={components}: the student's hidden states span fewer directions; take fewer components"
            )
        self.basis = vectors[:, order] / np.sqrt(values[order])
        return self.basis

    def output_layer(self, m: np.ndarray) -> np.ndarray:
        """``C_0 + P m``: the output layer ``(H, 2)`` of the policy ``m`` (``(k, 2)``)."""
        return self.c0 + self.basis @ m

    def save(self, m: np.ndarray, out: Path, stem: str) -> None:
        """Write the policy ``m`` as ``<stem>.zip`` (the student's PPO model with its output layer replaced) with
        the student's statistics beside it (``vecnormalize.pkl`` or ``best_vecnormalize.pkl``)."""
        import torch

        model = self.agent.model
        net = model.policy.action_net
        c = torch.as_tensor(self.output_layer(m).T, dtype=net.weight.dtype)
        with torch.no_grad():
            original = net.weight.detach().clone()
            if self.actor.twin is not None:
                net.weight.copy_(torch.cat([c, -c], dim=1))
            else:
                net.weight.copy_(c)
            model.save(out / f"{stem}.zip")
            net.weight.copy_(original)
        # The statistics the student was loaded with (load_agent's "best" choice), beside the model they belong to.
        source = _model_files(Path(self.agent.path).parent, "best")[1]
        if source.is_file():
            shutil.copy2(source, out / ("vecnormalize.pkl" if stem == "model" else "best_vecnormalize.pkl"))


class SearchedPolicy:
    """An :class:`OutputLayerSearch` acting on one batch of robots, through a compensation where one is named: what
    :func:`run_episodes` drives.

    :param policy: the searched policy.
    :param env: the robots' native vector env (the base and the compensation are built for it).
    :param compensation: a key of :data:`agents.suite.COMPENSATIONS`, or None.
    """

    def __init__(self, policy: OutputLayerSearch, env: Any, compensation: str | None = None) -> None:
        from agents.residual import make_base
        from agents.suite import COMPENSATIONS

        self.policy, self.env = policy, env
        self.base = make_base(policy.agent.config["run"].base, env) if policy.residual else None
        self.m: np.ndarray | None = None
        #: Where each step's hidden layer is appended, if set (the basis's rows).
        self.seen: list[np.ndarray] | None = None
        self.outer = None if compensation is None else COMPENSATIONS[compensation](self, env)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``predict``: the searched policy's command on the (compensated) observations."""
        obs = np.asarray(observation, dtype=np.float32)
        return self.policy.act(self.env, self.base, obs, self.m, episode_start, self.seen), state

    def reset(self, n_envs: int | None = None) -> None:
        """Nothing to forget: the policy has no state of its own (the compensation's is reset by its layers)."""

    def bind(self, m: np.ndarray | None) -> Any:
        """``act(obs, starts)`` for :func:`run_episodes`, robot ``i`` with ``m[i]`` (None: the student)."""

        def act(obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
            self.m = m
            if self.outer is None:
                return self.predict(obs, episode_start=starts)[0]
            return np.asarray(self.outer.predict(obs, episode_start=starts)[0], dtype=np.float32)

        return act


def _make_env(env_kwargs: dict[str, Any], n: int) -> Any:
    from wmr_gym.vector import WMRTrackVectorEnv

    return WMRTrackVectorEnv(n, autoreset_mode="disabled", **env_kwargs)


def run_episodes(env: Any, seeds: Sequence[int], act: Any) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's cost (minus its return) over one episode from ``reset(seed=seeds)``, and its length in steps;
    ``act(obs, starts) -> actions`` (``starts``: whether each robot's episode starts at this step). A robot whose
    episode has ended is reset and driven on, unseeded and uncounted, until every robot's has ended (its first step
    after the reset acts on the ended episode's last observation: it is not counted either)."""
    obs, _ = env.reset(seed=list(seeds))
    starts = np.ones(env.num_envs, dtype=bool)
    cost = np.zeros(env.num_envs)
    length = np.zeros(env.num_envs, dtype=np.int64)
    running = np.ones(env.num_envs, dtype=bool)
    while running.any():
        obs, reward, terminated, truncated, _ = env.step(act(obs, starts))
        cost[running] -= np.asarray(reward, dtype=np.float64)[running]
        length += running
        ended = np.asarray(terminated) | np.asarray(truncated)
        running &= ~ended
        starts = ended
        if running.any() and ended.any():
            env.reset(options={"reset_mask": ended})
    return cost, length


def search(
    config: SearchConfig,
    seed: int,
    out: str | Path,
    progress: bool = True,
    config_file: str | None = None,
    command_line: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run the search and write its run directory: ``best_model.zip`` (the best evaluation, the student's at
    iteration 0 included) and ``model.zip`` (the last iterate) with their statistics, ``config.json`` (the
    student's, with ``search``, ``seed`` and the ``training`` record), ``eval/evaluations.npz`` (the evaluations'
    returns, SB3's layout) and ``search.npz`` (``M`` of both, and ``P``).

    :param config_file: the search config's path, for the record.
    :param command_line: the command that ran it, for the record.
    :return: the training record written into ``config.json``.
    """
    from agents.distill import evaluation_seeds
    from baselines.policies import make_baseline

    started = time.time()
    out = Path(out)
    (out / "eval").mkdir(parents=True, exist_ok=True)
    agent = load_agent(config.base)
    policy = OutputLayerSearch(agent)
    rng = np.random.default_rng(seed)
    k, n_dir, n_ep = config.components, config.directions, config.episodes
    say = print if progress else (lambda *a, **kw: None)

    def robots(n: int) -> tuple[Any, SearchedPolicy]:
        env = _make_env(dict(config.env or {}), n)
        return env, SearchedPolicy(policy, env, config.compensation)

    # P: the student's own hidden states, on episodes of their own.
    env, actor = robots(config.basis_episodes)
    seen: list[np.ndarray] = []
    actor.seen = seen
    run_episodes(env, training_seeds(seed, 0, config.basis_episodes), actor.bind(None))
    policy.fit_basis(np.concatenate(seen), k)

    # ADRC+MPC on the evaluation episodes, once: the scale of every evaluation's cost ratios.
    eval_seeds = evaluation_seeds(config.eval_episodes)
    eval_env, eval_actor = robots(config.eval_episodes)
    mpc = make_baseline(config.reference, eval_env)
    mpc_cost, _ = run_episodes(eval_env, eval_seeds, lambda o, s: mpc.predict(o, episode_start=s)[0])

    def evaluate(m: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        ms = np.broadcast_to(m, (config.eval_episodes, k, 2))
        cost, length = run_episodes(eval_env, eval_seeds, eval_actor.bind(ms))
        return round_statistic(cost / mpc_cost, config.select), cost, length

    train_env, train_actor = robots(2 * n_dir * n_ep)
    line_env, line_actor = robots((1 + len(config.line_steps)) * n_ep)
    m = np.zeros((k, 2))
    radius = config.step_size
    score, cost, length = evaluate(m)
    best = {"iteration": 0, "score": score, "m": m.copy()}
    history = [{"iteration": 0, "env_steps": 0, "score": score, "mean_ratio": float(np.mean(cost / mpc_cost))}]
    evaluations: dict[str, list[Any]] = {"timesteps": [0], "results": [-cost], "ep_lengths": [length]}
    steps = 0
    say(f"[search] iteration 0 (the student): {config.select} cost ratio to {config.reference} {score:.5f}", flush=True)
    for it in range(1, config.iterations + 1):
        # The gradient of the mean per-episode cost ratio in M, from antithetic pairs on common episodes: robots
        # episode-major, then direction, then sign (+, -).
        deltas = rng.standard_normal((n_dir, k, 2))
        signed = np.stack([m + config.noise * deltas, m - config.noise * deltas], axis=1)
        lane_m = np.broadcast_to(signed[None], (n_ep, n_dir, 2, k, 2)).reshape(-1, k, 2)
        seeds = np.repeat(training_seeds(seed, 2 * it - 1, n_ep), 2 * n_dir).tolist()
        cost, length = run_episodes(train_env, seeds, train_actor.bind(lane_m))
        steps += int(length.sum())
        gradient = pair_gradient(cost.reshape(n_ep, n_dir, 2), deltas, config.noise)
        direction = -gradient / (np.linalg.norm(gradient) or 1.0)
        # The line search, on episodes of its own: the current policy and each step along the descent.
        candidates = [m] + [m + radius * t * direction for t in config.line_steps]
        lane_m = np.broadcast_to(np.stack(candidates)[None], (n_ep, len(candidates), k, 2)).reshape(-1, k, 2)
        seeds = np.repeat(training_seeds(seed, 2 * it, n_ep), len(candidates)).tolist()
        cost, length = run_episodes(line_env, seeds, line_actor.bind(lane_m))
        steps += int(length.sum())
        per_episode = cost.reshape(n_ep, len(candidates))
        line = (per_episode / per_episode[:, :1]).mean(axis=0)
        chosen = int(np.argmin(line))
        m = candidates[chosen]
        # The trust radius follows the steps taken: shrunk where no step helped, grown where the longest did.
        if chosen == 0:
            radius *= 0.5
        elif chosen == len(candidates) - 1:
            radius *= 2.0
        say(
            f"[search] iteration {it}: line {' '.join(f'{x:.5f}' for x in line)}, step {chosen}, radius {radius:.2e}",
            flush=True,
        )
        if it % config.eval_every and it != config.iterations:
            continue
        score, cost, length = evaluate(m)
        history.append(
            {"iteration": it, "env_steps": steps, "score": score, "mean_ratio": float(np.mean(cost / mpc_cost))}
        )
        for key, value in (("timesteps", steps), ("results", -cost), ("ep_lengths", length)):
            evaluations[key].append(value)
        np.savez(out / "eval" / "evaluations.npz", **{key: np.array(v) for key, v in evaluations.items()})
        improved = score < best["score"]
        if improved:
            best = {"iteration": it, "score": score, "m": m.copy()}
        say(
            f"[search] iteration {it}: {config.select} cost ratio {score:.5f}{' (best)' if improved else ''}, "
            f"|M| {np.linalg.norm(m):.4f}, {time.time() - started:.0f} s",
            flush=True,
        )
    policy.save(best["m"], out, "best_model")
    policy.save(m, out, "model")
    np.savez(out / "search.npz", best=best["m"], final=m, basis=policy.basis)
    return write_run_record(
        out,
        config,
        seed,
        history,
        best["iteration"],
        round(time.time() - started, 1),
        {config.reference: float(-np.mean(mpc_cost))},
        eval_seeds,
        config_file,
        command_line,
    )


def pair_gradient(costs: np.ndarray, deltas: np.ndarray, noise: float) -> np.ndarray:
    """The gradient in ``M`` of the mean per-episode cost ratio, from antithetic pairs on common episodes.

    :param costs: ``(episodes, N, 2)``: each episode's cost under ``M + noise * deltas[j]`` (``[..., 0]``) and
        ``M - noise * deltas[j]`` (``[..., 1]``).
    :param deltas: ``(N, k, 2)``, the directions.
    :param noise: their scale.
    :return: ``(k, 2)``, the central-difference estimate ``mean_j (r+_j - r-_j) / (2 noise) delta_j``.
    """
    # Each episode's costs over their mean on it: every reference weighs alike, as in the benchmark's ratio.
    ratio = (costs / costs.mean(axis=(1, 2), keepdims=True)).mean(axis=0)
    return np.einsum("j,jko->ko", ratio[:, 0] - ratio[:, 1], deltas) / (2 * noise * len(deltas))


def write_run_record(
    out: Path,
    config: SearchConfig,
    seed: int,
    history: list[dict[str, Any]],
    best_iteration: int,
    wall_time_s: float,
    reference_returns: dict[str, float],
    eval_seeds: Sequence[int],
    config_file: str | None = None,
    command_line: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Write a search run's ``config.json`` (the student's, with ``algo = "ars"``, ``search``, ``seed``,
    ``init_from``, the student's recipe and cost under ``student``, and the ``training`` record) and
    ``eval/baselines.json`` (the reference's mean return on the evaluation episodes), from the run's
    ``eval/evaluations.npz`` and its evaluations' ``history``.

    :return: the training record.
    """
    with np.load(out / "eval" / "evaluations.npz") as data:
        returns = data["results"].mean(axis=1)
    directory = saved_agent_dir(config.base)
    if directory is None:
        raise ValueError(f"base={config.base!r} is not a saved agent's directory (with its config.json)")
    steps = int(history[-1]["env_steps"])
    student = json.loads((directory / "config.json").read_text())
    taught = student.get("training", {})
    # A search from a searched policy: its student stays the student, the earlier search is kept beside it.
    earlier = student if student.get("algo") == "ars" else None
    evaluated = [h["iteration"] for h in history]
    earlier_wall = float(taught.get("total_wall_time_s", taught.get("wall_time_s", 0.0)))
    record = {
        "timesteps": steps,
        "wall_time_s": wall_time_s,
        "steps_per_s": round(steps / wall_time_s, 1) if wall_time_s else None,
        "best_eval_mean_return": float(returns[evaluated.index(best_iteration)]),
        "last_eval_mean_return": float(returns[-1]),
        "best_iteration": best_iteration,
        "best_score": float(history[evaluated.index(best_iteration)]["score"]),
        "history": history,
        # The student's labels and fit, then the search's episodes (its basis episodes, a few tenths of a percent
        # of them, left out).
        "total_timesteps": int(taught.get("total_timesteps", taught.get("timesteps", 0))) + steps,
        "total_wall_time_s": round(earlier_wall + wall_time_s, 1),
    }
    hidden = ("distill", "shipped_from", "training", "student", "searched_from")
    run_config = {key: value for key, value in student.items() if key not in hidden}
    run_config.update(
        {
            "algo": "ars",
            "search": asdict(config),
            "seed": seed,
            "init_from": config.base,
            "student": earlier["student"] if earlier else {"distill": student.get("distill"), "training": taught},
            "config_file": config_file,
            "command_line": list(command_line) if command_line is not None else None,
            "training": record,
        }
    )
    if earlier:
        run_config["searched_from"] = {
            "init_from": earlier.get("init_from"),
            "search": earlier.get("search"),
            "seed": earlier.get("seed"),
            "training": {key: value for key, value in taught.items() if key != "history"},
        }
    (out / "config.json").write_text(json.dumps(run_config, indent=2, sort_keys=True, default=json_default) + "\n")
    (out / "eval" / "baselines.json").write_text(
        json.dumps({"mean_return": reference_returns, "seeds": list(eval_seeds)}, indent=2) + "\n"
    )
    return record


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m agents.search", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="a search config (agents/configs/ars-*.toml)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="the run directory to write")
    parser.add_argument(
        "--base", help="the taught policy to start from, in place of the config's base (one family seed's per run)"
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        config = load_search_config(args.config)
        if args.base is not None:
            config = replace(config, base=args.base)
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    search(
        config,
        args.seed,
        args.out,
        progress=not args.no_progress,
        config_file=args.config,
        command_line=["python", "-m", "agents.search", *(sys.argv[1:] if argv is None else argv)],
    )


if __name__ == "__main__":
    main()
