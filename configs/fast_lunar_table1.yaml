# Issue 33, item 3(b): Table I's three copilot rows from one fast GPU recipe, collected
# as 2048 envs x 16 steps (benchmarks/device/recipe_sweeps.sh, NAMES=fast). The recipe is
# each row's paper-exact preset (configs/paper/lunar_{laggy,noisy,imitation}.yaml: goal
# seen, the original's loss form, lambda and draws) with ppo.gamma=0.999, the one change
# under which every arm of the 2048 x 16 ablation landed (docs/results.md, "The hover").
#   python -m rsajax.sweep --config configs/fast_lunar_table1.yaml --run-dir RUN \
#       --set env.n_envs=2048 --set ppo.rollout_steps=16 --set env.stagger_start=true \
#       --set env.solver_unroll=8 --set env.reset_pool=512
seeds: [0, 1, 2]
variants:
  - {preset: paper/lunar_laggy.yaml, name: fast_laggy, set: [ppo.gamma=0.999]}
  - {preset: paper/lunar_noisy.yaml, name: fast_noisy, set: [ppo.gamma=0.999]}
  - {preset: paper/lunar_imitation.yaml, name: fast_imitation, set: [ppo.gamma=0.999]}
