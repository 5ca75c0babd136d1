# Brax PPO settings for the Lunar Reacher expert (python -m rsajax.experts train
# --env lunar_reacher); fields: rsajax.pilots.expert_training.ExpertConfig, unknown keys are errors.
# Sized for a GPU: 262,144 env steps per update (2048 envs x 32 steps x 4 unrolls),
# 32 minibatches x 4 passes = 128 gradient steps per update.
env: lunar_reacher
seed: 0
num_timesteps: 100000000
num_envs: 2048
unroll_length: 32
batch_size: 256
num_minibatches: 32
num_updates_per_batch: 4
learning_rate: 3.0e-4
entropy_cost: 5.0e-3
# no landing rule: the target is reached in flight; 100 steps ahead
discounting: 0.99
gae_lambda: 0.95
clipping_epsilon: 0.2
reward_scaling: 0.1
max_grad_norm: 1.0
hidden: [256, 256]
value_hidden: [256, 256]
num_evals: 25
input_clip: 10.0
