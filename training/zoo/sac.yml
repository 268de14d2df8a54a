# rl-baselines3-zoo hyperparameters: SAC on the lexbus envs (one entry per env id).
#   python -m rl_zoo3.train --algo sac --env BusDecel-v0 --gym-packages lexbus.training.zoo \
#       -conf training/zoo/sac.yml
#   python -m rl_zoo3.train --algo sac --env BusDecelShielded-v0 --gym-packages lexbus.training.zoo \
#       -conf training/zoo/sac.yml
# BusDecelShielded-v0 (registered by lexbus.training.zoo) is BusDecel-v0 inside MPCShield; its
# env_kwargs are the env's `config` and the shield's (`shield`: ShieldConfig fields). See
# training/zoo/__init__.py. The observation is the scaled feature vector of BusFeatures.

# As training/configs/sac.yaml (`lexbus train --algo sac`): shorter routes than the default
# world (more terminal stops per step of experience), more obstacles, the default reward.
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
  learning_rate: !!float 3e-4
  buffer_size: 200000
  batch_size: 256
  learning_starts: 5000
  gamma: 0.99
  tau: 0.005
  train_freq: 2
  gradient_steps: 1
  ent_coef: auto
  policy_kwargs: "dict(net_arch=[128, 128])"

# As training/configs/sac-shaped2.yaml (the shipped `sac-shield`, trained for 100k steps): the
# shield projects the policy's jerk onto the safe set; progress is worth more, passenger steps
# and falls cost less, and every step the shield acts costs 0.3.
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
  learning_rate: !!float 3e-4
  buffer_size: 200000
  batch_size: 256
  learning_starts: 5000
  gamma: 0.99
  tau: 0.005
  train_freq: 2
  gradient_steps: 1
  ent_coef: auto
  policy_kwargs: "dict(net_arch=[128, 128])"
