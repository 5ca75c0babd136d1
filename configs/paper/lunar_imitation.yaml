# Paper-exact Lunar Lander copilot, imitation pilot: the original training as the rsa repository's
# ppo/configs/ppo_lunar.gin and its code (ppo/constrained_residual_ppo.py, base_actors.py,
# residual_wrapper.py, lunar_lander/fuel_wrapper.py, the dl library's rollout) define it.
# What reproduces the original, beyond the values the paper states:
# - copilot.sees_goal: the copilot's policy and value nets took the whole normalised
#   observation, the pad's x (index 8) included;
# - ppo.time_limit terminal: the rollout masked the bootstrap after any episode end, so a
#   time-limit end (after 999 agent steps) was not bootstrapped;
# - ppo.loss_form separate: the value and entropy terms sat outside lambda / (1 + lambda);
# - pilot.shared_draws: the surrogate's coins (and the imitation pilot's model) were drawn
#   once per step for the whole batch of envs, and survived episode ends;
# - lagrange.init 20.0 and lagrange.lr 3.0e-3 (the gin file's lambda_init, lambda_lr);
# - warm-up and the multiplier's start counted as the original counted them: its step
#   counter had already added the update's rollout when the losses ran, so the first 3
#   updates (steps before < 98,304) trained the value alone, and lambda first moved in the
#   update whose steps before were 61 x 32,768 = 1,998,848;
# - the learning-rate decay factor 1/sqrt(10) = 0.31622776601 every 20M steps.
# What still differs, and why:
# - the world: this project's JAX Box2D-style solver, checked against Box2D (docs/lunar.md);
# - the original's actor sampled the residual from the step its own counter passed 100K,
#   about 50 steps into the 4th rollout (its counter also ticked at start-up and at each
#   rollout's closing value call); here the whole 4th rollout samples (the update, not
#   the step, is the unit of the schedule);
# - the original evaluated 100 episodes on its training envs every 1M steps (train.eval),
#   which reset the running episodes without a done (read from the dl code, not run);
#   not reproduced: training here is never interrupted;
# - the multiplier's loss counts the episodes that end in the minibatch; the original
#   counted transitions whose mask was 0, each end one transition later;
# - the log-std layer starts at zero here; the original zeroed only the mean layer and
#   left the log-std layer at a small orthogonal init (the initial std is about 1 in both);
# - advantages are normalised with (std + 1e-8), the original with (std + 1e-5);
# - the release holds 6 of the lunar people's BC models (bc0-bc5); the original repository
#   lists 8 (bc0-bc7), and its BCMultiActor used every folder it found. Switch
#   probability 0.001 as in the gin file.
seed: 0
total_steps: 100000000
env:
  name: lunar_lander_general
  n_envs: 32
  fuel_term: true
pilot:
  kind: imitation
  source: release
  release_dir: ../shared/rsa_release
  shared_draws: true
copilot:
  sees_goal: true
ppo:
  rollout_steps: 1024
  minibatch_size: 256
  epochs: 4
  gamma: 0.99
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
  huber_delta: 1.0
  normalize_advantages: true
  time_limit: terminal
  loss_form: separate
lagrange:
  method: lagrangian
  init: 20.0
  lr: 3.0e-3
  threshold: -155
  start_step: 1998848
