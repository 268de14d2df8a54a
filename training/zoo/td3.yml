# rl-baselines3-zoo hyperparameters: TD3 on the lexbus envs (one entry per env id).
#   python -m rl_zoo3.train --algo td3 --env BusDecel-v0 --gym-packages lexbus.training.zoo \
#       -conf training/zoo/td3.yml
#   python -m rl_zoo3.train --algo td3 --env BusDecelShielded-v0 --gym-packages lexbus.training.zoo \
#       -conf training/zoo/td3.yml
# BusDecelShielded-v0 (registered by lexbus.training.zoo) is BusDecel-v0 inside MPCShield; its
# env_kwargs are the env's `config` and the shield's (`shield`: ShieldConfig fields). See
# training/zoo/__init__.py. The observation is the scaled feature vector of BusFeatures.

# As training/configs/td3.yaml (`lexbus train --algo td3`).
BusDecel-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 1
  normalize: false
  env_kwargs:
    config:
      route_length: 400.0
      time_limit: 80.0
      obstacles: {rate: 0.03}
  env_wrapper:
    - lexbus.training.zoo.ZooTrainSeeds
    - lexbus.training.features.BusFeatures
  callback: lexbus.training.zoo.BusStatsCallback
  learning_rate: !!float 1e-3
  buffer_size: 200000
  batch_size: 256
  learning_starts: 5000
  gamma: 0.99
  tau: 0.005
  train_freq: 2
  gradient_steps: 1
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[128, 128])"

# The reward shaping and intervention penalty of the shipped shielded agents
# (training/configs/*-shaped2.yaml); not tuned for TD3 (no shielded TD3 agent is shipped).
BusDecelShielded-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 1
  normalize: false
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
  learning_rate: !!float 1e-3
  buffer_size: 200000
  batch_size: 256
  learning_starts: 5000
  gamma: 0.99
  tau: 0.005
  train_freq: 2
  gradient_steps: 1
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[128, 128])"
