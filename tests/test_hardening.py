"""Bad input and damaged files: the compiled-code cache repairs what it finds damaged, sizes and parameters are
refused by name before anything is allocated, config and saved-agent errors are one line through the command
line, and the benchmark's tables say why a score is missing instead of printing ``nan``.

Every damaged library is loaded in a child process, so a crash (a SIGBUS from a truncated library) fails the
test instead of killing the test run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from baselines.mpc_codegen import RECORD_SUFFIX, compile_functions, find_compiler, record_path

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler: the cache holds nothing")
ROOT = Path(__file__).resolve().parents[1]

# --- the compiled-code cache ----------------------------------------------------------------------------------

#: A child process that builds the default ADRC+MPC policy and prints, as JSON, its actions and planned states on
#: a chain of observations (each solve warm-started from the last, as in an episode), whether its code is compiled
#: and the warnings it saw. No env is stepped: the plans are the compiled code's alone.
_POLICY_CHILD = textwrap.dedent("""
    import json, sys, warnings
    import numpy as np
    from baselines.mpc import ADRCMPCPolicy
    from wmr_gym.model import RobotParams
    from wmr_gym.observation import ObservationLayout
    layout = ObservationLayout(preview_steps=30, preview_dt=0.1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        policy = ADRCMPCPolicy(RobotParams(), layout, 0.01)
    actions, plans = [], []
    for k in range(8):
        x_e, y_e, theta_e, v_r, w_r = 1.0 - 0.1 * k, -0.5 + 0.05 * k, 0.3, 1.0, 0.75
        obs = np.zeros(layout.size, dtype=np.float32)
        obs[:8] = (x_e, y_e, np.sin(theta_e), np.cos(theta_e), v_r, w_r, v_r, w_r)
        obs[layout.preview] = np.tile((v_r, w_r), layout.preview_steps)
        action, _ = policy.predict(obs)
        actions.append([float(a) for a in action])
        plans.append(np.asarray(policy.last_stats[0].states).tolist())
    json.dump({"actions": actions, "plans": plans, "compiled": bool(policy.compiled),
               "direct": bool(policy.direct_qp),
               "warnings": [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]}, sys.stdout)
""")


def _run_child(code: str, cache: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "WMRTRACK_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)


def _policy_run(cache: Path) -> dict:
    result = _run_child(_POLICY_CHILD, cache)
    assert result.returncode == 0, f"exit {result.returncode}: {result.stderr[-2000:]}"
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> tuple[Path, dict]:
    """A cache holding the default policy's two libraries (compiled once for this module) and its plans."""
    if find_compiler() is None:
        pytest.skip("no C compiler")
    cache = tmp_path_factory.mktemp("pristine-cache")
    run = _policy_run(cache)
    assert run["compiled"] and run["direct"] and run["warnings"] == []
    assert len(run["plans"]) == 8 and len(run["plans"][0]) > 1
    return cache, run


def _libraries(cache: Path) -> list[Path]:
    return sorted(cache.glob("*.so"))


def _damage(path: Path, kind: str) -> None:
    """Damage ``path`` as an interrupted copy, a full disk or a stray tool leaves a file."""
    size = path.stat().st_size
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":  # the ELF headers intact, the segments cut off: dlopen maps them, then SIGBUS
        path.write_bytes(path.read_bytes()[:6000])
    elif kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(size))
    elif kind == "directory":
        path.unlink()
        path.mkdir()
        (path / "stray").write_text("x")
    else:
        raise AssertionError(kind)


def _assert_intact(cache: Path, names: list[str]) -> None:
    """The cache holds exactly ``names``' libraries, each a regular file that matches its record, and no
    leftover temporary build directory."""
    from baselines.mpc_codegen import _check_library

    assert [p.name for p in _libraries(cache)] == names
    for name in names:
        assert _check_library(cache / name) is None
        assert (cache / (name + RECORD_SUFFIX)).is_file()
    assert not [p for p in cache.iterdir() if p.name.startswith(".build-")]


@needs_compiler
@pytest.mark.parametrize("kind", ["empty", "truncated", "random", "directory"])
def test_a_damaged_cache_is_rebuilt_with_one_warning_each_and_the_same_plans(pristine, tmp_path, kind) -> None:
    """Both libraries (the linearization's and the direct QP's) damaged alike: the child process warns once per
    library, rebuilds both and plans exactly as from the intact cache."""
    source, reference = pristine
    cache = tmp_path / "cache"
    shutil.copytree(source, cache)
    names = [p.name for p in _libraries(cache)]
    assert len(names) == 2
    for name in names:
        _damage(cache / name, kind)
    run = _policy_run(cache)
    assert run["compiled"] and run["direct"]
    assert len(run["warnings"]) == 2, run["warnings"]
    for name in names:
        assert sum(name in w and "removed it and rebuilt it" in w for w in run["warnings"]) == 1
    assert run["actions"] == reference["actions"] and run["plans"] == reference["plans"]
    _assert_intact(cache, names)


@needs_compiler
def test_only_the_qp_library_truncated_is_rebuilt_alone(pristine, tmp_path) -> None:
    source, reference = pristine
    cache = tmp_path / "cache"
    shutil.copytree(source, cache)
    (qp,) = [p for p in _libraries(cache) if "_qp_direct_" in p.name]
    _damage(qp, "truncated")
    run = _policy_run(cache)
    assert len(run["warnings"]) == 1 and qp.name in run["warnings"][0] and "6000 bytes" in run["warnings"][0]
    assert run["direct"] and run["actions"] == reference["actions"] and run["plans"] == reference["plans"]
    _assert_intact(cache, [p.name for p in _libraries(source)])


@needs_compiler
def test_two_processes_repairing_at_once_end_with_one_good_library(pristine, tmp_path) -> None:
    """Both children find the libraries truncated at the same time; the lock lets one rebuild each library
    (one warning in all per library) and the other load what it built."""
    source, reference = pristine
    cache = tmp_path / "cache"
    shutil.copytree(source, cache)
    names = [p.name for p in _libraries(cache)]
    for name in names:
        _damage(cache / name, "truncated")
    env = {**os.environ, "WMRTRACK_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    children = [
        subprocess.Popen(
            [sys.executable, "-c", _POLICY_CHILD], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    runs = []
    for child in children:
        out, err = child.communicate(timeout=300)
        assert child.returncode == 0, err[-2000:]
        runs.append(json.loads(out))
    for run in runs:
        assert run["compiled"] and run["direct"] and run["plans"] == reference["plans"]
    warnings = [w for run in runs for w in run["warnings"]]
    for name in names:
        assert sum(name in w for w in warnings) == 1, warnings
    _assert_intact(cache, names)


def _tiny_functions():
    import casadi as ca

    x = ca.SX.sym("x")
    return [ca.Function("hardening_square", [x], [x * x + 1])]


@needs_compiler
@pytest.mark.parametrize(
    "damage, problem",
    [
        ("no record", "has no checksum record"),
        ("garbled record", "has an unreadable checksum record"),
        ("record a directory", "has an unreadable checksum record"),
        ("other size recorded", "bytes where its record says"),
        ("other checksum recorded", "does not match its recorded SHA-256"),
        ("library missing", "is missing beside its record"),
    ],
)
def test_a_library_whose_record_does_not_vouch_for_it_is_rebuilt(monkeypatch, tmp_path, damage, problem) -> None:
    monkeypatch.setenv("WMRTRACK_CACHE_DIR", str(tmp_path))
    (f,), compiled = compile_functions(_tiny_functions(), "hardening_tiny", "c")
    assert compiled and float(f(3.0)) == 10.0
    (library,) = _libraries(tmp_path)
    record = record_path(library)
    if damage == "no record":
        record.unlink()  # a cache written before the records existed
    elif damage == "garbled record":
        record.write_text("{not json")
    elif damage == "record a directory":
        record.unlink()
        record.mkdir()
    elif damage == "other size recorded":
        record.write_text(json.dumps({**json.loads(record.read_text()), "size": 1}))
    elif damage == "other checksum recorded":
        record.write_text(json.dumps({**json.loads(record.read_text()), "sha256": "0" * 64}))
    else:
        library.unlink()
    with pytest.warns(RuntimeWarning, match=f"{library.name}.*{problem}.*removed it and rebuilt it"):
        (f,), compiled = compile_functions(_tiny_functions(), "hardening_tiny", "c")
    assert compiled and float(f(3.0)) == 10.0
    _assert_intact(tmp_path, [library.name])


@needs_compiler
def test_a_library_that_matches_its_record_but_does_not_load_is_rebuilt(tmp_path) -> None:
    """Random bytes with a record forged to match pass the check; casadi.external refuses them (no ELF header),
    and the library is rebuilt once, with one warning."""
    code = textwrap.dedent("""
        import hashlib, json, sys, warnings
        from pathlib import Path
        import casadi as ca
        from baselines.mpc_codegen import compile_functions, record_path
        x = ca.SX.sym("x")
        functions = [ca.Function("hardening_square", [x], [x * x + 1])]
        compile_functions(functions, "hardening_tiny", "c")
        (library,) = Path(sys.argv[1]).glob("*.so")
        junk = bytes(range(256)) * 64
        library.write_bytes(junk)
        record_path(library).write_text(json.dumps({"sha256": hashlib.sha256(junk).hexdigest(), "size": len(junk)}))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            (f,), compiled = compile_functions(functions, "hardening_tiny", "c")
        print(json.dumps({"value": float(f(3.0)), "compiled": compiled, "warnings": [str(w.message) for w in caught]}))
    """)
    env = {**os.environ, "WMRTRACK_CACHE_DIR": str(tmp_path), "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    run = json.loads(result.stdout)
    assert run["compiled"] and run["value"] == 10.0
    assert len(run["warnings"]) == 1 and "does not load" in run["warnings"][0]
    _assert_intact(tmp_path, [p.name for p in _libraries(tmp_path)])


# --- num_envs ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "num_envs, kwargs",
    [
        (10**7, {}),
        (10**6, {}),
        (10**6, {"scenario": "random", "duration": 1.0}),
        (20_000, {"servo_noise": 0.1}),
    ],
)
def test_num_envs_beyond_the_memory_ceiling_is_refused_at_once(num_envs, kwargs) -> None:
    import gymnasium as gym

    import wmr_gym  # noqa: F401

    start = time.perf_counter()
    with pytest.raises(ValueError, match=rf"^num_envs={num_envs} .* [\d.]+ GiB .*above the limit of 1 GiB; "):
        gym.make_vec(
            "WMRTrack-v0",
            num_envs=num_envs,
            vectorization_mode="vector_entry_point",
            **{"scenario": "circle", **kwargs},
        )
    assert time.perf_counter() - start < 1.0


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"scenario": "random", "duration": 1.0}, {"servo_noise": 0.1}, {"preview_steps": 300, "action_delay": 4}],
)
def test_the_ceiling_says_how_many_lanes_fit_and_that_many_do(kwargs) -> None:
    """The message's largest num_envs passes the check and one more does not (the check alone: the arithmetic,
    not 1 GiB of arrays)."""
    import re

    from wmr_gym import rules
    from wmr_gym.vector import _shares_tables

    settings = rules.make_settings(["rgb_array"], **kwargs)
    shared = _shares_tables(settings)
    with pytest.raises(ValueError) as error:
        rules.check_vector_memory(settings, 10**8, shared)
    fits = int(re.search(r"at most num_envs=([\d,]+) fit", str(error.value)).group(1).replace(",", ""))
    assert fits > 1000
    rules.check_vector_memory(settings, fits, shared)
    with pytest.raises(ValueError, match=f"num_envs={fits + 1} "):
        rules.check_vector_memory(settings, fits + 1, shared)
    assert rules.vector_env_bytes(settings, fits, shared) <= rules.MAX_VECTOR_BYTES


def test_the_memory_estimate_is_above_what_a_vector_env_allocates() -> None:
    """tracemalloc's peak over construction, reset and steps stays below the estimate the ceiling uses."""
    import tracemalloc

    from wmr_gym import rules
    from wmr_gym.vector import WMRTrackVectorEnv, _shares_tables

    WMRTrackVectorEnv(num_envs=2, observation_noise=0.01, servo_noise=0.01).reset(seed=0)  # imports, kernels
    for kwargs in (
        {},
        {"observation_noise": 0.01, "servo_noise": 0.01, "action_delay": 3},
        {"scenario": "random", "duration": 0.5},
    ):
        tracemalloc.start()
        try:
            env = WMRTrackVectorEnv(num_envs=100, **kwargs)
            env.reset(seed=0)
            for _ in range(2):
                env.step(np.zeros((100, 2), np.float32))
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < rules.vector_env_bytes(env.settings, 100, _shares_tables(env.settings)), kwargs


# --- parameters: one rule per quantity ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "velocity, ok",
    [((30.0, 0.0), True), ((31.0, 0.0), False), ((0.0, 120.0), True), ((0.0, 121.0), False), ((-30.0, -120.0), True)],
)
def test_initial_velocity_is_bounded_as_the_observation_space_and_the_termination_are(velocity, ok) -> None:
    """10 (a, b) = (30 m/s, 120 rad/s) for the paper's robot: inside, reset's observation is in the space and
    the first step does not terminate; outside, a ValueError naming initial_velocity and both bounds."""
    from wmr_gym.env import WMRTrackEnv
    from wmr_gym.vector import WMRTrackVectorEnv

    if not ok:
        start = time.perf_counter()
        for make in (WMRTrackEnv, lambda **kw: WMRTrackVectorEnv(num_envs=2, **kw)):
            with pytest.raises(ValueError, match=r"^initial_velocity must be .*\|v\| <= 30 and \|w\| <= 120"):
                make(initial_velocity=velocity)
        assert time.perf_counter() - start < 1.0
        return
    env = WMRTrackEnv(initial_velocity=velocity, duration=0.05, inner_loop="ideal")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert not env.step(np.zeros(2, np.float32))[2]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"a": 1e38}, r"RobotParams\.a must be a finite positive number \[m/s\] in \[1e-06, 1000000.0\], got 1e\+38"),
        ({"d": 1e-300}, r"RobotParams\.d must be .* in \[1e-06, 1000000.0\], got 1e-300"),
        ({"m": 1e7}, r"RobotParams\.m must be .*\[kg\]"),
        ({"I0": float("inf")}, r"RobotParams\.I0 must be a finite positive number"),
        ({"L": True}, r"RobotParams\.L must be .*got True"),
        ({"r": "0.1"}, r"RobotParams\.r must be .*got '0.1'"),
        ({"a": (3.0,)}, r"RobotParams\.a must be .*got \(3.0,\)"),
        ({"a": np.array([3.0])}, r"RobotParams\.a must be"),
    ],
)
def test_robot_params_out_of_range_are_refused_by_field(kwargs, match) -> None:
    from wmr_gym import RobotParams

    start = time.perf_counter()
    with pytest.raises(ValueError, match=match):
        RobotParams(**kwargs)
    assert time.perf_counter() - start < 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"P": ("a", 1)}, r"CostWeights\.P must be two finite numbers \(weights of x_e, y_e\) >= 0, got \('a', 1\)"),
        ({"P": 1.0}, r"CostWeights\.P must be two finite numbers .*got 1.0"),
        ({"P": (True, 1)}, r"CostWeights\.P must be two .*got \(True, 1\)"),
        ({"P": (1e308, 1e308)}, r"CostWeights\.P must be .* in \[0.0, 1000000.0\]"),
        ({"P": (0.1, -1.0)}, r"CostWeights\.P must be .* in \[0.0, 1000000.0\]"),
        ({"R": (0.2, 0.4, 0.1)}, r"CostWeights\.R must be two finite numbers"),
        ({"R": "ab"}, r"CostWeights\.R must be two finite numbers"),
        ({"R": (0.2, float("nan"))}, r"CostWeights\.R must be two finite numbers"),
        ({"terminal": True}, r"CostWeights\.terminal must be a finite number >= 0, got True"),
        ({"terminal": 1e7}, r"CostWeights\.terminal must be at most 1e\+06"),
    ],
)
def test_cost_weights_out_of_range_are_refused_by_field(kwargs, match) -> None:
    from wmr_gym import CostWeights

    start = time.perf_counter()
    with pytest.raises(ValueError, match=match):
        CostWeights(**kwargs)
    assert time.perf_counter() - start < 1.0


def test_the_extreme_parameters_keep_every_derived_bound_a_finite_float32() -> None:
    """At the corners of the parameters' and weights' ranges, with the largest error bound, control period and
    noise, the observation and action spaces are finite and reset's observation and a step's reward too."""
    import warnings

    from wmr_gym import CostWeights, RobotParams
    from wmr_gym.env import WMRTrackEnv

    heavy = CostWeights(P=(1e6, 1e6), R=(1e6, 1e6), terminal=1e6)
    corners = [
        RobotParams(m=1e-6, I0=1e6, d=1e-6, a=1e6, L=1e6, r=1e-6),
        RobotParams(m=1e-6, I0=1e-6, d=1e-6, a=1e-6, L=1e-6, r=1e-6),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's overflow warnings included
        for robot in corners:
            for mode in ("normalized", "velocity"):
                # The regulation's reference is at rest, so even the slowest robot can follow it.
                env = WMRTrackEnv(
                    scenario="regulation",
                    robot=robot,
                    reward_weights=heavy,
                    max_tracking_error=1e6,
                    control_dt=10.0,
                    inner_dt=1.0,
                    preview_dt=10.0,
                    duration=10.0,
                    action_mode=mode,
                    observation_noise=100.0,
                )
                for space in (env.observation_space, env.action_space):
                    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
                obs, _ = env.reset(seed=0)
                assert env.observation_space.contains(obs)
                reward = env.step(env.action_space.high)[1]
                assert np.isfinite(np.float32(reward))


def test_robot_randomization_may_not_draw_outside_the_parameters_range() -> None:
    from wmr_gym import RobotParams
    from wmr_gym.env import WMRTrackEnv

    with pytest.raises(ValueError, match=r"robot_randomization=0.5 can draw m in \[5e-07, 1.5e-06\], outside"):
        WMRTrackEnv(plant_robot=RobotParams(m=1e-6), robot_randomization=0.5)


# --- configs and saved agents, through the command line ---------------------------------------------------------


def _config_with(tmp_path: Path, algo: str, lines: dict[str, str], table: str = "hyperparams") -> Path:
    """The shipped ``<algo>-command.toml`` with entries of ``[table]`` replaced or added."""
    from agents.config import config_path

    text = config_path(algo, "command").read_text().splitlines()
    if f"[{table}]" not in text:
        text += ["", f"[{table}]"]
    start = text.index(f"[{table}]")
    end = next((i for i, line in enumerate(text) if i > start and line.startswith("[")), len(text))
    for key, value in lines.items():
        found = [i for i, line in enumerate(text) if start < i < end and line.split("=")[0].strip() == key]
        if found:
            text[found[0]] = f"{key} = {value}"
        else:
            text.insert(start + 1, f"{key} = {value}")
    path = tmp_path / f"{algo}-bad.toml"
    path.write_text("\n".join(text) + "\n")
    return path


@pytest.mark.parametrize(
    "algo, key, value, takes",
    [
        ("ppo", "learning_rate", '"fast"', "a number or a schedule"),
        ("ppo", "n_steps", "64.5", "a whole number"),
        ("ppo", "normalize_advantage", "1", "true or false"),
        ("ppo", "rollout_buffer_kwargs", "3", "a table"),
        ("sac", "train_freq", "[1, 2]", r"a whole number or a list \[a whole number, a string\]"),
        ("sac", "action_noise", "0.1", "a Python ActionNoise object"),
    ],
)
def test_a_hyperparameter_of_the_wrong_type_is_one_error_line_with_status_2(
    tmp_path, capsys, algo, key, value, takes
) -> None:
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("sb3_contrib")
    import re

    from agents.train import main

    config = _config_with(tmp_path, algo, {key: value})
    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "--algo",
                algo,
                "--mode",
                "command",
                "--config",
                str(config),
                "--out",
                str(tmp_path / "run"),
                "--timesteps",
                "64",
                "--no-progress",
                "--no-final-eval",
            ]
        )
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "\n".join(err)
    assert re.search(
        rf"wmr-train: error: config file .*: \[hyperparams\] {key} = .* is not valid for "
        rf"{algo.upper()}: it takes {takes}",
        err[-1],
    ), err[-1]
    assert not (tmp_path / "run").exists()  # refused before anything was built


def test_a_value_sb3_refuses_is_one_error_line_with_status_2(tmp_path, capsys) -> None:
    """A value of the right type that SB3 refuses by an assert (PPO's batch_size must exceed 1) is still one
    line and status 2."""
    pytest.importorskip("stable_baselines3")
    from agents.train import main

    config = _config_with(tmp_path, "ppo", {"batch_size": "1", "n_steps": "16"})
    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "--algo",
                "ppo",
                "--mode",
                "command",
                "--config",
                str(config),
                "--out",
                str(tmp_path / "run"),
                "--timesteps",
                "64",
                "--n-envs",
                "1",
                "--no-progress",
                "--no-final-eval",
            ]
        )
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert (
        "error: PPO refused the run's [hyperparams] or [policy_kwargs]: `batch_size` must be greater than 1"
        in err.strip().splitlines()[-1]
    )


def _train_error(tmp_path: Path, capsys: pytest.CaptureFixture, algo: str, config: Path) -> str:
    """wmr-train's last line of error on ``config``, after checking it exits with status 2, without a traceback
    and before anything is built."""
    from agents.train import main

    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "--algo",
                algo,
                "--mode",
                "command",
                "--config",
                str(config),
                "--out",
                str(tmp_path / "run"),
                "--timesteps",
                "64",
                "--no-progress",
                "--no-final-eval",
            ]
        )
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and not (tmp_path / "run").exists()
    line = err.strip().splitlines()[-1]
    assert line.startswith("wmr-train: error: ") and line.count(str(config)) == 1, line  # the file named once
    return line


@pytest.mark.parametrize(
    "algo, key, value, takes",
    [
        (
            "ppo",
            "net_arch",
            "3",
            r"a list of layer sizes \(whole numbers >= 1, e.g. \[64, 64\]\) or a table "
            r"\{pi = \[...\], vf = \[...\]\}",
        ),
        ("ppo", "net_arch", "[64, 0]", "a list of layer sizes"),
        (
            "ppo",
            "net_arch",
            "{ pi = [64], qf = [64] }",
            r"a list of layer sizes .* or a table \{pi = \[...\], vf = \[...\]\}",
        ),
        ("sac", "net_arch", "{ pi = [64] }", r"a list of layer sizes .* or a table \{pi = \[...\], qf = \[...\]\}"),
        ("ppo", "log_std_init", "nan", "a finite number"),
        ("ppo", "log_std_init", '"big"', "a finite number"),
        ("ppo", "ortho_init", "1", "true or false"),
        ("ppo", "activation_fn", '"swish"', r"one of \['tanh', 'relu', 'elu', 'leaky_relu'\]"),
        ("sac", "n_critics", "0", "a whole number >= 1"),
        ("ppo", "optimizer_kwargs", "3", "a table"),
        ("ppo", "optimizer_class", '"Adam"', r"a Python class \(not in a config file\)"),
    ],
)
def test_a_policy_kwarg_of_the_wrong_kind_is_one_error_line_with_status_2(
    tmp_path, capsys, algo, key, value, takes
) -> None:
    pytest.importorskip("stable_baselines3")
    import re

    line = _train_error(tmp_path, capsys, algo, _config_with(tmp_path, algo, {key: value}, "policy_kwargs"))
    assert re.fullmatch(
        rf"wmr-train: error: config file '[^']*': \[policy_kwargs\] {key} = .* is not valid for "
        rf"{algo.upper()}'s MlpPolicy: it takes {takes}.*",
        line,
    ), line


def test_the_config_file_is_named_once_and_the_top_level_keys_include_distill(tmp_path, capsys) -> None:
    pytest.importorskip("stable_baselines3")
    file = tmp_path / "bad.toml"
    file.write_text('algo = "ppo"\nmode = "command"\n[distil]\nrounds = 2\n')
    line = _train_error(tmp_path, capsys, "ppo", file)
    assert line == (
        f"wmr-train: error: config file {str(file)!r} has unknown top-level key(s) ['distil']; valid: "
        "algo, mode, [run], [env], [hyperparams], [policy_kwargs], [distill] (--algo bc or dagger)"
    )
    file.write_text('algo = "ppo"\nmode = "command"\npolicy_kwargs = 3\n')
    assert (
        _train_error(tmp_path, capsys, "ppo", file)
        == f"wmr-train: error: config file {str(file)!r}: [policy_kwargs] must be a table, got 3"
    )
    file.write_text('algo = "ppo"\nmode = "command"\n[run]\nn_env = 4\n')
    assert _train_error(tmp_path, capsys, "ppo", file).startswith(
        f"wmr-train: error: config file {str(file)!r}: [run] has unknown key(s) ['n_env']; valid keys: "
    )


def test_train_freq_as_a_toml_list_reaches_sb3_as_its_tuple() -> None:
    pytest.importorskip("stable_baselines3")
    from agents.config import check_hyperparams

    assert check_hyperparams("sac", {"train_freq": [4, "episode"]})["train_freq"] == (4, "episode")
    assert check_hyperparams("sac", {"train_freq": 4})["train_freq"] == 4


@pytest.fixture
def shipped_seed() -> Path:
    pytest.importorskip("stable_baselines3")
    from agents.benchmark import MODELS_DIR

    seeds = sorted(MODELS_DIR.glob("ppo-command/seed*/config.json"))
    if not seeds:
        pytest.skip("no shipped ppo-command seed")
    return seeds[0].parent


@pytest.mark.parametrize(
    "damage, file, says",
    [
        ("config not json", "config.json", "is not a readable run configuration (JSONDecodeError"),
        ("config a list", "config.json", "holds a JSON list, not a run configuration"),
        ("config without run", "config.json", "lacks run: not a run configuration"),
        ("config of an unknown algo", "config.json", "algo='dqn' is not known"),
        ("model truncated", "model.zip", "cannot be loaded as a PPO model"),
        ("statistics truncated", "vecnormalize.pkl", "is not readable VecNormalize statistics"),
    ],
)
def test_a_saved_family_with_an_unreadable_file_is_named_through_the_command_line(
    tmp_path, capsys, shipped_seed, damage, file, says
) -> None:
    from agents.benchmark import main

    family = tmp_path / "family"
    seed = family / "seed0"
    shutil.copytree(shipped_seed, seed)
    target = seed / file
    if damage == "config not json":
        target.write_text('{"algo": "ppo", "mode": ')
    elif damage == "config a list":
        target.write_text("[1, 2]")
    elif damage == "config without run":
        config = json.loads(target.read_text())
        del config["run"]
        target.write_text(json.dumps(config))
    elif damage == "config of an unknown algo":
        target.write_text(json.dumps({**json.loads(target.read_text()), "algo": "dqn"}))
    else:
        target.write_bytes(target.read_bytes()[:100])
    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "--policy",
                str(family),
                "--suite",
                "tiny",
                "--backend",
                "serial",
                "--no-figures",
                "--out",
                str(tmp_path / "out"),
            ]
        )
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("wmr-benchmark: error: argument --policy: ")
    assert f"'{target}'" in err[-1] and says in err[-1], err[-1]


# --- tables where a score does not exist -------------------------------------------------------------------------


def _rows(costs: dict[str, list[float]]) -> list[dict]:
    """Episode rows of one scenario, one run per family, seed k costing ``costs[policy][k]``."""
    return [
        {"policy": p, "family": p, "run": "0", "scenario": "random", "seed": k, "return": -c}
        for p, cs in costs.items()
        for k, c in enumerate(cs)
    ]


def test_the_share_above_1_counts_only_the_episodes_with_a_score() -> None:
    pytest.importorskip("rliable")
    from agents.statistics import NO_SCORE, add_scores, group_statistics, statistics_markdown

    # Seed 0: the feed-forward (cost 1) is not worse than ADRC+MPC (2): no score. Seed 1: the agent beats
    # ADRC+MPC, so it is above 1 on every episode that has a score.
    rows = _rows({"adrc-mpc": [2.0, 1.0], "feedforward": [1.0, 10.0], "agent": [3.0, 0.5]})
    add_scores(rows)
    table, matrices = group_statistics(rows, {"random": ["random"]}, reps=50)
    agent = next(r for r in table if r["policy"] == "agent")
    assert (agent["episodes"], agent["unscored_episodes"], agent["share_better"]) == (1, 1, 1.0)
    assert matrices["random"]["agent"].shape == (1, 1)
    text = statistics_markdown(table)
    assert "| random | agent | 1 x 1 (+1 without a score) |" in text and "100 % of those with a score" in text
    assert NO_SCORE not in text and "nan" not in text


def test_a_group_without_a_scored_episode_says_why_in_every_cell() -> None:
    pytest.importorskip("rliable")
    from agents.benchmark import scores_markdown
    from agents.statistics import NO_SCORE, add_scores, group_statistics, per_scenario_scores, statistics_markdown

    rows = _rows({"adrc-mpc": [2.0, 1.0], "feedforward": [1.0, 1.0], "agent": [3.0, 0.5]})
    add_scores(rows)
    table, matrices = group_statistics(rows, {"random": ["random"]}, reps=50)
    assert matrices == {} and {r["note"] for r in table} == {NO_SCORE}
    assert all(r["episodes"] == 0 and r["unscored_episodes"] == 2 for r in table)
    text = statistics_markdown(table) + scores_markdown(per_scenario_scores(rows), ["random"])
    assert "nan" not in text.lower() and text.count(NO_SCORE) == 3 * 5 + 3


def test_a_model_card_of_a_group_without_a_score_says_why() -> None:
    """The model card's scores (agents.report) in the benchmark tables' wording: no score, no cost ratio, both read
    back from a CSV file as NaN, and never a bare nan."""
    from agents.report import model_card_scores
    from agents.statistics import NO_SCORE, add_scores, group_statistics

    # The feed-forward is never worse than ADRC+MPC: no episode has a score; the cost ratios exist (3/2, 0.5/1).
    rows = _rows({"adrc-mpc": [2.0, 1.0], "feedforward": [1.0, 1.0], "agent": [3.0, 0.5]})
    add_scores(rows)
    table, _ = group_statistics(rows, {"random": ["random"]}, reps=50)
    text = model_card_scores("agent", table, rows)
    assert (
        "| random | 1 x 0 (+2 without a score) | "
        + " | ".join([NO_SCORE] * 3)
        + " | n/a: no episode with a score | 1.5000 |"
        in text
    ), text
    # As agents.report reads statistics.csv and benchmark-episodes.csv back: NaN for every missing number.
    nan = float("nan")
    statistics = [
        {
            "group": "random",
            "policy": "agent",
            "runs": 1,
            "episodes": 0,
            "iqm": nan,
            "ci_low": nan,
            "ci_high": nan,
            "p_improvement": nan,
            "p_improvement_low": nan,
            "p_improvement_high": nan,
            "share_better": nan,
            "cost_ratio_iqm": nan,
        }
    ]
    episodes = [{"family": "agent", "scenario": "random", "cost_ratio": nan}]
    text = model_card_scores("agent", statistics, episodes)
    assert (
        "| random | 1 x 0 | " + " | ".join([NO_SCORE] * 3) + " | n/a: no episode with a score | "
        "n/a: adrc-mpc's cost is 0 on every episode |" in text
    ), text
    assert "n/a: no episode |" in model_card_scores("agent", statistics, [])
    # A score, but ADRC+MPC's cost is 0 on the episode: no cost ratio.
    statistics[0].update(
        episodes=1,
        iqm=0.5,
        ci_low=0.5,
        ci_high=0.5,
        p_improvement=1.0,
        p_improvement_low=1.0,
        p_improvement_high=1.0,
        share_better=0.0,
    )
    text = model_card_scores("agent", statistics, episodes)
    assert (
        "| random | 1 x 1 | 0.500000 | 1.00 | 0 % | n/a: adrc-mpc's cost is 0 on an episode | "
        "n/a: adrc-mpc's cost is 0 on every episode |" in text
    ), text
    for case in (statistics, table):
        assert "nan" not in model_card_scores("agent", case, episodes + rows).lower()


def test_the_benchmark_on_a_cut_episode_prints_no_bare_nan(tmp_path, capsys) -> None:
    """``wmr-benchmark --duration 0.5``: on the circle the feed-forward is not worse than ADRC+MPC over half a
    second, so that episode has no score; every table says so instead of printing nan."""
    pytest.importorskip("rliable")
    import re

    from agents.benchmark import main
    from agents.statistics import NO_SCORE

    main(
        [
            "--policy",
            "terminal",
            "--suite",
            "tiny",
            "--duration",
            "0.5",
            "--backend",
            "serial",
            "--no-figures",
            "--out",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    assert NO_SCORE in out
    cells = [c.strip() for line in out.splitlines() if line.startswith("|") for c in line.strip("|").split("|")]
    assert not [c for c in cells if re.search(r"\bnan\b", c, re.IGNORECASE)], out
    for name in ("summary.md", "statistics.md", "scores.md"):
        assert not re.search(r"\bnan\b", (tmp_path / name).read_text(), re.IGNORECASE), name
    # The circle (the paper group) has no score; its statistics rows count it as unscored.
    assert "| paper | terminal | 1 x 0 (+1 without a score) | " + NO_SCORE in out


def test_robustness_statistics_of_unscored_episodes_say_why(tmp_path) -> None:
    """Where the feed-forward is never worse than ADRC+MPC, every group's row says so (none vanishes) and the
    left-out episodes are named."""
    pytest.importorskip("rliable")
    from agents.robustness import PolicyVariant, make_conditions, make_suite, run_robustness
    from agents.statistics import NO_SCORE

    def job(variant, item, env_kwargs):
        return [
            {
                "policy": variant.label,
                "scenario": item.label,
                "seed": seed,
                "cost": 1.0,
                "terminated": False,
                "steps": 10,
                "rmse_x_e": 0.1,
                "rmse_y_e": 0.2,
                "rmse_theta_e": 0.3,
                "max_constraint_value": 0.5,
                "fallbacks": 0,
                "peak_wheel_torque": 5.0,
                "saturated_steps": 0,
                "wall_s": 0.0,
            }
            for seed in item.seeds
        ]

    conditions = make_conditions(mass=(0.0, 0.25), pose_noise=(), delay=(), torque_limit=(), realistic=False)
    run_robustness(
        [PolicyVariant("terminal", "terminal")],
        tmp_path,
        conditions,
        make_suite(random_seeds=(7,), duration=1.0),
        backend="serial",
        runner=job,
        pi_servo=False,
        figures=False,
        reps=50,
    )
    text = (tmp_path / "robustness-statistics.md").read_text()
    assert "nan" not in text.lower()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert rows and all(NO_SCORE in row for row in rows)
    assert {row.split("|")[1].strip() for row in rows} == {"robustness suite", "mass", "nominal"}
    assert "Left out" in text
