# PPO on BusDecel-v0: lexbus train's config, modelled on rl-baselines3-zoo's
# files (rl-zoo3's own files: training/zoo/ppo.yml).
# lexbus keys: env_config, eval_env_config, shield, eval, checkpoint (see training/train.py).
# store_executed_action does not apply to PPO (on-policy: it must store what it sampled).
BusDecel-v0:
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 2
  normalize: "dict(norm_obs=False, norm_reward=True)"
  env_wrapper:
    - lexbus.training.features.BusFeatures
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [64, 64]}
    log_std_init: -1.0
  env_config:
    route_length: 400.0
    time_limit: 80.0
    obstacles: {rate: 0.03}
  eval_env_config: {}
  shield:
    mode: none
    intervention_penalty: 0.05
    store_executed_action: false
    config: {}
  eval:
    freq: 20000
    episodes: 3
    final_episodes: 10
  checkpoint:
    freq: 50000
    save_replay_buffer: false
