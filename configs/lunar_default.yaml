# The main job (`python -m rsajax.train`): a goal-blind Lunar Lander copilot trained with a
# noisy surrogate pilot, from nothing but the repository. The pilot's expert is the
# project's own (models/experts/lunar_lander.npz, pilot.source: project; docs/pilots.md).
# The recipe is the paper-exact noisy preset (configs/paper/lunar_noisy.yaml: the
# original code's training) with the goal hidden from the copilot (copilot.sees_goal:
# false, what the paper claims) and gamma 0.999, the setting that buys back what hiding
# the goal costs (docs/results.md, "What hiding the goal costs"; docs/training.md, "The
# recipe").
# On a CPU it collects the paper's update as the paper did (32 envs x 1024 steps); on an
# accelerator the `on_accelerator` settings below apply (the same update, collected by
# more envs), and the driver says so before it compiles.
seed: 0
total_steps: 100000000
env:
  name: lunar_lander_general
  n_envs: 32
  fuel_term: true
pilot:
  kind: noisy
  source: project
  p_noise: 0.5
  shared_draws: true
copilot:
  sees_goal: false
ppo:
  rollout_steps: 1024
  minibatch_size: 256
  epochs: 4
  gamma: 0.999
  gae_lambda: 0.95
  clip: 0.2
  clip_value_loss: true
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
  lr: 1.0e-3
  adam_eps: 1.0e-5
  lr_decay_factor: 0.31622776601
  lr_decay_every: 20000000
  warmup_steps: 98304
  time_limit: terminal
  loss_form: separate
lagrange:
  method: lagrangian
  init: 10.0
  lr: 1.0e-3
  threshold: -50.0
  start_step: 1998848
log:
  updates_per_chunk: 1
  checkpoint_every_chunks: 10
on_accelerator:
  - env.n_envs=2048
  - ppo.rollout_steps=16
  - env.stagger_start=true
  - env.reset_pool=512
  - log.updates_per_chunk=28
  - log.checkpoint_every_chunks=4
