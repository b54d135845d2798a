"""Baselines for WMRTrack: the paper's ADRC+MPC outer loop and its terminal controller (28), as policies with
SB3's ``predict``; and the rollout and metrics that measure every policy the same way.

Nothing here imports torch or SB3.
"""

from baselines.metrics import PAPER_LANE_CHANGE_SSE, episode_metrics, sum_squared_error, summarize
from baselines.mpc import ADRCMPCPolicy, MPCConfig
from baselines.policies import BASELINES, make_baseline
from baselines.rollout import Trajectory, rollout
from baselines.terminal_controller import TerminalControllerPolicy, terminal_control

__all__ = [
    "ADRCMPCPolicy",
    "BASELINES",
    "MPCConfig",
    "PAPER_LANE_CHANGE_SSE",
    "TerminalControllerPolicy",
    "Trajectory",
    "episode_metrics",
    "make_baseline",
    "rollout",
    "summarize",
    "sum_squared_error",
    "terminal_control",
]
