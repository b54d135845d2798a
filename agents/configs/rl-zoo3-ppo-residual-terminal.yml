# rl-baselines3-zoo hyperparameters for WMRTrack-v0 in residual mode over the terminal controller (28), the
# settings of agents/configs/ppo-residual-terminal.toml, through rl-zoo3's env_wrapper:
#   python -m rl_zoo3.train --algo ppo --env WMRTrack-v0 --gym-packages wmr_gym \
#       -conf agents/configs/rl-zoo3-ppo-residual-terminal.yml
# rl-zoo3 does not zero the actor's last layer (wmr-train does), so its untrained agent is the base plus noise.
WMRTrack-v0:
  env_kwargs:
    scenario: random
    disturbance: random
    control_dt: 0.05
  env_wrapper:
    - agents.residual.ResidualWrapper:
        base: terminal
        residual_scale: 0.5
        residual_gate: 0.1
        residual_penalty: 0.05
  n_envs: 32
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=True, gamma=0.98)"
  learning_rate: !!float 2e-4
  n_steps: 128
  batch_size: 1024
  n_epochs: 5
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.0
  max_grad_norm: 0.5
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-1.5)"
