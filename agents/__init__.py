"""SB3 agents for WMRTrack: command mode (the agent outputs the velocity command) and residual mode (the agent
adds a learned correction to a baseline's command), their training CLI (``wmr-train``) and the RL-versus-baseline
benchmark (``wmr-benchmark``).

Unlike ``wmr_gym`` and ``baselines``, this package imports torch and Stable-Baselines3.
"""

__all__: list[str] = []
