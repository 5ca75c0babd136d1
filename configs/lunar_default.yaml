# The default preset: runs on a fresh machine with only what ships in the repository.
# Lunar Lander copilot trained with a noisy surrogate pilot whose expert is the project's
# scripted lander controller (pilot.source: scripted; rsajax.crppo.scripted_lunar_expert),
# so no model files are needed. The other settings are the paper's (spec-training.md).
# For the paper's pilots (the released TD3 expert and BC models) use lunar_noisy.yaml etc.
seed: 0
total_steps: 100000000
env:
  name: lunar_lander_general
  n_envs: 32
  fuel_term: true
pilot:
  kind: noisy
  source: scripted
  p_noise: 0.5
ppo:
  rollout_steps: 1024
  minibatch_size: 256
  epochs: 4
  warmup_steps: 100000
lagrange:
  method: lagrangian
  init: 20.0
  lr: 1e-3
  threshold: -50.0
  start_step: 2000000
log:
  updates_per_chunk: 1
  checkpoint_every_chunks: 10
