# Shipped-agent config (training/pretrained/README.md): sac-shaped2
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
    net_arch:
    - 128
    - 128
  env_config:
    route_length: 400.0
    time_limit: 80.0
    obstacles:
      rate: 0.03
    reward:
      progress: 2.0
      passenger_step: 0.2
      passenger_fall: 2.0
  eval_env_config: {}
  shield:
    mode: none
    intervention_penalty: 0.3
    store_executed_action: true
    config: {}
  eval:
    freq: 20000
    episodes: 3
    final_episodes: 10
  checkpoint:
    freq: 25000
    save_replay_buffer: false
