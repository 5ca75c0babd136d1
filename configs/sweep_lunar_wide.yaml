# Issue 21, item 6: the main job's recipe (configs/lunar_default.yaml: the original code's
# noisy training, goal-blind, gamma 0.999) at a wide GPU collection shape, 16384 envs x 32
# steps (524288 transitions an update, 192 updates in 100.7M steps; the paper's update is
# 32768, 3052 updates). With 16 times fewer updates the multiplier, one Adam step an update,
# moves 16 times less at the paper's lagrange.lr, so the arms scale it (and the policy's lr).
#   ENVS=16384 ROLL=32 CHUNK=16 UNROLL=1 EXTRA="--set ppo.minibatch_size=4096" \
#   NAMES=wide bash benchmarks/device/recipe_sweeps.sh
# Not run yet: no GPU was lent on 2026-12-18 (docs/results.md).
seeds: [0]
variants:
  - {preset: lunar_default.yaml, name: wide_lambda_lr1e-3}
  - {preset: lunar_default.yaml, name: wide_lambda_lr1.6e-2, set: [lagrange.lr=0.016]}
  - preset: lunar_default.yaml
    name: wide_lambda_lr1.6e-2_lr3e-3
    set: [lagrange.lr=0.016, ppo.lr=0.003]
  - preset: lunar_default.yaml
    name: wide_goal_lambda_lr1.6e-2
    set: [lagrange.lr=0.016, copilot.sees_goal=true]
