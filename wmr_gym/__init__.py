"""WMRTrack: the wheeled mobile robot of the dual closed-loop ADRC+MPC paper as a Gymnasium environment.

``import wmr_gym`` registers ``WMRTrack-v0``; ``gym.make("wmr_gym:WMRTrack-v0")`` works without the import.
"""

from gymnasium.envs.registration import register, registry

from wmr_gym.disturbances import DISTURBANCES, NoDisturbance, PaperDisturbance, RandomDisturbance
from wmr_gym.env import WMRTrackEnv
from wmr_gym.model import CostWeights, RobotParams, diamond_to_velocity, velocity_to_diamond
from wmr_gym.observation import ObservationLayout
from wmr_gym.references import PAPER_SCENARIOS, SCENARIOS, Scenario
from wmr_gym.servo import SERVOS, ADRCGains, PIGains

__version__ = "0.1.0"

__all__ = [
    "ADRCGains",
    "CostWeights",
    "DISTURBANCES",
    "NoDisturbance",
    "ObservationLayout",
    "PAPER_SCENARIOS",
    "PIGains",
    "PaperDisturbance",
    "RandomDisturbance",
    "RobotParams",
    "SCENARIOS",
    "SERVOS",
    "Scenario",
    "WMRTrackEnv",
    "diamond_to_velocity",
    "velocity_to_diamond",
]

if "WMRTrack-v0" not in registry:
    # The env truncates at the scenario's duration itself, so no TimeLimit wrapper (max_episode_steps) is set.
    register(
        id="WMRTrack-v0", entry_point="wmr_gym.env:WMRTrackEnv", vector_entry_point="wmr_gym.vector:WMRTrackVectorEnv"
    )
