# Copilot for Lunar Lander trained with the noisy surrogate pilot (spec-training.md).
# The pilot is built on the paper's released models, read from pilot.release_dir.
seed: 0
total_steps: 100000000
env:
  name: lunar_lander_general
  n_envs: 32
  fuel_term: true
pilot:
  kind: noisy
  source: release
  release_dir: ../shared/rsa_release
ppo:
  rollout_steps: 1024
  minibatch_size: 256
  epochs: 4
  # gamma stays the spec's 0.99 (the default). With it this preset settles on a hover;
  # `--set ppo.gamma=0.999` trained the shipped lunar_noisy_gamma999*.npz copilots,
  # which land and meet the noisy copilot's targets (docs/training.md, "Six noisy seeds
  # at gamma 0.999").
  warmup_steps: 100000
lagrange:
  method: lagrangian
  init: 20.0
  lr: 1e-3
  threshold: -50
  start_step: 2000000
