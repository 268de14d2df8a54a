# Training config of the shipped residual agent `agent` (training/pretrained/agent.json):
#   python -m lexbus.training.residual --config training/pretrained/agent-train.yaml --out runs/agent
# Fields of lexbus.training.residual.ResidualConfig. Rollouts use the train seeds of the five
# target suites of evaluation/suites.yaml; the held-out report uses their validation seeds.
teacher: {policy: strict, speed_levels: settling, passenger_accel: 1.8, comfort_jerk: 1.0}
bound: 1.0
hidden: [128, 128]
activation: tanh
epochs: 30
batch_size: 1024
learning_rate: 0.001
suites: [sudden-obstacle, lead-vehicle, red-light, pedestrians, mixed]
bc_episodes: 40
dagger_iters: 8
dagger_episodes: 20
beta0: 0.5
heldout_episodes: 2
seed: 0
shield_mode: override
