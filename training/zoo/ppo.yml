# rl-baselines3-zoo hyperparameters: PPO on the lexbus envs (one entry per env id).
#   python -m rl_zoo3.train --algo ppo --env BusDecel-v0 --gym-packages lexbus.training.zoo \
#       -conf training/zoo/ppo.yml
#   python -m rl_zoo3.train --algo ppo --env BusDecelShielded-v0 --gym-packages lexbus.training.zoo \
#       -conf training/zoo/ppo.yml
# BusDecelShielded-v0 (registered by lexbus.training.zoo) is BusDecel-v0 inside MPCShield; its
# env_kwargs are the env's `config` and the shield's (`shield`: ShieldConfig fields). See
# training/zoo/__init__.py. The observation is the scaled feature vector of BusFeatures; the two
# envs step in one process (add `--vec-env subproc` for one process each).

# As training/configs/ppo.yaml (`lexbus train --algo ppo`): VecNormalize on the reward only.
BusDecel-v0:
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 2
  normalize: "dict(norm_obs=False, norm_reward=True)"
  env_kwargs:
    config:
      route_length: 400.0
      time_limit: 80.0
      obstacles: {rate: 0.03}
  env_wrapper:
    - lexbus.training.zoo.ZooTrainSeeds
    - lexbus.training.features.BusFeatures
  callback: lexbus.training.zoo.BusStatsCallback
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=dict(pi=[64, 64], vf=[64, 64]))"

# As training/configs/ppo-shaped2.yaml (the shipped `ppo-shield`, trained for 200k steps).
BusDecelShielded-v0:
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 2
  normalize: "dict(norm_obs=False, norm_reward=True)"
  env_kwargs:
    config:
      route_length: 400.0
      time_limit: 80.0
      obstacles: {rate: 0.03}
      reward: {progress: 2.0, passenger_step: 0.2, passenger_fall: 2.0}
    shield:
      mode: project
      intervention_penalty: 0.3
  env_wrapper:
    - lexbus.training.zoo.ZooTrainSeeds
    - lexbus.training.features.BusFeatures
  callback: lexbus.training.zoo.BusStatsCallback
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
