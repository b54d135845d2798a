"""Run configurations: one versioned TOML file per algorithm and mode in ``agents/configs`` (rl-baselines3-zoo's
layout), read with the stdlib ``tomllib``, then overridden from the command line and saved resolved with the run.

A file has ``algo``, ``mode`` and the tables ``[run]`` (wrapper, normalization and schedule settings: the typed
:class:`RunConfig`), ``[env]`` (the training env's ``gym.make`` kwargs), ``[hyperparams]`` (the SB3 algorithm's
constructor arguments) and ``[policy_kwargs]``. Every table is checked: an unknown key anywhere (``n_env = 4`` in
``[run]``, a misspelt env kwarg, a hyperparameter the algorithm does not take) is a ``ValueError`` naming the key
and the valid ones; every ``[run]`` value is checked by :mod:`wmr_gym.validation`, and every ``[hyperparams]``
and ``[policy_kwargs]`` value against the algorithm's constructor and its ``MlpPolicy`` (:func:`check_hyperparams`,
:func:`check_policy_kwargs`), before anything is built.

:func:`load_config` returns the configuration as a dict of its tables, ``"run"`` the :class:`RunConfig` itself (read
its fields as attributes; change them with ``dataclasses.replace``, which checks them again). A run's
``config.json`` holds it as a table (:func:`json_default` writes it); :func:`run_from_saved` reads one back, from
files written before a field existed too (:data:`SAVED_DEFAULTS`).
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wmr_gym.rules import ROBUSTNESS_FIELDS, make_settings
from wmr_gym.validation import check_choice, check_nonnegative, check_positive, check_whole

CONFIG_DIR = Path(__file__).parent / "configs"
#: ``bc`` and ``dagger`` distil a baseline into a PPO ``ActorCriticPolicy`` (:mod:`agents.distill`); their configs
#: have a ``[distill]`` table, and their ``[hyperparams]`` are PPO's (for fine-tuning from the student).
DISTILL_ALGOS = ("bc", "dagger")
ALGOS = ("ppo", "sac", "td3", "tqc", *DISTILL_ALGOS)
MODES = ("command", "residual")
#: How training envs are vectorized: the native vector env behind SB3's VecEnv (default, fast), or SB3's
#: DummyVecEnv of single envs.
VEC_ENVS = ("native", "dummy")
TOP_LEVEL_KEYS = ("algo", "mode", "run", "env", "hyperparams", "policy_kwargs", "distill")


def check_bool(name: str, value: Any) -> bool:
    """:raises ValueError: unless ``value`` is a bool (a TOML ``true`` or ``false``), naming ``name``."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return value


@dataclass
class RunConfig:
    """The ``[run]`` table: everything about a run that is not the env or the algorithm.

    :param base: residual mode's base policy (a key of :data:`baselines.policies.BASELINES`).
    :param base_kwargs: passed to the base's ``from_env`` (e.g. ``{batch = "map"}`` for ADRC+MPC).
    :param residual_scale: factor on the agent's residual, in ``(0, 2]``.
    :param residual_gate: the residual's error gate [m] (:mod:`agents.residual`); 0: none.
    :param residual_penalty: weight of the residual's size in the training reward; 0: none.
    :param zero_init: start the actor's mean at zero (residual mode: the untrained agent is the base).
    :param n_envs: training envs (robots of the native vector env).
    :param timesteps: total env steps.
    :param normalize_obs: VecNormalize the observation.
    :param normalize_reward: VecNormalize the reward (training only).
    :param eval_freq: env steps (all envs together) between evaluations on the held-out evaluation seeds.
    :param eval_episodes: episodes per evaluation (one per evaluation seed).
    :param checkpoint_freq: env steps between checkpoints.
    :param critic_warmup_steps: env steps during which the actor stays at its initial weights.
    :param vec_env: ``native`` (the native vector env, default) or ``dummy`` (SB3's DummyVecEnv).
    :param eval_conditions: the evaluation's robustness conditions, each a table of the env's robustness kwargs
        (:data:`wmr_gym.rules.ROBUSTNESS_FIELDS`), those it leaves out off and the rest of the env as ``[env]`` says
        (e.g. ``[{}, {torque_limit = 8.0}]``: the nominal robot, and the same with 8 N m motors). Every evaluation
        runs ``eval_episodes`` episodes under each, on the same seeds, and the best model is the best on their
        mean. Empty (default): the training's env as it is.
    :param teacher_coef: PPO fine-tuning (``--init-from``): weight of the cloning term toward the initial policy
        (:class:`agents.algos.TeacherRegularizedPPO`); 0: plain PPO.
    :param teacher_decay_steps: env steps over which ``teacher_coef`` decays linearly to 0; 0: it stays.
    """

    base: str = "adrc-mpc"
    base_kwargs: dict[str, Any] = field(default_factory=dict)
    residual_scale: float = 0.25
    residual_gate: float = 0.0
    residual_penalty: float = 0.0
    zero_init: bool = True
    n_envs: int = 1
    timesteps: int = 100_000
    normalize_obs: bool = True
    normalize_reward: bool = True
    eval_freq: int = 10_000
    eval_episodes: int = 6
    checkpoint_freq: int = 50_000
    critic_warmup_steps: int = 0
    vec_env: str = "native"
    eval_conditions: list[dict[str, Any]] = field(default_factory=list)
    teacher_coef: float = 0.0
    teacher_decay_steps: int = 0

    def __post_init__(self) -> None:
        from baselines.policies import BASELINES

        if self.base not in BASELINES:
            from agents.residual import saved_agent_dir

            if not isinstance(self.base, str) or saved_agent_dir(self.base) is None:
                raise ValueError(
                    f"[run] base={self.base!r} is not known; valid choices: {list(BASELINES)}, or a "
                    "saved agent's directory (with its config.json)"
                )
        if not isinstance(self.base_kwargs, dict):
            raise ValueError(f"[run] base_kwargs must be a table, got {self.base_kwargs!r}")
        self.residual_scale = check_positive("[run] residual_scale", self.residual_scale, high=2.0)
        self.residual_gate = check_nonnegative("[run] residual_gate", self.residual_gate, high=100.0, unit="m")
        self.residual_penalty = check_nonnegative("[run] residual_penalty", self.residual_penalty, high=1e6)
        for name in ("zero_init", "normalize_obs", "normalize_reward"):
            setattr(self, name, check_bool(f"[run] {name}", getattr(self, name)))
        for name in ("n_envs", "timesteps", "eval_freq", "eval_episodes", "checkpoint_freq"):
            setattr(self, name, check_whole(f"[run] {name}", getattr(self, name), low=1))
        self.n_envs = check_whole("[run] n_envs", self.n_envs, low=1, high=4096)
        self.critic_warmup_steps = check_whole("[run] critic_warmup_steps", self.critic_warmup_steps, low=0)
        self.teacher_coef = check_nonnegative("[run] teacher_coef", self.teacher_coef, high=1e6)
        self.teacher_decay_steps = check_whole("[run] teacher_decay_steps", self.teacher_decay_steps, low=0)
        self.vec_env = check_choice("[run] vec_env", self.vec_env, VEC_ENVS)
        if not isinstance(self.eval_conditions, list) or not all(isinstance(c, dict) for c in self.eval_conditions):
            raise ValueError(
                "[run] eval_conditions must be a list of tables of robustness conditions (e.g. [{}, "
                f"{{torque_limit = 8.0}}]), got {self.eval_conditions!r}"
            )
        for i, condition in enumerate(self.eval_conditions):
            unknown = sorted(set(condition) - set(ROBUSTNESS_FIELDS))
            if unknown:
                raise ValueError(
                    f"[run] eval_conditions[{i}] has unknown key(s) {unknown}; valid keys (the env's "
                    f"robustness conditions): {list(ROBUSTNESS_FIELDS)}"
                )
            try:  # the values, as the env checks them (with the env's other defaults)
                make_settings([], **condition)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"[run] eval_conditions[{i}]: {exc}") from None
        self.eval_conditions = [dict(c) for c in self.eval_conditions]

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str = "[run]") -> RunConfig:
        """:raises ValueError: an unknown key (naming it and the valid ones) or a bad value."""
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(table) - set(valid))
        if unknown:
            raise ValueError(f"{where} has unknown key(s) {unknown}; valid keys: {valid}")
        return cls(**table)


#: Defaults of ``[run]`` for settings a file leaves out.
RUN_DEFAULTS: dict[str, Any] = dataclasses.asdict(RunConfig())
#: What a saved ``config.json`` without the field ran with, where that is not the current default: a run saved before
#: ``vec_env`` existed trained on SB3's DummyVecEnv.
SAVED_DEFAULTS: dict[str, Any] = {"vec_env": "dummy"}


def run_from_saved(table: dict[str, Any], where: str = "run") -> RunConfig:
    """The :class:`RunConfig` of a saved ``config.json``'s ``run`` table; fields the file lacks take
    :data:`SAVED_DEFAULTS`, else their defaults.

    :raises ValueError: an unknown key or a bad value, naming ``where``.
    """
    return RunConfig.from_table({**SAVED_DEFAULTS, **table}, where)


def json_default(value: Any) -> Any:
    """``json.dumps``' ``default`` for a configuration: a :class:`RunConfig` (any dataclass) as its table, anything
    else JSON lacks (a path, a numpy number) as its ``str``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return str(value)


#: The training env, unless the file says otherwise: randomized references and disturbances.
ENV_DEFAULTS: dict[str, Any] = {"scenario": "random", "disturbance": "random"}


def env_keys() -> list[str]:
    """The keyword arguments ``gym.make("WMRTrack-v0", ...)`` takes (read from the env's signature)."""
    from wmr_gym.env import WMRTrackEnv

    params = inspect.signature(WMRTrackEnv.__init__).parameters
    return [n for n, p in params.items() if n != "self" and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]


def check_env_table(table: dict[str, Any], where: str = "[env]") -> dict[str, Any]:
    """:raises ValueError: a key the env does not take, naming it and the valid ones."""
    valid = env_keys()
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ValueError(f"{where} has unknown key(s) {unknown}; valid keys (WMRTrack-v0's kwargs): {valid}")
    return dict(table)


#: Constructor arguments ``agents.algos.make_model`` sets itself, and the extras it understands.
_SET_BY_MAKE_MODEL = {
    "self",
    "policy",
    "env",
    "policy_kwargs",
    "seed",
    "device",
    "tensorboard_log",
    "verbose",
    "_init_setup_model",
}
_EXTRA_HYPERPARAMS = {"td3": {"action_noise_sigma"}, "sac": {"action_noise_sigma"}, "tqc": {"action_noise_sigma"}}


def check_hyperparams(algo: str, table: dict[str, Any]) -> dict[str, Any]:
    """Check ``[hyperparams]`` against the algorithm's constructor: its keys, and each value's type against the
    constructor's annotation (so a bad value is refused before training starts, not deep inside SB3).

    :raises ValueError: a key that is not a constructor argument of the algorithm, naming the valid ones; a value
        of a type the argument does not take, naming the key and what it takes.
    """
    from agents.algos import algo_class

    cls = algo_class(algo)
    parameters = inspect.signature(cls.__init__).parameters
    valid = sorted((set(parameters) - _SET_BY_MAKE_MODEL) | _EXTRA_HYPERPARAMS.get(algo, set()))
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ValueError(f"[hyperparams] has unknown key(s) {unknown} for {algo}; valid keys: {valid}")
    checked = copy.deepcopy(table)
    for key, value in table.items():
        if key == "action_noise_sigma":
            check_nonnegative("[hyperparams] action_noise_sigma", value)
            continue
        annotation = parameters[key].annotation
        if _accepts(annotation, value) is False:
            raise ValueError(
                f"[hyperparams] {key} = {value!r} is not valid for {cls.__name__}: it takes "
                f"{_describe_type(annotation)}"
            )
        if isinstance(value, list) and _accepts(annotation, tuple(value)) and not _accepts(annotation, []):
            # TOML has lists only; SB3 tells a tuple (train_freq = [1, "episode"]) from a list.
            checked[key] = tuple(checked[key])
    return checked


def _type_arguments(annotation: Any) -> tuple[Any, Any]:
    """``(origin, args)`` of a typing annotation (``X | Y`` and ``Union[X, Y]`` alike)."""
    import types
    import typing

    if isinstance(annotation, types.UnionType):
        return typing.Union, annotation.__args__
    return typing.get_origin(annotation), typing.get_args(annotation)


def _accepts(annotation: Any, value: Any) -> bool | None:
    """Whether a config value (TOML's: a bool, a number, a string, a list or a table) has a type ``annotation``
    takes; None where the annotation is not understood here (a name SB3 imports only for type checkers): SB3
    judges it then."""
    import collections.abc
    import typing

    if annotation is inspect.Parameter.empty or annotation is Any:
        return True
    if isinstance(annotation, (str, typing.ForwardRef)):
        return None
    origin, args = _type_arguments(annotation)
    if origin is typing.Union:
        verdicts = [_accepts(a, value) for a in args]
        return True if True in verdicts else None if None in verdicts else False
    if annotation is type(None):
        return value is None
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if origin is collections.abc.Callable or annotation is collections.abc.Callable:
        return callable(value)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                return False
            verdicts = [_accepts(a, v) for a, v in zip(args, value)]
        else:
            verdicts = [_accepts(args[0], v) for v in value] if args else []
        return False if False in verdicts else None if None in verdicts else True
    if origin is dict or annotation is dict:
        return isinstance(value, dict)
    if origin is type:
        return isinstance(value, type)
    if isinstance(annotation, type):
        return isinstance(value, annotation)
    return None


def _describe_type(annotation: Any) -> str:
    """What ``annotation`` takes, as a config's author reads it (TOML's names)."""
    import collections.abc
    import typing

    origin, args = _type_arguments(annotation)
    if origin is typing.Union:
        return " or ".join(dict.fromkeys(_describe_type(a) for a in args if a is not type(None)))
    names = {bool: "true or false", int: "a whole number", float: "a number", str: "a string", dict: "a table"}
    if annotation in names:
        return names[annotation]
    if origin is collections.abc.Callable or annotation is collections.abc.Callable:
        return "a schedule (a Python callable: not in a config file)"
    if origin in (tuple, list):
        if origin is tuple and args and args[-1] is not Ellipsis:
            return "a list [" + ", ".join(_describe_type(a) for a in args) + "]"
        return f"a list of {_describe_type(args[0]) if args else 'values'}"
    if origin is dict:
        return "a table"
    if origin is type:
        return "a Python class (not in a config file)"
    return f"a Python {getattr(annotation, '__name__', annotation)} object (not in a config file)"


#: The networks a ``net_arch`` table of ``[policy_kwargs]`` sizes: PPO's actor and value function (a distilled
#: student is PPO's policy), the off-policy algorithms' actor and Q-functions.
NET_ARCH_KEYS = {
    "ppo": ("pi", "vf"),
    "bc": ("pi", "vf"),
    "dagger": ("pi", "vf"),
    "sac": ("pi", "qf"),
    "td3": ("pi", "qf"),
    "tqc": ("pi", "qf"),
}


def _layer_sizes(value: Any) -> bool:
    """Whether ``value`` is a list of hidden-layer sizes (whole numbers >= 1)."""
    return isinstance(value, list) and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in value)


def _net_arch_ok(algo: str, value: Any) -> bool:
    """Whether ``value`` is a ``net_arch`` SB3 builds for ``algo``: a list of layer sizes, or a table of one per
    network (PPO: ``pi`` and ``vf``, either left out for none; off-policy: both ``pi`` and ``qf``)."""
    if not isinstance(value, dict):
        return _layer_sizes(value)
    keys = NET_ARCH_KEYS[algo]
    needed = set(keys) if keys[1] == "qf" else set()  # SB3's off-policy policies assert both; PPO's default each
    return needed <= set(value) <= set(keys) and all(_layer_sizes(v) for v in value.values())


def check_policy_kwargs(algo: str, table: dict[str, Any]) -> dict[str, Any]:
    """Check ``[policy_kwargs]`` against the algorithm's ``MlpPolicy``: its keys, and each value (so a bad value is
    refused before anything is built, not deep inside SB3): ``net_arch`` a list of layer sizes or a table of one per
    network (:data:`NET_ARCH_KEYS`), ``activation_fn`` a name of :data:`agents.algos._ACTIVATIONS`, a number finite,
    a count (``n_critics``, ``n_quantiles``) at least 1, and every other value of the type the policy's signature
    annotates (``ortho_init`` true or false, ``optimizer_kwargs`` a table, a class not at all: not in a config file).

    :raises ValueError: a key the policy does not take, naming the valid ones; a bad value, naming the key and what
        it takes.
    """
    import math

    from agents.algos import _ACTIVATIONS, algo_class

    name = f"{algo_class(algo).__name__}'s MlpPolicy"
    parameters = inspect.signature(algo_class(algo).policy_aliases["MlpPolicy"].__init__).parameters
    valid = sorted(set(parameters) - {"self", "observation_space", "action_space", "lr_schedule"})
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ValueError(f"[policy_kwargs] has unknown key(s) {unknown} for {algo}'s MlpPolicy; valid keys: {valid}")
    for key, value in table.items():
        annotation = parameters[key].annotation
        if key == "net_arch":
            pi, other = NET_ARCH_KEYS[algo]
            ok, takes = (
                _net_arch_ok(algo, value),
                (
                    f"a list of layer sizes (whole numbers >= 1, e.g. [64, 64]) or a table {{{pi} = [...], "
                    f"{other} = [...]}}"
                ),
            )
        elif key == "activation_fn":
            ok, takes = isinstance(value, str) and value in _ACTIVATIONS, f"one of {list(_ACTIVATIONS)}"
        elif annotation is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            takes = "a finite number"
        elif annotation is int:
            ok, takes = isinstance(value, int) and not isinstance(value, bool) and value >= 1, "a whole number >= 1"
        else:
            ok, takes = _accepts(annotation, value) is not False, _describe_type(annotation)
        if not ok:
            raise ValueError(f"[policy_kwargs] {key} = {value!r} is not valid for {name}: it takes {takes}")
    return copy.deepcopy(table)


def config_path(algo: str, mode: str) -> Path:
    """The shipped config file of ``algo`` in ``mode``.

    :raises ValueError: unknown algorithm or mode.
    """
    check_choice("algo", algo, ALGOS)
    check_choice("mode", mode, MODES)
    return CONFIG_DIR / f"{algo}-{mode}.toml"


def resolve_tables(algo: str, mode: str, raw: dict[str, Any], where: str = "config") -> dict[str, Any]:
    """A configuration dict from raw tables, every table checked (see the module docstring).

    :raises ValueError: an unknown key or a bad value anywhere.
    """
    unknown = sorted(set(raw) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise ValueError(
            f"{where} has unknown top-level key(s) {unknown}; valid: algo, mode, [run], [env], "
            f"[hyperparams], [policy_kwargs], [distill] (--algo {' or '.join(DISTILL_ALGOS)})"
        )
    for key in ("run", "env", "hyperparams", "policy_kwargs"):
        if not isinstance(raw.get(key, {}), dict):
            raise ValueError(f"{where}: [{key}] must be a table, got {raw[key]!r}")
    run = RunConfig.from_table(raw.get("run", {}))
    config = {
        "algo": algo,
        "mode": mode,
        "run": run,
        "env": check_env_table({**ENV_DEFAULTS, **raw.get("env", {})}),
        "hyperparams": check_hyperparams(algo, raw.get("hyperparams", {})),
        "policy_kwargs": check_policy_kwargs(algo, raw.get("policy_kwargs", {})),
    }
    if algo in DISTILL_ALGOS:
        from agents.distill import DistillConfig

        if not isinstance(raw.get("distill", {}), dict):
            raise ValueError(f"{where}: [distill] must be a table, got {raw['distill']!r}")
        config["distill"] = dataclasses.asdict(DistillConfig.from_table(raw.get("distill", {}), algo))
    elif "distill" in raw:
        raise ValueError(f"{where}: [distill] is for --algo {' or '.join(DISTILL_ALGOS)}, not {algo}")
    return config


def load_config(algo: str, mode: str, path: str | Path | None = None) -> dict[str, Any]:
    """Read a run configuration, with :class:`RunConfig`'s and :data:`ENV_DEFAULTS`' defaults filled in.

    :param algo: the algorithm (``ppo``, ``sac``, ``td3``, ``tqc``).
    :param mode: ``command`` or ``residual``.
    :param path: a TOML file to read instead of the shipped ``agents/configs/<algo>-<mode>.toml``.
    :raises ValueError: the file is missing, unreadable, names another algorithm or mode, or has an unknown key or
        a bad value in any table.
    """
    file = Path(path) if path is not None else config_path(algo, mode)
    where = f"config file {str(file)!r}"
    if not file.is_file():
        raise ValueError(
            f"{where} does not exist; pass --config with a TOML file or use one of "
            f"{sorted(p.name for p in CONFIG_DIR.glob('*.toml'))}"
        )
    try:
        raw = tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{where} is not valid TOML: {exc}") from exc
    for key, want in (("algo", algo), ("mode", mode)):
        if raw.get(key, want) != want:
            raise ValueError(f"{where} is for {key}={raw[key]!r}, not {want!r}")
    try:
        config = resolve_tables(algo, mode, raw, where)
    except ValueError as exc:  # the file named once: some of resolve_tables' messages start with it
        message = str(exc)
        raise ValueError(message if message.startswith(where) else f"{where}: {message}") from exc
    config["config_file"] = str(file)
    return config
