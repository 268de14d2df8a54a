# SAC on BusDecel-v0: lexbus train's config, modelled on rl-baselines3-zoo's
# files (rl-zoo3's own files: training/zoo/sac.yml).
# lexbus keys: env_config, eval_env_config, shield, eval, checkpoint (see training/train.py).
BusDecel-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 1
  normalize: false
  env_wrapper:
    - lexbus.training.features.BusFeatures
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 256
  learning_starts: 5000
  gamma: 0.99
  tau: 0.005
  train_freq: 2
  gradient_steps: 1
  ent_coef: auto
  policy_kwargs:
    net_arch: [128, 128]
  # training env: shorter routes (more terminal stops per step of experience), more obstacles
  env_config:
    route_length: 400.0
    time_limit: 80.0
    obstacles: {rate: 0.03}
  eval_env_config: {}
  shield:
    mode: none
    intervention_penalty: 0.05
    store_executed_action: true
    config: {}
  eval:
    freq: 20000
    episodes: 3
    final_episodes: 10
  checkpoint:
    freq: 25000
    save_replay_buffer: false
