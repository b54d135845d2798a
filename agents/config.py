"""Run configurations: one versioned TOML file per algorithm and mode in ``agents/configs`` (rl-baselines3-zoo's
layout), read with the stdlib ``tomllib``, then overridden from the command line and saved resolved with the run.

A file has ``algo``, ``mode`` and the tables ``[run]`` (wrapper, normalization and schedule settings),
``[env]`` (the training env's ``gym.make`` kwargs), ``[hyperparams]`` (the SB3 algorithm's constructor
arguments) and ``[policy_kwargs]``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import tomllib

CONFIG_DIR = Path(__file__).parent / "configs"
ALGOS = ("ppo", "sac", "td3", "tqc")
MODES = ("command", "residual")

#: Defaults of ``[run]`` for settings a file leaves out.
RUN_DEFAULTS: dict[str, Any] = {
    "base": "adrc-mpc", "residual_scale": 0.25, "zero_init": True, "n_envs": 1, "timesteps": 100_000,
    "normalize_obs": True, "normalize_reward": True, "eval_freq": 10_000, "eval_episodes": 5,
    "checkpoint_freq": 50_000, "critic_warmup_steps": 0,
}
#: The training env, unless the file says otherwise: randomized references and disturbances.
ENV_DEFAULTS: dict[str, Any] = {"scenario": "random", "disturbance": "random"}


def config_path(algo: str, mode: str) -> Path:
    """The shipped config file of ``algo`` in ``mode``.

    :raises ValueError: unknown algorithm or mode.
    """
    if algo not in ALGOS:
        raise ValueError(f"algo={algo!r} is not known; valid choices: {list(ALGOS)}")
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not known; valid choices: {list(MODES)}")
    return CONFIG_DIR / f"{algo}-{mode}.toml"


def load_config(algo: str, mode: str, path: str | Path | None = None) -> dict[str, Any]:
    """Read a run configuration, with :data:`RUN_DEFAULTS` and :data:`ENV_DEFAULTS` filled in.

    :param algo: the algorithm (``ppo``, ``sac``, ``td3``, ``tqc``).
    :param mode: ``command`` or ``residual``.
    :param path: a TOML file to read instead of the shipped ``agents/configs/<algo>-<mode>.toml``.
    :raises ValueError: the file is missing, unreadable, or names another algorithm or mode.
    """
    file = Path(path) if path is not None else config_path(algo, mode)
    if not file.is_file():
        raise ValueError(f"config file {str(file)!r} does not exist; pass --config with a TOML file or use one of "
                         f"{sorted(p.name for p in CONFIG_DIR.glob('*.toml'))}")
    try:
        raw = tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {str(file)!r} is not valid TOML: {exc}") from exc
    for key, want in (("algo", algo), ("mode", mode)):
        if raw.get(key, want) != want:
            raise ValueError(f"config file {str(file)!r} is for {key}={raw[key]!r}, not {want!r}")
    unknown = set(raw) - {"algo", "mode", "run", "env", "hyperparams", "policy_kwargs"}
    if unknown:
        raise ValueError(f"config file {str(file)!r} has unknown keys {sorted(unknown)}; valid: algo, mode, [run], "
                         "[env], [hyperparams], [policy_kwargs]")
    return {
        "algo": algo, "mode": mode, "config_file": str(file),
        "run": {**RUN_DEFAULTS, **raw.get("run", {})},
        "env": {**ENV_DEFAULTS, **raw.get("env", {})},
        "hyperparams": copy.deepcopy(raw.get("hyperparams", {})),
        "policy_kwargs": copy.deepcopy(raw.get("policy_kwargs", {})),
    }
