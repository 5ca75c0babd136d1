# Copilot for the drone (trained in Drone Stabilizer, R_general) with the imitation surrogate
# pilot (spec-training.md, the drone's bracketed values). Pilot from the paper's release.
seed: 0
total_steps: 100000000
env:
  name: drone_stabilizer
  n_envs: 64
  fuel_term: false
pilot:
  kind: imitation
  source: release
  release_dir: ../shared/rsa_release
ppo:
  rollout_steps: 1024
  minibatch_size: 512
  epochs: 4
  warmup_steps: 500000
lagrange:
  method: lagrangian
  init: 10.0
  lr: 1e-3
  threshold: -0.875
  start_step: 5000000
