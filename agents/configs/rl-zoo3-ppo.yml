# rl-baselines3-zoo hyperparameters for WMRTrack-v0, the settings of agents/configs/ppo-command.toml:
#   python -m rl_zoo3.train --algo ppo --env WMRTrack-v0 --gym-packages wmr_gym -conf agents/configs/rl-zoo3-ppo.yml
# (add -n 20000 for a quick try). rl-zoo3 builds a DummyVecEnv of single envs, so it runs at the single env's
# speed; wmr-train uses the native vector env (several times faster) with the same hyperparameters.
WMRTrack-v0:
  env_kwargs:
    scenario: random
    disturbance: random
    control_dt: 0.05
  n_envs: 32
  n_timesteps: !!float 3e6
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=True, gamma=0.98)"
  learning_rate: !!float 3e-4
  n_steps: 128
  batch_size: 1024
  n_epochs: 5
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-0.5)"
