# PPO fine-tuning of the shipped residual agent `agent` (training/pretrained/agent.json), from
# the DAgger net of agent-train.yaml:
#   python -m lexbus.training.residual --config training/pretrained/agent-train.yaml --out runs/agent-dagger
#   python -m lexbus.training.finetune --config training/pretrained/agent-finetune.yaml --out runs/agent
# The shipped net is the run's checkpoint at 151,552 steps (runs/agent/checkpoints/agent-151552.npz),
# chosen on the validation seeds (docs/performance.md, "RL fine-tuning").
# Fields of lexbus.training.finetune.FinetuneConfig; episodes from the train seeds of the five
# target suites, in the agent's shield (override). Reward: lexbus.training.finetune.PassengerReward.
init: runs/agent-dagger
suites: [sudden-obstacle, lead-vehicle, red-light, pedestrians, mixed]
reward: {fall: 1.0, step: 0.05, comfort: 2.0, time: 2.0, margin: 1.0, margin_threshold: 0.3}
timesteps: 900000
n_envs: 2
value_warmup: 40000
log_std_init: -2.5
n_steps: 1024
batch_size: 256
n_epochs: 5
learning_rate: 3.0e-5
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.1
vf_hidden: [128, 128]
seed: 0
checkpoint_every: 150000
