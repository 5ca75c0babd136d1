# Paper-exact drone copilot, noisy pilot: the original training as the rsa repository's
# ppo/configs/ppo_drone_noisy.gin and its code (ppo/constrained_residual_ppo.py, ppo/actor.py,
# base_actors.py, residual_wrapper.py, drone_sim/env.py, drone_sim/__init__.py, the dl
# library's rollout) define it.
# What reproduces the original, beyond the values the paper states:
# - env.name drone_stabilizer_paper: Drone Stabilizer (R_general: shaping difference, crash
#   -10, the target never ends an episode; drone_sim/env.py, class DroneStabilizer) with the
#   reference simulator's Coriolis error switched on (coriolis_quirk 1.0, envs/registry.py),
#   the dynamics the original copilot and the released pilots were trained in;
# - episode length: gym's TimeLimit of 1000 agent steps (max_episode_steps in
#   drone_sim/__init__.py; the env's own MAX_NUM_STEPS of 1500 in drone_sim/env.py is never
#   reached), counted from reset as envs/drone.py counts it: the same 1000 steps;
# - ppo.time_limit terminal: that time-limit end reached the rollout as a plain done, and the
#   dl library's rollout multiplied the bootstrap by a mask that is 0 after any done, so it
#   was not bootstrapped;
# - copilot.sees_goal: the copilot's policy and value nets took the whole normalised
#   15-value observation (ppo/actor.py concatenates it with the pilot's action), the target
#   vector (indices 12-14) included: DroneStabilizer keeps the goal in the state;
# - ppo.loss_form separate: the value and entropy terms sat outside lambda / (1 + lambda)
#   (ppo/constrained_residual_ppo.py, loss);
# - pilot.shared_draws: base_actors.py draws the surrogate's coin once per step for the
#   whole batch of 64 envs, and keeps the laggy pilot's held action and the imitation
#   pilot's model across episode ends;
# - lagrange.init 10.0 (lambda_init 10: not below 10, so stored as the parameter itself)
#   and lagrange.lr 1.0e-3 (lambda_lr); the multiplier's Adam shares the copilot's
#   betas (0.9, 0.999) and eps 1e-5 (optim.Adam bindings);
# - lagrange.threshold -0.875 (reward_threshold);
# - warm-up and the multiplier's start counted as the original counted them: its step
#   counter had already added the update's rollout (64 x 1024 = 65,536 steps) when the
#   losses ran, so with policy_training_start 500,000 the first 7 updates (steps before
#   < 458,752 = 7 x 65,536) trained the value alone, and with lambda_training_start
#   5,000,000 lambda first moved in the update whose steps before were
#   76 x 65,536 = 4,980,736;
# - learning-rate decay: both rates x 0.31622776601 (lr_decay_rate) every 20M steps
#   (lr_decay_freq), read from the steps before the update, as here;
# - 64 envs x 1024 steps, minibatch 512, 4 epochs, gamma 0.99, GAE 0.95, clip 0.2 (the
#   value loss clipped by the same amount), ent 0.01, vf 0.5, grad norm 0.5 over both
#   nets, Adam lr 1e-3 eps 1e-5, Huber (SmoothL1, beta 1) penalty, advantages normalised
#   (norm_advantages); 100M steps = 1526 updates = 100,007,936 steps, the step count of
#   the released copilot's checkpoint (ppo/models/pretrained_drone/ckpts/100007936.pt).
# What still differs, and why (none of it has a config key):
# - the world: MuJoCo MJX's semi-implicit Euler step in place of the reference's explicit
#   Euler (outcome rates move by <= 0.03, docs/drone.md), and every step, the first
#   included, is rewarded with the shaping difference from the reset state, where the
#   reference gave its first step no shaping term (the first state's shaping, ~0.01 for
#   a typical first step, docs/drone.md);
# - the original's actor sampled the residual from the step its own counter passed 500K:
#   that counter also advanced on the rollout's closing value call (and once at start-up)
#   in the dl rollout code, so the first 637 of the 8th rollout's 1024 steps still used
#   the mean (645 if only rollout steps counted); here the whole 8th rollout samples (the
#   update, not the step, is the unit of the schedule);
# - the original evaluated 100 episodes every 1M steps (train.eval, eval_period) on the
#   training envs themselves: dl's rl_evaluate starts with a reset, which cut the 64
#   running episodes without a done, and the next rollout began from the observation
#   stored before the evaluation; this trainer never touches its training envs;
# - the multiplier's episode count: the original counted transitions whose observation
#   opened an episode (mask 0), i.e. each end one transition late (an end on a rollout's
#   last step falls into the next rollout); here the ending transition is counted;
# - advantages are normalised with (std + 1e-8), the original with (std + 1e-5);
# - the copilot's log-std layer starts at zero here; the original zeroed only the mean
#   layer (ppo/actor.py) and left the log-std layer to dl's DiagGaussian initialiser
#   (orthogonal, gain 0.01, bias 0, in the dl versions that could be read);
# - random streams: JAX keys instead of numpy/torch seeded with train.seed 0;
# - (the same as the original) the expert is the released drone PPO model, sampled and
#   not clipped as DroneReacherActor handed it on (drone_reacher_agent);
#   noise probability 0.5 (NoisyActor.eps).
seed: 0
total_steps: 100000000
env:
  name: drone_stabilizer_paper
  n_envs: 64
  stagger_start: false
  fuel_term: false
pilot:
  kind: noisy
  source: release
  release_dir: ../shared/rsa_release
  p_noise: 0.5
  shared_draws: true
copilot:
  sees_goal: true
ppo:
  rollout_steps: 1024
  minibatch_size: 512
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
  warmup_steps: 458752
  huber_delta: 1.0
  hidden: [128, 128]
  normalize_advantages: true
  time_limit: terminal
  loss_form: separate
lagrange:
  method: lagrangian
  init: 10.0
  lr: 1.0e-3
  threshold: -0.875
  start_step: 4980736
