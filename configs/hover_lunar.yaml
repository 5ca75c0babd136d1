# Issue 33, item 2: why the paper-exact lunar copilots hover at gamma 0.99 when the
# paper's update (32768 transitions) is collected as 2048 envs x 16 steps. Everything is
# the paper-exact preset (configs/paper/lunar_{noisy,imitation}.yaml: goal seen, gamma
# 0.99, lambda 10 / 20, terminal time limits, the original loss form); one factor changes
# at a time. This file holds the arms that differ only in sweepable keys; the collection
# shape (env.n_envs x ppo.rollout_steps) and env.stagger_start come from the command line
# (benchmarks/device/recipe_sweeps.sh, NAMES=hover16 ...; docs/results.md, "The hover"):
#   python -m rsajax.sweep --config configs/hover_lunar.yaml --run-dir RUN \
#       --set env.n_envs=2048 --set ppo.rollout_steps=16 --set env.stagger_start=true \
#       --set total_steps=40370176
seeds: [0, 1, 2]
variants:
  # the control: the paper's pilot draws, one coin (one person) per step for the batch
  - {preset: paper/lunar_noisy.yaml, name: noisy}
  # per-env draws: every env its own coin each step (the same marginal process per env)
  - {preset: paper/lunar_noisy.yaml, name: noisy_perenv, set: [pilot.shared_draws=false]}
  # the multiplier's learning rate a tenth of the paper's: lambda winds up ten times more
  # slowly while J is below d, so the residual penalty keeps its weight for longer
  - {preset: paper/lunar_noisy.yaml, name: noisy_lambda_lr1e-4, set: [lagrange.lr=1.0e-4]}
  # the imitation row with per-env draws: each env its own person, switched alone
  - preset: paper/lunar_imitation.yaml
    name: imitation_perenv
    set: [pilot.shared_draws=false]
