# The zero-cost affine world (envs/affine.py) with its scripted expert made noisy: a
# seconds-long smoke test of the whole trainer and the speed "ceiling" of the loop.
seed: 0
total_steps: 200000
env:
  name: affine
  n_envs: 32
  fuel_term: false
pilot:
  kind: noisy
  source: scripted
ppo:
  rollout_steps: 128
  minibatch_size: 256
  warmup_steps: 8192
lagrange:
  init: 20.0
  lr: 1e-3
  threshold: -15.0
  start_step: 20000
log:
  updates_per_chunk: 5
