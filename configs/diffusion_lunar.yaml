# The diffusion copilot of "To the Noise and Back" (Yoneda et al., RSS 2023) for Lunar Lander,
# and its IDA copilot (McMahan et al., NeurIPS 2024):
#   python -m rsajax.train_diffusion --config configs/diffusion_lunar.yaml \
#       --out models/copilots/lunar_diffusion.npz --ida-out models/copilots/lunar_ida.npz
# The expert is the paper's TD3 lunar expert (its critics are IDA's Q); the DDPM and its
# optimiser are the original's (T = 50, sigmoid betas 1e-4..0.26, 3 x 128, Adam 1e-3,
# batch 4096, 30k steps). The original kept 10M landed transitions; 4096 landed episodes
# here give about 1M.
world: lunar_lander
expert: release
seed: 0
data:
  n_episodes: 4096
  keep: success
  random_action_prob: 0.0
model:
  n_steps: 50
  beta_start: 1.0e-4
  beta_end: 0.26
  hidden: [128, 128, 128]
  gamma: 0.4
optim:
  steps: 30000
  batch_size: 4096
  learning_rate: 1.0e-3
  grad_clip: 1.0
ida:
  n_goals: 9
  margin: 0.99
  critic: q1
  gamma: 0.4
