"""CI rollouts: the ADRC+MPC baseline over the paper's four scenarios at full length.

Bounds live in tests/baseline_thresholds.toml, so a regression in the controller or the plant fails here, loudly,
with the measured value beside the bound.
"""

import tomllib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from baselines.metrics import max_error_after, sum_squared_error
from baselines.mpc import ADRCMPCPolicy
from baselines.reproduce import env_kwargs
from baselines.rollout import rollout
from wmr_gym.references import PAPER_SCENARIOS
from wmr_gym.rules import REALISTIC_CONDITIONS

THRESHOLDS = tomllib.loads((Path(__file__).parent / "baseline_thresholds.toml").read_text())


def _failures(traj, bounds, steps):
    """What of ``bounds`` the rollout ``traj`` breaks, each with the measured value beside the bound."""
    if traj.terminated:
        return [f"episode terminated at t={traj.t[-1]:.2f} s"]
    failures = [] if traj.steps == steps else [f"{traj.steps} steps, not {steps}"]
    position, heading = max_error_after(traj, bounds["settle"])
    if position > bounds["position_after"]:
        failures.append(f"max ||xi_e|| after {bounds['settle']} s = {position:.3g} m > {bounds['position_after']}")
    if "heading_after" in bounds and heading > bounds["heading_after"]:
        failures.append(f"max |theta_e| after {bounds['settle']} s = {heading:.3g} rad > {bounds['heading_after']}")
    final = float(np.hypot(*traj.tracking_error[-1, :2]))
    if final > bounds["final_position"]:
        failures.append(f"final ||xi_e|| = {final:.3g} m > {bounds['final_position']}")
    if "sse" in bounds:
        sse = sum_squared_error(traj)
        if np.any(sse > np.asarray(bounds["sse"])):
            failures.append(f"SSE {np.round(sse, 5).tolist()} exceeds {bounds['sse']} in some component")
    fallbacks = int(traj.fallback.sum())
    if fallbacks > bounds["max_fallbacks"]:
        failures.append(f"{fallbacks} solver fallbacks > {bounds['max_fallbacks']}")
    worst = float(traj.constraint_value.max())
    if worst > bounds["max_constraint"]:
        failures.append(f"constraint value {worst!r} > {bounds['max_constraint']}")
    cost = -traj.episode_return
    if "max_cost" in bounds and cost > bounds["max_cost"]:
        failures.append(f"closed-loop cost {cost:.6g} > {bounds['max_cost']}")
    return failures


@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_baseline_keeps_the_tracking_bounds(scenario):
    env = gym.make("WMRTrack-v0", **env_kwargs(scenario))
    traj = rollout(ADRCMPCPolicy.from_env(env), env, seed=0)
    failures = _failures(traj, THRESHOLDS[scenario], env.unwrapped.max_steps)
    assert not failures, f"{scenario}: " + "; ".join(failures)


@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_baseline_keeps_its_bounds_under_realistic_conditions(scenario):
    """Model mismatch, noise, a step of delay and 8 N m motors at once (wmr_gym.rules.REALISTIC_CONDITIONS)."""
    env = gym.make("WMRTrack-v0", **env_kwargs(scenario), **REALISTIC_CONDITIONS)
    traj = rollout(ADRCMPCPolicy.from_env(env), env, seed=0)
    failures = _failures(traj, THRESHOLDS["realistic"][scenario], env.unwrapped.max_steps)
    assert not failures, f"{scenario} (realistic): " + "; ".join(failures)
