"""The baseline policies by name: the one registry the reproduction (``wmr-bench --policies``), the residual
agents' bases (``wmr-train --base``) and the benchmark (``wmr-benchmark --policy``) all read.

``feedforward`` is the trivial policy ``u_c = u_r`` that the normalized score calls 0 (``adrc-mpc`` is 1)."""

from __future__ import annotations

from typing import Any, Callable

from baselines.terminal_controller import FeedForwardPolicy, TerminalControllerPolicy, check_normalized_actions


def _adrc_mpc(env: Any, **kwargs: Any) -> Any:
    # Imported lazily: the MPC builds its NLP with CasADi; the terminal controller needs neither.
    from baselines.mpc import ADRCMPCPolicy

    return ADRCMPCPolicy.from_env(env, **kwargs)


def _adrc_mpc_delay(env: Any, **kwargs: Any) -> Any:
    from baselines.delay_compensation import DelayCompensatedMPCPolicy

    return DelayCompensatedMPCPolicy.from_env(env, **kwargs)


def _adrc_mpc_filter(env: Any, **kwargs: Any) -> Any:
    from baselines.pose_filter import FilteredMPCPolicy

    return FilteredMPCPolicy.from_env(env, **kwargs)


def _adrc_mpc_governor(env: Any, **kwargs: Any) -> Any:
    from baselines.rate_governor import RateGovernedMPCPolicy

    return RateGovernedMPCPolicy.from_env(env, **kwargs)


def aware_layers(core: Any, env: Any) -> Any:
    """``core`` inside adrc-mpc-aware's three compensations, each the identity where its condition is off: ``core``
    commands from the predicted (delay) state of the filtered (noise) observation, and the governor limits its
    command inside the delay's layer, so the commands that layer remembers in flight are the governed ones the
    robot is given.

    :param core: a command policy with SB3's ``predict`` (and ``reset(n_envs)``) on ``env``'s observation:
        :class:`baselines.mpc.ADRCMPCPolicy` for ``adrc-mpc-aware``, or a saved agent's policy (``<agent>+aware``
        in the benchmark and the robustness suite, :mod:`agents.suite`).
    :param env: the env (or a native vector env) it acts on: its robot, observation layout, control period and
        conditions (``torque_limit``, ``action_delay``, ``observation_noise``).
    :return: the composed policy, SB3's ``predict`` on ``env``'s observation.

    The delay's layer moves the pose, velocity and preview of the observation ahead, not its ``command_history``
    entries: the MPC does not read them, but a core that does sees the commands of the observation's own time.
    """
    from baselines.delay_compensation import DelayCompensatedMPCPolicy, env_action_delay
    from baselines.pose_filter import FilteredMPCPolicy, env_pose_noise
    from baselines.rate_governor import RateGovernedMPCPolicy, env_torque_limit

    base = check_normalized_actions(env, "the aware compensation")
    robot, layout, h = base.robot, base.observation_layout, base.control_dt
    governed = RateGovernedMPCPolicy(core, env_torque_limit(base), robot, h, layout=layout)
    delayed = DelayCompensatedMPCPolicy(governed, env_action_delay(base), robot, layout, h)
    return FilteredMPCPolicy(delayed, env_pose_noise(base), robot, layout, h)


def _adrc_mpc_aware(env: Any, **kwargs: Any) -> Any:
    from baselines.mpc import ADRCMPCPolicy

    return aware_layers(ADRCMPCPolicy.from_env(env, **kwargs), env)


#: ``name -> (factory(env, **kwargs), one-line description)``; kwargs go to the policy's ``from_env``.
BASELINES: dict[str, tuple[Callable[..., Any], str]] = {
    "adrc-mpc": (_adrc_mpc, "the paper's MPC (26)-(33) over the env's ADRC servo"),
    "adrc-mpc-delay": (
        _adrc_mpc_delay,
        "ADRC+MPC planning from the state its command acts in, predicted through "
        "the commands in flight (the env's action_delay); the plain MPC without delay",
    ),
    "adrc-mpc-filter": (
        _adrc_mpc_filter,
        "ADRC+MPC planning from the tracking error filtered against the env's pose noise (observation_noise) by "
        "kinematics (1); the plain MPC without noise",
    ),
    "adrc-mpc-governor": (
        _adrc_mpc_governor,
        "ADRC+MPC whose command changes no faster than half of what the env's torque_limit can accelerate the "
        "robot by; the plain MPC without a limit",
    ),
    "adrc-mpc-aware": (
        _adrc_mpc_aware,
        "adrc-mpc-filter over adrc-mpc-delay over adrc-mpc-governor: each compensation where its condition is on; "
        "the plain MPC where none is",
    ),
    "terminal": (TerminalControllerPolicy.from_env, "the terminal controller (28) alone, projected onto the diamond"),
    "feedforward": (FeedForwardPolicy.from_env, "the reference's feed-forward u_c = u_r, no feedback (score 0)"),
}


#: Baselines that differ from another only under a robustness condition (name -> the env keyword): the robustness
#: suite takes them (``--policy``); the RL benchmark's default set leaves them out, since on its episodes they are
#: the other baseline, action for action.
CONDITION_BASELINES: dict[str, str] = {
    "adrc-mpc-delay": "action_delay",
    "adrc-mpc-filter": "observation_noise",
    "adrc-mpc-governor": "torque_limit",
    "adrc-mpc-aware": "action_delay, observation_noise, torque_limit",
}


def baseline_names() -> list[str]:
    """The registry's names, in order."""
    return list(BASELINES)


def describe(name: str) -> str:
    """A baseline's one-line description.

    :raises ValueError: an unknown name.
    """
    if name not in BASELINES:
        raise ValueError(f"baseline {name!r} is not known; valid choices: {list(BASELINES)}")
    return BASELINES[name][1]


def make_baseline(name: str, env: Any, **kwargs: Any) -> Any:
    """Build the baseline ``name`` for ``env`` (wrapped or not).

    :param name: a key of :data:`BASELINES` (``"adrc-mpc"`` or ``"terminal"``).
    :param kwargs: passed to the policy's ``from_env`` (e.g. ``config=MPCConfig.paper()`` or ``solver="ipopt"``).
    :raises ValueError: an unknown name.
    """
    if name not in BASELINES:
        raise ValueError(f"baseline {name!r} is not known; valid choices: {list(BASELINES)}")
    return BASELINES[name][0](env, **kwargs)
